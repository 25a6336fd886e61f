"""The keypoint expert: one successful demonstration per task, and failures that are loud."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("pydrake")

from fleetmerge.envs.tools import (
    ACTION_LIMITS,
    TASKS,
    ExpertPolicy,
    InfeasibleIKError,
    ToolsEnv,
    collect_episode,
)
from fleetmerge.envs.tools.task_base import Waypoint, tool_down

pytestmark = pytest.mark.tools


@pytest.mark.parametrize("task", list(TASKS))
def test_expert_demonstration_succeeds(task: str) -> None:
    arrays, success, reason = collect_episode(task, 1, seed=5, num_points=128)
    assert success, reason
    assert reason == ""
    T = len(arrays["action"])
    assert 20 < T <= TASKS[task]().max_steps
    assert arrays["point_cloud"].shape == (T, 128, 4)
    assert arrays["proprio"].shape == (T, 23)
    assert np.all(np.abs(arrays["action"]) <= ACTION_LIMITS + 1e-6)
    assert arrays["progress"][-1] >= 1.0


def test_demonstrations_replay_in_the_env() -> None:
    """The recorded actions, replayed open loop from the same seed, give the same episode."""
    arrays, success, _ = collect_episode("knife", 0, seed=2, num_points=128)
    assert success
    env = ToolsEnv("knife", 0, num_points=128)
    env.reset(seed=2)
    for action in arrays["action"]:
        _, _, terminated, _, info = env.step(action)
    assert terminated and info["success"]


def test_unknown_tool_instance_raises() -> None:
    with pytest.raises(ValueError, match="does not exist"):
        collect_episode("wrench", 17, seed=0)


def test_infeasible_keyframe_raises() -> None:
    env = ToolsEnv("wrench", 0, num_points=64)
    env.reset(seed=0)
    expert = ExpertPolicy(env)
    far = Waypoint(np.array([2.0, 0.0, 0.1]), tool_down(0.0), 1.0, "unreachable")
    with pytest.raises(InfeasibleIKError, match="unreachable"):
        expert.planner.plan(
            [far], env.X_HT, env.scene.tool.keypoints["head"], env.q_des, np.random.default_rng(0)
        )


def test_infeasible_plan_discards_the_episode(monkeypatch: pytest.MonkeyPatch) -> None:
    from fleetmerge.envs.tools.tasks import WrenchTask

    def unreachable(self, plant, context, tool):
        return [Waypoint(np.array([0.0, 0.0, 2.0]), tool_down(0.0), 1.0, "unreachable")]

    monkeypatch.setattr(WrenchTask, "keyframes", unreachable)
    arrays, success, reason = collect_episode("wrench", 0, seed=0, env=ToolsEnv("wrench", 0, num_points=64))
    assert not success and reason.startswith("infeasible IK")
    assert len(arrays["action"]) == 0
