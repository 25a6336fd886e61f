"""Tiny recurrent cores, their probes and the output gap: shared by the probe mergers' tests."""

from __future__ import annotations

from typing import Any

import torch
from hypothesis import strategies as st

from fleetmerge.policies import RecurrentCore
from fleetmerge.policies.core import PolicyConfig
from fleetmerge.policies.probe import trace_core
from fleetmerge.symmetry import apply_permutation, random_perms

TOLERANCE = 1e-4


def small_core(kind: str, layers: int, pointnet: bool, seed: int) -> RecurrentCore:
    """A tiny recurrent core (7 units) of ``kind``, with an MLP or a PointNet encoder."""
    torch.manual_seed(seed)
    if pointnet:
        config = PolicyConfig(4 * 3 + 2, 2, encoder=(6, 5), hidden=7, layers=layers, core=kind,
                              encoder_type="pointnet", points=4, point_channels=3)  # fmt: skip
    else:
        config = PolicyConfig(5, 2, encoder=(6,), hidden=7, layers=layers, head=(4,), core=kind)
    return RecurrentCore(config)


def probe_of(core: RecurrentCore, seed: int):  # type: ignore[no-untyped-def]
    """A probe over 16 random windows of 6 steps (4 of them cut short) drawn with ``seed``."""
    generator = torch.Generator().manual_seed(seed)
    obs = torch.randn(16, 6, core.config.obs_dim, generator=generator)
    mask = torch.ones(16, 6, dtype=torch.bool)
    mask[:4, 4:] = False
    work = RecurrentCore(core.config)
    return lambda params: trace_core(work, params, obs, mask)


def output_gap(core: RecurrentCore, a: dict, b: dict) -> float:  # type: ignore[type-arg]
    """The largest difference between the outputs of ``core`` with weights ``a`` and ``b``."""
    obs = torch.randn(4, 5, core.config.obs_dim, generator=torch.Generator().manual_seed(99))
    one, two = RecurrentCore(core.config), RecurrentCore(core.config)
    one.load_state_dict(a)
    two.load_state_dict(b)
    with torch.no_grad():
        return float((one(obs)[0] - two(obs)[0]).abs().max())


CORE_CASES = {
    "kind": st.sampled_from(["lstm", "gru"]),
    "layers": st.sampled_from([1, 2]),
    "pointnet": st.booleans(),
    "n": st.sampled_from([2, 3, 5]),
    "seed": st.integers(0, 10_000),
    "order": st.randoms(use_true_random=False),
}
"""The hypothesis cases of the permuted-copies properties: core, fleet size, seed and model order."""


def permuted_copies(
    case: dict[str, Any],
) -> tuple[RecurrentCore, Any, dict[str, torch.Tensor], list[Any], list[Any]]:
    """``case``'s core, its spec and weights, ``n`` copies of it (all but one randomly permuted) in
    the case's order, and one probe per copy."""
    core = small_core(case["kind"], case["layers"], case["pointnet"], case["seed"])
    spec, theta = core.permutation_spec(), core.state_dict()
    generator = torch.Generator().manual_seed(case["seed"] + 1)
    copies = [theta] + [
        apply_permutation(spec, random_perms(spec, generator), theta) for _ in range(case["n"] - 1)
    ]
    case["order"].shuffle(copies)
    probes = [probe_of(core, case["seed"] + i) for i in range(len(copies))]
    return core, spec, theta, copies, probes


def gram_updates(
    anchor: dict[str, torch.Tensor], generator: torch.Generator, step: float, counts: list[int]
) -> list[Any]:
    """One ``Update`` a robot (``counts``: their sample counts) that moved every weight of ``anchor``
    by ``step`` times Gaussian noise and carries a random Gram matrix (of 50 random samples and a
    constant) for each 2-D weight: a RegMean round's replies, by hand."""
    from fleetmerge.fleet.robot import Update

    updates = []
    for robot, count in enumerate(counts):
        params = {k: v + step * torch.randn(v.shape, generator=generator) for k, v in anchor.items()}
        grams = {}
        for key, weight in anchor.items():
            if weight.dim() == 2:
                x = torch.randn(50, weight.shape[1] + 1, generator=generator, dtype=torch.float64)
                grams[key] = x.T @ x / 50
        updates.append(Update(robot, params, count, {}, grams))
    return updates
