"""FLEET-TOOLS fleet: one robot per (task, tool instance), keypoint-expert demonstrations in Drake.

Robots hold demonstrations of their tool on their task (``fleetmerge.envs.tools``) and train a
PointNet + LSTM policy on point clouds and proprioception; the score of a (task, tool) is the
success rate of a policy in closed loop from fixed evaluation seeds, disjoint from the
demonstrations'. Drake is an optional extra: constructing the benchmark without it raises an
ImportError that names ``pip install -e '.[tools]'``.

Point order. The fleet normalises every flattened observation feature with pooled moments
(``fleetmerge.fleet.robot.local_moments``). The env's clouds list tool points first and object
points second, so per row the mask channel would be constant and normalise to zero, and the
PointNet (which cannot see row numbers) would lose which point is which. The robots' datasets
therefore hold, per step, ``points`` rows drawn from the collected cloud (half tool, half object,
without replacement) in a random order: every row then sees the same mixture, the per-feature
normaliser acts as one per-coordinate normaliser, and the mask survives as about ±1.
Evaluation feeds the env's cloud as it comes (``num_points=points``): the PointNet ignores order.
"""

from __future__ import annotations

import importlib
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar, Literal

import numpy as np

from fleetmerge.data import Episode, dataset_info, read_episodes, write_episodes
from fleetmerge.fleet.benchmark import FleetData, LossKind, RobotDataset, dataset_key, regression_loss
from fleetmerge.policies import PolicyConfig, RecurrentPolicy

INSTALL_HINT = "pip install -e '.[tools]'"
PROPRIO_DIM = 23
POINT_CHANNELS = 4
OBS_KEYS = ("point_cloud", "proprio")
"""Observation keys of the robots' datasets, in the (sorted) order the fleet flattens them."""


def require_tools() -> Any:
    """Import ``fleetmerge.envs.tools`` or raise ``ImportError`` saying how to install Drake."""
    try:
        return importlib.import_module("fleetmerge.envs.tools")
    except ImportError as err:
        raise ImportError(
            f"the tools benchmark needs the tools extra, Drake ({err}): run {INSTALL_HINT}"
        ) from err


def parse_ints(text: str | int, valid: range, what: str) -> tuple[int, ...]:
    """``"0,2"`` -> ``(0, 2)``; ``"all"`` -> every value of ``valid``."""
    if str(text) == "all":
        return tuple(valid)
    try:
        values = tuple(int(x) for x in str(text).split(",") if x.strip())
    except ValueError:
        raise ValueError(f"{what} must be comma-separated integers or 'all', got {text!r}") from None
    if not values:
        raise ValueError(f"{what} is empty; give comma-separated integers or 'all'")
    return values


def resolve_pairs(tasks: str, tools: str | int) -> list[tuple[str, int]]:
    """Every (task, tool instance) of ``tasks`` (names or ``all``) x ``tools`` (instances or ``all``).

    Raises ``ValueError`` naming the valid tasks or instances for one that does not exist.
    """
    env = require_tools()
    from fleetmerge.envs.tools.demos import check_task_tool

    names = list(env.TASKS) if tasks == "all" else [t.strip() for t in tasks.split(",") if t.strip()]
    if not names:
        raise ValueError(f"no tasks given; valid tasks: {', '.join(env.TASKS)}")
    pairs = [(t, k) for t in names for k in parse_ints(tools, range(env.NUM_INSTANCES), "tool instances")]
    for task, k in pairs:
        check_task_tool(task, k)
    return pairs


def task_name(task: str, tool_instance: int) -> str:
    """The fleet's name of a (task, tool instance): ``wrench/tool2``."""
    return f"{task}/tool{tool_instance}"


def demo_dir(
    cache_dir: Path, point_cloud: str, num_points: int, seed: int, action_noise: float = 0.0
) -> Path:
    """Where the tools benchmark (and ``fleetmerge collect --benchmark tools``) keeps demonstrations
    (per version of the success rules, which filtered them, and per injected noise level)."""
    from fleetmerge.envs.tools.tasks import RULES_VERSION

    name = f"{point_cloud}-p{num_points}-seed{seed}-rules{RULES_VERSION}"
    if action_noise > 0:
        name += f"-noise{action_noise:g}"
    return Path(cache_dir) / "tools" / "demos" / name


@dataclass
class ToolsFleet:
    """Robot ``i`` holds demonstrations of pair ``i % len(pairs)``; score = success rate per pair."""

    score_name: ClassVar[str] = "the success rate of closed-loop episodes on each (task, tool) pair"
    """What the score is, in the words of the run's table (``fleetmerge.eval.reading``)."""

    robots: int = 2
    """Robots; (task, tool) pairs are dealt round-robin (robots > pairs gives several per pair)."""
    tasks: str = "wrench"
    """Comma-separated task names (hammer, spatula, knife, wrench) or ``all``."""
    tools: str | int = "0,1"
    """Comma-separated tool instances (0-4) or ``all``; every task is paired with every tool."""
    episodes: int = 10
    """Successful expert demonstrations per robot."""
    eval_episodes: int = 5
    """Evaluation episodes per pair (fixed seeds, disjoint from the demonstrations')."""
    eval_first: int = 0
    """Index of the first evaluation episode (0: the reported ones; see ``fleetmerge evaluate
    --first-episode``)."""
    points: int = 128
    """Points per step the policy sees (drawn from the collected cloud; the env's at evaluation)."""
    resamples: int = 1
    """Times each demonstration is dealt to its robot, each time with its own random draw of the
    policy's ``points`` from the collected cloud: an augmentation against over-fitting a few
    demonstrations (1: dealt once, as collected)."""
    demo_points: int = 512
    """Points per step of the collected demonstrations (the env's default)."""
    action_noise: float = 0.0
    """Noise injected into the expert's executed actions during collection, as a fraction of the
    env's action limits, with the expert's own actions recorded (DART: the demonstrations show
    recoveries from the drift a learned policy makes; ``docs/notes/tools.md``). 0: clean."""
    point_cloud: Literal["sampled", "rendered"] = "sampled"
    """Point clouds of the demonstrations: ``sampled`` (geometry) or ``rendered`` (depth cameras)."""
    eval_point_cloud: Literal["sampled", "rendered"] = "sampled"
    """Point clouds at evaluation (``rendered`` is ~10x slower)."""
    encoder: str | int = "64,64"
    """Widths of the shared point MLP (comma-separated)."""
    hidden: int = 128
    """LSTM hidden units."""
    max_steps: int = 0
    """Evaluation horizon in control steps (0: the task's, 200 = 10 s)."""
    workers: int = 1
    """Demonstration collection worker processes."""
    name: str = "tools"
    window: int = 10
    window_starts: Literal["all", "episode"] = "all"
    mixture: int = 0
    """Components of a Gaussian-mixture action head trained by likelihood (robomimic's BC-RNN-GMM;
    ``docs/fleet.md``); 0: a deterministic head trained by mean squared error."""
    loss_kind: LossKind = "mse"
    _envs: dict[tuple[str, int], Any] = field(default_factory=dict, repr=False)

    def __post_init__(self) -> None:
        self.pairs = resolve_pairs(self.tasks, self.tools)
        for mode in (self.point_cloud, self.eval_point_cloud):
            if mode not in ("sampled", "rendered"):
                raise ValueError(f"point clouds are 'sampled' or 'rendered', got {mode!r}")
        if self.eval_first < 0:
            raise ValueError(f"eval_first must be >= 0, got {self.eval_first}")
        if min(self.episodes, self.eval_episodes, self.workers, self.resamples) < 1 or self.max_steps < 0:
            raise ValueError(
                "episodes, eval_episodes, workers and resamples must be >= 1 and max_steps >= 0; got "
                f"{self.episodes}, {self.eval_episodes}, {self.workers}, {self.resamples}, {self.max_steps}"
            )
        if not 0 <= self.action_noise <= 2:
            raise ValueError(
                f"action_noise is a fraction of the action limits in [0, 2], got {self.action_noise}"
            )
        if not 2 <= self.points <= self.demo_points:
            raise ValueError(f"points must lie in [2, demo_points={self.demo_points}], got {self.points}")
        if self.robots < len(self.pairs):
            raise ValueError(
                f"tools has one robot per (task, tool instance): {len(self.pairs)} pairs "
                f"{[task_name(*p) for p in self.pairs]} need robots >= {len(self.pairs)}, got {self.robots}"
            )
        self.encoder_widths = parse_ints(self.encoder, range(0), "encoder")
        self.loss_kind = regression_loss(self.mixture)

    def robot_pairs(self) -> list[tuple[str, int]]:
        return [self.pairs[i % len(self.pairs)] for i in range(self.robots)]

    def policy_config(self) -> PolicyConfig:
        return PolicyConfig(
            self.points * POINT_CHANNELS + PROPRIO_DIM,
            6,
            encoder=self.encoder_widths,
            hidden=self.hidden,
            obs_keys=OBS_KEYS,
            encoder_type="pointnet",
            points=self.points,
            point_channels=POINT_CHANNELS,
            mixture=self.mixture,
        )

    def prepare(self, cache_dir: Path, seed: int) -> FleetData:
        """Collect (once, cached) enough demonstrations per pair, then deal them to the robots."""
        from fleetmerge.envs.tools.demos import collect_demos, collection_progress, demo_path

        pairs = self.robot_pairs()
        demos = demo_dir(cache_dir, self.point_cloud, self.demo_points, seed, self.action_noise)
        for task, k in self.pairs:
            needed = pairs.count((task, k)) * self.episodes
            desc = f"demos {task_name(task, k)} seed {seed}"
            with collection_progress(demo_path(demos, task, k), needed, desc) as tick:
                stats = collect_demos(
                    task,
                    k,
                    episodes=needed,
                    out_dir=demos,
                    seed=seed,
                    workers=self.workers,
                    point_cloud=self.point_cloud,
                    num_points=self.demo_points,
                    action_noise=self.action_noise,
                    on_attempt=tick,
                )
            if not stats.complete:
                raise RuntimeError(
                    f"the expert collected {stats.episodes} of {needed} demonstrations of "
                    f"{task_name(task, k)} (discarded: {stats.discarded}); see the .discarded.json "
                    f"next to {stats.path}"
                )
        params = {
            "robots": self.robots,
            "pairs": [task_name(*p) for p in self.pairs],
            "episodes": self.episodes,
            "points": self.points,
            "demo_points": self.demo_points,
            "point_cloud": self.point_cloud,
            "seed": seed,
        }
        if self.resamples > 1:  # only then, so that the datasets cached before the option keep their key
            params["resamples"] = self.resamples
        if self.action_noise > 0:  # likewise
            params["action_noise"] = self.action_noise
        root = Path(cache_dir) / self.name / dataset_key(self.name, params)
        seen: dict[tuple[str, int], int] = {}
        robots = []
        for i, pair in enumerate(pairs):
            j = seen[pair] = seen.get(pair, -1) + 1
            path = root / f"robot_{i}.hdf5"
            if not path.exists():
                episodes = read_episodes(demo_path(demos, *pair))[j * self.episodes : (j + 1) * self.episodes]
                rng = np.random.default_rng([seed, i, 4242])
                dealt = [_subsample(ep, self.points, rng) for ep in episodes for _ in range(self.resamples)]
                meta = {"benchmark": "tools", "task": pair[0], "tool_instance": pair[1], "robot": i}
                write_episodes(path, dealt, env_meta=meta)
            dataset_info(path)  # a corrupt cached file fails here, naming the file
            robots.append(RobotDataset(i, path, (task_name(*pair),)))
        owner = {task_name(*p): pairs.index(p) for p in self.pairs}
        return FleetData(tuple(robots), owner, {"seed": seed, **params})

    def evaluate(self, policy: RecurrentPolicy, tasks: Sequence[str], data: FleetData) -> dict[str, float]:
        """Success rate of ``policy`` on each (task, tool) of ``tasks`` over ``eval_episodes`` seeds."""
        from fleetmerge.envs.tools.demos import eval_seed

        actor = policy.actor()
        seed = int(data.meta["seed"])
        scores = {}
        for name in tasks:
            task, _, tool = name.partition("/tool")
            env = self._env(task, int(tool))
            wins = [
                rollout(env, actor, eval_seed(seed, self.eval_first + e), self.max_steps)
                for e in range(self.eval_episodes)
            ]
            scores[name] = float(np.mean(wins))
        return scores

    def _env(self, task: str, tool: int) -> Any:
        """One evaluation env per pair, built once and reused (``reset(seed=)`` sets the whole state)."""
        if (task, tool) not in self._envs:
            tools = require_tools()
            self._envs[(task, tool)] = tools.ToolsEnv(
                task, tool, point_cloud=self.eval_point_cloud, num_points=self.points
            )
        return self._envs[(task, tool)]


def flat_observation(obs: dict[str, np.ndarray]) -> np.ndarray:
    """The env's observation as the fleet flattens a dataset step: sorted keys, each flattened."""
    return np.concatenate([np.asarray(obs[k], np.float32).reshape(-1) for k in OBS_KEYS])


def rollout(env: Any, actor: Any, seed: int, max_steps: int = 0) -> bool:
    """One closed-loop episode of ``actor`` (numpy ``act`` protocol) from ``reset(seed=seed)``."""
    obs, info = env.reset(seed=seed)
    state = actor.initial_state(1)
    for _ in range(max_steps or env.scene.task.max_steps):
        action, state = actor.act(flat_observation(obs)[None], state)
        obs, _, terminated, _, info = env.step(action[0])
        if terminated:
            break
    return bool(info["success"]) and not bool(info["diverged"])


def _subsample(ep: Episode, points: int, rng: np.random.Generator) -> Episode:
    """``ep`` with, per step, ``points`` cloud rows (half tool, half object) in a random order."""
    cloud = ep.obs["point_cloud"]  # (T, N, 4): tool rows first, object rows second
    steps, total = cloud.shape[:2]
    half_in, half_out = total // 2, points // 2
    tool = np.argsort(rng.random((steps, half_in)), axis=1)[:, :half_out]
    obj = half_in + np.argsort(rng.random((steps, total - half_in)), axis=1)[:, : points - half_out]
    rows = np.concatenate([tool, obj], axis=1)
    rows = np.take_along_axis(rows, np.argsort(rng.random(rows.shape), axis=1), axis=1)
    picked = np.take_along_axis(cloud, rows[..., None], axis=1)
    obs = {"point_cloud": picked.astype(np.float32), "proprio": ep.obs["proprio"]}
    return Episode(obs=obs, actions=ep.actions, rewards=ep.rewards, attrs=ep.attrs)
