"""The phases of one seed of a fleet run: local, one-shot, iterative, joint, fine-tuning.

Every phase checkpoints what it finished into the run's :class:`RunStore` and, when resumed,
loads it instead of recomputing; every random draw comes from a seed derived from
``(run seed, phase, robot, round)``, so a resumed run computes exactly what an uninterrupted
one does.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from functools import cached_property
from pathlib import Path
from typing import Any

import numpy as np
import torch

from fleetmerge.data import dataset_info
from fleetmerge.fleet.benchmarks.base import Benchmark, FleetData
from fleetmerge.fleet.config import FleetConfig
from fleetmerge.fleet.robot import (
    Robot,
    RoundConfig,
    Update,
    derive_seed,
    fixed_batch_loss,
    local_moments,
    make_robot,
    read_normalised,
    robot_step,
    train,
)
from fleetmerge.fleet.server import ServerOptimiser, ServerResult, merge_updates, round_record, screen_updates
from fleetmerge.fleet.store import RunStore
from fleetmerge.merge import MergeResult, fedavg, fleet_merge, git_rebasin
from fleetmerge.policies import Normalizer, RecurrentCore, RecurrentPolicy, pool_normalizers
from fleetmerge.symmetry import PermutationSpec, moved_fraction
from fleetmerge.symmetry.spec import Params

log = logging.getLogger(__name__)

UpdateHook = Callable[[str, int, list[Update]], list[Update]]
"""Called with (method, round, updates) before the server merges them (tests inject faults here)."""
Progress = Callable[[str], None]


@dataclass
class Fleet:
    """What every phase of one seed shares."""

    config: FleetConfig
    benchmark: Benchmark
    data: FleetData
    robots: list[Robot]
    obs_norm: Normalizer
    act_norm: Normalizer | None
    spec: PermutationSpec
    seed: int
    device: torch.device
    store: RunStore
    progress: Progress = field(default=lambda _: None)
    update_hook: UpdateHook | None = None

    @property
    def tasks(self) -> list[str]:
        return sorted(self.data.task_owner)

    def key(self, *parts: object) -> str:
        return "/".join([f"seed_{self.seed}", *map(str, parts)])

    def new_core(self, *parts: object) -> RecurrentCore:
        """A freshly initialised core, its initialisation fixed by ``parts``."""
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(derive_seed(self.seed, "init", *parts))
            core = RecurrentCore(self.benchmark.policy_config())
        return core.to(self.device)

    def policy(self, params: Params) -> RecurrentPolicy:
        core = RecurrentCore(self.benchmark.policy_config()).to(self.device)
        core.load_state_dict(params)
        core.eval()
        return RecurrentPolicy(core, self.obs_norm, self.act_norm)

    def evaluate(self, params: Params, tasks: Sequence[str] | None = None) -> dict[str, float]:
        return self.benchmark.evaluate(self.policy(params), list(tasks or self.tasks), self.data)

    @cached_property
    def param_bytes(self) -> int:
        core = RecurrentCore(self.benchmark.policy_config())
        return sum(v.numel() * v.element_size() for v in core.state_dict().values())

    @cached_property
    def pooling_bytes(self) -> int:
        return sum(dataset_info(d.path).raw_nbytes for d in self.data.robots)


def build_fleet(
    config: FleetConfig,
    benchmark: Benchmark,
    seed: int,
    *,
    cache_dir: Path,
    store: RunStore,
    device: torch.device,
) -> Fleet:
    """Prepare the data, pool the normalisation moments fleet-wide, load every robot."""
    data = benchmark.prepare(cache_dir, seed)
    moments = [local_moments(d) for d in data.robots]
    obs_norm = pool_normalizers([m[0] for m in moments])
    act_norm = pool_normalizers([m[1] for m in moments]) if benchmark.loss_kind != "ce_last" else None
    robots = [
        make_robot(
            d.robot,
            read_normalised(d, obs_norm, act_norm),
            window=benchmark.window,
            window_starts=benchmark.window_starts,
            loss_kind=benchmark.loss_kind,
            device=device,
        )
        for d in data.robots
    ]
    spec = RecurrentCore(benchmark.policy_config()).permutation_spec()
    return Fleet(config, benchmark, data, robots, obs_norm, act_norm, spec, seed, device, store)


def method_record(
    method: str, per_task: dict[str, float], comm: int, wall: float, **extra: Any
) -> dict[str, Any]:
    """One method's result of one seed: scores per task and their mean, bytes sent, wall seconds."""
    return {
        "method": method,
        "per_task": per_task,
        "score_mean": float(np.mean(list(per_task.values()))),
        "comm_bytes": int(comm),
        "wall_s": float(wall),
        **extra,
    }


def run_local(fleet: Fleet) -> list[Params]:
    """Each robot trains its own, independently initialised policy on its own data."""
    out = []
    for robot in fleet.robots:
        name = fleet.key("local", f"robot_{robot.robot}")
        if fleet.store.record(name) is None:
            start = time.perf_counter()
            core = fleet.new_core("local", robot.robot)
            generator = torch.Generator().manual_seed(derive_seed(fleet.seed, "local", robot.robot))
            metrics = train(core, robot, fleet.config.resolved_oneshot_steps, fleet.config.train, generator)
            wall = time.perf_counter() - start
            fleet.store.save(name, core.state_dict(), {"metrics": metrics, "wall_s": wall})
        fleet.progress(f"local robot {robot.robot}")
        out.append(fleet.store.params(name, fleet.device))
    return out


def local_result(fleet: Fleet, locals_: list[Params]) -> dict[str, Any]:
    """Each task scored by the local policy of the robot that owns it (stored: a resume reuses it)."""

    def evaluate() -> dict[str, Any]:
        per_task: dict[str, float] = {}
        for robot in fleet.robots:
            owned = [t for t in fleet.tasks if fleet.data.task_owner[t] == robot.robot]
            if owned:
                per_task.update(fleet.evaluate(locals_[robot.robot], owned))
        walls = [fleet.store.record(fleet.key("local", f"robot_{r.robot}")) or {} for r in fleet.robots]
        return method_record("local", per_task, 0, sum(w.get("wall_s", 0.0) for w in walls))

    return fleet.store.computed(fleet.key("local", "result"), evaluate)


def robot_loss_fns(
    fleet: Fleet, phase: str, robots: Sequence[Robot] | None = None
) -> list[Callable[[Params], torch.Tensor]]:
    """Per-robot alignment losses on fresh local batches (each robot's own data only)."""
    fns: list[Callable[[Params], torch.Tensor]] = []
    core = RecurrentCore(fleet.benchmark.policy_config()).to(fleet.device)
    for robot in fleet.robots if robots is None else robots:
        generator = torch.Generator().manual_seed(derive_seed(fleet.seed, phase, "align", robot.robot))

        def loss(
            params: Params, robot: Robot = robot, generator: torch.Generator = generator
        ) -> torch.Tensor:
            return robot.loss(core, params, robot.sample(fleet.config.train.batch_size, generator))

        fns.append(loss)
    return fns


def merge_apart(
    fleet: Fleet, method: str, models: list[Params], robots: Sequence[Robot], phase: str, seed: int
) -> tuple[MergeResult, int]:
    """Merge models trained apart (no anchor): the one-shot merge, and an independent start's round 0.

    ``robots`` are the robots the models came from (their data drives FLEET-MERGE's alignment).
    Returns the merge and the bytes it moved beyond one upload and one download per robot
    (FLEET-MERGE on the robots: the anchor goes down, the aligned policies come up).
    """
    weights = [float(r.num_samples) for r in robots]
    if method == "fedavg":
        return fedavg(fleet.spec, models, weights), 0
    if method == "git_rebasin":
        return git_rebasin(fleet.spec, models, weights, seed=seed), 0
    if not fleet.config.align_on_robot:
        return fleet_merge(fleet.spec, models, weights, config=fleet.config.align, seed=seed), 0
    core = RecurrentCore(fleet.benchmark.policy_config()).to(fleet.device)
    judges = [fixed_batch_loss(r, core, derive_seed(fleet.seed, phase, "guard", r.robot)) for r in robots]
    result = fleet_merge(
        fleet.spec,
        models,
        weights,
        loss_fns=robot_loss_fns(fleet, phase, robots),
        guard_fns=judges,
        config=fleet.config.align,
        seed=seed,
    )
    return result, 2 * len(models) * fleet.param_bytes


def run_oneshot(fleet: Fleet, method: str, locals_: list[Params]) -> dict[str, Any]:
    """Merge the independently trained local policies once."""
    name = fleet.key(f"oneshot_{method}", "result")
    done = fleet.store.record(name)
    if done is not None:
        return done
    start = time.perf_counter()
    result, extra = merge_apart(fleet, method, locals_, fleet.robots, "oneshot", fleet.seed)
    comm = 2 * len(locals_) * fleet.param_bytes + extra  # every robot uploads its policy, downloads the merge
    per_task = fleet.evaluate(result.params)
    record = method_record(f"oneshot_{method}", per_task, comm, time.perf_counter() - start)
    fleet.store.save(name, result.params, record)
    fleet.progress(f"one-shot {method}")
    return record


def run_iterative(fleet: Fleet, method: str) -> tuple[Params, dict[str, Any]]:
    """R rounds: a fraction of robots trains K steps from the global policy, the server merges."""
    cfg = fleet.config
    global_params = {k: v.detach().clone() for k, v in fleet.new_core("global").state_dict().items()}
    rounds, start_round = [], 0
    for r in range(cfg.rounds):
        record = fleet.store.record(fleet.key(method, f"round_{r:04d}"))
        if record is None:
            break
        rounds.append(record)
        start_round = r + 1
    if start_round:
        global_params = fleet.store.params(fleet.key(method, f"round_{start_round - 1:04d}"), fleet.device)
    work = RecurrentCore(fleet.benchmark.policy_config()).to(fleet.device)
    round_cfg = RoundConfig(method, cfg.local_steps, cfg.round_train, cfg.round_align, cfg.align_on_robot)
    server = ServerOptimiser(
        cfg.server, fleet.store, lambda r: fleet.key(method, f"server_{r:04d}"), cfg.rounds
    )
    server.resume(start_round)
    for r in range(start_round, cfg.rounds):
        start = time.perf_counter()
        global_params, record = _one_round(fleet, method, r, work, round_cfg, global_params, server)
        record["wall_s"] = time.perf_counter() - start
        fleet.store.save(fleet.key(method, f"round_{r:04d}"), global_params, record)
        if r:
            fleet.store.supersede_round(fleet.key(method, f"round_{r - 1:04d}"))
        rounds.append(record)
        fleet.progress(f"{method} round {r + 1}/{cfg.rounds}")
    comm = sum(int(x["comm/bytes_up"]) + int(x["comm/bytes_down"]) for x in rounds)
    wall = sum(float(x["wall_s"]) for x in rounds)
    record = fleet.store.computed(  # the final evaluation; the params are the last round's
        fleet.key(method, "result"),
        lambda: method_record(method, fleet.evaluate(global_params), comm, wall, rounds=len(rounds)),
        redo=start_round < cfg.rounds,
    )
    return global_params, record


def sample_robots(fleet: Fleet, r: int) -> list[int]:
    """The robots sampled in round ``r`` (the same for every method: paired comparisons)."""
    return choose_robots(fleet.seed, len(fleet.robots), fleet.config.fraction, r)


def choose_robots(seed: int, robots: int, fraction: float, r: int) -> list[int]:
    """Indices of the ``max(1, round(fraction * robots))`` robots sampled in round ``r`` of ``seed``."""
    count = max(1, round(fraction * robots))
    rng = np.random.default_rng(derive_seed(seed, "sample", r))
    return sorted(int(i) for i in rng.choice(robots, size=count, replace=False))


def _one_round(
    fleet: Fleet,
    method: str,
    r: int,
    work: RecurrentCore,
    round_cfg: RoundConfig,
    global_params: Params,
    server: ServerOptimiser,
) -> tuple[Params, dict[str, Any]]:
    chosen = sample_robots(fleet, r)
    apart = r == 0 and fleet.config.start == "independent"
    if apart:  # each robot trains from its own initialisation; nothing to align to yet
        round_cfg = replace(round_cfg, align_on_robot=False)
    updates = [
        robot_step(
            fleet.robots[i],
            work,
            fleet.spec,
            fleet.new_core("local", fleet.robots[i].robot).state_dict() if apart else global_params,
            round_cfg,
            derive_seed(fleet.seed, "round", r, i),
        )
        for i in chosen
    ]
    if fleet.update_hook is not None:
        updates = fleet.update_hook(method, r, updates)
    server_seed = derive_seed(fleet.seed, "server", r) % 2**31
    extra = 0
    if apart:
        result, extra = _merge_first_round(fleet, method, global_params, updates, server_seed)
        params = result.params  # the server optimiser's first move is in round 1
    else:
        result = merge_updates(
            method, fleet.spec, global_params, updates, align=fleet.config.align,
            align_on_robot=fleet.config.align_on_robot, seed=server_seed,
            anchor_mode="leave_one_out" if fleet.config.round_anchor == "fresh" else "anchor",
        )  # fmt: skip
        params = server.step(r, global_params, result)
    record = round_record(r, chosen, updates, result, fleet.param_bytes)
    record["comm/bytes_up"] += extra // 2
    record["comm/bytes_down"] += extra - extra // 2
    if "moved_fraction" in result.info:
        record["align/moved_fraction"] = result.info["moved_fraction"]
    record["train/loss"] = float(np.mean([u.metrics.get("train/loss", np.nan) for u in updates]))
    if (r + 1) % fleet.config.eval_every == 0 or r + 1 == fleet.config.rounds:
        scores = fleet.evaluate(params)
        record["eval/score_mean"] = float(np.mean(list(scores.values())))
    return params, record


def _merge_first_round(
    fleet: Fleet, method: str, global_params: Params, updates: list[Update], seed: int
) -> tuple[ServerResult, int]:
    """Round 0 of an independent start: the valid updates merged as the one-shot merge does it."""
    good, rejected = screen_updates(fleet.spec, global_params, updates)
    if not good:
        kept = {k: v.clone() for k, v in global_params.items()}
        return ServerResult(kept, [], rejected, {"skipped": True}), 0
    by_id = {r.robot: r for r in fleet.robots}
    robots = [by_id[u.robot] for u in good]
    merged, extra = merge_apart(fleet, method, [u.params for u in good], robots, "round0", seed)
    info: dict[str, Any] = {"merge": merged.info}
    if merged.perms:  # Git Re-Basin and FLEET-MERGE: how far the alignment moved the robots' units
        info["moved_fraction"] = float(np.mean([moved_fraction(p) for p in merged.perms]))
    return ServerResult(merged.params, [u.robot for u in good], rejected, info), extra


def run_joint(fleet: Fleet) -> tuple[Params, dict[str, Any]]:
    """One policy trained on the pooled data of every robot (the upper bound)."""
    name = fleet.key("joint", "result")
    done = fleet.store.record(name)
    if done is not None:
        return fleet.store.params(name, fleet.device), done
    start = time.perf_counter()
    episodes = [ep for d in fleet.data.robots for ep in read_normalised(d, fleet.obs_norm, fleet.act_norm)]
    pooled = make_robot(
        -1,
        episodes,
        window=fleet.benchmark.window,
        window_starts=fleet.benchmark.window_starts,
        loss_kind=fleet.benchmark.loss_kind,
        device=fleet.device,
    )
    core = fleet.new_core("joint")
    generator = torch.Generator().manual_seed(derive_seed(fleet.seed, "joint"))
    train(core, pooled, fleet.config.resolved_joint_steps, fleet.config.train, generator)
    params = core.state_dict()
    record = method_record("joint", fleet.evaluate(params), fleet.pooling_bytes, time.perf_counter() - start)
    fleet.store.save(name, params, record)
    fleet.progress("joint")
    return params, record


def run_finetune(fleet: Fleet, method: str, merged: Params, base_comm: int) -> dict[str, Any]:
    """Every robot fine-tunes the merged policy on its own data; tasks scored by their owner's copy."""

    def finetune() -> dict[str, Any]:
        start = time.perf_counter()
        per_task: dict[str, float] = {}
        for robot in fleet.robots:
            owned = [t for t in fleet.tasks if fleet.data.task_owner[t] == robot.robot]
            if not owned:
                continue
            core = fleet.new_core("finetune", robot.robot)
            core.load_state_dict(merged)
            generator = torch.Generator().manual_seed(derive_seed(fleet.seed, "finetune", robot.robot))
            train(core, robot, fleet.config.finetune_steps, fleet.config.train, generator)
            per_task.update(fleet.evaluate(core.state_dict(), owned))
        return method_record(f"{method}+finetune", per_task, base_comm, time.perf_counter() - start)

    return fleet.store.computed(fleet.key(f"{method}+finetune", "result"), finetune)
