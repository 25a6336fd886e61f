"""Run the expert in the env and return one demonstration as arrays."""

from __future__ import annotations

from typing import Literal

import numpy as np

from .env import ACTION_LIMITS, ToolsEnv
from .expert import ExpertConfig, ExpertPolicy, InfeasibleIKError
from .tasks import make_task
from .toolgen import make_tool

NOISE_CORR = 0.8
"""Step-to-step correlation of the injected action noise (a ~5-step, 0.25 s drift at 20 Hz)."""
NOISE_STREAM = 0x0DA7
"""Second word of the noise generator's seed, ``default_rng([seed, NOISE_STREAM])``."""


def _empty() -> dict[str, np.ndarray]:
    return {
        "point_cloud": np.zeros((0, 0, 4), np.float32),
        "proprio": np.zeros((0, 0), np.float32),
        "action": np.zeros((0, 6), np.float32),
        "reward": np.zeros(0, np.float32),
        "progress": np.zeros(0, np.float32),
    }


def collect_episode(
    task: str,
    tool_instance: int,
    seed: int,
    point_cloud: Literal["sampled", "rendered"] = "sampled",
    num_points: int = 512,
    env: ToolsEnv | None = None,
    config: ExpertConfig | None = None,
    action_noise: float = 0.0,
    noise_corr: float = NOISE_CORR,
) -> tuple[dict[str, np.ndarray], bool, str]:
    """One expert episode of ``task`` with tool ``tool_instance`` from ``env.reset(seed=seed)``.

    Returns ``(arrays, success, reason)``. ``arrays`` hold, per step t (length T):
    ``point_cloud`` (T, num_points, 4) and ``proprio`` (T, 23) observed *before* the action,
    ``action`` (T, 6), ``reward`` (T,) and ``progress`` (T,) after it. ``reason`` is ``""`` on
    success, otherwise why the episode must be discarded (infeasible IK, diverging simulation,
    the goal not reached). An unknown task or tool instance raises ``ValueError``.

    Pass ``env`` (a :class:`ToolsEnv` of this task and tool) to reuse one across episodes;
    otherwise one is built (about 0.05 s, 0.3 s with cameras).

    ``action_noise`` > 0 injects noise into the *executed* actions while the recorded action
    stays the expert's (DART, Laskey et al. 2017): the env runs ``clip(a + n_t)`` with
    ``n_t = noise_corr * n_{t-1} + sqrt(1 - noise_corr**2) * e_t``, ``e_t ~ N(0, (action_noise *
    ACTION_LIMITS)^2)`` drawn from ``seed``, so the hand drifts off the plan and the expert's next
    actions, which aim the commanded pose back at its trajectory, label the recovery.
    """
    if action_noise < 0 or not 0 <= noise_corr < 1:
        raise ValueError(f"need action_noise >= 0 and 0 <= noise_corr < 1; got {action_noise}, {noise_corr}")
    make_tool(make_task(task).tool_class, tool_instance)  # fail fast, before building an env
    if env is None:
        env = ToolsEnv(task, tool_instance, point_cloud=point_cloud, num_points=num_points)
    elif (env.task_name, env.tool_instance) != (task, tool_instance):
        raise ValueError(
            f"env is {env.task_name!r} with tool {env.tool_instance}, not {task!r} with tool {tool_instance}"
        )
    obs, info = env.reset(seed=seed)
    expert = ExpertPolicy(env, config)
    try:
        expert.reset(seed)
    except InfeasibleIKError as err:
        return _empty(), False, f"infeasible IK: {err}"
    rows: dict[str, list] = {k: [] for k in _empty()}
    max_steps = env.scene.task.max_steps
    rng = np.random.default_rng([seed, NOISE_STREAM])
    noise = np.zeros(6)
    for _ in range(max_steps):
        action = expert(obs)
        rows["point_cloud"].append(obs["point_cloud"])
        rows["proprio"].append(obs["proprio"])
        executed = action
        if action_noise > 0:
            step = rng.normal(0.0, action_noise, 6) * ACTION_LIMITS
            noise = noise_corr * noise + np.sqrt(1 - noise_corr**2) * step
            executed = np.clip(action + noise, -ACTION_LIMITS, ACTION_LIMITS).astype(np.float32)
        obs, reward, terminated, _, info = env.step(executed)
        rows["action"].append(action)
        rows["reward"].append(reward)
        rows["progress"].append(info["progress"])
        if terminated or expert.done:
            break
    arrays = {k: np.asarray(v, np.float32) for k, v in rows.items()}
    if info["diverged"]:
        return arrays, False, info["reason"]
    if not info["success"]:
        return arrays, False, f"goal not reached (progress {info['progress']:.2f})"
    return arrays, True, ""
