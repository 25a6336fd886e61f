"""Demonstration datasets: success-filtered, discards recorded with reasons, resumable by seed."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest

pytest.importorskip("pydrake")

from fleetmerge.data import DatasetError, read_episodes
from fleetmerge.envs.tools.demos import (
    EVAL_SEED_OFFSET,
    check_task_tool,
    collect_demos,
    demo_path,
    demo_seed,
    discard_path,
    eval_seed,
)
from fleetmerge.envs.tools.task_base import Waypoint, tool_down
from fleetmerge.envs.tools.tasks import WrenchTask

pytestmark = pytest.mark.tools
POINTS = 32


class _Interrupt(Exception):
    pass


def test_an_interrupted_collection_resumes_to_the_uninterrupted_result(tmp_path: Path) -> None:
    # Prepare: the reference collection, in one go
    reference = collect_demos("wrench", 2, episodes=3, out_dir=tmp_path / "once", num_points=POINTS)
    settled: list[bool] = []

    def interrupt_after_two(ok: bool, reason: str) -> None:
        settled.append(ok)
        if len(settled) == 2:
            raise _Interrupt

    # Execute: interrupted after two settled attempts, then resumed
    with pytest.raises(_Interrupt):
        collect_demos("wrench", 2, episodes=3, out_dir=tmp_path / "twice", num_points=POINTS,
                      flush_every=5, on_attempt=interrupt_after_two)  # fmt: skip
    partial = read_episodes(demo_path(tmp_path / "twice", "wrench", 2))
    resumed = collect_demos("wrench", 2, episodes=3, out_dir=tmp_path / "twice", num_points=POINTS)
    again = collect_demos("wrench", 2, episodes=3, out_dir=tmp_path / "twice", num_points=POINTS)
    # Assert: the settled episodes were written on the way out, the rest collected once, nothing twice
    assert len(partial) == 2
    assert (resumed.episodes, resumed.new_episodes, again.new_episodes) == (3, 1, 0)
    assert reference.complete and resumed.complete and reference.expert_success_rate == 1.0
    once = read_episodes(reference.path)
    twice = read_episodes(resumed.path)
    assert [ep.attrs["seed"] for ep in twice] == [demo_seed(0, a) for a in range(3)]
    assert once == twice  # episode for episode, array for array
    ep = twice[0]
    assert ep.obs["point_cloud"].shape == (ep.num_samples, POINTS, 4)
    assert ep.obs["proprio"].shape == (ep.num_samples, 23) and ep.actions.shape == (ep.num_samples, 6)


def test_discarded_attempts_are_recorded_with_their_reason_and_not_rerun(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    # Prepare: every other plan (attempts 0, 2, ...) asks for an unreachable keyframe -> real IK failure
    original = WrenchTask.keyframes
    calls = []

    def sometimes_unreachable(self, plant, context, tool):  # type: ignore[no-untyped-def]
        calls.append(1)
        if len(calls) % 2 == 1:
            return [Waypoint(np.array([0.0, 0.0, 2.0]), tool_down(0.0), 1.0, "unreachable")]
        return original(self, plant, context, tool)

    monkeypatch.setattr(WrenchTask, "keyframes", sometimes_unreachable)
    # Execute
    stats = collect_demos("wrench", 0, episodes=2, out_dir=tmp_path, num_points=POINTS)
    monkeypatch.setattr(WrenchTask, "keyframes", original)
    more = collect_demos("wrench", 0, episodes=3, out_dir=tmp_path, num_points=POINTS)
    # Assert
    record = json.loads(discard_path(stats.path).read_text())
    assert [row["attempt"] for row in record["discarded"]] == [0, 2]
    assert all(row["reason"].startswith("infeasible IK") for row in record["discarded"])
    assert (
        stats.discarded == {"infeasible IK": 2} and stats.attempts == 4 and stats.expert_success_rate == 0.5
    )
    assert [ep.attrs["attempt"] for ep in read_episodes(stats.path)] == [1, 3, 4]  # 0 and 2 not rerun
    assert more.new_attempts == 1 and more.attempts == 5


def test_a_file_collected_with_other_settings_is_refused(tmp_path: Path) -> None:
    collect_demos("wrench", 1, episodes=1, out_dir=tmp_path, num_points=POINTS)
    with pytest.raises(DatasetError, match="other settings"):
        collect_demos("wrench", 1, episodes=2, out_dir=tmp_path, num_points=2 * POINTS)


def test_unknown_task_or_tool_names_the_valid_ones() -> None:
    with pytest.raises(ValueError, match="hammer, spatula, knife, wrench"):
        check_task_tool("screwdriver", 0)
    with pytest.raises(ValueError, match="valid tool instances: 0, 1, 2, 3, 4"):
        check_task_tool("wrench", 5)
    with pytest.raises(ValueError, match="valid tasks"):
        collect_demos("wrenchy", 0, episodes=1, out_dir="/nonexistent")


def test_evaluation_seeds_never_meet_demonstration_seeds() -> None:
    assert demo_seed(999, 999_999) < EVAL_SEED_OFFSET <= eval_seed(0, 0)
    assert eval_seed(1, 0) != eval_seed(0, 1)
    with pytest.raises(ValueError):
        demo_seed(1000, 0)


def test_parallel_workers_collect_the_same_episodes(tmp_path: Path) -> None:
    serial = collect_demos("hammer", 3, episodes=3, out_dir=tmp_path / "serial", num_points=POINTS)
    parallel = collect_demos(
        "hammer", 3, episodes=3, out_dir=tmp_path / "parallel", num_points=POINTS, workers=2
    )
    assert read_episodes(serial.path) == read_episodes(parallel.path)


def test_injected_noise_drives_the_env_while_the_expert_actions_are_recorded(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    from fleetmerge.envs.tools import ToolsEnv
    from fleetmerge.envs.tools.collect import collect_episode
    from fleetmerge.envs.tools.env import ACTION_LIMITS

    # Prepare: the real env, its step wrapped to see what it is asked to execute
    env = ToolsEnv("wrench", 1, num_points=POINTS)
    executed: list[np.ndarray] = []
    step = env.step

    def seen_step(action: np.ndarray) -> Any:
        executed.append(np.array(action))
        return step(action)

    monkeypatch.setattr(env, "step", seen_step)

    def run(noise: float) -> tuple[dict[str, np.ndarray], np.ndarray]:
        executed.clear()
        arrays, success, reason = collect_episode("wrench", 1, 77, env=env, action_noise=noise)
        assert success, reason
        return arrays, np.array(executed)

    # Execute
    clean, clean_run = run(0.0)
    noisy, noisy_run = run(0.3)
    again, again_run = run(0.3)
    # Assert: clean runs what it records; noisy records the expert, runs something else, in the limits
    np.testing.assert_array_equal(clean["action"], clean_run)
    offsets = (noisy_run - noisy["action"]) / ACTION_LIMITS
    assert np.abs(offsets).mean() > 0.05 and np.all(np.abs(noisy_run) <= ACTION_LIMITS + 1e-6)
    assert not np.allclose(noisy["proprio"][:20], clean["proprio"][: len(noisy["proprio"][:20])])
    for key in noisy:  # the noise comes from the seed: the same episode again
        np.testing.assert_array_equal(noisy[key], again[key])
    np.testing.assert_array_equal(noisy_run, again_run)
    with pytest.raises(ValueError, match="action_noise"):
        collect_episode("wrench", 1, 77, env=env, action_noise=-0.1)


def test_noisy_demonstrations_are_kept_apart_from_clean_ones(tmp_path: Path) -> None:
    from fleetmerge.data import dataset_info

    stats = collect_demos("wrench", 0, episodes=1, out_dir=tmp_path, num_points=POINTS, action_noise=0.2)
    meta = dataset_info(stats.path).env_meta
    assert meta["action_noise"] == 0.2 and 0 < meta["noise_corr"] < 1
    with pytest.raises(DatasetError, match="action_noise"):  # a clean call does not extend a noisy file
        collect_demos("wrench", 0, episodes=2, out_dir=tmp_path, num_points=POINTS)
    with pytest.raises(ValueError, match="action_noise"):
        collect_demos("wrench", 0, episodes=1, out_dir=tmp_path, num_points=POINTS, action_noise=-1.0)
