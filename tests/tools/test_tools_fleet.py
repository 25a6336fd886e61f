"""The FLEET-TOOLS fleet benchmark: cached datasets dealt to robots, closed-loop success as the score."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch

pytest.importorskip("pydrake")

from fleetmerge.benchmarks.presets import resolve_config
from fleetmerge.benchmarks.registry import make_benchmark
from fleetmerge.benchmarks.tools import ToolsFleet, demo_dir, flat_observation, rollout
from fleetmerge.cli.main import main
from fleetmerge.data import dataset_info, read_episodes
from fleetmerge.envs.tools import ExpertPolicy, ToolsEnv
from fleetmerge.envs.tools.demos import demo_path, eval_seed
from fleetmerge.fleet.robot import _flat_obs, local_moments
from fleetmerge.policies import RecurrentCore, RecurrentPolicy
from fleetmerge.runs.run import run_fleet

pytestmark = pytest.mark.tools


def _bench(**kw: Any) -> ToolsFleet:
    base: dict[str, Any] = {"robots": 2, "tools": "0,1", "episodes": 2, "eval_episodes": 1, "points": 16,
                            "demo_points": 32, "encoder": "8", "hidden": 8, "max_steps": 15}  # fmt: skip
    return ToolsFleet(**{**base, **kw})


@pytest.fixture(scope="module")
def prepared(tmp_path_factory: pytest.TempPathFactory) -> tuple[ToolsFleet, Any, Path]:
    cache = tmp_path_factory.mktemp("cache")
    bench = _bench()
    return bench, bench.prepare(cache, seed=3), cache


def test_prepare_deals_one_robot_per_tool_with_subsampled_shuffled_clouds(prepared: Any) -> None:
    bench, data, cache = prepared
    assert [r.tasks for r in data.robots] == [("wrench/tool0",), ("wrench/tool1",)]
    assert dict(data.task_owner) == {"wrench/tool0": 0, "wrench/tool1": 1}
    demos = read_episodes(demo_path(demo_dir(cache, "sampled", 32, 3), "wrench", 1))
    dealt = read_episodes(data.robots[1].path)
    assert len(dealt) == 2 and [ep.attrs["seed"] for ep in dealt] == [ep.attrs["seed"] for ep in demos]
    for src, ep in zip(demos, dealt, strict=True):
        np.testing.assert_array_equal(ep.obs["proprio"], src.obs["proprio"])
        np.testing.assert_array_equal(ep.actions, src.actions)
        cloud = ep.obs["point_cloud"]
        assert cloud.shape == (src.num_samples, 16, 4)
        assert (cloud[..., 3] == 0).sum(axis=1).tolist() == [8] * src.num_samples  # half tool, half object
        for t in (0, src.num_samples - 1):  # every row is one of the collected points of that step
            rows = {tuple(r) for r in src.obs["point_cloud"][t]}
            assert all(tuple(r) in rows for r in cloud[t])
        assert 0 < cloud[:, :8, 3].mean() < 1  # rows are shuffled: the mask is not constant per row


def test_prepare_reuses_the_cache(prepared: Any) -> None:
    bench, data, cache = prepared
    before = {p: p.stat().st_mtime_ns for p in Path(cache).rglob("*.hdf5")}
    again = bench.prepare(cache, seed=3)
    assert again.robots == data.robots
    assert {p: p.stat().st_mtime_ns for p in Path(cache).rglob("*.hdf5")} == before


def test_resamples_deal_each_demonstration_with_its_own_draws_of_points(prepared: Any) -> None:
    _, once, cache = prepared
    data = _bench(resamples=3).prepare(cache, seed=3)
    assert data.robots[1].path != once.robots[1].path  # its own cached datasets
    single, dealt = read_episodes(once.robots[1].path), read_episodes(data.robots[1].path)
    assert len(dealt) == 3 * len(single)
    for k, src in enumerate(single):
        copies = dealt[3 * k : 3 * k + 3]
        for ep in copies:
            np.testing.assert_array_equal(ep.actions, src.actions)
            assert ep.attrs["seed"] == src.attrs["seed"]
        assert not np.array_equal(copies[0].obs["point_cloud"], copies[1].obs["point_cloud"])
    with pytest.raises(ValueError, match="resamples must be >= 1"):
        _bench(resamples=0)


def test_evaluation_flattens_observations_as_the_fleet_flattens_datasets(prepared: Any) -> None:
    bench, data, _ = prepared
    ep = read_episodes(data.robots[0].path)[0]
    step = {k: v[0] for k, v in ep.obs.items()}
    np.testing.assert_array_equal(flat_observation(step), _flat_obs(ep)[0])
    assert bench.policy_config().obs_dim == _flat_obs(ep).shape[1]


def test_evaluate_scores_an_untrained_policy_in_unit_interval(prepared: Any) -> None:
    bench, data, _ = prepared
    obs_norm, act_norm = local_moments(data.robots[0])
    torch.manual_seed(0)
    policy = RecurrentPolicy(RecurrentCore(bench.policy_config()), obs_norm, act_norm)
    scores = bench.evaluate(policy, ["wrench/tool0", "wrench/tool1"], data)
    assert set(scores) == {"wrench/tool0", "wrench/tool1"}
    assert all(0.0 <= s <= 1.0 for s in scores.values())


class _ExpertActor:
    """The privileged expert behind the numpy actor protocol (it reads the env, not the observation)."""

    def __init__(self, env: ToolsEnv, seed: int) -> None:
        self.expert, self.seed = ExpertPolicy(env), seed

    def initial_state(self, batch_size: int) -> None:
        self.expert.reset(self.seed)  # rollout resets the env first, then asks for the initial state

    def act(self, obs: np.ndarray, state: None) -> tuple[np.ndarray, None]:
        return self.expert(None)[None].astype(np.float32), state


def test_rollout_counts_a_success_and_a_failure() -> None:
    env = ToolsEnv("wrench", 0, num_points=16)
    seed = eval_seed(0, 0)
    assert rollout(env, _ExpertActor(env, seed), seed)
    assert not rollout(env, _ExpertActor(env, seed), seed, max_steps=10)  # cut off before the turn


def test_bad_options_name_what_is_valid() -> None:
    with pytest.raises(ValueError, match="valid tool instances"):
        _bench(tools="0,7")
    with pytest.raises(ValueError, match="valid tasks"):
        _bench(tasks="sawing")
    with pytest.raises(ValueError, match="robots >= 3"):
        _bench(tools="0,1,2")
    with pytest.raises(ValueError, match="points"):
        _bench(points=64)
    with pytest.raises(ValueError, match="action_noise"):
        _bench(action_noise=-0.1)


def test_noisy_demonstrations_get_their_own_directory_and_dataset_key(tmp_path: Path) -> None:
    assert (
        demo_dir(tmp_path, "sampled", 32, 3, 0.3).name
        == demo_dir(tmp_path, "sampled", 32, 3).name + "-noise0.3"
    )
    data = _bench(robots=1, tools="0", episodes=1, action_noise=0.3).prepare(tmp_path, seed=3)
    assert data.meta["action_noise"] == 0.3
    assert "action_noise" not in _bench().prepare(tmp_path, seed=3).meta  # clean keeps its key
    assert dataset_info(demo_path(demo_dir(tmp_path, "sampled", 32, 3, 0.3), "wrench", 0)).num_episodes == 1


def test_registered_with_presets_and_a_derivable_spec() -> None:
    for preset in ("smoke", "default", "tasks"):
        config = resolve_config("tools", preset, {})
        bench = make_benchmark(config)
        assert isinstance(bench, ToolsFleet) and len(bench.pairs) == config.robots
        RecurrentCore(bench.policy_config()).permutation_spec()  # derived and checked numerically


def test_tools_fleet_runs_end_to_end_on_a_tiny_budget(tmp_path: Path) -> None:
    from fleetmerge.fleet.robot import TrainConfig
    from fleetmerge.merge import AlignConfig

    config = resolve_config(
        "tools", "smoke",
        {"rounds": 1, "local_steps": 3, "align": AlignConfig(steps=2), "round_align_steps": 2,
         "train": TrainConfig(batch_size=4), "barrier_points": 3,
         "methods": ("local", "fedavg", "fleet_merge", "oneshot_fleet_merge", "joint"),
         "options": {"episodes": 1, "eval_episodes": 1, "points": 16, "demo_points": 32, "encoder": "8",
                     "hidden": 8, "max_steps": 10}},
    )  # fmt: skip
    summary = run_fleet(config, make_benchmark(config), tmp_path / "run", cache_dir=tmp_path / "cache")
    on_disk = json.loads((tmp_path / "run" / "summary.json").read_text())
    assert on_disk["benchmark"] == "tools"
    assert set(summary["methods"]) == {"local", "fedavg", "fleet_merge", "oneshot_fleet_merge", "joint"}
    for method in on_disk["methods"].values():
        assert set(method["per_task"]) == {"wrench/tool0", "wrench/tool1"}
        assert all(v in (0.0, 1.0) for v in method["per_task"].values())  # one episode per task
    assert dataset_info(next((tmp_path / "cache" / "tools").rglob("robot_0.hdf5"))).num_episodes == 1
    # the results page of the run: the paper's wrench figures beside ours, and an appended section
    extra = tmp_path / "scenes.md"
    extra.write_text("## Scenes\n\n![wrench](tools/scene-wrench.png)\n")
    page = tmp_path / "docs" / "tools.md"
    argv = [
        "results",
        str(tmp_path / "run"),
        "--out",
        str(page),
        "--title",
        "Wrench fleet",
        "--append",
        str(extra),
    ]
    assert main(argv) == 0
    text = page.read_text()
    # the page names the command that regenerates it, title included
    assert text.startswith("# Wrench fleet\n") and "--title 'Wrench fleet' --append" in text
    fm = summary["methods"]["fleet_merge"]
    assert f"| FLEET-MERGE | 0.65 | {fm['score_mean']:.2f} ± {fm['score_std']:.2f}" in text
    assert "| joint training | ≈0.82 |" in text and text.rstrip().endswith(
        "![wrench](tools/scene-wrench.png)"
    )


@pytest.mark.slow
def test_smoke_preset_runs_end_to_end(tmp_path: Path) -> None:
    """The CI smoke job: ``fleetmerge run --benchmark tools --preset smoke`` (about 80 s on one core)."""
    config = resolve_config("tools", "smoke", {})
    summary = run_fleet(config, make_benchmark(config), tmp_path / "run", cache_dir=tmp_path / "cache")
    assert set(summary["methods"]["joint"]["per_task"]) == {"wrench/tool0", "wrench/tool1"}
    assert (tmp_path / "run" / "report.md").exists()
    assert all(0.0 <= m["score_mean"] <= 1.0 for m in summary["methods"].values())
