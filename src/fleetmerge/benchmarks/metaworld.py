"""Meta-World fleet: one robot per task (or several per task), scripted-expert demonstrations.

The simulator is an optional extra: constructing the benchmark without it raises an ImportError
that names ``pip install -e '.[metaworld]'``.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar, Literal

import numpy as np

from fleetmerge.data import dataset_info, read_episodes, write_episodes
from fleetmerge.fleet.benchmark import FleetData, LossKind, RobotDataset, dataset_key, regression_loss
from fleetmerge.policies import PolicyConfig, RecurrentPolicy


def demo_dir(cache_dir: Path, onehot: bool, seed: int) -> Path:
    """Where the benchmark (and ``fleetmerge collect --benchmark metaworld``) keeps demonstrations."""
    return Path(cache_dir) / "metaworld" / "demos" / f"onehot{int(onehot)}-seed{seed}"


@dataclass
class MetaWorldFleet:
    """Robots hold demonstrations of their task(s); score = success rate per task."""

    score_name: ClassVar[str] = "the success rate of closed-loop episodes on each Meta-World task"
    """What the score is, in the words of the run's table (``fleetmerge.eval.reading``)."""

    robots: int = 5
    """Robots; the tasks are dealt round-robin (robots > tasks gives several robots per task)."""
    tasks: str = "reach,push,pick-place,door-open,drawer-open"
    """Task names, ``mt10`` or ``mt50`` (see ``fleetmerge.envs.metaworld.resolve_tasks``)."""
    tasks_per_robot: int = 1
    """Tasks each robot holds: robot ``i`` the ``k`` tasks ``i, i + 1, ..., i + k - 1`` of the list
    (cyclically), ``episodes`` demonstrations of each. With ``k >= 2`` every task is held by ``k``
    robots, so a robot that fails does not take a task with it (``docs/benchmarks/metaworld.md``)."""
    episodes: int = 20
    """Successful expert demonstrations per robot and task."""
    eval_episodes: int = 5
    """Evaluation episodes per task (fixed seeds, disjoint from the demonstrations')."""
    eval_first: int = 0
    """Index of the first evaluation episode (0: the episodes every page reports; ``fleetmerge
    evaluate --first-episode 500000`` scores validation episodes that no page reports)."""
    onehot: bool = False
    """Append the 50-way one-hot task id to the observation (the paper infers the task from the state)."""
    hidden: int = 128
    """LSTM hidden units."""
    max_steps: int = 500
    """Episode horizon."""
    workers: int = 2
    """Collection worker processes."""
    name: str = "metaworld"
    window: int = 10
    window_starts: Literal["all", "episode"] = "all"
    mixture: int = 0
    """Components of a Gaussian-mixture action head trained by likelihood (robomimic's BC-RNN-GMM;
    ``docs/fleet.md``); 0: a deterministic head trained by mean squared error."""
    loss_kind: LossKind = "mse"
    _evaluators: dict[tuple[str, ...], Any] = field(default_factory=dict, repr=False)

    def __post_init__(self) -> None:
        from fleetmerge.envs.metaworld import require_metaworld, resolve_tasks

        require_metaworld()
        if self.eval_first < 0:
            raise ValueError(f"eval_first must be >= 0, got {self.eval_first}")
        self.task_list = resolve_tasks(self.tasks)
        if not 1 <= self.tasks_per_robot <= len(self.task_list):
            raise ValueError(
                f"tasks_per_robot must be between 1 and the number of tasks ({len(self.task_list)}), "
                f"got {self.tasks_per_robot}"
            )
        held = {t for ts in self.robot_tasks() for t in ts}
        if len(held) < len(self.task_list):
            missing = [t for t in self.task_list if t not in held]
            raise ValueError(
                f"{len(missing)} task(s) are held by no robot ({', '.join(missing[:5])}): with "
                f"{self.robots} robots and tasks_per_robot={self.tasks_per_robot}, raise --robots or "
                "tasks_per_robot, or name fewer tasks"
            )
        self.loss_kind = regression_loss(self.mixture)

    def robot_tasks(self) -> list[tuple[str, ...]]:
        """Each robot's tasks, its own (round-robin) first."""
        n, k = len(self.task_list), self.tasks_per_robot
        return [tuple(self.task_list[(i + j) % n] for j in range(k)) for i in range(self.robots)]

    def task_owner(self) -> dict[str, int]:
        """The robot whose local policy is each task's local reference: the robot that holds it first
        (round-robin), else the first that holds it at all."""
        owner: dict[str, int] = {}
        held = self.robot_tasks()
        for j in range(self.tasks_per_robot):
            for i, tasks in enumerate(held):
                owner.setdefault(tasks[j], i)
        return {t: owner[t] for t in self.task_list}

    def policy_config(self) -> PolicyConfig:
        from fleetmerge.envs.metaworld import obs_dim

        return PolicyConfig(
            obs_dim(task_id_onehot=self.onehot),
            4,
            encoder=(256,),
            hidden=self.hidden,
            head=(256,),
            mixture=self.mixture,
        )

    def prepare(self, cache_dir: Path, seed: int) -> FleetData:
        """Collect (once, cached) enough demonstrations per task, then deal them to the robots."""
        from fleetmerge.envs.metaworld import collect, demo_path

        held = self.robot_tasks()
        per_task = {t: sum(t in ts for ts in held) for t in self.task_list}
        needed = max(per_task.values()) * self.episodes
        demos = demo_dir(cache_dir, self.onehot, seed)
        stats = collect(self.task_list, episodes=needed, out_dir=demos, seed=seed, task_id_onehot=self.onehot,
                        workers=self.workers, max_steps=self.max_steps)  # fmt: skip
        short = {t: s.episodes for t, s in stats.items() if s.episodes < needed}
        if short:
            raise RuntimeError(
                f"the scripted experts collected fewer than {needed} successful demonstrations for {short} "
                f"within max_steps={self.max_steps}; raise max_steps or choose other tasks"
            )
        params = {"robots": self.robots, "tasks": self.task_list, "episodes": self.episodes,
                  "onehot": self.onehot, "seed": seed}  # fmt: skip
        if self.tasks_per_robot != 1:  # one task each keeps the key (and the cache) it always had
            params["tasks_per_robot"] = self.tasks_per_robot
        root = Path(cache_dir) / self.name / dataset_key(self.name, params)
        seen: dict[str, int] = {}
        robots = []
        for i, tasks in enumerate(held):
            path = root / f"robot_{i}.hdf5"
            # the demonstrations of a task are dealt in order: its first holder the first block, ...
            blocks = {t: (seen.setdefault(t, -1) + 1) for t in tasks}
            seen.update(blocks)
            if not path.exists():
                episodes = []
                for t, k in blocks.items():
                    first = k * self.episodes
                    episodes += read_episodes(demo_path(demos, t))[first : first + self.episodes]
                named: dict[str, Any] = {"task": tasks[0]} if len(tasks) == 1 else {"tasks": list(tasks)}
                meta = {"benchmark": "metaworld", **named, "robot": i}
                write_episodes(path, episodes, env_meta=meta)
            dataset_info(path)
            robots.append(RobotDataset(i, path, tasks))
        return FleetData(tuple(robots), self.task_owner(), {"seed": seed, **params})

    def evaluate(self, policy: RecurrentPolicy, tasks: Sequence[str], data: FleetData) -> dict[str, float]:
        from fleetmerge.envs.metaworld import Evaluator

        key, suite = tuple(tasks), tuple(self.task_list)
        if key not in self._evaluators:
            # The suite's environments are kept; of the subsets (a robot's own task, for its local
            # policy: one ~22 MB environment per episode) only the latest, as keeping all of them
            # held 2.4 GB per process on MT10. An episode starts from its seeded reset on a fresh
            # or a reused environment alike, so results do not depend on it.
            if key != suite:
                for other in [k for k in self._evaluators if k != suite]:
                    self._evaluators.pop(other).close()
            self._evaluators[key] = Evaluator(list(key), task_id_onehot=self.onehot, max_steps=self.max_steps)
        result = self._evaluators[key].run(
            policy.actor(),
            episodes_per_task=self.eval_episodes,
            seed=int(data.meta["seed"]),
            first_episode=self.eval_first,
        )
        return {t: float(np.mean(result.per_task[t].successes)) for t in tasks}
