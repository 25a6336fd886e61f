"""The Meta-World fleet through the real simulator, on a tiny budget."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

pytest.importorskip("metaworld")

from fleetmerge.benchmarks.presets import resolve_config
from fleetmerge.benchmarks.registry import make_benchmark
from fleetmerge.fleet.robot import TrainConfig
from fleetmerge.merge import AlignConfig
from fleetmerge.runs.run import run_fleet

pytestmark = pytest.mark.metaworld


def test_metaworld_fleet_runs_end_to_end(tmp_path: Path) -> None:
    config = resolve_config(
        "metaworld",
        "smoke",
        {
            "rounds": 1,
            "local_steps": 5,
            "methods": ("local", "oneshot_fleet_merge", "fedavg", "fleet_merge", "joint"),
            "align": AlignConfig(steps=3),
            "train": TrainConfig(batch_size=16),
            "barrier_points": 3,
            "options": {"episodes": 2, "eval_episodes": 1, "max_steps": 150, "workers": 1},
        },
    )
    summary = run_fleet(config, make_benchmark(config), tmp_path / "run", cache_dir=tmp_path / "cache")
    on_disk = json.loads((tmp_path / "run" / "summary.json").read_text())
    assert on_disk["benchmark"] == "metaworld"
    assert set(summary["methods"]["fedavg"]["per_task"]) == {"reach-v3", "drawer-close-v3"}
    for method in on_disk["methods"].values():
        assert all(v in (0.0, 1.0) for v in method["per_task"].values())  # one episode per task
    # fleetmerge evaluate: the same episode count gives the run's scores, on the real simulator
    from fleetmerge.runs.rescore import rescore_run

    again = rescore_run(tmp_path / "run", 1, cache_dir=tmp_path / "cache", make_benchmark=make_benchmark)
    for name, method in on_disk["methods"].items():
        assert again["methods"][name]["per_task"] == method["per_task"], name
    # later episodes on a page: beside the run's own first ones (read back), paired over the seeds
    from fleetmerge.cli.main import main

    page = tmp_path / "later.md"
    argv = ["evaluate", str(tmp_path / "run"), "--episodes", "1", "--first-episode", "1"]
    argv += ["--methods", "fedavg,joint", "--cache", str(tmp_path / "cache"), "--out", str(page)]
    assert main(argv) == 0
    text = page.read_text()
    assert "## Later episodes against the run's own" in text and "episodes from 1" in text
    own = json.loads((tmp_path / "run" / "evaluations" / "episodes_1.json").read_text())
    assert own["methods"]["fedavg"]["per_task"] == on_disk["methods"]["fedavg"]["per_task"]
    assert "| task | fedavg | fedavg, the run's | joint | joint, the run's |" in text  # per task, both


def test_evaluation_keeps_the_suite_and_one_subset_of_environments() -> None:
    import torch

    from fleetmerge.benchmarks.metaworld import MetaWorldFleet
    from fleetmerge.fleet.benchmark import FleetData
    from fleetmerge.policies import Normalizer, RecurrentCore, RecurrentPolicy

    fleet = MetaWorldFleet(robots=2, tasks="reach,drawer-close", eval_episodes=3, max_steps=5, hidden=8)
    config = fleet.policy_config()
    torch.manual_seed(0)
    identity = Normalizer(torch.zeros(config.obs_dim), torch.ones(config.obs_dim), 1)
    policy = RecurrentPolicy(RecurrentCore(config), identity, Normalizer(torch.zeros(4), torch.ones(4), 1))
    data = FleetData((), {"reach-v3": 0, "drawer-close-v3": 1}, {"seed": 0})
    suite = ("reach-v3", "drawer-close-v3")

    def envs() -> dict[tuple[str, ...], int]:
        return {k: sum(map(len, e._groups[0]._pool.values())) for k, e in fleet._evaluators.items()}

    first = fleet.evaluate(policy, ["reach-v3"], data)
    fleet.evaluate(policy, list(suite), data)
    assert envs() == {("reach-v3",): 3, suite: 6}  # one wave each: an environment per episode
    fleet.evaluate(policy, ["drawer-close-v3"], data)
    assert set(envs()) == {("drawer-close-v3",), suite}  # the earlier subset's environments were closed
    assert set(fleet.evaluate(policy, ["reach-v3"], data)) == set(first)  # a closed subset is rebuilt
    assert set(envs()) == {("reach-v3",), suite}
    for evaluator in fleet._evaluators.values():
        evaluator.close()


def test_unknown_task_lists_the_valid_ones() -> None:
    config = resolve_config("metaworld", "smoke", {"options": {"tasks": "reach,flyy"}})
    with pytest.raises(ValueError, match="reach"):
        make_benchmark(config)


def test_tasks_per_robot_deals_each_task_to_k_robots() -> None:
    from fleetmerge.benchmarks.metaworld import MetaWorldFleet

    fleet = MetaWorldFleet(robots=5, tasks_per_robot=2)
    assert fleet.robot_tasks() == [
        ("reach-v3", "push-v3"),
        ("push-v3", "pick-place-v3"),
        ("pick-place-v3", "door-open-v3"),
        ("door-open-v3", "drawer-open-v3"),
        ("drawer-open-v3", "reach-v3"),
    ]
    assert fleet.task_owner() == {t: i for i, (t, _) in enumerate(fleet.robot_tasks())}
    one = MetaWorldFleet(robots=7)  # one task each, dealt round-robin as before
    assert one.robot_tasks()[5:] == [("reach-v3",), ("push-v3",)]
    assert one.task_owner()["reach-v3"] == 0
    with pytest.raises(ValueError, match="held by no robot"):
        MetaWorldFleet(robots=3)
    with pytest.raises(ValueError, match="tasks_per_robot must be between 1 and"):
        MetaWorldFleet(robots=5, tasks_per_robot=6)


def test_tasks_per_robot_files_hold_disjoint_demonstrations_of_each_task(tmp_path: Path) -> None:
    from fleetmerge.benchmarks.metaworld import MetaWorldFleet
    from fleetmerge.data import dataset_info, read_episodes

    fleet = MetaWorldFleet(robots=2, tasks="reach,drawer-close", tasks_per_robot=2, episodes=1, max_steps=150,
                           workers=1)  # fmt: skip
    data = fleet.prepare(tmp_path, 0)
    assert [r.tasks for r in data.robots] == [
        ("reach-v3", "drawer-close-v3"),
        ("drawer-close-v3", "reach-v3"),
    ]
    assert data.task_owner == {"reach-v3": 0, "drawer-close-v3": 1}
    starts = []
    for robot in data.robots:
        assert dataset_info(robot.path).env_meta["tasks"] == list(robot.tasks)
        episodes = read_episodes(robot.path)
        assert len(episodes) == 2  # one demonstration of each of its tasks
        starts.append({ep.obs["state"][0].tobytes() for ep in episodes})
    assert not starts[0] & starts[1]  # no demonstration is held by both robots
    single = MetaWorldFleet(robots=2, tasks="reach,drawer-close", episodes=1, max_steps=150, workers=1)
    assert single.prepare(tmp_path, 0).robots[0].path.parent != data.robots[0].path.parent
