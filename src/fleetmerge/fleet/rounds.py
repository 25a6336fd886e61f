"""The one round loop of every fleet: behaviour cloning (:mod:`fleetmerge.fleet.phases`) and online RL
(:mod:`fleetmerge.fleet.rl.loop`) supply their robots' step; the Flower strategy shares the robot
sampling (:func:`choose_robots`) and the server's merge (:func:`fleetmerge.fleet.server.merge_updates`).

The loop owns what every fleet does the same way: which robots a round samples, resuming from the
last stored round, the server optimiser, the round's record (who took part, what was rejected,
bytes, alignment metrics, evaluations every ``eval_every`` rounds), storing the round, and the
method's final record. A fleet says, through :class:`Rounds`, what its robots do in a round, what
its records add, how it scores a policy, and what robot state a resumed run must get back.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any, Generic, Protocol, TypeVar

import numpy as np
import torch

from fleetmerge.comm.channel import Channel
from fleetmerge.fleet.config import FleetConfig, MergeSettings
from fleetmerge.fleet.direction import AgreementMemory, DirectionMemory, ScreenMemory
from fleetmerge.fleet.robot import Update, derive_seed
from fleetmerge.fleet.server import (
    Rejection,
    ServerOptimiser,
    ServerResult,
    merge_updates,
    round_record,
)
from fleetmerge.fleet.store import RunStore
from fleetmerge.merge import Probe
from fleetmerge.symmetry import PermutationSpec
from fleetmerge.symmetry.spec import Params

log = logging.getLogger(__name__)

UpdateHook = Callable[[str, int, list[Update]], list[Update]]
"""``hook(method, round, updates) -> updates``: what the server receives instead (tests use it to
send malformed or adversarial updates through the real loop)."""


class RoundFleet(Protocol):
    """What the loop reads of a fleet (one seed)."""

    @property
    def config(self) -> FleetConfig: ...

    @property
    def seed(self) -> int: ...

    @property
    def spec(self) -> PermutationSpec: ...

    @property
    def store(self) -> RunStore: ...

    @property
    def progress(self) -> Callable[[str], None]: ...

    @property
    def update_hook(self) -> UpdateHook | None: ...

    def key(self, *parts: object) -> str: ...

    @property
    def param_bytes(self) -> int: ...


def choose_robots(seed: int, robots: int, fraction: float, r: int) -> list[int]:
    """Indices of the ``max(1, round(fraction * robots))`` robots sampled in round ``r`` of ``seed``
    (the same for every method and transport: paired comparisons)."""
    count = max(1, round(fraction * robots))
    rng = np.random.default_rng(derive_seed(seed, "sample", r))
    return sorted(int(i) for i in rng.choice(robots, size=count, replace=False))


F = TypeVar("F", bound=RoundFleet)


@dataclass
class Rounds(Generic[F]):
    """One iterative method of one seed; a fleet overrides the hooks that are its own."""

    fleet: F
    method: str
    robot_count: int
    device: torch.device | str = "cpu"
    name: str = ""
    """What the rounds are stored and reported as, when not ``method`` (rounds of FedAvg after a
    one-shot merge: ``oneshot_regmean+fedavg3``)."""

    @property
    def label(self) -> str:
        """The name the rounds' records and results are stored under."""
        return self.name or self.method

    def initial_params(self) -> Params:
        """The global model of round 0 (and anything the robots need built before it)."""
        raise NotImplementedError

    def robot_updates(self, r: int, chosen: list[int], global_params: Params) -> list[Update]:
        """The updates the ``chosen`` robots send in round ``r``."""
        raise NotImplementedError

    def starts_apart(self, r: int) -> bool:
        """Whether round ``r``'s robots train from their own weights, not the broadcast (an
        independent start's first round; its updates travel uncompressed)."""
        return False

    def merge_apart(
        self, r: int, global_params: Params, updates: list[Update], seed: int
    ) -> tuple[ServerResult, int] | None:
        """For a round whose updates did not start from ``global_params`` (an independent start's
        first round): their merge and the bytes it moved beyond one upload and one download per
        robot; ``None`` (the default): the server merges around ``global_params``."""
        return None

    def describe(self, updates: list[Update]) -> dict[str, Any]:
        """What this fleet's round record adds (losses, returns, environment steps)."""
        return {}

    def holders(self) -> Mapping[int, frozenset[str]] | None:
        """Robot -> the tasks its data holds, for the direction screen's ``holders`` rule; ``None``
        (the default): the fleet does not say."""
        return None

    def probes(self) -> Mapping[int, Probe] | None:
        """Robot -> its probe (its own windows behind ``probe(params) -> Trace``) when the server's
        merge reads the robots' data in every round (the zip; activation matching's and RegMean's
        robots align on their own probes in ``robot_updates``); ``None`` (the default): it does not."""
        return None

    def known_samples(self) -> Mapping[int, int] | None:
        """Robot -> the sample count the server knows it holds (an update claiming more is refused);
        ``None`` (the default): the fleet's counts vary by round, so none is checked."""
        return None

    def scores(self, params: Params) -> dict[str, Any]:
        """The evaluation fields of a round record (``eval/score_mean`` and the fleet's own)."""
        raise NotImplementedError

    def result(self, params: Params, comm: int, wall: float, rounds: int) -> dict[str, Any]:
        """The method's final record, from the last round's global model."""
        raise NotImplementedError

    def save_robots(self, r: int) -> None:
        """Store the robots' own state after round ``r`` (before the round's record marks it done)."""

    def restore_robots(self, r: int) -> None:
        """Give the robots back their state after round ``r`` (resuming after it)."""

    def drop_robots(self, r: int) -> None:
        """Remove the robots' stored state of round ``r`` (a later round supersedes it)."""


def stored_rounds(store: RunStore, name: Callable[[int], str], rounds: int) -> list[dict[str, Any]]:
    """The records of the rounds already stored (round ``r`` under ``name(r)``), in order, up to the
    first missing one."""
    records = []
    for r in range(rounds):
        record = store.record(name(r))
        if record is None:
            break
        records.append(record)
    return records


def round_metrics(fleet: RoundFleet, method: str) -> list[dict[str, Any]]:
    """The stored rounds of ``method`` as ``metrics.jsonl`` rows (with the method and seed)."""
    rows = []
    for r in range(fleet.config.rounds):
        record = fleet.store.record(fleet.key(method, f"round_{r:04d}"))
        if record is not None:
            rows.append({"method": method, "seed": fleet.seed, **record})
    return rows


def totals(records: list[dict[str, Any]]) -> tuple[int, float]:
    """Bytes sent (up and down) and wall seconds of the rounds ``records``."""
    comm = sum(int(x["comm/bytes_up"]) + int(x["comm/bytes_down"]) for x in records)
    return comm, sum(float(x["wall_s"]) for x in records)


def run_rounds(rounds: Rounds[Any]) -> tuple[Params, dict[str, Any]]:
    """R rounds: the sampled robots step from the global model, the server merges; resumes after the
    last stored round. Returns the final global model and the method's record."""
    fleet, method, cfg = rounds.fleet, rounds.label, rounds.fleet.config
    global_params = rounds.initial_params()
    records = stored_rounds(fleet.store, lambda r: fleet.key(method, f"round_{r:04d}"), cfg.rounds)
    start_round = len(records)
    if start_round:
        rounds.restore_robots(start_round - 1)
        global_params = fleet.store.params(fleet.key(method, f"round_{start_round - 1:04d}"), rounds.device)
    server = ServerOptimiser(
        cfg.server, fleet.store, lambda r: fleet.key(method, f"server_{r:04d}"), cfg.rounds
    )
    server.resume(start_round)
    memory = direction_memory(
        cfg, fleet.store, lambda r: fleet.key(method, f"direction_{r:04d}"), start_round, rounds.holders
    )
    channel = open_channel(fleet, method, start_round)
    for r in range(start_round, cfg.rounds):
        start = time.perf_counter()
        global_params, record = one_round(rounds, r, global_params, server, channel, memory)
        record["wall_s"] = time.perf_counter() - start
        rounds.save_robots(r)
        if channel is not None:
            fleet.store.save(fleet.key(method, f"channel_{r:04d}"), *channel.state())
        store_round(fleet.store, lambda i: fleet.key(method, f"round_{i:04d}"), r, global_params, record)
        if r:  # resuming needs only the last round
            rounds.drop_robots(r - 1)
            if channel is not None:
                fleet.store.remove(fleet.key(method, f"channel_{r - 1:04d}"))
        records.append(record)
        fleet.progress(f"{method} round {r + 1}/{cfg.rounds}")
    comm, wall = totals(records)
    final = global_params
    often = warn_bounded(method, records)
    record = fleet.store.computed(  # the final evaluation; the params are the last round's
        fleet.key(method, "result"),
        lambda: (
            rounds.result(final, comm, wall, len(records))
            | ({"screen/bounded_rounds": often} if often else {})
        ),
        redo=start_round < cfg.rounds,
    )
    return global_params, record


BOUNDED_OFTEN = 0.2
"""A robot whose updates the bound scaled back in this share of its rounds (or more) is named at the end."""


def warn_bounded(method: str, records: Sequence[Mapping[str, Any]]) -> dict[str, int]:
    """Robot -> rounds in which the update bound scaled its update back, for the robots it held back
    in at least :data:`BOUNDED_OFTEN` of their rounds (and three); a warning names them and the remedy
    when they are honest (robots whose tasks give larger updates than the others')."""
    took_part: dict[int, int] = {}
    bounded: dict[int, int] = {}
    for record in records:
        for robot in record.get("robots", []):
            took_part[robot] = took_part.get(robot, 0) + 1
        for note in record.get("bounded", []):
            bounded[note["robot"]] = bounded.get(note["robot"], 0) + 1
    often = {i: n for i, n in sorted(bounded.items()) if n >= 3 and n >= BOUNDED_OFTEN * took_part.get(i, n)}
    if often:
        named = ", ".join(f"robot {i} in {n} of {took_part.get(i, n)} rounds" for i, n in often.items())
        log.warning(
            "%s: the update bound scaled back %s. If these robots are honest (their tasks move them "
            "farther than the others), the bound holds their skills back: raise --update-bound or set it "
            "to 0 (docs/robustness-plan.md)", method, named,
        )  # fmt: skip
    return {str(i): n for i, n in often.items()}


def direction_memory(
    cfg: FleetConfig,
    store: RunStore,
    key: Callable[[int], str],
    start_round: int,
    holders: Callable[[], Mapping[int, frozenset[str]] | None] = lambda: None,
) -> ScreenMemory | None:
    """The direction screen's memory of a run (``--direction-memory``; the agreement rules' always),
    after round ``start_round - 1`` when resuming; ``None`` without one. ``holders`` gives each
    robot's tasks, which the ``holders`` rule judges by (a fleet that cannot say is refused)."""
    memory: ScreenMemory
    if cfg.direction_screen and cfg.direction_rule in ("agreement", "holders"):
        tasks = holders() if cfg.direction_rule == "holders" else None
        if cfg.direction_rule == "holders" and tasks is None:
            raise ValueError(
                "--direction-rule holders judges each robot by the robots that hold its tasks, and "
                "this fleet does not say which robot holds which task: use --direction-rule agreement"
            )
        memory = AgreementMemory(cfg.direction_memory, store, key, tasks)
    elif cfg.direction_memory:
        memory = DirectionMemory(cfg.direction_memory, store, key)
    else:
        return None
    memory.resume(start_round)
    return memory


def open_channel(fleet: RoundFleet, method: str, start_round: int) -> Channel | None:
    """The run's :class:`Channel` under ``--compress`` (its state after round ``start_round - 1``
    when resuming); ``None`` without compression."""
    if not fleet.config.compress.active:
        return None
    channel = Channel(fleet.config.compress, fleet.param_bytes)
    if start_round:
        name = fleet.key(method, f"channel_{start_round - 1:04d}")
        record = fleet.store.record(name)
        if record is None:
            raise RuntimeError(
                f"the run's compression state after round {start_round - 1} is missing ({name})"
            )
        channel.load(fleet.store.params(name), record)
    return channel


def one_round(
    rounds: Rounds[Any],
    r: int,
    global_params: Params,
    server: ServerOptimiser,
    channel: Channel | None = None,
    memory: ScreenMemory | None = None,
) -> tuple[Params, dict[str, Any]]:
    """Round ``r``: sample, the robots' updates, the server's merge and step, the round's record.
    With a ``channel`` the robots start from its broadcast and their updates travel compressed;
    ``memory``: the direction screen's (``--direction-memory``)."""
    fleet, method, cfg = rounds.fleet, rounds.method, rounds.fleet.config
    chosen = choose_robots(fleet.seed, rounds.robot_count, cfg.fraction, r)
    broadcast, down, up = global_params, None, 0
    if channel is not None and not rounds.starts_apart(r):
        broadcast, down = channel.down(r, global_params, chosen)
    elif channel is not None:
        channel.forget()
    updates = rounds.robot_updates(r, chosen, broadcast)
    if channel is not None and down is not None:
        updates, up = channel.up(updates, broadcast)
    if fleet.update_hook is not None:
        updates = fleet.update_hook(method, r, updates)
    apart = rounds.merge_apart(r, global_params, updates, server_seed(fleet.seed, r))
    extra = 0
    if apart is not None:
        result, extra = apart
        params = result.params  # the server optimiser's first move is in the next round
    else:
        params, result = server_merge(
            method, fleet.spec, r, fleet.seed, broadcast, updates, cfg.merge_settings, server,
            known_samples=rounds.known_samples(), base=global_params, probes=rounds.probes(), memory=memory,
        )  # fmt: skip
    record = round_record(r, chosen, updates, result, fleet.param_bytes)
    record["comm/bytes_up"] += extra // 2
    record["comm/bytes_down"] += extra - extra // 2
    if down is not None:  # the encoded sizes of what was sent
        record["comm/bytes_down"], record["comm/bytes_up"] = down, up
        record["comm/codec"] = cfg.compress.label
    if apart is None and result.info.get("probe_bytes"):  # a probe merger's moments, and a zip's steps
        record["comm/bytes_up"] += int(result.info["probe_bytes"])
    record.update(rounds.describe(updates))
    if eval_due(cfg, r):
        record.update(rounds.scores(params))
    return params, record


def server_seed(seed: int, r: int) -> int:
    """The seed of the server's merge in round ``r`` of a run of ``seed``."""
    return derive_seed(seed, "server", r) % 2**31


def server_merge(
    method: str,
    spec: PermutationSpec,
    r: int,
    seed: int,
    global_params: Params,
    updates: Sequence[Update],
    settings: MergeSettings,
    server: ServerOptimiser | None,
    *,
    known_samples: Mapping[int, int] | None = None,
    min_robots: int = 1,
    dropped: Sequence[Rejection] = (),
    base: Params | None = None,
    probes: Mapping[int, Probe] | None = None,
    memory: ScreenMemory | None = None,
) -> tuple[Params, ServerResult]:
    """The server's half of round ``r``, in process and on Flower alike: screen and merge the updates
    around the global model (:func:`merge_updates` with ``settings``), then the server optimiser's
    step. With fewer than ``min_robots`` accepted updates the round is skipped: the global model is
    kept and the optimiser does not move. ``dropped``: updates refused before the merge (Flower's
    unreadable replies), listed first among the round's rejections. ``base``: the server's model
    when the robots started from a compressed broadcast ``global_params`` of it: the merge's move
    from the broadcast is applied to ``base`` (what the broadcast missed is kept, not lost).
    ``probes``: robot -> its probe, for a probe merger. ``memory``: the direction screen's running
    means (``--direction-memory``, ``--direction-rule``; ``fleet.direction``), checkpointed after the
    merge.

    Returns the next global model and the merge (``accepted``, ``rejected``, ``info``)."""
    result = merge_updates(
        method, spec, global_params, updates, align=settings.align,
        align_on_robot=settings.align_on_robot, seed=server_seed(seed, r),
        anchor_mode=settings.anchor_mode, known_samples=known_samples,
        aggregate=settings.aggregate, screen=settings.screen, bound=settings.bound, probes=probes,
        direction=settings.direction, memory=memory,
    )  # fmt: skip
    if memory is not None:
        memory.save(r)
    result.rejected = [*dropped, *result.rejected]
    if len(result.accepted) < min_robots and not result.info.get("skipped"):
        log.error(
            "round %d: %d valid updates, fewer than min_robots=%d; the global model is kept",
            r, len(result.accepted), min_robots,
        )  # fmt: skip
        kept = {k: v.clone() for k, v in global_params.items()}
        result = ServerResult(kept, [], result.rejected, {"skipped": True, "too_few": len(result.accepted)})
    anchor = global_params
    if base is not None and base is not global_params:
        result.params = {k: v + (base[k] - global_params[k]) if torch.is_floating_point(v) else v
                         for k, v in result.params.items()}  # fmt: skip
        anchor = base
    return (result.params if server is None else server.step(r, anchor, result)), result


def eval_due(cfg: FleetConfig, r: int) -> bool:
    """Whether round ``r``'s global model is scored (every ``eval_every`` rounds, and the last)."""
    return (r + 1) % cfg.eval_every == 0 or r + 1 == cfg.rounds


def store_round(
    store: RunStore, name: Callable[[int], str], r: int, params: Params, record: Mapping[str, Any]
) -> None:
    """Store round ``r``'s global model and record under ``name(r)`` (the record marks the round
    done), and drop round ``r - 1``'s weights, which a resume no longer needs."""
    store.save(name(r), params, dict(record))
    if r:
        store.supersede_round(name(r - 1))
