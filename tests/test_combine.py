"""``fleetmerge combine``: runs of one configuration on different seeds read as one run of all of them."""

from __future__ import annotations

import json
import shutil
from pathlib import Path
from typing import Any

import pytest

from fleetmerge.benchmarks.presets import resolve_config
from fleetmerge.benchmarks.registry import make_benchmark
from fleetmerge.cli.main import main
from fleetmerge.eval.report import read_metrics
from fleetmerge.eval.results import load_runs, write_results
from fleetmerge.fleet.config import FleetConfig
from fleetmerge.runs.combine import combine_runs
from fleetmerge.runs.rescore import rescore_run
from fleetmerge.runs.run import RunDirError, run_fleet
from tiny import TINY_FLEET, without_times

METHODS = ("local", "fedavg", "fleet_merge", "joint")


def _config(seeds: tuple[int, ...], **overrides: Any) -> FleetConfig:
    settings = {**TINY_FLEET, "methods": METHODS, "seeds": seeds, "options": {"eval_episodes": 3}}
    return resolve_config("linear", "smoke", {**settings, **overrides})


@pytest.fixture(scope="module")
def runs(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("combine")
    out = {"cache": root / "cache"}
    for name, seeds in (("both", (0, 1)), ("a", (0,)), ("b", (1,))):
        config = _config(seeds)
        run_fleet(config, make_benchmark(config), root / name, cache_dir=out["cache"])
        out[name] = root / name
    return out


def test_two_one_seed_runs_combine_into_the_two_seed_run(runs: dict[str, Path], tmp_path: Path) -> None:
    summary = combine_runs([runs["a"], runs["b"]], tmp_path / "ab")
    both = json.loads((runs["both"] / "summary.json").read_text())
    assert summary["seeds"] == [0, 1]
    assert without_times(summary["methods"]) == without_times(both["methods"])
    assert summary["barriers"] == both["barriers"] and summary["barriers"]["1"]
    assert without_times(read_metrics(tmp_path / "ab")) == without_times(read_metrics(runs["both"]))
    assert json.loads((tmp_path / "ab" / "summary.json").read_text()) == json.loads(json.dumps(summary))
    for part in ("a", "b"):
        spent = json.loads((runs[part] / "summary.json").read_text())["wall_s_total"]
        assert spent > 0
    assert summary["wall_s_total"] == pytest.approx(
        sum(json.loads((runs[p] / "summary.json").read_text())["wall_s_total"] for p in ("a", "b"))
    )
    saved = json.loads((tmp_path / "ab" / "config.json").read_text())
    assert saved["config"]["seeds"] == [0, 1]
    assert [s["seeds"] for s in saved["combined_from"]] == [[0], [1]]
    assert saved["combined_from"][0]["versions"]["torch"]
    assert (tmp_path / "ab" / "report.md").exists() and (tmp_path / "ab" / "plots" / "scores.png").exists()


def test_a_combined_run_is_read_as_any_run_and_keeps_its_own_files(
    runs: dict[str, Path], tmp_path: Path
) -> None:
    copies = {p: tmp_path / p for p in ("a", "b")}
    for part, copy in copies.items():
        shutil.copytree(runs[part], copy)
    combine_runs([copies["b"], copies["a"]], tmp_path / "ba")  # the seeds in the order given
    for copy in copies.values():
        shutil.rmtree(copy)  # the combined run holds its seeds' weights itself
    result = rescore_run(tmp_path / "ba", 3, cache_dir=runs["cache"], make_benchmark=make_benchmark)
    both = json.loads((runs["both"] / "summary.json").read_text())
    assert result["seeds"] == [1, 0]
    assert result["methods"]["fedavg"]["per_seed"] == both["methods"]["fedavg"]["per_seed"][::-1]
    page = write_results([tmp_path / "ba"], tmp_path / "page.md", "combined", "test")
    text = page.read_text()
    assert "Seeds [1, 0]" in text and "Combined (`fleetmerge combine`) from `b` (seeds [1], cpu" in text
    assert load_runs([tmp_path / "ba"])[0][1]["combined_from"][0]["seeds"] == [1]


def test_the_command_prints_the_table(
    runs: dict[str, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["combine", str(runs["a"]), str(runs["b"]), "--out", str(tmp_path / "ab")]) == 0
    out = capsys.readouterr().out
    assert "fleet_merge" in out and "seeds [0, 1]" in out


def test_runs_that_cannot_be_combined_are_refused_with_the_reason(
    runs: dict[str, Path], tmp_path: Path
) -> None:
    with pytest.raises(RunDirError, match="seed 0 is in both"):
        combine_runs([runs["a"], runs["both"]], tmp_path / "x")
    other = _config((2,), rounds=3)
    run_fleet(other, make_benchmark(other), tmp_path / "other", cache_dir=runs["cache"])
    with pytest.raises(RunDirError, match=r"different configurations \(differ in \['rounds'\]\)"):
        combine_runs([runs["a"], tmp_path / "other"], tmp_path / "x")
    shutil.copytree(runs["b"], tmp_path / "unfinished")
    (tmp_path / "unfinished" / "summary.json").unlink()
    with pytest.raises(RunDirError, match="has not finished.*--resume"):
        combine_runs([runs["a"], tmp_path / "unfinished"], tmp_path / "x")
    shutil.copytree(runs["b"], tmp_path / "damaged")
    (tmp_path / "damaged" / "state" / "seed_1" / "joint" / "result.json").unlink()
    with pytest.raises(RunDirError, match=r"lacks the results of \['joint'\]"):
        combine_runs([runs["a"], tmp_path / "damaged"], tmp_path / "x")
    with pytest.raises(FileNotFoundError, match="not a fleetmerge run directory"):
        combine_runs([runs["a"], tmp_path / "nothing"], tmp_path / "x")
    with pytest.raises(RunDirError, match="not empty"):
        combine_runs([runs["a"], runs["b"]], runs["both"])
    with pytest.raises(ValueError, match="at least two"):
        combine_runs([runs["a"]], tmp_path / "x")
    assert not (tmp_path / "x").exists()  # nothing written for a refused combination
    with pytest.raises(SystemExit, match="fleetmerge combine: .*seed 0 is in both"):
        main(["combine", str(runs["a"]), str(runs["both"]), "--out", str(tmp_path / "x")])
