"""Meta-World v3: task names, the Gymnasium wrapper, experts, evaluation, resumable collection.

Everything but the missing-extra test needs the metaworld extra (``pip install -e '.[metaworld]'``)
and is marked ``metaworld``. Easy tasks (short expert episodes) keep the file under a minute.
"""

from __future__ import annotations

import subprocess
import sys
import textwrap
import warnings
from pathlib import Path
from types import ModuleType
from typing import TYPE_CHECKING, Any

import numpy as np
import pytest

from fleetmerge.data import DatasetError, dataset_info, read_episodes
from fleetmerge.envs.actor import Actor
from fleetmerge.envs.metaworld import (
    Evaluator,
    ExpertActor,
    all_tasks,
    collect,
    demo_seed,
    eval_seed,
    evaluate,
    make_env,
    mt10_tasks,
    mt50_tasks,
    obs_dim,
    resolve_tasks,
    task_index,
)
from fleetmerge.envs.metaworld import chunks as chunks_module
from fleetmerge.envs.metaworld import collection as collection_module

if TYPE_CHECKING:
    from fleetmerge.envs.metaworld import CollectStats
    from fleetmerge.envs.metaworld.gym_env import MetaWorldEnv

EASY = ["reach-v3", "button-press-topdown-v3"]
"""Expert success 1.0 on every seed tried, 40–70 steps per episode."""


@pytest.fixture(scope="module")
def mw() -> ModuleType:
    return pytest.importorskip("metaworld")


metaworld_test = pytest.mark.metaworld


# ----------------------------------------------------------------------------- task names


@metaworld_test
def test_task_lists_come_from_the_package(mw: ModuleType) -> None:
    from metaworld.env_dict import ALL_V3_ENVIRONMENTS, MT10_V3

    assert all_tasks() == tuple(ALL_V3_ENVIRONMENTS)
    assert len(all_tasks()) == 50 and len(set(all_tasks())) == 50
    assert all(name.endswith("-v3") for name in all_tasks())
    assert mt10_tasks() == tuple(MT10_V3) and len(mt10_tasks()) == 10
    assert set(mt10_tasks()) < set(all_tasks())
    assert set(mt50_tasks()) == set(all_tasks())


@metaworld_test
def test_resolve_tasks(mw: ModuleType) -> None:
    assert resolve_tasks("mt10") == list(mt10_tasks())
    assert resolve_tasks("MT50") == list(mt50_tasks())
    assert resolve_tasks("reach-v3, push-v3") == ["reach-v3", "push-v3"]
    assert resolve_tasks(["door-open"]) == ["door-open-v3"]  # the -v3 suffix may be left out


@metaworld_test
def test_unknown_task_lists_valid_names_and_close_matches(mw: ModuleType) -> None:
    with pytest.raises(ValueError, match="unknown Meta-World task 'reach-v2'") as info:
        resolve_tasks("reach-v3,reach-v2")
    message = str(info.value)
    assert "Did you mean 'reach-v3'" in message
    assert all(name in message for name in all_tasks())
    with pytest.raises(ValueError, match="more than once"):
        resolve_tasks("push-v3,push")
    with pytest.raises(ValueError, match="no Meta-World task"):
        resolve_tasks(" , ")
    with pytest.raises(ValueError, match="unknown Meta-World task"):
        make_env("pick-plaice-v3", seed=0, task_id_onehot=False)


def test_missing_extra_names_the_install_command() -> None:
    """Without metaworld the package imports; using it raises ImportError with the pip command."""
    code = textwrap.dedent(
        """
        import sys
        sys.modules["metaworld"] = None  # makes `import metaworld` raise ImportError
        sys.modules["gymnasium"] = None
        import fleetmerge.envs.metaworld as mw
        for call in (lambda: mw.resolve_tasks("mt10"), lambda: mw.make_env("reach-v3", seed=0, task_id_onehot=False)):
            try:
                call()
            except ImportError as err:
                assert "pip install -e '.[metaworld]'" in str(err), err
            else:
                raise AssertionError("no ImportError")
        print("ok")
        """
    )
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip() == "ok"


# ----------------------------------------------------------------------------- environment


@metaworld_test
@pytest.mark.parametrize("onehot", [False, True])
def test_spaces_and_step(mw: ModuleType, onehot: bool) -> None:
    env = make_env("push-v3", seed=0, task_id_onehot=onehot, max_steps=7)
    obs, info = env.reset(seed=3)
    dim = 89 if onehot else 39
    assert obs.shape == (dim,) and obs.dtype == np.float32 and env.observation_space.shape == (dim,)
    assert env.action_space.shape == (4,)
    assert env.observation_space.contains(obs)
    assert np.any(obs[36:39] != 0), "the goal is observable"
    if onehot:
        assert obs[39:].sum() == 1.0 and obs[39 + task_index("push-v3")] == 1.0
    for step in range(7):
        obs, reward, terminated, truncated, info = env.step(env.action_space.sample())
        assert obs.shape == (dim,) and isinstance(reward, float) and not terminated
        assert truncated == (step == 6)
        assert "success" in info
    env.close()


@metaworld_test
@pytest.mark.parametrize("onehot", [False, True])
def test_step_into_gives_the_numbers_of_step(mw: ModuleType, onehot: bool) -> None:
    actions = np.random.default_rng(1).uniform(-1.5, 1.5, size=(12, 4)).astype(np.float32)
    env = make_env("push-v3", seed=0, task_id_onehot=onehot, max_steps=12)
    other = make_env("push-v3", seed=0, task_id_onehot=onehot, max_steps=12)
    env.reset(seed=7)
    other.reset(seed=7)
    row = np.full(obs_dim(task_id_onehot=onehot), np.nan, dtype=np.float32)
    for action in actions:
        obs, reward, terminated, truncated, info = env.step(action)
        got = other.step_into(np.clip(action, -1.0, 1.0), row)
        np.testing.assert_array_equal(row, obs)
        assert got == (reward, terminated or truncated, bool(info["success"]))
    assert got[1], "the last step truncates"


@metaworld_test
def test_gymnasium_check_env(mw: ModuleType) -> None:
    from gymnasium.utils.env_checker import check_env

    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=".*infinity.*")  # the state space is unbounded
        check_env(make_env("reach-v3", seed=0, task_id_onehot=True), skip_render_check=True)


def _trajectory(env: MetaWorldEnv, seed: int, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    obs, _ = env.reset(seed=seed)
    observations, rewards = [obs], []
    for action in actions:
        obs, reward, *_ = env.step(action)
        observations.append(obs)
        rewards.append(reward)
    return np.stack(observations), np.asarray(rewards)


@metaworld_test
def test_reset_seed_determinism(mw: ModuleType) -> None:
    actions = np.random.default_rng(0).uniform(-1, 1, size=(40, 4)).astype(np.float32)
    first = make_env("pick-place-v3", seed=0, task_id_onehot=False)
    other = make_env("pick-place-v3", seed=99, task_id_onehot=False)
    obs_a, rew_a = _trajectory(first, 5, actions)
    _trajectory(first, 6, actions[::-1])  # history in between must not matter
    obs_b, rew_b = _trajectory(first, 5, actions)
    obs_c, rew_c = _trajectory(other, 5, actions)
    np.testing.assert_array_equal(obs_a, obs_b)
    np.testing.assert_array_equal(obs_a, obs_c)
    np.testing.assert_array_equal(rew_a, rew_c)
    assert not np.array_equal(first.reset(seed=6)[0], obs_a[0]), "another seed gives another layout"
    fresh = make_env("pick-place-v3", seed=11, task_id_onehot=False)
    again = make_env("pick-place-v3", seed=11, task_id_onehot=False)
    np.testing.assert_array_equal(fresh.reset()[0], again.reset()[0])  # make_env's seed seeds reset()


def test_seed_ranges_are_disjoint() -> None:
    assert max(demo_seed(999, 999_999), demo_seed(0, 0)) < eval_seed(0, 0)
    assert demo_seed(1, 0) == demo_seed(0, 999_999) + 1
    with pytest.raises(ValueError):
        demo_seed(1000, 0)
    with pytest.raises(ValueError):
        eval_seed(0, 1_000_000)


# ----------------------------------------------------------------------------- experts and evaluation


@metaworld_test
def test_expert_through_actor_protocol(mw: ModuleType) -> None:
    actor = ExpertActor(EASY)
    assert isinstance(actor, Actor)
    result = evaluate(actor, EASY, episodes_per_task=4, seed=0, task_id_onehot=True, num_envs=4)
    for task in EASY:
        score = result.per_task[task]
        assert score.success_rate == 1.0, score
        assert all(length < 200 for length in score.lengths)  # stop_on_success ends episodes early
    assert result.env_steps == sum(sum(s.lengths) for s in result.per_task.values())
    assert result.metrics()["eval/success"] == 1.0
    with pytest.raises(ValueError, match="one-hot"):
        evaluate(actor, EASY, episodes_per_task=1, seed=0, task_id_onehot=False)


@metaworld_test
def test_evaluation_is_independent_of_num_envs_and_workers(mw: ModuleType) -> None:
    actor = ExpertActor("reach-v3")
    kwargs = {"episodes_per_task": 3, "seed": 4, "task_id_onehot": False, "max_steps": 60}
    one = evaluate(actor, ["reach-v3"], num_envs=1, **kwargs)
    three = evaluate(actor, ["reach-v3"], num_envs=3, **kwargs)
    assert one.per_task == three.per_task
    in_worker = evaluate(actor, ["reach-v3"], num_envs=3, workers=2, **kwargs)  # 2 of 3 envs in a worker
    assert in_worker.per_task == one.per_task


@metaworld_test
def test_waves_task_by_task_give_the_results_of_waves_episode_by_episode(mw: ModuleType) -> None:
    actor = ExpertActor(EASY)
    settings = {"task_id_onehot": True, "max_steps": 60, "num_envs": 2}
    with Evaluator(EASY, **settings) as by_task, Evaluator(EASY, max_envs=1, **settings) as by_episode:
        assert by_task.jobs(2) == [(EASY[0], 0), (EASY[0], 1), (EASY[1], 0), (EASY[1], 1)]
        assert by_episode.jobs(2) == [(EASY[0], 0), (EASY[1], 0), (EASY[0], 1), (EASY[1], 1)]
        a = by_task.run(actor, episodes_per_task=2, seed=3)
        b = by_episode.run(actor, episodes_per_task=2, seed=3)
    assert a.per_task == b.per_task


@metaworld_test
def test_a_later_first_episode_scores_the_later_episodes_of_the_seed(mw: ModuleType) -> None:
    """``first_episode=k`` starts where episode ``k`` of a run from 0 starts (fresh or validation
    episodes: ``fleetmerge evaluate --first-episode``)."""
    actor = ExpertActor("reach-v3")
    with Evaluator(["reach-v3"], task_id_onehot=False, max_steps=60, num_envs=2) as evaluator:
        full = evaluator.run(actor, episodes_per_task=3, seed=4).per_task["reach-v3"]
        tail = evaluator.run(actor, episodes_per_task=1, seed=4, first_episode=2).per_task["reach-v3"]
        with pytest.raises(ValueError, match="first_episode"):
            evaluator.run(actor, episodes_per_task=1, seed=4, first_episode=-1)
    assert tail.returns == full.returns[2:] and tail.successes == full.successes[2:]
    assert full.returns[0] != full.returns[2]  # the episodes differ, so the check can fail


class _ConstantActor:
    """A memoryless actor that counts its calls."""

    def __init__(self) -> None:
        self.calls = 0

    def initial_state(self, batch_size: int) -> None:
        return None

    def act(self, obs: np.ndarray, state: None) -> tuple[np.ndarray, None]:
        self.calls += 1
        return np.zeros((obs.shape[0], 4), dtype=np.float32), None


@metaworld_test
def test_evaluation_runs_failures_to_max_steps_in_waves(mw: ModuleType) -> None:
    actor = _ConstantActor()
    result = evaluate(
        actor, ["reach-v3"], episodes_per_task=3, seed=0, task_id_onehot=False, max_steps=20, num_envs=2
    )
    assert result.per_task["reach-v3"].lengths == (20, 20, 20)
    assert result.success_rate == 0.0
    assert actor.calls == 40  # two waves (2 + 1 episodes) of 20 steps, one call per step


# ----------------------------------------------------------------------------- collection


def _collect(out: Path, **kwargs: Any) -> dict[str, CollectStats]:
    settings: dict[str, Any] = {"episodes": 5, "seed": 3, "task_id_onehot": False, "workers": 1}
    settings |= {"progress": False, "chunk_size": 2}
    return collect(EASY, out_dir=out, **(settings | kwargs))


@pytest.fixture(scope="module")
def reference(tmp_path_factory: pytest.TempPathFactory, mw: ModuleType) -> Path:
    """An uninterrupted collection of EASY, 5 episodes each."""
    out = tmp_path_factory.mktemp("reference")
    stats = _collect(out)
    for task in EASY:
        assert stats[task].complete and stats[task].episodes == stats[task].new_episodes == 5
        assert stats[task].expert_success_rate == 1.0
    return out


@metaworld_test
def test_collected_files_follow_the_dataset_format(reference: Path) -> None:
    for task in EASY:
        info = dataset_info(reference / f"{task}.hdf5")
        assert info.num_episodes == 5 and info.obs_shapes == {"state": (39,)} and info.action_dim == 4
        assert info.env_meta["task"] == task and info.env_meta["task_id_onehot"] is False
        episodes = read_episodes(reference / f"{task}.hdf5")
        assert [ep.attrs["seed"] for ep in episodes] == [demo_seed(3, a) for a in range(5)]
        for ep in episodes:
            assert ep.attrs["task"] == task and ep.attrs["success"] is True
            assert ep.obs["state"].dtype == np.float32 and ep.rewards is not None
            assert np.abs(ep.actions).max() <= 1.0
            assert 10 < ep.num_samples < 200  # ends at the first success


@metaworld_test
def test_second_call_collects_nothing(reference: Path) -> None:
    stamps = {task: (reference / f"{task}.hdf5").stat().st_mtime_ns for task in EASY}
    stats = _collect(reference)
    assert all(stats[t].new_episodes == 0 and stats[t].new_steps == 0 and stats[t].complete for t in EASY)
    assert stamps == {task: (reference / f"{task}.hdf5").stat().st_mtime_ns for task in EASY}


@metaworld_test
def test_interrupted_collection_resumes_exactly(reference: Path, tmp_path: Path) -> None:
    # chunks of 2 attempts, settled in order: reach [0,2) [2,4) [4,6) -> 5 episodes, then button [0,2)
    partial = _collect(tmp_path, max_chunks=4)
    assert [partial[t].episodes for t in EASY] == [5, 2]
    assert [partial[t].complete for t in EASY] == [True, False]
    resumed = _collect(tmp_path)
    assert [resumed[t].new_episodes for t in EASY] == [0, 3]
    for task in EASY:
        got = read_episodes(tmp_path / f"{task}.hdf5")
        assert got == read_episodes(reference / f"{task}.hdf5")  # no duplicate, no loss, same arrays


@metaworld_test
def test_worker_failure_keeps_settled_chunks(
    reference: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    real = chunks_module.run_chunk
    calls = {"n": 0}

    def flaky(chunk: chunks_module.Chunk) -> chunks_module.ChunkResult:
        calls["n"] += 1
        if calls["n"] == 3:
            raise RuntimeError("worker died")
        return real(chunk)

    monkeypatch.setattr(collection_module, "run_chunk", flaky)
    with pytest.raises(RuntimeError, match="worker died"):
        _collect(tmp_path)  # the third chunk, reach [4,6), fails
    assert len(read_episodes(tmp_path / "reach-v3.hdf5")) == 4
    assert not (tmp_path / "button-press-topdown-v3.hdf5").exists()
    assert not list(tmp_path.glob(".*.tmp")), "no temporary file is left behind"
    monkeypatch.undo()
    _collect(tmp_path)
    for task in EASY:
        assert read_episodes(tmp_path / f"{task}.hdf5") == read_episodes(reference / f"{task}.hdf5")


@metaworld_test
def test_parallel_workers_give_the_same_files(reference: Path, tmp_path: Path) -> None:
    stats = _collect(tmp_path, workers=2)
    assert all(stats[t].complete for t in EASY)
    assert all(stats[t].steps_per_second > 0 for t in EASY)
    for task in EASY:
        assert read_episodes(tmp_path / f"{task}.hdf5") == read_episodes(reference / f"{task}.hdf5")


@metaworld_test
def test_other_settings_are_refused(reference: Path) -> None:
    with pytest.raises(DatasetError, match="other settings"):
        _collect(reference, task_id_onehot=True)


@metaworld_test
def test_onehot_collection_and_expert_rate_matches_evaluation(tmp_path: Path, mw: ModuleType) -> None:
    stats = collect(
        ["reach-v3"], episodes=4, out_dir=tmp_path, seed=0, task_id_onehot=True, workers=1, progress=False
    )
    (episode, *_) = read_episodes(tmp_path / "reach-v3.hdf5")
    assert episode.obs["state"].shape[1] == 89
    assert np.all(episode.obs["state"][:, 39 + task_index("reach-v3")] == 1.0)
    evaluated = evaluate(
        ExpertActor("reach-v3"), ["reach-v3"], episodes_per_task=4, seed=0, task_id_onehot=True
    )
    assert abs(evaluated.success_rate - stats["reach-v3"].expert_success_rate) <= 0.25
