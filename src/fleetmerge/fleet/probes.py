"""Each robot's probe for the mergers that read its data (``fleetmerge.merge.activations``), and
what those mergers move beyond an ordinary one-shot merge."""

from __future__ import annotations

import torch

from fleetmerge.fleet.methods import FleetMethod
from fleetmerge.fleet.robot import Robot
from fleetmerge.merge import Probe, Trace
from fleetmerge.policies import PolicyConfig, RecurrentCore
from fleetmerge.policies.probe import trace_core
from fleetmerge.symmetry.spec import Params

__all__ = ["PROBE_WINDOWS", "probe_bytes", "robot_probe"]

PROBE_WINDOWS = 256
"""Windows of its own data each robot runs the models over for a probe merger."""


def robot_probe(robot: Robot, config: PolicyConfig, device: torch.device, seed: int) -> Probe:
    """``robot``'s probe: a model run over :data:`PROBE_WINDOWS` fixed windows of its own data
    (drawn with ``seed``)."""
    batch = robot.sample(PROBE_WINDOWS, torch.Generator().manual_seed(seed))
    core = RecurrentCore(config).to(device)
    obs, mask = batch.obs["state"], batch.mask

    checked = False

    def probe(params: Params) -> Trace:
        nonlocal checked
        trace = trace_core(core, params, obs, mask, check=not checked)  # the layout, checked once
        checked = True
        trace.units = {k: [s.cpu() for s in v] for k, v in trace.units.items()}
        trace.inputs = {k: v.cpu() for k, v in trace.inputs.items()}
        return trace

    return probe


def probe_bytes(method: FleetMethod, config: PolicyConfig, param_bytes: int, robots: int) -> int:
    """What a probe merger moves beyond each robot's upload and the merge's download: the reference
    policy down to every robot (activation matching; FLEET-MERGE's alignment counts its own), and
    each robot's Gram matrices up (float32) for a least-squares merge."""
    extra = robots * param_bytes if method.reference_down else 0
    if method.grams:
        weights = RecurrentCore(config).state_dict().values()
        extra += robots * 4 * sum((v.shape[1] + 1) ** 2 for v in weights if v.dim() == 2)
    return extra
