"""The phases of one seed of a fleet run: local, one-shot, iterative, joint, fine-tuning.

Every phase checkpoints what it finished into the run's :class:`RunStore` and, when resumed,
loads it instead of recomputing; every random draw comes from a seed derived from
``(run seed, phase, robot, round)``, so a resumed run computes exactly what an uninterrupted
one does.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field, replace
from functools import cached_property
from pathlib import Path
from typing import Any

import numpy as np
import torch

from fleetmerge.data import dataset_info
from fleetmerge.fleet.benchmark import Benchmark, FleetData
from fleetmerge.fleet.config import FleetConfig
from fleetmerge.fleet.grouped import supported as grouped_supported
from fleetmerge.fleet.grouped import train_grouped
from fleetmerge.fleet.methods import MergeContext, aligns_on_robot, fleet_method, merge_models, uses_probes
from fleetmerge.fleet.probes import probe_bytes, robot_probe, round_probe_seed
from fleetmerge.fleet.robot import (
    Robot,
    RoundConfig,
    Update,
    benchmark_robot,
    check_fleet_data,
    derive_seed,
    fixed_batch_loss,
    local_moments,
    read_normalised,
    robot_step,
    train,
)
from fleetmerge.fleet.rounds import Rounds, UpdateHook, run_rounds
from fleetmerge.fleet.server import ServerResult, screen_updates
from fleetmerge.fleet.store import RunStore, evaluation_settings, fingerprint
from fleetmerge.merge import MergeResult, Probe
from fleetmerge.policies import Normalizer, RecurrentCore, RecurrentPolicy
from fleetmerge.policies.normalizer import pool_fleet_moments
from fleetmerge.symmetry import PermutationSpec, moved_fraction
from fleetmerge.symmetry.spec import Params

log = logging.getLogger(__name__)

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
    notes: list[str] = field(default_factory=list)
    """What the data checks changed, for the summary (a robot left out of the pooled moments)."""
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
        """The benchmark's scores of ``params`` on ``tasks`` (all by default). Weights this seed has
        already scored with the same evaluation settings are read back, not scored again: the
        evaluation is deterministic, and methods that return the same weights (FedAvg, Git Re-Basin
        and FLEET-MERGE when nothing moves) would otherwise pay for it two or three times."""
        chosen = list(tasks or self.tasks)
        name = self.key("evaluations", fingerprint(params, chosen, evaluation_settings(self.benchmark)))
        record = self.store.computed(
            name, lambda: {"per_task": self.benchmark.evaluate(self.policy(params), chosen, self.data)}
        )
        return dict(record["per_task"])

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
    check_fleet_data(data.robots, benchmark.policy_config(), benchmark.loss_kind)
    moments = [local_moments(d) for d in data.robots]
    labels = [f"robot {d.robot} ({d.path})" for d in data.robots]
    obs_norm, notes = pool_fleet_moments("observation", [m[0] for m in moments], labels, screen=config.screen)
    act_norm = None
    if benchmark.loss_kind != "ce_last":
        act_norm, act_notes = pool_fleet_moments(
            "action", [m[1] for m in moments], labels, screen=config.screen
        )
        notes += act_notes
    robots = []
    for d in data.robots:
        episodes, left_out = read_normalised(d, obs_norm, act_norm, screen=config.screen)
        notes += left_out
        robots.append(benchmark_robot(benchmark, d.robot, episodes, device))
    spec = RecurrentCore(benchmark.policy_config()).permutation_spec()
    return Fleet(config, benchmark, data, robots, obs_norm, act_norm, spec, seed, device, store, notes)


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


def grouped_applies(fleet: Fleet, robots: int) -> bool:
    """Whether ``robots`` robots of this fleet train grouped (``--grouped-robots``, more than one
    robot, and an architecture :mod:`fleetmerge.fleet.grouped` covers)."""
    return fleet.config.grouped_robots and robots > 1 and grouped_supported(fleet.benchmark.policy_config())


def _local_grouped(fleet: Fleet) -> None:
    """``--grouped-robots``: every robot whose local policy is not stored yet trains it in one
    batched computation, each from its own initialisation and with its own generator (as
    :func:`run_local` trains them one by one); each robot's record gets an equal share of the wall."""
    missing = [r for r in fleet.robots if fleet.store.record(fleet.key("local", f"robot_{r.robot}")) is None]
    if not grouped_applies(fleet, len(missing)):
        return
    clock = time.perf_counter()
    starts = [fleet.new_core("local", r.robot).state_dict() for r in missing]
    generators = [torch.Generator().manual_seed(derive_seed(fleet.seed, "local", r.robot)) for r in missing]
    config = fleet.benchmark.policy_config()
    trained = train_grouped(
        config, starts, missing, fleet.config.resolved_oneshot_steps, fleet.config.train, generators
    )
    share = (time.perf_counter() - clock) / len(missing)
    for robot, (params, metrics) in zip(missing, trained, strict=True):
        name = fleet.key("local", f"robot_{robot.robot}")
        fleet.store.save(name, params, {"metrics": metrics, "wall_s": share, "grouped": True})


def run_local(fleet: Fleet) -> list[Params]:
    """Each robot trains its own, independently initialised policy on its own data."""
    _local_grouped(fleet)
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
    (FLEET-MERGE on the robots: the anchor goes down, the aligned policies come up; a probe merger:
    :func:`probe_bytes`, and what a merger itself reports as ``moved_bytes``: a zip's steps).
    """
    weights = [float(r.num_samples) for r in robots]
    context = MergeContext(seed=seed, align=fleet.config.align)
    extra = 0
    if aligns_on_robot(method, fleet.config.align_on_robot):
        core = RecurrentCore(fleet.benchmark.policy_config()).to(fleet.device)
        judges = [fixed_batch_loss(r, core, derive_seed(fleet.seed, phase, "guard", r.robot)) for r in robots]
        context = replace(context, loss_fns=robot_loss_fns(fleet, phase, robots), guard_fns=judges)
        extra += 2 * len(models) * fleet.param_bytes
    if uses_probes(method):
        config = fleet.benchmark.policy_config()
        probes = [
            robot_probe(r, config, fleet.device, derive_seed(fleet.seed, phase, "probe", r.robot))
            for r in robots
        ]
        context = replace(context, probes=probes)
        extra += probe_bytes(fleet_method(method), config, fleet.param_bytes, len(models))
    result = merge_models(method, fleet.spec, models, weights, context)
    return result, extra + int(result.info.get("moved_bytes", 0))  # what a zip moved, step by step


def run_oneshot(fleet: Fleet, method: str, locals_: list[Params]) -> dict[str, Any]:
    """Merge the independently trained local policies once."""
    name = fleet.key(f"oneshot_{method}", "result")
    done = fleet.store.record(name)
    if done is not None:  # reused: reported as done all the same, so a resumed run's bar completes
        fleet.progress(f"one-shot {method}")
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
    """R rounds: a fraction of robots trains K steps from the global policy, the server merges
    (the loop is :func:`fleetmerge.fleet.rounds.run_rounds`)."""
    return run_rounds(BCRounds(fleet, method, len(fleet.robots), fleet.device))


@dataclass
class BCRounds(Rounds[Fleet]):
    """The behaviour-cloning robots in the round loop: K BC steps from the global policy (FLEET-MERGE
    robots align theirs on their data); from an independent start, round 0 trains each robot from its
    own initialisation and merges the policies as the one-shot merge does."""

    work: RecurrentCore = field(init=False)
    """The module every robot trains in (each step overwrites its weights)."""
    round_cfg: RoundConfig = field(init=False)
    round_probes: dict[int, Probe] | None = field(default=None, init=False)
    """The robots' probes for a probe merger's rounds (:meth:`probes`)."""

    def initial_params(self) -> Params:
        fleet, cfg = self.fleet, self.fleet.config
        global_params = {k: v.detach().clone() for k, v in fleet.new_core("global").state_dict().items()}
        self.work = RecurrentCore(fleet.benchmark.policy_config()).to(fleet.device)
        self.round_cfg = RoundConfig(
            self.method, cfg.local_steps, cfg.round_train, cfg.round_align, cfg.align_on_robot
        )
        return global_params

    def apart(self, r: int) -> bool:
        """Round ``r`` starts each robot from its own initialisation (nothing to align to yet)."""
        return r == 0 and self.fleet.config.start == "independent"

    def starts_apart(self, r: int) -> bool:
        return self.apart(r)

    def holders(self) -> Mapping[int, frozenset[str]]:
        return {d.robot: frozenset(d.tasks) for d in self.fleet.data.robots}

    def robot_updates(self, r: int, chosen: list[int], global_params: Params) -> list[Update]:
        fleet, apart = self.fleet, self.apart(r)
        # trained apart, the robots only train (no broadcast to align to): the server merges them
        round_cfg = replace(self.round_cfg, method="fedavg") if apart else self.round_cfg
        probes = None if apart or not fleet_method(self.method).robot_round else self.robot_probes()
        starts = {
            i: fleet.new_core("local", fleet.robots[i].robot).state_dict() if apart else global_params
            for i in chosen
        }
        seeds = {i: derive_seed(fleet.seed, "round", r, i) for i in chosen}
        trained = self.grouped_training(chosen, starts, seeds, round_cfg)
        return [
            robot_step(
                fleet.robots[i],
                self.work,
                fleet.spec,
                starts[i],
                round_cfg,
                seeds[i],
                None if probes is None else probes[fleet.robots[i].robot],
                trained=trained.get(i),
            )
            for i in chosen
        ]

    def grouped_training(
        self, chosen: list[int], starts: dict[int, Params], seeds: dict[int, int], round_cfg: RoundConfig
    ) -> dict[int, tuple[Params, dict[str, float], float]]:
        """With ``--grouped-robots``: the chosen robots' local steps of this round as one batched
        computation (``fleet.grouped``), each with the generator :func:`robot_step` would seed; an
        empty map otherwise (each robot trains in :func:`robot_step`)."""
        fleet = self.fleet
        if not grouped_applies(fleet, len(chosen)):
            return {}
        clock = time.perf_counter()
        generators = [torch.Generator().manual_seed(seeds[i]) for i in chosen]
        robots = [fleet.robots[i] for i in chosen]
        config = fleet.benchmark.policy_config()
        out = train_grouped(
            config, [starts[i] for i in chosen], robots, round_cfg.local_steps, round_cfg.train, generators
        )
        share = (time.perf_counter() - clock) / len(chosen)
        return {i: (params, metrics, share) for i, (params, metrics) in zip(chosen, out, strict=True)}

    def known_samples(self) -> dict[int, int]:
        return {robot.robot: robot.num_samples for robot in self.fleet.robots}

    def probes(self) -> dict[int, Probe] | None:
        """The robots' probes for a probe merger the server runs over them (the zip); the others'
        robots align on their own probes (:meth:`robot_updates`)."""
        if not uses_probes(self.method) or fleet_method(self.method).robot_round:
            return None
        return self.robot_probes()

    def robot_probes(self) -> dict[int, Probe]:
        """Each robot's probe over fixed windows of its own data, for a probe merger's rounds (built
        once: a robot's windows stay the same in every round; on Flower, a node draws the same
        windows from the seed the server sends it)."""
        if self.round_probes is None:
            fleet = self.fleet
            config = fleet.benchmark.policy_config()
            self.round_probes = {
                r.robot: robot_probe(r, config, fleet.device, round_probe_seed(fleet.seed, r.robot))
                for r in fleet.robots
            }
        return self.round_probes

    def merge_apart(
        self, r: int, global_params: Params, updates: list[Update], seed: int
    ) -> tuple[ServerResult, int] | None:
        if not self.apart(r):
            return None
        fleet = self.fleet
        cfg = fleet.config
        screened = screen_updates(
            fleet.spec,
            global_params,
            updates,
            self.known_samples(),
            screen=cfg.screen,
            bound=cfg.update_bound,
        )
        good, rejected = screened.good, screened.rejected
        if not good:
            kept = {k: v.clone() for k, v in global_params.items()}
            return ServerResult(kept, [], rejected, {"skipped": True}), 0
        by_id = {x.robot: x for x in fleet.robots}
        robots = [by_id[u.robot] for u in good]
        merged, extra = merge_apart(fleet, self.method, [u.params for u in good], robots, "round0", seed)
        info: dict[str, Any] = {"merge": merged.info}
        if merged.perms:  # Git Re-Basin and FLEET-MERGE: how far the alignment moved the robots' units
            info["moved_fraction"] = float(np.mean([moved_fraction(p) for p in merged.perms]))
        return ServerResult(
            merged.params, [u.robot for u in good], rejected, info, screened.bounded, screened.max_ratio
        ), extra

    def describe(self, updates: list[Update]) -> dict[str, Any]:
        return {"train/loss": float(np.mean([u.metrics.get("train/loss", np.nan) for u in updates]))}

    def scores(self, params: Params) -> dict[str, Any]:
        return {"eval/score_mean": float(np.mean(list(self.fleet.evaluate(params).values())))}

    def result(self, params: Params, comm: int, wall: float, rounds: int) -> dict[str, Any]:
        return method_record(self.method, self.fleet.evaluate(params), comm, wall, rounds=rounds)


def run_joint(fleet: Fleet) -> tuple[Params, dict[str, Any]]:
    """One policy trained on the pooled data of every robot (the upper bound)."""
    name = fleet.key("joint", "result")
    done = fleet.store.record(name)
    if done is not None:
        fleet.progress("joint")
        return fleet.store.params(name, fleet.device), done
    start = time.perf_counter()
    screen = fleet.config.screen  # the episodes each robot left out stay out of the pool (noted once, above)
    episodes = [
        ep
        for d in fleet.data.robots
        for ep in read_normalised(d, fleet.obs_norm, fleet.act_norm, screen=screen, warn=False)[0]
    ]
    pooled = benchmark_robot(fleet.benchmark, -1, episodes, fleet.device)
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
