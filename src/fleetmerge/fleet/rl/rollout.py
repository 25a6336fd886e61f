"""Collecting experience with a recurrent agent: rollouts that carry episodes across their boundaries.

A robot's :class:`EnvRunner` owns its vector env and, per env, the observations of the episode it is
in. A PPO rollout starts from the hidden state obtained by re-reading those observations with the
*current* weights (:meth:`RecurrentActorCritic.burn_in`), so the state is exact after a gradient
update or a merge, not stale; within the rollout the state is carried step by step and zeroed where
an episode ends. Training re-runs the rollout as *segments* — runs of steps of one env within one
episode — each from its stored initial state (carried or zero), in one batched RNN call.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch

from fleetmerge.fleet.rl.agent import AgentState, RecurrentActorCritic, reset_done, select_rows
from fleetmerge.fleet.rl.robot_env import RobotEnv, make_vector_env, sub_envs


@dataclass(frozen=True)
class StepResult:
    """One step of every env of a runner."""

    rewards: np.ndarray
    """``(E,)`` float32, multiplied by the runner's ``reward_scale``."""
    done: np.ndarray
    """``(E,)`` bool: the episode ended (terminated or truncated); the env already reset."""
    truncated: np.ndarray
    """``(E,)`` bool: the episode ended at the time limit without terminating."""
    final_obs: np.ndarray
    """``(E, obs_dim)`` float32: the last observation of each ended episode (zeros elsewhere)."""


@dataclass
class EnvRunner:
    """A robot's envs, the current observation and, per env, the current episode's observations."""

    variants: tuple[RobotEnv, ...]
    max_episode_steps: int
    seed: int
    recent_size: int = 8
    recent_window: int | None = None
    """Keep only the first this many steps of each recent episode (all of them: ``None``)."""
    reward_scale: float = 1.0
    """Multiplies the rewards the learner sees (returns are reported unscaled)."""
    envs: Any = field(init=False, repr=False)
    obs: np.ndarray = field(init=False)
    history: list[list[np.ndarray]] = field(init=False)
    running: np.ndarray = field(init=False)
    succeeded: np.ndarray = field(init=False)
    """Per env: whether ``info["success"]`` was set in the current episode."""
    recent: deque[np.ndarray] = field(init=False)
    """Observations of the most recent finished episodes (the robot's own recent trajectories)."""
    finished: list[float] = field(init=False, default_factory=list)
    """Returns of the episodes finished since :meth:`pop_returns` was last called."""
    finished_success: list[bool] = field(init=False, default_factory=list)
    """... and whether each succeeded (envs that report ``info["success"]``)."""
    env_steps: int = field(init=False, default=0)
    """Sub-env steps taken by this runner (diagnostic, for throughput)."""
    reports_success: bool = field(init=False, default=False)
    """Whether the envs set ``info["success"]`` (Meta-World does, CartPole does not)."""

    def __post_init__(self) -> None:
        self.envs = make_vector_env(self.variants, self.max_episode_steps)
        obs, _ = self.envs.reset(seed=self.seed)
        self.obs = np.asarray(obs, dtype=np.float32)
        self.history = [[] for _ in self.variants]
        self.running = np.zeros(len(self.variants))
        self.succeeded = np.zeros(len(self.variants), dtype=bool)
        self.recent = deque(maxlen=self.recent_size)

    @property
    def num_envs(self) -> int:
        return len(self.variants)

    def histories(self) -> list[np.ndarray]:
        """Per env ``(L_e, obs_dim)``: what the agent has read of the current episode."""
        dim = self.obs.shape[-1]
        return [np.asarray(h, dtype=np.float32).reshape(len(h), dim) for h in self.history]

    def step(self, actions: np.ndarray) -> StepResult:
        """Act in every env (actions already in the env's action space)."""
        next_obs, rewards, terminated, truncated, info = self.envs.step(actions)
        done = np.logical_or(terminated, truncated)
        self.env_steps += self.num_envs
        self.running += rewards
        self.succeeded |= _step_success(info, done, self.num_envs)
        self.reports_success |= "success" in info or "success" in info.get("final_info", {})
        final_obs = np.zeros_like(self.obs)
        for e in range(self.num_envs):
            self.history[e].append(self.obs[e].copy())
            if done[e]:
                final_obs[e] = info["final_obs"][e]
                self.recent.append(np.stack(self.history[e][: self.recent_window]))
                self.finished.append(float(self.running[e]))
                self.finished_success.append(bool(self.succeeded[e]))
                self.history[e], self.running[e], self.succeeded[e] = [], 0.0, False
        self.obs = np.asarray(next_obs, dtype=np.float32)
        scaled = np.asarray(rewards, dtype=np.float32) * np.float32(self.reward_scale)
        return StepResult(scaled, done, np.logical_and(truncated, ~terminated), final_obs)

    def pop_returns(self) -> list[float]:
        out, self.finished = self.finished, []
        return out

    def pop_successes(self) -> list[bool]:
        out, self.finished_success = self.finished_success, []
        return out

    def snapshot(self) -> dict[str, Any]:
        """JSON-serialisable state: the envs' snapshots and the episodes' running sums. The arrays
        (current observations, episode histories, recent episodes) are in :meth:`tensors`."""
        return {
            "envs": [env.snapshot() for env in sub_envs(self.envs)],
            "running": self.running.tolist(),
            "succeeded": self.succeeded.tolist(),
            "recent": len(self.recent),
        }

    def tensors(self) -> dict[str, torch.Tensor]:
        """The arrays of the runner's state, named ``obs``, ``history.<env>``, ``recent.<i>``."""
        out = {"obs": torch.as_tensor(self.obs).clone()}
        out.update({f"history.{e}": torch.as_tensor(h) for e, h in enumerate(self.histories())})
        out.update({f"recent.{i}": torch.as_tensor(ep) for i, ep in enumerate(self.recent)})
        return out

    def restore(self, snapshot: dict[str, Any], tensors: Mapping[str, torch.Tensor]) -> None:
        """Return to a :meth:`snapshot` with its :meth:`tensors` (the runner must have the same variants)."""
        for env, state in zip(sub_envs(self.envs), snapshot["envs"], strict=True):
            env.restore(state)
        self.obs = tensors["obs"].numpy().astype(np.float32)
        self.history = [list(tensors[f"history.{e}"].numpy()) for e in range(self.num_envs)]
        self.running = np.asarray(snapshot["running"], dtype=np.float64)
        self.succeeded = np.asarray(snapshot["succeeded"], dtype=bool)
        self.recent = deque(
            (tensors[f"recent.{i}"].numpy() for i in range(snapshot["recent"])), maxlen=self.recent_size
        )
        self.finished, self.finished_success = [], []


def _step_success(info: Mapping[str, Any], done: np.ndarray, n: int) -> np.ndarray:
    """Per env, ``info["success"]`` of the step just taken (``final_info`` where the env reset)."""
    out = np.zeros(n, dtype=bool)
    if "success" in info:
        out |= np.asarray(info["success"], dtype=bool) & np.asarray(info["_success"], dtype=bool)
    final = info.get("final_info", {})
    if "success" in final:
        ended = np.asarray(final["success"], dtype=bool) & np.asarray(final["_success"], dtype=bool)
        out = np.where(done, ended, out)
    return out


@dataclass
class Rollout:
    """``T`` steps of ``E`` envs. ``starts[t, e]``: step ``t`` opens an episode; ``dones[t, e]``: the
    episode ends after step ``t``. ``initial_state`` is the agent state before step 0 (per env)."""

    obs: torch.Tensor
    """``(T, E, obs_dim)``"""
    actions: torch.Tensor
    """``(T, E)`` long (categorical) or ``(T, E, A)`` float (Gaussian; before clipping)"""
    logprobs: torch.Tensor
    """``(T, E)``"""
    values: torch.Tensor
    """``(T, E)``"""
    rewards: torch.Tensor
    """``(T, E)``: scaled, plus ``γ·V(final obs)`` at truncations when bootstrapping"""
    dones: torch.Tensor
    """``(T, E)`` bool"""
    starts: torch.Tensor
    """``(T, E)`` bool"""
    initial_state: AgentState
    last_value: torch.Tensor
    """``(E,)``: the critic's value of the observation after the last step."""


@torch.no_grad()
def collect(
    agent: RecurrentActorCritic,
    runner: EnvRunner,
    steps: int,
    generator: torch.Generator,
    bootstrap_gamma: float | None = None,
) -> Rollout:
    """``steps`` steps in every env of ``runner``, starting from the burnt-in hidden state.

    With ``bootstrap_gamma`` (and a critic), an episode cut by the time limit gets
    ``γ·V(final obs)`` added to its last reward, the critic reading the final observation from its
    carried state: the time limit is then not mistaken for a terminal state (Meta-World has none).
    """
    state = agent.burn_in(runner.histories())
    initial = state
    buffers: dict[str, list[torch.Tensor]] = {
        k: [] for k in ("obs", "act", "logp", "val", "rew", "done", "st")
    }
    for _ in range(steps):
        obs = torch.as_tensor(runner.obs)
        buffers["st"].append(torch.tensor([not h for h in runner.history]))
        out, values, state = agent(obs[:, None], state)
        action = agent.head.sample(out[:, 0], generator)
        step = runner.step(agent.head.to_env(action))
        rewards = torch.as_tensor(step.rewards)
        if bootstrap_gamma is not None and agent.critic is not None and step.truncated.any():
            rows = torch.as_tensor(np.flatnonzero(step.truncated))
            final = torch.as_tensor(step.final_obs)[rows][:, None]
            _, final_values, _ = agent(final, select_rows(state, rows))
            assert final_values is not None
            rewards[rows] += bootstrap_gamma * final_values[:, 0]
        done_t = torch.as_tensor(step.done)
        state = reset_done(state, done_t)
        buffers["obs"].append(obs)
        buffers["act"].append(action)
        buffers["logp"].append(agent.head.log_prob(out[:, 0], action))
        buffers["val"].append(values[:, 0] if values is not None else torch.zeros(len(action)))
        buffers["rew"].append(rewards)
        buffers["done"].append(done_t)
    _, last, _ = agent(torch.as_tensor(runner.obs)[:, None], state)
    return Rollout(
        obs=torch.stack(buffers["obs"]),
        actions=torch.stack(buffers["act"]),
        logprobs=torch.stack(buffers["logp"]),
        values=torch.stack(buffers["val"]),
        rewards=torch.stack(buffers["rew"]),
        dones=torch.stack(buffers["done"]),
        starts=torch.stack(buffers["st"]),
        initial_state=initial,
        last_value=last[:, 0] if last is not None else torch.zeros(runner.num_envs),
    )


@dataclass(frozen=True)
class Segments:
    """Runs of consecutive steps of one env inside one episode, padded to ``(S, L)``.

    ``time``/``env`` index the rollout (padding points at step 0); ``valid`` marks real steps;
    ``carry[s]``: segment ``s`` continues an episode from before the rollout (starts from the stored
    initial state), else it starts from a zero state.
    """

    time: torch.Tensor
    env: torch.Tensor
    valid: torch.Tensor
    carry: torch.Tensor
    owner: torch.Tensor
    """``(S,)``: the env of each segment."""


def segments(starts: torch.Tensor) -> Segments:
    """Split a ``(T, E)`` rollout at its episode starts."""
    steps, envs = starts.shape
    spans: list[tuple[int, int, int]] = []
    for e in range(envs):
        cuts = [0, *[t for t in range(1, steps) if bool(starts[t, e])], steps]
        spans += [(e, a, b) for a, b in zip(cuts[:-1], cuts[1:], strict=True)]
    longest = max(b - a for _, a, b in spans)
    time = torch.zeros(len(spans), longest, dtype=torch.long)
    valid = torch.zeros(len(spans), longest, dtype=torch.bool)
    for s, (_, a, b) in enumerate(spans):
        time[s, : b - a] = torch.arange(a, b)
        valid[s, : b - a] = True
    owner = torch.tensor([e for e, _, _ in spans])
    carry = torch.tensor([a == 0 and not bool(starts[0, e]) for e, a, _ in spans])
    return Segments(time, owner[:, None].expand_as(time).clone(), valid, carry, owner)


def segment_forward(
    agent: RecurrentActorCritic, rollout: Rollout, seg: Segments, rows: torch.Tensor | None = None
) -> tuple[torch.Tensor, torch.Tensor | None]:
    """Distribution outputs ``(S', L, W)`` and values ``(S', L)`` of segments ``rows`` (all by default)."""
    rows = torch.arange(len(seg.owner)) if rows is None else rows
    obs = rollout.obs[seg.time[rows], seg.env[rows]]
    state = select_rows(rollout.initial_state, seg.owner[rows])
    state = reset_done(state, ~seg.carry[rows])
    logits, values, _ = agent(obs, state)
    return logits, values


@dataclass
class EpisodeBatch:
    """Whole episodes from a reset, padded: ``obs (E, L, D)``, ``rewards``/``mask (E, L)``, ``actions``
    ``(E, L)`` or ``(E, L, A)``."""

    obs: torch.Tensor
    actions: torch.Tensor
    rewards: torch.Tensor
    mask: torch.Tensor


@torch.no_grad()
def collect_episodes(
    agent: RecurrentActorCritic, runner: EnvRunner, seed: int, generator: torch.Generator
) -> EpisodeBatch:
    """One whole episode per env from ``reset(seed=seed)`` (REINFORCE); steps after an env's end are
    masked out."""
    obs_np, _ = runner.envs.reset(seed=seed)
    runner.obs = np.asarray(obs_np, dtype=np.float32)
    runner.history = [[] for _ in runner.variants]
    runner.running[:] = 0.0
    runner.succeeded[:] = False
    alive = torch.ones(runner.num_envs, dtype=torch.bool)
    state = agent.initial_state(runner.num_envs)
    rows: dict[str, list[torch.Tensor]] = {"obs": [], "act": [], "rew": [], "mask": []}
    while bool(alive.any()) and len(rows["obs"]) < runner.max_episode_steps:
        obs = torch.as_tensor(runner.obs)
        out, _, state = agent(obs[:, None], state)
        action = agent.head.sample(out[:, 0], generator)
        step = runner.step(agent.head.to_env(action))
        rows["obs"].append(obs)
        rows["act"].append(action)
        rows["rew"].append(torch.as_tensor(step.rewards) * alive)
        rows["mask"].append(alive.clone())
        alive &= ~torch.as_tensor(step.done)
    return EpisodeBatch(*(torch.stack(rows[k], dim=1) for k in ("obs", "act", "rew", "mask")))


def pad_episodes(episodes: Sequence[np.ndarray], window: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Episodes ``(L_i, D)`` cut to ``window`` steps and padded: ``obs (B, L, D)``, ``mask (B, L)``."""
    cut = [torch.as_tensor(ep[:window], dtype=torch.float32) for ep in episodes if len(ep)]
    longest = max(len(c) for c in cut)
    obs = torch.zeros(len(cut), longest, cut[0].shape[-1])
    mask = torch.zeros(len(cut), longest, dtype=torch.bool)
    for i, c in enumerate(cut):
        obs[i, : len(c)], mask[i, : len(c)] = c, True
    return obs, mask
