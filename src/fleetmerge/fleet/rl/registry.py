"""The RL fleet's benchmarks by name: :data:`FAMILIES`, and :func:`resolve_rl`, which splits
``FleetConfig.options`` between the family's settings and the learner's
:class:`fleetmerge.fleet.rl.config.RLConfig`."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import fields
from typing import Any

from fleetmerge.fleet.options import check_options
from fleetmerge.fleet.rl.config import RLConfig
from fleetmerge.fleet.rl.family import CartPoleFamily, EnvFamily


def _metaworld_family() -> type:
    from fleetmerge.fleet.rl.metaworld import MetaWorldFamily

    return MetaWorldFamily


FAMILIES: Mapping[str, Any] = {"cartpole": lambda: CartPoleFamily, "metaworld-rl": _metaworld_family}
"""Benchmark name -> the family's class (imported on use: Meta-World is an optional extra)."""


def resolve_rl(benchmark: str, options: Mapping[str, Any]) -> tuple[EnvFamily, RLConfig]:
    """The family and learner settings of ``options``; an unknown key raises, listing the valid ones."""
    if benchmark not in FAMILIES:
        raise ValueError(f"no RL benchmark {benchmark!r}; choose one of {sorted(FAMILIES)}")
    cls = FAMILIES[benchmark]()
    family_keys = {f.name for f in fields(cls) if f.init} - {"name"}
    learner_keys = {f.name for f in fields(RLConfig)}
    unknown = sorted(set(options) - family_keys - learner_keys)
    if unknown:
        raise ValueError(
            f"{benchmark} has no options {unknown}; it knows {sorted(family_keys | learner_keys)}"
        )
    family_options = {k: v for k, v in options.items() if k in family_keys}
    learner_options = {k: v for k, v in options.items() if k in learner_keys}
    check_options(cls, family_options, benchmark, fixed=("name",))
    check_options(RLConfig, learner_options, benchmark)
    family = cls(**family_options)
    rl = RLConfig(**learner_options)
    return family, rl
