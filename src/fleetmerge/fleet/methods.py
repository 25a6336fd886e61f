"""The fleet's merge methods, resolved once from :data:`fleetmerge.merge.MERGERS`.

Every place a fleet merges (the server's round, the one-shot merge of policies trained apart, an
independent start's first round, the Flower strategy) calls :func:`merge_models` with what it knows
(its seed, the alignment settings, the anchor, the robots' losses), and each merger takes the part of
that context it uses (:data:`METHODS`). :func:`aligns_on_robot` is the one predicate for whether
the robots align their own update on their data before they send it.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any, Literal

import torch

from fleetmerge.merge import MERGERS, AlignConfig, LossFn, MergeResult, Probe
from fleetmerge.symmetry import PermutationSpec
from fleetmerge.symmetry.spec import Params

AnchorMode = Literal["auto", "anchor", "leave_one_out"]


@dataclass(frozen=True)
class MergeContext:
    """What a fleet knows when it merges; each method takes the part it uses."""

    seed: int = 0
    align: AlignConfig = AlignConfig()
    anchor: Mapping[str, torch.Tensor] | None = None
    anchor_mode: AnchorMode = "auto"
    loss_fns: Sequence[LossFn] | None = None
    guard_fns: Sequence[Callable[[Params], float]] | None = None
    probes: Sequence[Probe] | None = None
    """One per model: its robot's data behind ``probe(params) -> Trace`` (the probe mergers)."""


@dataclass(frozen=True)
class FleetMethod:
    """A merger as a fleet runs it."""

    merger: str
    """Its name in :data:`fleetmerge.merge.MERGERS`."""
    options: Callable[[MergeContext], dict[str, Any]]
    """The merger's keyword options from the fleet's context."""
    data_alignment: bool = False
    """It can align each robot's update on that robot's data (FLEET-MERGE's data objective)."""
    probes: bool = False
    """It reads each robot's data through a probe (``MergeContext.probes``)."""
    reference_down: bool = False
    """It sends a reference policy to every robot before they align (activation matching)."""
    grams: bool = False
    """Each robot sends the Gram matrices of its layers' inputs (a least-squares merge)."""
    robot_round: bool = False
    """In a round from the broadcast, each robot aligns its update to it on its own windows and
    sends that (with its Gram matrices where ``grams``); the server only combines
    (``fleet.server.merge_updates``), in process and on Flower alike."""


def _fleet_merge_options(context: MergeContext) -> dict[str, Any]:
    return {
        "anchor": context.anchor,
        "anchor_mode": context.anchor_mode,
        "loss_fns": context.loss_fns,
        "guard_fns": context.guard_fns,
        "config": context.align,
        "seed": context.seed,
    }


def _probe_options(context: MergeContext) -> dict[str, Any]:
    return {"probes": context.probes, "anchor": context.anchor, "margin": context.align.match_margin}


METHODS: Mapping[str, FleetMethod] = {
    "fedavg": FleetMethod("fedavg", lambda context: {}),
    "git_rebasin": FleetMethod("git_rebasin", lambda context: {"seed": context.seed}),
    "fleet_merge": FleetMethod("fleet_merge", _fleet_merge_options, data_alignment=True),
    "activation_match": FleetMethod(
        "activation_match", _probe_options, probes=True, reference_down=True, robot_round=True
    ),
    "regmean": FleetMethod(
        "regmean", _probe_options, probes=True, reference_down=True, grams=True, robot_round=True
    ),
    "fleet_merge_regmean": FleetMethod(
        "fleet_merge_regmean",
        lambda context: {**_fleet_merge_options(context), "probes": context.probes},
        data_alignment=True,
        probes=True,
        grams=True,
    ),
    "zip_merge": FleetMethod("zip_merge", lambda context: {"probes": context.probes}, probes=True),
    "regmean_sequential": FleetMethod(
        "regmean_sequential", _probe_options, probes=True, reference_down=True, grams=True
    ),
}
"""Merge method name -> how a fleet runs it."""


def fleet_method(name: str) -> FleetMethod:
    """The method called ``name``; an unknown name lists the valid ones."""
    try:
        return METHODS[name]
    except KeyError:
        raise ValueError(f"unknown merge method {name!r}; choose one of {sorted(METHODS)}") from None


def aligns_on_robot(method: str, align_on_robot: bool) -> bool:
    """Whether the robots align their update on their own data before sending it (then the server
    averages what they send)."""
    return align_on_robot and fleet_method(method).data_alignment


def uses_probes(method: str) -> bool:
    """Whether ``method`` reads the robots' data through probes (then the fleet builds them)."""
    return fleet_method(method).probes


def merge_models(
    method: str,
    spec: PermutationSpec,
    models: Sequence[Mapping[str, torch.Tensor]],
    weights: Sequence[float] | None,
    context: MergeContext,
) -> MergeResult:
    """``models`` merged by ``method``'s merger, with the options it takes from ``context``."""
    chosen = fleet_method(method)
    return MERGERS[chosen.merger](spec, models, weights, **chosen.options(context))
