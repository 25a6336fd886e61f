"""The online-RL fleet: every method of one seed, checkpointed per round (the run directory around it is
:func:`fleetmerge.runs.rl.run_rl_fleet`).

Same robots / server / strategy ideas as the behaviour-cloning fleet: robots run K on-policy updates
on their own env variant (a CartPole physics, a Meta-World task) from the global weights, FLEET-MERGE
robots align their update on their own recent trajectories, and the server step is
:func:`fleetmerge.fleet.server.merge_updates`. The run directory (``config.json``, ``state/``,
``metrics.jsonl``, ``summary.json``, ``report.md``, ``plots/``) and the summary schema are those of
:func:`fleetmerge.runs.run.run_fleet`. A task is a robot's variant; its score (in [0, 1]) is the
family's (:mod:`fleetmerge.fleet.rl.family`): CartPole's greedy return / ``max_episode_steps``,
Meta-World's success rate. Every method also reports the mean return (``return_mean``,
``per_task_return``).
"""

from __future__ import annotations

import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np
import torch

from fleetmerge.fleet.config import FleetConfig
from fleetmerge.fleet.methods import MergeContext, aligns_on_robot, merge_models
from fleetmerge.fleet.rl.agent import AgentConfig, RecurrentActorCritic
from fleetmerge.fleet.rl.config import RLConfig
from fleetmerge.fleet.rl.family import EnvFamily, EvalScore
from fleetmerge.fleet.rl.learner import Learner, distillation_loss, learner_step, make_learner
from fleetmerge.fleet.rl.registry import resolve_rl
from fleetmerge.fleet.rl.robot_env import RobotEnv
from fleetmerge.fleet.rl.rollout import collect, pad_episodes
from fleetmerge.fleet.robot import Update, derive_seed
from fleetmerge.fleet.rounds import Rounds, UpdateHook, round_metrics, run_rounds
from fleetmerge.fleet.seed import Phases, run_methods, score_line
from fleetmerge.fleet.store import RunStore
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
    if done is not None:  # reused: reported as done all the same, so a resumed run's bar completes
        fleet.progress(f"one-shot {method}")
        return done
    start = time.perf_counter()
    comm = 2 * len(locals_) * fleet.param_bytes
    context = MergeContext(seed=fleet.seed, align=fleet.config.align)
    if aligns_on_robot(method, fleet.config.align_on_robot):
        agent = fleet.new_agent("align")
        losses = [distillation_loss(agent, p, *trajectories(fleet, i, p)) for i, p in enumerate(locals_)]
        context = replace(context, loss_fns=losses)
        comm *= 2  # the anchor goes down and the aligned policy comes up, robot by robot
    result = merge_models(method, fleet.spec, locals_, None, context)
    record = _record(f"oneshot_{method}", fleet.evaluate(result.params), comm, time.perf_counter() - start)
    fleet.store.save(name, result.params, record)
    fleet.progress(f"one-shot {method}")
    return record


def run_iterative(fleet: RLFleet, method: str) -> tuple[Params, dict[str, Any]]:
    """R rounds: the sampled robots run K updates from the global weights, the server merges (the
    loop is :func:`fleetmerge.fleet.rounds.run_rounds`)."""
    return run_rounds(RLRounds(fleet, method, len(fleet.variants)))


@dataclass
class RLRounds(Rounds[RLFleet]):
    """The RL robots in the round loop: each keeps its learner (optimiser moments, the envs' state)
    from round to round, stored with the round so that a resumed run continues it."""

    learners: list[Learner] = field(init=False)

    def initial_params(self) -> Params:
        fleet = self.fleet
        global_params = {k: v.detach().clone() for k, v in fleet.new_agent("global").state_dict().items()}
        self.learners = [fleet.new_learner(i, "iterative", global_params) for i in range(len(fleet.variants))]
        return global_params

    def robot_updates(self, r: int, chosen: list[int], global_params: Params) -> list[Update]:
        cfg = self.fleet.config
        return [
            learner_step(
                self.learners[i],
                self.fleet.spec,
                global_params,
                method=self.method,
                updates=cfg.local_steps,
                align=cfg.round_align,  # as the behaviour-cloning fleet's rounds
                align_on_robot=cfg.align_on_robot,
            )
            for i in chosen
        ]

    def holders(self) -> Mapping[int, frozenset[str]]:
        return {i: frozenset({task}) for i, task in enumerate(self.fleet.tasks)}

    def describe(self, updates: list[Update]) -> dict[str, Any]:
        record: dict[str, Any] = {"env_steps": int(sum(u.metrics.get("train/env_steps", 0) for u in updates))}
        returns = {str(u.robot): u.metrics.get("train/episode_return") for u in updates}
        record["robot/episode_return"] = {k: v for k, v in returns.items() if v is not None}
        successes = {str(u.robot): u.metrics.get("train/success") for u in updates}
        if any(v is not None for v in successes.values()):
            record["robot/success"] = {k: v for k, v in successes.items() if v is not None}
        return record

    def scores(self, params: Params) -> dict[str, Any]:
        evaluated = _record("global", self.fleet.evaluate(params), 0, 0.0)
        return {
            "eval/score_mean": evaluated["score_mean"],
            "eval/per_task": evaluated["per_task"],
            "eval/return_mean": evaluated["return_mean"],
            "eval/per_task_return": evaluated["per_task_return"],
        }

    def result(self, params: Params, comm: int, wall: float, rounds: int) -> dict[str, Any]:
        return _record(self.method, self.fleet.evaluate(params), comm, wall, rounds=rounds)

    def _name(self, r: int, learner: Learner) -> str:
        return self.fleet.key(self.method, f"round_{r:04d}", f"robot_{learner.robot}")

    def save_robots(self, r: int) -> None:
        for learner in self.learners:
            self.fleet.store.save(self._name(r, learner), learner.state_tensors(), learner.snapshot())

    def restore_robots(self, r: int) -> None:
        for learner in self.learners:
            name = self._name(r, learner)
            snapshot = self.fleet.store.record(name)
            if snapshot is None:
                raise RuntimeError(
                    f"{name} is missing from the run directory: delete {self.fleet.key(self.method)} "
                    "to redo the method"
                )
            learner.restore(snapshot, self.fleet.store.params(name))

    def drop_robots(self, r: int) -> None:
        for learner in self.learners:
            self.fleet.store.remove(self._name(r, learner))


def run_joint(fleet: RLFleet) -> dict[str, Any]:
    """One learner whose envs cover every variant (``num_envs`` each), for the local update count:
    the same env steps as all local learners together — the pooled-experience reference."""
    name = fleet.key("joint", "result")
    done = fleet.store.record(name)
    if done is not None:
        fleet.progress("joint")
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
    metrics: list[dict[str, Any]] = []

    def after_iterative(method: str, params: Params, record: dict[str, Any]) -> list[dict[str, Any]]:
        metrics.extend(round_metrics(fleet, method))
        return []

    phases = Phases(
        local=lambda: run_local(fleet),
        local_result=lambda locals_: local_result(fleet, locals_),
        oneshot=lambda method, locals_: run_oneshot(fleet, method, locals_),
        iterative=lambda method: run_iterative(fleet, method),
        joint=lambda: (None, run_joint(fleet)),
        after_iterative=after_iterative,
        finished=lambda record: fleet.progress(score_line(fleet.seed, record)),
    )
    results = run_methods(fleet.config.methods, phases).results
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
