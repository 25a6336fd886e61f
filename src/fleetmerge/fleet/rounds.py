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

import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any, Generic, Protocol, TypeVar

import numpy as np
import torch

from fleetmerge.fleet.config import FleetConfig
from fleetmerge.fleet.robot import Update, derive_seed
from fleetmerge.fleet.server import ServerOptimiser, ServerResult, merge_updates, round_record
from fleetmerge.fleet.store import RunStore
from fleetmerge.symmetry import PermutationSpec
from fleetmerge.symmetry.spec import Params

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

    def initial_params(self) -> Params:
        """The global model of round 0 (and anything the robots need built before it)."""
        raise NotImplementedError

    def robot_updates(self, r: int, chosen: list[int], global_params: Params) -> list[Update]:
        """The updates the ``chosen`` robots send in round ``r``."""
        raise NotImplementedError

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
    fleet, method, cfg = rounds.fleet, rounds.method, rounds.fleet.config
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
    for r in range(start_round, cfg.rounds):
        start = time.perf_counter()
        global_params, record = one_round(rounds, r, global_params, server)
        record["wall_s"] = time.perf_counter() - start
        rounds.save_robots(r)
        fleet.store.save(fleet.key(method, f"round_{r:04d}"), global_params, record)
        if r:  # resuming needs only the last round
            fleet.store.supersede_round(fleet.key(method, f"round_{r - 1:04d}"))
            rounds.drop_robots(r - 1)
        records.append(record)
        fleet.progress(f"{method} round {r + 1}/{cfg.rounds}")
    comm, wall = totals(records)
    final = global_params
    record = fleet.store.computed(  # the final evaluation; the params are the last round's
        fleet.key(method, "result"),
        lambda: rounds.result(final, comm, wall, len(records)),
        redo=start_round < cfg.rounds,
    )
    return global_params, record


def one_round(
    rounds: Rounds[Any], r: int, global_params: Params, server: ServerOptimiser
) -> tuple[Params, dict[str, Any]]:
    """Round ``r``: sample, the robots' updates, the server's merge and step, the round's record."""
    fleet, method, cfg = rounds.fleet, rounds.method, rounds.fleet.config
    chosen = choose_robots(fleet.seed, rounds.robot_count, cfg.fraction, r)
    updates = rounds.robot_updates(r, chosen, global_params)
    if fleet.update_hook is not None:
        updates = fleet.update_hook(method, r, updates)
    server_seed = derive_seed(fleet.seed, "server", r) % 2**31
    apart = rounds.merge_apart(r, global_params, updates, server_seed)
    extra = 0
    if apart is not None:
        result, extra = apart
        params = result.params  # the server optimiser's first move is in the next round
    else:
        result = merge_updates(
            method, fleet.spec, global_params, updates, align=cfg.align,
            align_on_robot=cfg.align_on_robot, seed=server_seed,
            anchor_mode="leave_one_out" if cfg.round_anchor == "fresh" else "anchor",
            known_samples=rounds.known_samples(), aggregate=cfg.aggregate, screen=cfg.screen,
            bound=cfg.update_bound,
        )  # fmt: skip
        params = server.step(r, global_params, result)
    record = round_record(r, chosen, updates, result, fleet.param_bytes)
    record["comm/bytes_up"] += extra // 2
    record["comm/bytes_down"] += extra - extra // 2
    if "moved_fraction" in result.info:
        record["align/moved_fraction"] = result.info["moved_fraction"]
    record.update(rounds.describe(updates))
    if (r + 1) % cfg.eval_every == 0 or r + 1 == cfg.rounds:
        record.update(rounds.scores(params))
    return params, record
