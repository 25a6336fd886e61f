"""The server step: validate robots' updates, merge the accepted ones into the next anchor.

A pure function of serialisable inputs (the anchor, the updates, the method) used by the
in-process fleet and by the Flower strategy alike; then, optionally, a server optimiser that
treats ``anchor - merged`` as a pseudo-gradient (FedAvgM, FedAdam; :func:`server_step`).
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field, replace
from typing import Any, Literal

import numpy as np
import torch

from fleetmerge.fleet.config import UPDATE_BOUND, ServerOptConfig
from fleetmerge.fleet.direction import ScreenMemory, direction_screen
from fleetmerge.fleet.methods import MergeContext, aligns_on_robot, fleet_method, merge_models
from fleetmerge.fleet.probes import probe_round_bytes
from fleetmerge.fleet.robot import Update
from fleetmerge.fleet.store import RunStore
from fleetmerge.merge import AlignConfig, MergeInputError, MergeResult, Probe, check_models, fedavg
from fleetmerge.merge.activations import check_grams, least_squares_merge
from fleetmerge.merge.average import distance, interpolate
from fleetmerge.merge.result import normalise_weights
from fleetmerge.merge.robust import aligned_models, robust_average
from fleetmerge.symmetry import PermutationSpec
from fleetmerge.symmetry.spec import Params, identity_perms

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class Rejection:
    """An update the server refused (or, in ``ServerResult.bounded``, scaled down), and why."""

    robot: int
    reason: str


@dataclass
class ServerResult:
    params: Params
    accepted: list[int]
    rejected: list[Rejection]
    info: dict[str, Any] = field(default_factory=dict)
    bounded: list[Rejection] = field(default_factory=list)
    """Accepted updates the server scaled down to the round's bound (:func:`screen_updates`)."""
    max_ratio: float | None = None
    """The farthest kept update's distance from the anchor over the round's median (``None``: not
    screened, or fewer than three updates)."""


ALIGN_METRICS = (
    "align/moved_fraction",
    "align/proposed_fraction",
    "align/guard_rejected",
    "align/skipped",
    "align/start_fraction",
    "align/matched_correlation",
)
"""Robot-side alignment metrics a round record averages over its robots (``align/skipped``: the
fraction whose weight-matching start was the identity, so no soft step ran)."""


def round_record(
    r: int,
    chosen: Sequence[int],
    updates: Sequence[Update],
    result: ServerResult,
    size: int,
    *,
    sent: int | None = None,
    received: int | None = None,
) -> dict[str, Any]:
    """The per-round metrics every fleet loop records: who took part, rejections, bytes, alignment,
    and the robots' own seconds (``time/robots_s``, their sum; ``time/robot_max_s``, the slowest).

    ``sent`` and ``received``: the models that went down and came up (default: one per chosen
    robot and one per update; on Flower, the robots that were connected and the replies without
    an error, readable or not)."""
    record: dict[str, Any] = {
        "round": r,
        "robots": list(chosen),
        "accepted": result.accepted,
        "rejected": [{"robot": x.robot, "reason": x.reason} for x in result.rejected],
        "comm/bytes_down": (len(chosen) if sent is None else sent) * size,
        "comm/bytes_up": (len(updates) if received is None else received) * size,
    }
    for key in ALIGN_METRICS:
        values = [u.metrics[key] for u in updates if key in u.metrics]
        if values:
            record[key] = sum(values) / len(values)
    seconds = [float(u.metrics["robot/seconds"]) for u in updates if "robot/seconds" in u.metrics]
    if seconds:  # the robots' own time in the round: the rest of its wall time is the fleet's
        record["time/robots_s"], record["time/robot_max_s"] = sum(seconds), max(seconds)
    if "moved_fraction" in result.info:  # the server's alignment (an independent start's round 0)
        record["align/moved_fraction"] = result.info["moved_fraction"]
    if "min_cosine" in result.info:  # the direction screen's closest call
        record["screen/min_cosine"] = result.info["min_cosine"]
    return record | screen_record(result.bounded, result.max_ratio) | aggregate_metrics(result.info)


def screen_record(bounded: Sequence[Rejection], max_ratio: float | None) -> dict[str, Any]:
    """The round record's entries from the scale screens: ``bounded`` (robot and reason per
    scaled-down update), if any, and ``screen/max_ratio`` (the farthest update in medians), if
    measured."""
    out: dict[str, Any] = {}
    if bounded:
        out["bounded"] = [{"robot": x.robot, "reason": x.reason} for x in bounded]
    if max_ratio is not None:
        out["screen/max_ratio"] = max_ratio
    return out


def aggregate_metrics(info: Mapping[str, Any]) -> dict[str, Any]:
    """A robust aggregation rule's own figures from a merge's ``info`` (``aggregate/clipped``, ...)."""
    return {
        f"aggregate/{key}": value
        for key, value in info.get("aggregate", {}).items()
        if isinstance(value, int | float) and not isinstance(value, bool)
    }


def validate_update(spec: PermutationSpec, anchor: Mapping[str, torch.Tensor], update: Update) -> str | None:
    """``None`` if ``update`` can be merged with ``anchor``, else the reason (keys, shapes, dtypes, NaN)."""
    if not isinstance(update.num_samples, int) or update.num_samples <= 0:
        return f"robot {update.robot}: num_samples must be a positive integer, got {update.num_samples!r}"
    try:
        check_models(spec, [anchor, update.params])
    except MergeInputError as err:
        return f"robot {update.robot}: {str(err).removeprefix('model 1: ')}"
    wrong = check_grams(anchor, update.grams)
    return None if wrong is None else f"robot {update.robot}: {wrong}"


ABSURD_RATIO = 100.0
"""How many times the round's median distance from the anchor an update may move before the
server refuses it (:func:`screen_updates`; three updates or more)."""


@dataclass
class Screened:
    """A round's updates after :func:`screen_updates`: those to merge (some scaled down), the refused."""

    good: list[Update]
    rejected: list[Rejection]
    bounded: list[Rejection] = field(default_factory=list)
    max_ratio: float | None = None
    """The farthest kept update's distance from the anchor, in medians of the round (before bounding)."""
    min_cosine: float | None = None
    """The direction screen's closest call (``None``: not run): the smallest cosine to the round's
    median change, or under the agreement rule the lowest mean running cosine with the others
    (``fleet.direction.direction_screen``)."""


WARNED_BOUNDED: set[int] = set()
"""Robots whose bounded update this process has warned about (the rest are logged at INFO)."""


def screen_updates(
    spec: PermutationSpec,
    anchor: Mapping[str, torch.Tensor],
    updates: Sequence[Update],
    known_samples: Mapping[int, int] | None = None,
    *,
    screen: bool = True,
    bound: float = UPDATE_BOUND,
    direction: bool = False,
    memory: ScreenMemory | None = None,
) -> Screened:
    """The updates that can be merged with ``anchor``, and the others refused (each reason logged).

    Refused without any option, in process and on Flower alike (all but the first only while
    ``screen``, which is off only to measure what the screens defend against):

    - an update that does not fit the anchor (keys, shapes, dtypes) or is not finite;
    - a robot's second update of the round (the first is kept; a reply delivered twice must not
      count twice);
    - a sample count above what the server knows the robot holds (``known_samples``: its count of
      samples, as the robot reported it with its normalisation moments before round 1); an honest
      robot reports exactly that count, and its count weights its update in the average;
    - with three updates or more, an update whose distance from the anchor is over
      :data:`ABSURD_RATIO` times the median distance of the round's valid updates (an update of
      1e30, or one scaled up to dominate the average).

    Bounded (while ``screen``, and ``bound`` > 0): with three kept updates or more, one that moved
    over ``bound`` times their median distance from the anchor is scaled back to that distance
    along its own direction (``Screened.bounded`` says which and why). Random weights or a long
    step the wrong way then weigh no more than ``bound`` honest updates. An honest fleet's updates
    stayed close to their median at 50-100 local steps (at most 1.13 x on digits and the 5-task
    Meta-World fleet; ``screen/max_ratio`` in each round's record), so such a fleet merges as it
    would without the bound. Not so at one local step on MT10: two robots' honest updates lay beyond
    2 x the median in about a third of the rounds (``docs/bytes-plan.md``); the loop warns at the end
    of such a run (``fleet.rounds.warn_bounded``).

    Refused with ``direction`` (off by default): an update whose change points away from the round's
    median change; with a ``memory``, each robot's running mean of its changes is judged instead of
    this round's; with an agreement memory, a robot whose changes point away from the other robots'
    (``fleet.direction``).
    """
    good, rejected = [], []
    seen: set[int] = set()
    for update in updates:
        reason = validate_update(spec, anchor, update)
        if reason is None and screen:
            reason = _claim_refused(update, seen, known_samples)
        seen.add(update.robot)
        if reason is None:
            good.append(update)
        else:
            rejected.append(Rejection(update.robot, reason))
    bounded: list[Rejection] = []
    max_ratio = min_cosine = None
    if screen:
        good, far, bounded, max_ratio = _scale_screens(anchor, good, bound)
        rejected += far
    if screen and direction:
        good, away, min_cosine = direction_screen(anchor, good, memory)
        rejected += [Rejection(robot, reason) for robot, reason in away]
    for rejection in rejected:
        log.warning("rejected update: %s", rejection.reason)
    for note in bounded:
        if note.robot in WARNED_BOUNDED:  # once a robot: its rounds' records count the rest
            log.info("bounded update: %s", note.reason)
            continue
        WARNED_BOUNDED.add(note.robot)
        log.warning("bounded update: %s (this robot's later ones are logged at INFO; the round records "
                    "list every one)", note.reason)  # fmt: skip
    return Screened(good, sorted(rejected, key=lambda x: x.robot), bounded, max_ratio, min_cosine)


def _claim_refused(update: Update, seen: set[int], known_samples: Mapping[int, int] | None) -> str | None:
    """Why ``update`` is refused for what it claims (a second update, more samples than the robot
    holds), or ``None``."""
    if update.robot in seen:
        return f"robot {update.robot}: a second update in one round; only its first is merged"
    known = None if known_samples is None else known_samples.get(update.robot)
    if known is not None and update.num_samples > known:
        return (
            f"robot {update.robot}: claims {update.num_samples} samples but holds {known}; its "
            "update would outweigh the fleet's"
        )
    return None


def _scale_screens(
    anchor: Mapping[str, torch.Tensor], updates: list[Update], bound: float
) -> tuple[list[Update], list[Rejection], list[Rejection], float | None]:
    """The updates within :data:`ABSURD_RATIO` times the round's median distance (the others
    refused), those over ``bound`` times the kept ones' median scaled back to it, which were, and
    the farthest kept one's distance in those medians."""
    if len(updates) < 3:
        return updates, [], [], None
    dist = [distance(anchor, u.params) for u in updates]
    median = float(np.median(dist))
    if median <= 0:
        return updates, [], [], None
    kept, far = [], []
    for update, d in zip(updates, dist, strict=True):
        if d > ABSURD_RATIO * median:
            reason = f"moved {d:.3g} from the anchor, over {ABSURD_RATIO:g}x the round's median {median:.3g}"
            far.append(Rejection(update.robot, f"robot {update.robot}: {reason}"))
        else:
            kept.append((update, d))
    if len(kept) < 3:
        return [u for u, _ in kept], far, [], None
    median = float(np.median([d for _, d in kept]))
    if median <= 0:
        return [u for u, _ in kept], far, [], None
    max_ratio = max(d for _, d in kept) / median
    out, bounded = [], []
    for update, d in kept:
        if bound <= 0 or d <= bound * median:
            out.append(update)
            continue
        # back to bound x median along its own direction (non-float tensors: the anchor's)
        out.append(replace(update, params=interpolate(anchor, update.params, bound * median / d)))
        reason = (
            f"moved {d:.3g} from the anchor, over {bound:g}x the round's median {median:.3g}; scaled "
            f"down to {bound * median:.3g}"
        )
        bounded.append(Rejection(update.robot, f"robot {update.robot}: {reason}"))
    return out, far, bounded, max_ratio


def merge_updates(
    method: str,
    spec: PermutationSpec,
    anchor: Mapping[str, torch.Tensor],
    updates: Sequence[Update],
    *,
    align: AlignConfig = AlignConfig(),
    align_on_robot: bool = True,
    anchor_mode: Literal["anchor", "leave_one_out"] = "anchor",
    seed: int = 0,
    known_samples: Mapping[int, int] | None = None,
    aggregate: str = "mean",
    screen: bool = True,
    bound: float = UPDATE_BOUND,
    probes: Mapping[int, Probe] | None = None,
    direction: bool = False,
    memory: ScreenMemory | None = None,
) -> ServerResult:
    """Merge the valid updates; an invalid one is rejected with a logged reason, the rest go on.

    ``fleet_merge`` with ``align_on_robot``, and the probe mergers that robots run themselves in a
    round (activation matching, RegMean: ``FleetMethod.robot_round``): the robots already aligned
    their weights to the anchor on their own data, so the server takes the sample-weighted average,
    or for RegMean solves each 2-D weight by least squares on the Gram matrices the robots sent
    (:func:`robot_aligned_merge`). Without it, the
    server runs data-free FLEET-MERGE around the anchor (``anchor_mode="anchor"``) or each update
    around the mean of the others (``"leave_one_out"``, a fresh anchor). ``git_rebasin`` merges the updates by
    MergeMany weight matching; ``fedavg`` averages. What is screened out first:
    :func:`screen_updates`. ``aggregate`` other than ``mean`` combines the aligned updates by that
    rule instead of the merger's weighted mean (``fleetmerge.merge.robust``). A probe merger the
    server runs (the zip) reads each accepted robot's data through ``probes[robot]``;
    ``info["probe_bytes"]`` is what a probe merger moved beyond the updates' weights
    (``fleet.probes.probe_round_bytes``: the Gram matrices sent, a zip's steps).
    """
    screened = screen_updates(
        spec, anchor, updates, known_samples, screen=screen, bound=bound, direction=direction, memory=memory
    )
    good, rejected = screened.good, screened.rejected
    if fleet_method(method).robot_round and fleet_method(method).grams:
        for update in (u for u in good if not u.grams):
            reason = f"robot {update.robot}: sent no Gram matrices of its inputs for {method}'s solve"
            log.warning("rejected update: %s", reason)
            rejected.append(Rejection(update.robot, reason))
        good = [u for u in good if u.grams]
    if not good:
        return ServerResult({k: v.clone() for k, v in anchor.items()}, [], rejected, {"skipped": True})
    models = [u.params for u in good]
    weights = [float(u.num_samples) for u in good]
    if aligns_on_robot(method, align_on_robot):  # the robots aligned to the anchor: average
        result = fedavg(spec, models, weights)
    elif fleet_method(method).robot_round:
        result = robot_aligned_merge(method, spec, good)
    else:
        centre = anchor if anchor_mode == "anchor" else None
        context = MergeContext(seed=seed, align=align, anchor=centre, anchor_mode=anchor_mode)
        if fleet_method(method).probes:
            if probes is None or any(u.robot not in probes for u in good):
                raise MergeInputError(f"{method} merges a round on each robot's probe; none was given")
            context = replace(context, probes=[probes[u.robot] for u in good])
        result = merge_models(method, spec, models, weights, context)
    info: dict[str, Any] = {"merge": result.info}
    if fleet_method(method).probes:
        info["probe_bytes"] = probe_round_bytes(result.info, good)
    params = result.params
    if aggregate != "mean":  # align as the merger did, then combine by the robust rule
        aligned = aligned_models(spec, models, result)
        params, info["aggregate"] = robust_average(aligned, weights, rule=aggregate, anchor=anchor)
    if screened.min_cosine is not None:
        info["min_cosine"] = screened.min_cosine
    return ServerResult(params, [u.robot for u in good], rejected, info, screened.bounded, screened.max_ratio)


def robot_aligned_merge(method: str, spec: PermutationSpec, updates: Sequence[Update]) -> MergeResult:
    """The server's half of a probe merger's round whose robots aligned their updates themselves:
    the sample-weighted average (activation matching), or RegMean's least-squares solve on the Gram
    matrices each robot sent (:func:`fleetmerge.merge.activations.least_squares_merge`), which is
    :func:`fleetmerge.merge.activations.regmean` around the anchor, bit for bit. For RegMean every
    update carries its Gram matrices (:func:`merge_updates` refuses those that do not)."""
    models = [u.params for u in updates]
    weights = [float(u.num_samples) for u in updates]
    if not fleet_method(method).grams:
        return fedavg(spec, models, weights)
    device = next(iter(models[0].values())).device
    merged, solved = least_squares_merge(
        spec, [{k: v.cpu() for k, v in m.items()} for m in models], [u.grams for u in updates],
        normalise_weights(weights, len(models)),
    )  # fmt: skip
    perms = [identity_perms(spec) for _ in models]  # already aligned (what a robust rule combines)
    return MergeResult({k: v.to(device) for k, v in merged.items()}, perms, {"least_squares": solved})


ServerState = dict[str, torch.Tensor]
"""The server optimiser's state: ``m/<key>``, ``v/<key>`` (Adam) and ``step``; saved as safetensors."""


def server_step(
    config: ServerOptConfig,
    anchor: Mapping[str, torch.Tensor],
    merged: Mapping[str, torch.Tensor],
    state: ServerState | None,
    lr_scale: float = 1.0,
) -> tuple[Params, ServerState]:
    """The next anchor from this round's ``merged`` weights, and the optimiser's next state.

    ``lr_scale`` multiplies the step size (the schedule's value for this round). Pure: ``state`` is
    not modified. Non-float entries (counters, masks) take the merge's value.
    """
    if not config.active:
        return {k: v.clone() for k, v in merged.items()}, {}
    state = dict(state or {})
    step = int(state.get("step", torch.zeros(())).item()) + 1
    out: Params = {}
    new: ServerState = {"step": torch.tensor(step, dtype=torch.int64)}
    lr = config.step_size * lr_scale
    for key, base in anchor.items():
        target = merged[key]
        if not torch.is_floating_point(base):
            out[key] = target.clone()
            continue
        move = (target - base).to(torch.float32)
        m = state.get(f"m/{key}")
        if config.name == "momentum":
            m = move if m is None else config.momentum * m.to(move.device) + move
            out[key] = (base + lr * m).to(base.dtype)
            new[f"m/{key}"] = m
            continue
        grad = -move
        m = (
            (1 - config.momentum) * grad
            if m is None
            else config.momentum * m.to(grad.device) + (1 - config.momentum) * grad
        )
        v = state.get(f"v/{key}")
        v = (
            (1 - config.beta2) * grad * grad
            if v is None
            else config.beta2 * v.to(grad.device) + (1 - config.beta2) * grad * grad
        )
        m_hat = m / (1 - config.momentum**step)
        v_hat = v / (1 - config.beta2**step)
        out[key] = (base - lr * m_hat / (v_hat.sqrt() + config.eps)).to(base.dtype)
        new[f"m/{key}"], new[f"v/{key}"] = m, v
    return out, new


@dataclass
class ServerOptimiser:
    """:func:`server_step` across rounds, its state checkpointed in ``store`` under ``key(round)``.

    The state is saved before the round's record (the record marks a round complete), so a resumed
    run continues from exactly the state an uninterrupted one had. Only the last two rounds' states
    are kept (a resume needs the one before the round in flight): at one local step per round a
    run has thousands of rounds, and each state is twice the policy's size for Adam. ``rounds`` is
    the run's length, which a decaying ``schedule`` needs.
    """

    config: ServerOptConfig
    store: RunStore
    key: Callable[[int], str]
    rounds: int
    state: ServerState | None = None

    def __post_init__(self) -> None:
        if self.rounds < 1:
            raise ValueError(f"a server optimiser needs the run's rounds (>= 1), got {self.rounds}")

    def resume(self, rounds_done: int) -> None:
        """Load the state after round ``rounds_done - 1`` (none before the first round)."""
        self.state = None
        if self.config.active and rounds_done and self.store.record(self.key(rounds_done - 1)) is not None:
            self.state = self.store.params(self.key(rounds_done - 1))

    def step(self, r: int, anchor: Mapping[str, torch.Tensor], result: ServerResult) -> Params:
        """Round ``r``'s next anchor: the merge, moved by the optimiser (a skipped round moves nothing)."""
        if not self.config.active:
            return result.params
        params = result.params
        if not result.info.get("skipped"):
            scale = self.config.lr_scale(r, self.rounds)
            params, self.state = server_step(self.config, anchor, result.params, self.state, scale)
            result.info["server"] = self.config.name
        if self.state:
            self.store.save(self.key(r), self.state, {"round": r, "server": self.config.name})
            if r >= 2:
                self.store.remove(self.key(r - 2))
        return params
