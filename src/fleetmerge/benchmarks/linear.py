"""Linear control fleet: one partially observed linear system per robot, LQG expert demonstrations."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import ClassVar, Literal

from fleetmerge.data import Episode, dataset_info, write_episodes
from fleetmerge.envs.linear import LinearSystem, expert_demonstrations, sample_systems, score
from fleetmerge.fleet.benchmark import FleetData, LossKind, RobotDataset, dataset_key
from fleetmerge.policies import PolicyConfig, RecurrentPolicy


@dataclass
class LinearFleet:
    """Robot ``i`` holds LQG demonstrations on system ``i``; score = optimal / achieved cost."""

    score_name: ClassVar[str] = (
        "the LQG expert's cost over the policy's on each robot's system (the expert scores 1)"
    )
    """What the score is, in the words of the run's table (``fleetmerge.eval.reading``)."""

    robots: int = 4
    """Number of robots (one system each)."""
    spread: float = 0.2
    """Size of each system's perturbation from the nominal one."""
    episodes: int = 64
    """Expert demonstrations per robot."""
    eval_episodes: int = 64
    """Evaluation episodes per system (common random numbers with the expert)."""
    hidden: int = 64
    """LSTM hidden units."""
    name: str = "linear"
    window_starts: Literal["all", "episode"] = "episode"
    loss_kind: LossKind = "mse"
    _systems: dict[int, list[LinearSystem]] = field(default_factory=dict, repr=False)

    @property
    def window(self) -> int:
        return self.systems(0)[0].horizon

    def systems(self, seed: int) -> list[LinearSystem]:
        """The fleet's systems for data seed ``seed`` (drawn once per instance)."""
        if seed not in self._systems:
            self._systems[seed] = sample_systems(self.robots, spread=self.spread, seed=seed)
        return self._systems[seed]

    def policy_config(self) -> PolicyConfig:
        system = self.systems(0)[0]
        return PolicyConfig(
            system.obs_dim, system.act_dim, encoder=(64,), hidden=self.hidden, activation="tanh"
        )

    def prepare(self, cache_dir: Path, seed: int) -> FleetData:
        params = {"robots": self.robots, "spread": self.spread, "episodes": self.episodes, "seed": seed}
        root = Path(cache_dir) / self.name / dataset_key(self.name, params)
        datasets = []
        for i, system in enumerate(self.systems(seed)):
            path = root / f"robot_{i}.hdf5"
            if not path.exists():
                _write_demonstrations(path, system, self.episodes, seed * 1000 + i, i)
            dataset_info(path)  # a corrupt cached file fails here, naming the file
            datasets.append(RobotDataset(i, path, (f"system_{i}",)))
        owner = {f"system_{i}": i for i in range(self.robots)}
        return FleetData(tuple(datasets), owner, {"seed": seed, **params})

    def evaluate(self, policy: RecurrentPolicy, tasks: Sequence[str], data: FleetData) -> dict[str, float]:
        systems = self.systems(int(data.meta["seed"]))
        actor = policy.actor()
        eval_seed = 10_000_000 + int(data.meta["seed"])  # disjoint from demonstration seeds
        return {
            t: score(systems[int(t.split("_")[1])], actor, episodes=self.eval_episodes, seed=eval_seed)
            for t in tasks
        }


def _write_demonstrations(path: Path, system: LinearSystem, episodes: int, seed: int, robot: int) -> None:
    demos = expert_demonstrations(system, episodes=episodes, seed=seed)
    eps = [
        Episode(obs={"state": demos.obs[e]}, actions=demos.actions[e], attrs={"robot": robot, "seed": seed})
        for e in range(episodes)
    ]
    write_episodes(path, eps, env_meta={"benchmark": "linear", "robot": robot})
