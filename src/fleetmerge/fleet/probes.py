"""Each robot's probe for the mergers that read its data (``fleetmerge.merge.activations``), and
what those mergers move beyond an ordinary one-shot merge."""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from typing import Any

import torch

from fleetmerge.fleet.methods import FleetMethod
from fleetmerge.fleet.robot import Robot, Update, derive_seed
from fleetmerge.merge import Probe, Trace
from fleetmerge.policies import PolicyConfig, RecurrentCore
from fleetmerge.policies.probe import trace_core
from fleetmerge.symmetry.spec import Params

__all__ = [
    "PROBE_WINDOWS",
    "gram_bytes",
    "probe_bytes",
    "probe_round_bytes",
    "robot_probe",
    "round_probe_seed",
]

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


def round_probe_seed(seed: int, robot: int) -> int:
    """The seed of ``robot``'s windows for a probe merger's rounds in a run of ``seed`` (in process
    and on Flower, where the server sends it to the node)."""
    return derive_seed(seed, "rounds", "probe", robot)


def gram_bytes(weights: Iterable[torch.Tensor], robots: int) -> int:
    """What ``robots`` robots send for a least-squares merge of ``weights``: one Gram matrix of each
    2-D weight's inputs and a constant, float64 (as :func:`fleetmerge.merge.activations.input_grams`
    makes it and a round's update carries it)."""
    return robots * 8 * sum((w.shape[1] + 1) ** 2 for w in weights if w.dim() == 2)


def probe_bytes(method: FleetMethod, config: PolicyConfig, param_bytes: int, robots: int) -> int:
    """What a probe merger moves beyond each robot's upload and the merge's download: the reference
    policy down to every robot (activation matching; FLEET-MERGE's alignment counts its own), and
    each robot's Gram matrices up for a least-squares merge."""
    extra = robots * param_bytes if method.reference_down else 0
    if method.grams:
        extra += gram_bytes(RecurrentCore(config).state_dict().values(), robots)
    return extra


def probe_round_bytes(info: Mapping[str, Any], updates: Iterable[Update]) -> int:
    """What a probe merger's round moves beyond the updates' weights: the robots already hold the
    broadcast they align to, so activation matching moves nothing more; RegMean's robots send their
    Gram matrices (the bytes of those the updates carry); a zip moves what its steps did
    (``moved_bytes``)."""
    sent = sum(g.numel() * g.element_size() for u in updates for g in u.grams.values())
    return int(info.get("moved_bytes", 0)) + sent
