"""``fleetmerge evaluate``: a finished run's policies scored again with more evaluation episodes."""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import pytest

from fleetmerge.benchmarks.linear import LinearFleet
from fleetmerge.benchmarks.presets import resolve_config
from fleetmerge.benchmarks.registry import make_benchmark
from fleetmerge.cli.main import main
from fleetmerge.fleet.config import FleetConfig
from fleetmerge.runs.rescore import against_own, rescore_run
from fleetmerge.runs.run import run_fleet
from tiny import TINY_FLEET

METHODS = ("local", "oneshot_fedavg", "fedavg", "fleet_merge", "joint")


@pytest.fixture(scope="module")
def linear_run(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    root = tmp_path_factory.mktemp("rescore")
    config = resolve_config(
        "linear",
        "smoke",
        {
            **TINY_FLEET,
            "methods": METHODS,
            "finetune_steps": 2,
            "options": {"eval_episodes": 4, "episodes": 8},
        },
    )
    run_fleet(config, make_benchmark(config), root / "run", cache_dir=root / "cache")
    return root / "run", root / "cache"


def test_the_runs_own_episode_count_reproduces_its_scores(linear_run: tuple[Path, Path]) -> None:
    run, cache = linear_run
    result = rescore_run(run, 4, cache_dir=cache, make_benchmark=make_benchmark)
    for method in METHODS:
        stored = json.loads((run / "state" / "seed_0" / method / "result.json").read_text())
        assert result["methods"][method]["per_task"] == stored["per_task"], method
        assert result["methods"][method]["per_seed"] == [stored["score_mean"]], method
    # the fine-tuned copies are not kept: reported, not scored
    assert "fleet_merge+finetune" not in result["methods"]
    assert "not kept" in result["not_rescored"]["fleet_merge+finetune"]
    on_disk = json.loads((run / "evaluations" / "episodes_4.json").read_text())
    assert on_disk == json.loads(json.dumps(result))


@dataclass
class _NoEvaluation(LinearFleet):
    def evaluate(self, *args, **kwargs):  # type: ignore[no-untyped-def]
        raise AssertionError("evaluated again")


def test_more_episodes_are_stored_so_a_second_call_evaluates_nothing(linear_run: tuple[Path, Path]) -> None:
    run, cache = linear_run
    first = rescore_run(run, 12, cache_dir=cache, make_benchmark=make_benchmark, methods=["fedavg", "joint"])
    assert set(first["methods"]) == {"fedavg", "joint"} and first["run_episodes"] == 4
    record = json.loads((run / "state" / "seed_0" / "fedavg" / "eval_episodes_12.json").read_text())
    assert record["per_task"] == first["methods"]["fedavg"]["per_task"]
    stored = json.loads((run / "state" / "seed_0" / "fedavg" / "result.json").read_text())
    assert record["per_task"] != stored["per_task"]  # 12 episodes are not the run's 4

    def frozen(config: FleetConfig) -> LinearFleet:
        return _NoEvaluation(robots=config.robots, **dict(config.options))

    again = rescore_run(run, 12, cache_dir=cache, make_benchmark=frozen, methods=["fedavg", "joint"])
    assert again["methods"] == first["methods"]


def test_the_command_prints_a_table_and_writes_a_page(
    linear_run: tuple[Path, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    run, cache = linear_run
    page = tmp_path / "page.md"
    argv = ["evaluate", str(run), "--episodes", "4", "--methods", "fedavg,joint", "--cache", str(cache)]
    assert main([*argv, "--out", str(page), "--title", "Linear, again"]) == 0
    out = capsys.readouterr().out
    assert "score (mean ± std)" in out and "fedavg" in out and "episodes_4.json" in out
    text = page.read_text()
    assert text.startswith("# Linear, again") and "fleetmerge evaluate" in text and "| joint" in text


def test_bad_requests_say_what_is_wrong(linear_run: tuple[Path, Path], tmp_path: Path) -> None:
    run, cache = linear_run
    with pytest.raises(ValueError, match="did not run.*git_rebasin"):
        rescore_run(run, 4, cache_dir=cache, make_benchmark=make_benchmark, methods=["git_rebasin"])
    with pytest.raises(ValueError, match="at least 1"):
        rescore_run(run, 0, cache_dir=cache, make_benchmark=make_benchmark)
    with pytest.raises(ValueError, match="cannot score other episodes"):  # linear: one fixed set
        rescore_run(run, 4, cache_dir=cache, make_benchmark=make_benchmark, first_episode=1000)
    with pytest.raises(FileNotFoundError, match="not a fleetmerge run directory"):
        rescore_run(tmp_path, 4, cache_dir=cache, make_benchmark=make_benchmark)
    config = resolve_config("digits", "smoke", {**TINY_FLEET, "methods": ("fedavg",)})
    run_fleet(config, make_benchmark(config), tmp_path / "digits", cache_dir=cache)
    with pytest.raises(ValueError, match="fixed test set"):
        rescore_run(tmp_path / "digits", 4, cache_dir=cache, make_benchmark=make_benchmark)
    (tmp_path / "digits" / "summary.json").unlink()
    with pytest.raises(ValueError, match="has not finished.*--resume"):
        rescore_run(tmp_path / "digits", 4, cache_dir=cache, make_benchmark=make_benchmark)
    with pytest.raises(SystemExit, match="fleetmerge evaluate: .*has not finished"):
        main(["evaluate", str(tmp_path / "digits"), "--episodes", "4", "--cache", str(cache)])


def test_seeds_evaluated_in_processes_score_as_in_this_one(tmp_path: Path) -> None:
    config = resolve_config(
        "linear",
        "smoke",
        {**TINY_FLEET, "methods": ("fedavg",), "seeds": (0, 1), "options": {"eval_episodes": 2}},
    )
    run, cache = tmp_path / "run", tmp_path / "cache"
    run_fleet(config, make_benchmark(config), run, cache_dir=cache)
    labels: list[str] = []
    apart = rescore_run(
        run, 6, cache_dir=cache, make_benchmark=make_benchmark, jobs=2, progress=labels.append
    )
    assert sorted(labels) == ["seed 0: fedavg", "seed 1: fedavg"]
    assert len(set(apart["methods"]["fedavg"]["per_seed"])) == 2  # two seeds, two policies
    for seed in (0, 1):
        (run / "state" / f"seed_{seed}" / "fedavg" / "eval_episodes_6.json").unlink()
    labels.clear()
    here = rescore_run(run, 6, cache_dir=cache, make_benchmark=make_benchmark, progress=labels.append)
    assert here["methods"] == apart["methods"] and labels == ["seed 0: fedavg", "seed 1: fedavg"]
    with pytest.raises(ValueError, match="jobs must be at least 1"):
        rescore_run(run, 6, cache_dir=cache, make_benchmark=make_benchmark, jobs=0)
    # a subset of the seeds: scored alone, beside the run's own figures for those seeds only
    one = rescore_run(run, 6, cache_dir=cache, make_benchmark=make_benchmark, seeds=[1])
    assert one["seeds"] == [1] and one["file"] == "episodes_6_seeds_1.json"
    assert one["methods"]["fedavg"]["per_seed"] == here["methods"]["fedavg"]["per_seed"][1:]
    assert one["methods"]["fedavg"]["run_per_seed"] == here["methods"]["fedavg"]["run_per_seed"][1:]
    assert one["methods"]["fedavg"]["run_score_mean"] == here["methods"]["fedavg"]["run_per_seed"][1]
    assert json.loads((run / "evaluations" / "episodes_6.json").read_text())["seeds"] == [0, 1]
    for bad, why in (([2], r"did not run seeds \[2\]"), ([1, 1], "twice"), ([], "at least one")):
        with pytest.raises(ValueError, match=why):
            rescore_run(run, 6, cache_dir=cache, make_benchmark=make_benchmark, seeds=bad)
    page = tmp_path / "page.md"
    argv = ["evaluate", str(run), "--episodes", "6", "--seeds", "1", "--cache", str(cache)]
    assert main([*argv, "--out", str(page)]) == 0
    assert "--seeds 1 " in page.read_text() and "Seeds [1]" in page.read_text()


def _scoring(first: int, per_seed: list[float], solved: list[int]) -> dict[str, object]:
    method = {"per_seed": per_seed, "score_mean": sum(per_seed) / len(per_seed), "score_std": 0.0,
              "solved_on_mean": max(solved), "solved_per_seed": solved, "tasks": 50}  # fmt: skip
    return {
        "run": "r",
        "seeds": [0, 1, 2],
        "episodes": 20,
        "first_episode": first,
        "methods": {"fedavg": method},
    }


def test_later_episodes_are_paired_with_the_runs_own_seed_by_seed() -> None:
    own = _scoring(0, [0.80, 0.70, 0.90], [45, 40, 47])
    later = _scoring(1000, [0.75, 0.60, 0.88], [43, 38, 47])
    [row] = against_own(later, own)
    assert row[:4] == ["r", "fedavg", "0.800 ± 0.000", "0.743 ± 0.000"]
    # differences -0.05, -0.10, -0.02: mean -0.057, sample std 0.040, t(2) 4.303 -> half 0.100
    assert row[4] == "-0.057 [-0.157, +0.044]"
    assert row[5] == "47 / 50; 45, 40, 47" and row[6] == "47 / 50; 43, 38, 47"
    assert row[7].startswith("-1.3 [")  # tasks: -2, -2, 0
    with pytest.raises(ValueError, match="same seeds and episode count"):
        against_own({**later, "seeds": [0, 1]}, own)
