"""Each robot's probe for the mergers that read its data (``fleetmerge.merge.activations``), and
what those mergers move beyond an ordinary one-shot merge."""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from typing import Any

import torch

from fleetmerge.fleet.methods import FleetMethod, fleet_method
from fleetmerge.fleet.robot import Robot
from fleetmerge.merge import Probe, Trace
from fleetmerge.policies import PolicyConfig, RecurrentCore
from fleetmerge.policies.probe import trace_core
from fleetmerge.symmetry.spec import Params

__all__ = ["PROBE_WINDOWS", "gram_bytes", "probe_bytes", "probe_round_bytes", "robot_probe"]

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


def gram_bytes(weights: Iterable[torch.Tensor], robots: int) -> int:
    """What ``robots`` robots send for a least-squares merge of ``weights``: one Gram matrix of each
    2-D weight's inputs and a constant, float32."""
    return robots * 4 * sum((w.shape[1] + 1) ** 2 for w in weights if w.dim() == 2)


def probe_bytes(method: FleetMethod, config: PolicyConfig, param_bytes: int, robots: int) -> int:
    """What a probe merger moves beyond each robot's upload and the merge's download: the reference
    policy down to every robot (activation matching; FLEET-MERGE's alignment counts its own), and
    each robot's Gram matrices up for a least-squares merge."""
    extra = robots * param_bytes if method.reference_down else 0
    if method.grams:
        extra += gram_bytes(RecurrentCore(config).state_dict().values(), robots)
    return extra


def probe_round_bytes(
    method: str, model: Mapping[str, torch.Tensor], info: Mapping[str, Any], robots: int
) -> int:
    """What a probe merger's round moves beyond the updates: the robots already hold the broadcast
    they were matched to, so activation matching moves nothing more; RegMean's robots send the Gram
    matrices of the weights it solved; a zip moves what its steps did (``moved_bytes``)."""
    extra = int(info.get("moved_bytes", 0))
    if fleet_method(method).grams:
        extra += gram_bytes((model[key] for key in info.get("least_squares", [])), robots)
    return extra
