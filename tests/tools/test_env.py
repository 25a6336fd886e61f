"""The Gymnasium environments: API, spaces, registration, determinism, divergence."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("pydrake")
gym = pytest.importorskip("gymnasium")

from gymnasium.utils.env_checker import check_env  # noqa: E402

from fleetmerge.envs.tools import ACTION_LIMITS, ENV_IDS, ToolsEnv, register_envs  # noqa: E402
from fleetmerge.envs.tools.env import PROPRIO_DIM  # noqa: E402

pytestmark = pytest.mark.tools


@pytest.fixture(scope="module")
def wrench_env() -> ToolsEnv:
    return ToolsEnv("wrench", 1, num_points=256)


def test_check_env_passes(wrench_env: ToolsEnv) -> None:
    check_env(wrench_env, skip_render_check=True)


def test_observation_layout(wrench_env: ToolsEnv) -> None:
    obs, info = wrench_env.reset(seed=0)
    cloud, proprio = obs["point_cloud"], obs["proprio"]
    assert cloud.shape == (256, 4) and cloud.dtype == np.float32
    assert proprio.shape == (PROPRIO_DIM,)
    np.testing.assert_array_equal(cloud[:128, 3], 0.0)  # tool points first
    np.testing.assert_array_equal(cloud[128:, 3], 1.0)
    # The tool is held about 10 cm in front of the hand, along +z of the hand frame.
    assert 0.05 < np.median(cloud[:128, 2]) < 0.16
    assert info["success"] is False and info["progress"] == 0.0


def test_same_seed_same_episode(wrench_env: ToolsEnv) -> None:
    actions = np.random.default_rng(0).uniform(-1, 1, (8, 6)) * ACTION_LIMITS
    runs = []
    for _ in range(2):
        obs, _ = wrench_env.reset(seed=11)
        trace = [obs["proprio"].copy()]
        for a in actions:
            obs, *_ = wrench_env.step(a)
            trace.append(np.concatenate([obs["proprio"], obs["point_cloud"].ravel()]))
        runs.append(trace)
    for a, b in zip(*runs, strict=True):
        np.testing.assert_array_equal(a, b)
    other, _ = wrench_env.reset(seed=12)
    assert not np.array_equal(other["proprio"], runs[0][0])


def test_action_moves_the_hand_in_the_hand_frame(wrench_env: ToolsEnv) -> None:
    wrench_env.reset(seed=0)
    start = wrench_env.hand_pose()
    for _ in range(10):
        wrench_env.step(np.array([0.0, 0.0, -0.01, 0, 0, 0], np.float32))  # back along z_H
    moved = start.inverse() @ wrench_env.hand_pose()
    assert moved.translation()[2] == pytest.approx(-0.1, abs=0.02)
    assert abs(moved.translation()[0]) < 0.01 and abs(moved.translation()[1]) < 0.01


def test_actions_are_clipped(wrench_env: ToolsEnv) -> None:
    wrench_env.reset(seed=0)
    before = wrench_env.X_cmd
    wrench_env.step(np.array([1.0, 0, 0, 0, 0, 0], np.float32))
    step = (before.inverse() @ wrench_env.X_cmd).translation()
    assert step[0] == pytest.approx(ACTION_LIMITS[0], abs=1e-9)


def test_divergence_is_reported(wrench_env: ToolsEnv) -> None:
    wrench_env.reset(seed=0)
    plant = wrench_env.scene.plant
    v = plant.GetVelocities(wrench_env.plant_context)
    v[:] = 1e3
    plant.SetVelocities(wrench_env.plant_context, v)
    _, _, terminated, _, info = wrench_env.step(np.zeros(6, np.float32))
    assert terminated and info["diverged"] and info["reason"]


def test_register_and_make_every_task() -> None:
    ids = register_envs()
    assert register_envs() == ids  # idempotent
    assert ids == list(ENV_IDS.values()) and "fleetmerge/Tools-Wrench-v0" in ids
    env = gym.make("fleetmerge/Tools-Hammer-v0", tool_instance=2, num_points=64)
    obs, _ = env.reset(seed=0)
    assert obs["point_cloud"].shape == (64, 4)
    assert env.spec.max_episode_steps == 200
    env.close()


def test_unknown_task_or_tool_raises() -> None:
    with pytest.raises(ValueError, match="unknown task"):
        ToolsEnv("saw")
    with pytest.raises(ValueError, match="does not exist"):
        ToolsEnv("knife", 99)


def test_pressing_the_nut_down_turns_it_but_is_no_wrench_success() -> None:
    # the screw couples rotation to height: a hand that only moves down turns the nut past the goal
    # (this seed, measured); the rule counts only the turning done while the wrench turns too
    from fleetmerge.envs.tools.tasks import TOOL_TURN_GOAL, TURN_GOAL

    env = ToolsEnv("wrench", 1, num_points=64)
    env.reset(seed=1_001_000_002)
    down = np.array([0.0, 0.0, ACTION_LIMITS[2], 0.0, 0.0, 0.0], np.float32)
    for _ in range(160):
        _, _, terminated, _, info = env.step(down)
        assert not terminated
    assert info["metrics"]["turned"] >= TURN_GOAL
    assert info["metrics"]["turned_by_tool"] < 0.1 * TOOL_TURN_GOAL
    assert not info["success"]


@pytest.mark.parametrize(("task", "target"), [("hammer", "pin"), ("knife", "tab")])
def test_only_the_working_head_acts_on_the_hammer_pin_and_the_knife_cut(task: str, target: str) -> None:
    # rules 3: straight down from this start (the base range of rules 2 and 3) the handle lies over
    # the pin (the slab) and drove it to success under rules 2 (measured); the handle now passes
    # through, the head still collides
    from fleetmerge.envs.tools.task_base import BaseRandomization

    env = ToolsEnv(task, 0, num_points=64)
    s = env.scene
    s.task.randomization = BaseRandomization()
    inspector = s.scene_graph.model_inspector()
    targets = s.plant.GetCollisionGeometriesForBody(getattr(s.task, target))
    for i, geometry in enumerate(s.plant.GetCollisionGeometriesForBody(s.tool_body)):
        handle = s.tool.pieces[i].role == "handle"
        assert all(inspector.CollisionFiltered(geometry, t) == handle for t in targets)
    env.reset(seed=1_000_000_000)
    down = np.array([0.0, 0.0, ACTION_LIMITS[2], 0.0, 0.0, 0.0], np.float32)
    for _ in range(160):
        _, _, terminated, _, info = env.step(down)
        assert not terminated
    assert info["progress"] < 0.05


@pytest.mark.parametrize("task", ["hammer", "knife"])
def test_the_hammer_and_knife_objects_are_placed_over_the_wide_range(task: str) -> None:
    # rules 4: over the narrow base range the mean demonstration action, replayed blind,
    # succeeded 40 % (hammer) and 80 % (knife); the wide range leaves it ~10 % (measured)
    from fleetmerge.envs.tools.tasks import WIDE, make_task

    rng = np.random.default_rng(0)
    xy = np.array([make_task(task).sample_base_pose(rng).translation()[:2] for _ in range(400)])
    assert xy[:, 0].min() < WIDE.x[0] + 0.01 and xy[:, 0].max() > WIDE.x[1] - 0.01
    assert xy[:, 1].min() < WIDE.y[0] + 0.01 and xy[:, 1].max() > WIDE.y[1] - 0.01
    assert make_task("wrench").randomization != WIDE  # the other tasks keep their ranges
