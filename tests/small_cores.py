"""Tiny recurrent cores, their probes and the output gap: shared by the probe mergers' tests."""

from __future__ import annotations

import torch

from fleetmerge.policies import RecurrentCore
from fleetmerge.policies.core import PolicyConfig
from fleetmerge.policies.probe import trace_core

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
