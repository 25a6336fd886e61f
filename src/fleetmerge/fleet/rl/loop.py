"""The online-RL fleet: every seed and method, checkpointed per round, written as a run directory.

Same robots / server / strategy ideas as the behaviour-cloning fleet: robots run K on-policy updates
on their own env variant (a CartPole physics, a Meta-World task) from the global weights, FLEET-MERGE
robots align their update on their own recent trajectories, and the server step is
:func:`fleetmerge.fleet.server.merge_updates`. The run directory (``config.json``, ``state/``,
``metrics.jsonl``, ``summary.json``, ``report.md``, ``plots/``) and the summary schema are those of
:func:`fleetmerge.fleet.run.run_fleet`. A task is a robot's variant; its score (in [0, 1]) is the
family's (:mod:`fleetmerge.fleet.rl.family`): CartPole's greedy return / ``max_episode_steps``,
Meta-World's success rate. Every method also reports the mean return (``return_mean``,
``per_task_return``).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from fleetmerge.fleet.config import FleetConfig
from fleetmerge.fleet.rl.agent import AgentConfig, RecurrentActorCritic
from fleetmerge.fleet.rl.config import RLConfig
from fleetmerge.fleet.rl.family import EnvFamily, EvalScore
from fleetmerge.fleet.rl.learner import Learner, distillation_loss, learner_step, make_learner
from fleetmerge.fleet.rl.registry import resolve_rl
from fleetmerge.fleet.rl.report import write_rl_report
from fleetmerge.fleet.rl.robot_env import RobotEnv
from fleetmerge.fleet.rl.rollout import collect, pad_episodes
from fleetmerge.fleet.robot import Update, derive_seed
from fleetmerge.fleet.run import prepare_run_dir, summarise, write_outputs
from fleetmerge.fleet.server import ServerOptimiser, merge_updates, round_record
from fleetmerge.fleet.store import RunStore
from fleetmerge.merge import fedavg, fleet_merge, git_rebasin
from fleetmerge.symmetry import PermutationSpec
from fleetmerge.symmetry.spec import Params

RL_METHODS = (
    "local",
    "fedavg",
    "git_rebasin",
    "fleet_merge",
    "oneshot_fedavg",
    "oneshot_fleet_merge",
    "joint",
)
UpdateHook = Callable[[str, int, list[Update]], list[Update]]


@dataclass
class RLFleet:
    """What every phase of one seed shares."""

    config: FleetConfig
    rl: RLConfig
    family: EnvFamily
    variants: list[RobotEnv]
    spec: PermutationSpec
    seed: int
    store: RunStore
    progress: Callable[[str], None] = field(default=lambda _: None)
    update_hook: UpdateHook | None = None

    @property
    def tasks(self) -> list[str]:
        """The ``per_task`` key of each robot's variant (``robot_i`` for CartPole, the task name for
        Meta-World; the variants of every seed are in ``summary["variants"]``)."""
        return self.family.task_keys(self.variants)

    @property
    def agent_config(self) -> AgentConfig:
        return self.family.agent_config(self.rl)

    def key(self, *parts: object) -> str:
        return "/".join([f"seed_{self.seed}", *map(str, parts)])

    def new_agent(self, *parts: object) -> RecurrentActorCritic:
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(derive_seed(self.seed, "init", *parts))
            return RecurrentActorCritic(self.agent_config)

    def new_learner(self, robot: int, phase: str, params: Params | None = None) -> Learner:
        agent = self.new_agent(phase, robot)
        if params is not None:
            agent.load_state_dict(params)
        variants = (self.variants[robot],) * self.rl.num_envs
        return make_learner(robot, agent, variants, self.rl, derive_seed(self.seed, phase, robot))

    def evaluate(self, params: Params, robots: list[int] | None = None) -> dict[str, EvalScore]:
        """The policy ``params`` on each robot's variant (all robots by default), keyed by task."""
        agent = self.new_agent("eval")
        agent.load_state_dict(params)
        chosen = range(len(self.variants)) if robots is None else robots
        tasks = self.tasks
        return {
            tasks[i]: self.family.evaluate(
                agent, self.variants[i], self.rl, derive_seed(self.seed, "eval", i) % 2**31
            )
            for i in chosen
        }

    @property
    def param_bytes(self) -> int:
        return sum(v.numel() * v.element_size() for v in self.new_agent("size").state_dict().values())


def _record(
    method: str, scores: dict[str, EvalScore], comm: int, wall: float, **extra: Any
) -> dict[str, Any]:
    per_task = {t: s.score for t, s in scores.items()}
    returns = {t: s.mean_return for t, s in scores.items()}
    return {
        "method": method,
        "per_task": per_task,
        "score_mean": float(np.mean(list(per_task.values()))),
        "per_task_return": returns,
        "return_mean": float(np.mean(list(returns.values()))),
        "comm_bytes": int(comm),
        "wall_s": wall,
        **extra,
    }


def local_updates(fleet: RLFleet) -> int:
    return fleet.config.resolved_oneshot_steps


def run_local(fleet: RLFleet) -> list[Params]:
    """Each robot learns alone on its own variant for ``rounds × K`` updates (the same env steps)."""
    out = []
    for robot in range(len(fleet.variants)):
        name = fleet.key("local", f"robot_{robot}")
        if fleet.store.record(name) is None:
            start = time.perf_counter()
            learner = fleet.new_learner(robot, "local")
            metrics = learner.train(local_updates(fleet))
            fleet.store.save(
                name, learner.params(), {"metrics": metrics, "wall_s": time.perf_counter() - start}
            )
        fleet.progress(f"local robot {robot}")
        out.append(fleet.store.params(name))
    return out


def local_result(fleet: RLFleet, locals_: list[Params]) -> dict[str, Any]:
    """Each variant scored by the local policy of the robot that owns it (stored: a resume reuses it)."""

    def evaluate() -> dict[str, Any]:
        scores: dict[str, EvalScore] = {}
        for robot, params in enumerate(locals_):
            scores.update(fleet.evaluate(params, [robot]))
        walls = [fleet.store.record(fleet.key("local", f"robot_{r}")) or {} for r in range(len(locals_))]
        return _record("local", scores, 0, float(sum(w.get("wall_s", 0.0) for w in walls)))

    return fleet.store.computed(fleet.key("local", "result"), evaluate)


def trajectories(fleet: RLFleet, robot: int, params: Params) -> tuple[torch.Tensor, torch.Tensor]:
    """Fresh episodes of a robot's own policy on its own variant (one-shot alignment data)."""
    learner = fleet.new_learner(robot, "oneshot_align", params)
    generator = torch.Generator().manual_seed(derive_seed(fleet.seed, "oneshot_align", robot))
    while len(learner.runner.recent) < fleet.rl.align_episodes:
        collect(learner.agent, learner.runner, fleet.rl.align_window, generator)
    return pad_episodes(list(learner.runner.recent), fleet.rl.align_window)


def run_oneshot(fleet: RLFleet, method: str, locals_: list[Params]) -> dict[str, Any]:
    """Merge the independently learnt local policies once."""
    name = fleet.key(f"oneshot_{method}", "result")
    done = fleet.store.record(name)
    if done is not None:
        return done
    start = time.perf_counter()
    comm = 2 * len(locals_) * fleet.param_bytes
    if method == "fedavg":
        result = fedavg(fleet.spec, locals_)
    elif method == "git_rebasin":
        result = git_rebasin(fleet.spec, locals_, seed=fleet.seed)
    elif fleet.config.align_on_robot:
        agent = fleet.new_agent("align")
        losses = [distillation_loss(agent, p, *trajectories(fleet, i, p)) for i, p in enumerate(locals_)]
        result = fleet_merge(fleet.spec, locals_, loss_fns=losses, config=fleet.config.align, seed=fleet.seed)
        comm *= 2  # the anchor goes down and the aligned policy comes up, robot by robot
    else:
        result = fleet_merge(fleet.spec, locals_, config=fleet.config.align, seed=fleet.seed)
    record = _record(f"oneshot_{method}", fleet.evaluate(result.params), comm, time.perf_counter() - start)
    fleet.store.save(name, result.params, record)
    fleet.progress(f"one-shot {method}")
    return record


def sample_robots(fleet: RLFleet, r: int) -> list[int]:
    count = max(1, round(fleet.config.fraction * len(fleet.variants)))
    rng = np.random.default_rng(derive_seed(fleet.seed, "sample", r))
    return sorted(int(i) for i in rng.choice(len(fleet.variants), size=count, replace=False))


def _resume_iterative(
    fleet: RLFleet, method: str, learners: list[Learner], global_params: Params
) -> tuple[int, Params, list[dict[str, Any]]]:
    rounds: list[dict[str, Any]] = []
    for r in range(fleet.config.rounds):
        record = fleet.store.record(fleet.key(method, f"round_{r:04d}"))
        if record is None:
            break
        rounds.append(record)
    if not rounds:
        return 0, global_params, rounds
    last = len(rounds) - 1
    for learner in learners:
        name = fleet.key(method, f"round_{last:04d}", f"robot_{learner.robot}")
        snapshot = fleet.store.record(name)
        assert snapshot is not None, f"{name} is missing: delete {fleet.key(method)} to redo the method"
        learner.restore(snapshot, fleet.store.params(name))
    return len(rounds), fleet.store.params(fleet.key(method, f"round_{last:04d}")), rounds


def run_iterative(fleet: RLFleet, method: str) -> tuple[Params, dict[str, Any]]:
    """R rounds: the sampled robots run K updates from the global weights, the server merges."""
    cfg = fleet.config
    global_params = {k: v.detach().clone() for k, v in fleet.new_agent("global").state_dict().items()}
    learners = [fleet.new_learner(i, "iterative", global_params) for i in range(len(fleet.variants))]
    start_round, global_params, rounds = _resume_iterative(fleet, method, learners, global_params)
    server = ServerOptimiser(
        cfg.server, fleet.store, lambda r: fleet.key(method, f"server_{r:04d}"), cfg.rounds
    )
    server.resume(start_round)
    for r in range(start_round, cfg.rounds):
        start = time.perf_counter()
        global_params, record = _one_round(fleet, method, r, learners, global_params, server)
        record["wall_s"] = time.perf_counter() - start
        for learner in learners:  # robots' state first: the round's record marks it complete
            name = fleet.key(method, f"round_{r:04d}", f"robot_{learner.robot}")
            fleet.store.save(name, learner.state_tensors(), learner.snapshot())
        fleet.store.save(fleet.key(method, f"round_{r:04d}"), global_params, record)
        if r:  # resuming restores the robots from the last round only
            fleet.store.supersede_round(fleet.key(method, f"round_{r - 1:04d}"))
            for learner in learners:
                fleet.store.remove(fleet.key(method, f"round_{r - 1:04d}", f"robot_{learner.robot}"))
        rounds.append(record)
        fleet.progress(f"{method} round {r + 1}/{cfg.rounds}")
    comm = sum(int(x["comm/bytes_up"]) + int(x["comm/bytes_down"]) for x in rounds)
    wall = sum(float(x["wall_s"]) for x in rounds)
    record = fleet.store.computed(  # the final evaluation; the params are the last round's
        fleet.key(method, "result"),
        lambda: _record(method, fleet.evaluate(global_params), comm, wall, rounds=len(rounds)),
        redo=start_round < cfg.rounds,
    )
    return global_params, record


def _one_round(
    fleet: RLFleet,
    method: str,
    r: int,
    learners: list[Learner],
    global_params: Params,
    server: ServerOptimiser,
) -> tuple[Params, dict[str, Any]]:
    cfg = fleet.config
    align = cfg.round_align  # as the behaviour-cloning fleet's rounds
    chosen = sample_robots(fleet, r)
    updates = [
        learner_step(
            learners[i],
            fleet.spec,
            global_params,
            method=method,
            updates=cfg.local_steps,
            align=align,
            align_on_robot=cfg.align_on_robot,
        )
        for i in chosen
    ]
    if fleet.update_hook is not None:
        updates = fleet.update_hook(method, r, updates)
    server_seed = derive_seed(fleet.seed, "server", r) % 2**31
    result = merge_updates(
        method,
        fleet.spec,
        global_params,
        updates,
        align=cfg.align,
        align_on_robot=cfg.align_on_robot,
        seed=server_seed,
    )
    params = server.step(r, global_params, result)
    record = round_record(r, chosen, updates, result, fleet.param_bytes)
    record["env_steps"] = int(sum(u.metrics.get("train/env_steps", 0) for u in updates))
    returns = {str(u.robot): u.metrics.get("train/episode_return") for u in updates}
    record["robot/episode_return"] = {k: v for k, v in returns.items() if v is not None}
    successes = {str(u.robot): u.metrics.get("train/success") for u in updates}
    if any(v is not None for v in successes.values()):
        record["robot/success"] = {k: v for k, v in successes.items() if v is not None}
    if (r + 1) % cfg.eval_every == 0 or r + 1 == cfg.rounds:
        evaluated = _record("global", fleet.evaluate(params), 0, 0.0)
        record["eval/score_mean"] = evaluated["score_mean"]
        record["eval/per_task"] = evaluated["per_task"]
        record["eval/return_mean"] = evaluated["return_mean"]
        record["eval/per_task_return"] = evaluated["per_task_return"]
    return params, record


def run_joint(fleet: RLFleet) -> dict[str, Any]:
    """One learner whose envs cover every variant (``num_envs`` each), for the local update count:
    the same env steps as all local learners together — the pooled-experience reference."""
    name = fleet.key("joint", "result")
    done = fleet.store.record(name)
    if done is not None:
        return done
    start = time.perf_counter()
    agent = fleet.new_agent("joint")
    variants = tuple(v for v in fleet.variants for _ in range(fleet.rl.num_envs))
    learner = make_learner(-1, agent, variants, fleet.rl, derive_seed(fleet.seed, "joint"))
    learner.train(local_updates(fleet))
    comm = pooling_bytes(fleet.config, fleet.rl, fleet.family)
    record = _record("joint", fleet.evaluate(learner.params()), comm, time.perf_counter() - start)
    fleet.store.save(name, learner.params(), record)
    fleet.progress("joint")
    return record


def run_rl_seed(fleet: RLFleet) -> tuple[list[dict[str, Any]], list[dict[str, Any]]]:
    """Every method of one seed: results and per-round metrics."""
    methods = fleet.config.methods
    results, metrics = [], []
    locals_ = run_local(fleet) if "local" in methods or any(m.startswith("oneshot_") for m in methods) else []
    if "local" in methods:
        results.append(local_result(fleet, locals_))
    for method in ("fedavg", "git_rebasin", "fleet_merge"):
        if f"oneshot_{method}" in methods:
            results.append(run_oneshot(fleet, method, locals_))
    for method in ("fedavg", "git_rebasin", "fleet_merge"):
        if method in methods:
            _, record = run_iterative(fleet, method)
            results.append(record)
            for r in range(fleet.config.rounds):
                row = fleet.store.record(fleet.key(method, f"round_{r:04d}"))
                if row is not None:
                    metrics.append({"method": method, "seed": fleet.seed, **row})
    if "joint" in methods:
        results.append(run_joint(fleet))
    return results, metrics


def pooling_bytes(config: FleetConfig, rl: RLConfig, family: EnvFamily) -> int:
    """Bytes the robots would send to pool their experience (``family.step_bytes()`` per env step)."""
    steps_per_update = rl.num_envs * (rl.rollout_steps if rl.algo == "ppo" else rl.max_episode_steps)
    return config.robots * config.resolved_oneshot_steps * steps_per_update * family.step_bytes()


def check_config(config: FleetConfig) -> tuple[EnvFamily, RLConfig]:
    """The env family and RL settings of ``config``; raises ``ValueError`` for what it cannot run."""
    bad = sorted(set(config.methods) - set(RL_METHODS))
    if bad:
        raise ValueError(f"the RL fleet has no methods {bad}; choose from {list(RL_METHODS)}")
    if config.finetune_steps:
        raise ValueError("finetune_steps is not implemented for the RL fleet; leave it at 0")
    return resolve_rl(config.benchmark, config.options)


def add_returns(summary: dict[str, Any], per_seed: dict[int, list[dict[str, Any]]]) -> None:
    """Beside each method's score: ``return_mean``/``return_std`` over seeds and ``per_task_return``."""
    for name, method in summary["methods"].items():
        rows = [next(r for r in results if r["method"] == name) for results in per_seed.values()]
        method["return_mean"] = float(np.mean([r["return_mean"] for r in rows]))
        method["return_std"] = float(np.std([r["return_mean"] for r in rows]))
        tasks = sorted(rows[0]["per_task_return"])
        method["per_task_return"] = {
            t: float(np.mean([r["per_task_return"][t] for r in rows])) for t in tasks
        }
        method["per_task_return_std"] = {
            t: float(np.std([r["per_task_return"][t] for r in rows])) for t in tasks
        }


def run_rl_fleet(
    config: FleetConfig,
    out: Path,
    *,
    resume: bool = False,
    progress: Callable[[str], None] | None = None,
    update_hook: UpdateHook | None = None,
) -> dict[str, Any]:
    """Run every seed and method of an RL ``config``; write the run directory; return the summary."""
    family, rl = check_config(config)
    out = Path(out)
    prepare_run_dir(out, config, resume)
    store = RunStore(out)
    start = time.perf_counter()
    spec = RecurrentActorCritic(family.agent_config(rl)).permutation_spec()
    per_seed, metrics, variants = {}, [], {}
    try:
        for seed in config.seeds:
            drawn = family.variants(config.robots, seed)
            fleet = RLFleet(
                config, rl, family, drawn, spec, seed, store, progress or (lambda _: None), update_hook
            )
            per_seed[seed], rows = run_rl_seed(fleet)
            metrics += rows
            variants[str(seed)] = [v.to_json() for v in drawn]
    finally:
        family.close()
    extra = {
        "device": "cpu",
        "score": family.score_name,
        "rl": rl.to_json(),
        "env": family.to_json(),
        "variants": variants,
        "param_bytes": fleet.param_bytes,
        "pooling_bytes": pooling_bytes(config, rl, family),
        "wall_s_total": time.perf_counter() - start,
    }
    summary = summarise(config, per_seed, extra)
    add_returns(summary, per_seed)
    write_rl_report(out, summary, metrics)
    write_outputs(out, summary, metrics)
    return summary
