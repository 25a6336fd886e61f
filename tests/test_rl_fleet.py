"""The online-RL fleet end to end on a tiny budget: schema, rejected updates, resume, the CLI smoke preset."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch

from faults import Interrupt, crash_at
from fleetmerge.benchmarks.presets import resolve_config
from fleetmerge.cli.main import main
from fleetmerge.fleet.robot import Update
from fleetmerge.merge import AlignConfig
from fleetmerge.runs.rl import run_rl_fleet
from tiny import without_times

TINY = {
    "methods": ("local", "fedavg", "fleet_merge", "oneshot_fleet_merge"),
    "robots": 2,
    "rounds": 2,
    "local_steps": 1,
    "seeds": (0,),
    "eval_every": 1,
    "align": AlignConfig(steps=3),
    "options": {
        "num_envs": 2,
        "rollout_steps": 16,
        "eval_episodes": 1,
        "max_episode_steps": 50,
        "align_episodes": 2,
        "align_window": 16,
    },
}


@pytest.fixture(autouse=True)
def _one_thread() -> None:
    torch.set_num_threads(1)


def _scores(summary: dict) -> dict:  # type: ignore[type-arg]
    return {m: (v["score_mean"], v["per_task"], v["comm_bytes"]) for m, v in summary["methods"].items()}


def _metrics(run: Path) -> list[dict]:  # type: ignore[type-arg]
    rows = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    return without_times(rows)


def test_rl_run_writes_the_fleet_summary_schema(tmp_path: Path) -> None:
    config = resolve_config("cartpole", "smoke", TINY)
    summary = run_rl_fleet(config, tmp_path / "run")
    on_disk = json.loads((tmp_path / "run" / "summary.json").read_text())
    assert on_disk == json.loads(json.dumps(summary))
    assert set(on_disk["methods"]) == set(TINY["methods"])  # type: ignore[arg-type]
    for method in on_disk["methods"].values():
        assert {"score_mean", "score_std", "per_task", "comm_bytes", "wall_s"} <= set(method)
        assert len(method["per_task"]) == 2 and all(0.0 < v <= 1.0 for v in method["per_task"].values())
    assert on_disk["benchmark"] == "cartpole" and on_disk["preset"] == "smoke" and on_disk["seeds"] == [0]
    assert on_disk["methods"]["local"]["comm_bytes"] == 0 < on_disk["methods"]["fedavg"]["comm_bytes"]
    for name in ("config.json", "metrics.jsonl", "report.md", "plots/scores.png", "plots/rounds.png"):
        assert (tmp_path / "run" / name).exists(), name
    rows = _metrics(tmp_path / "run")
    assert {r["method"] for r in rows} == {"fedavg", "fleet_merge"}
    assert all("eval/score_mean" in r and r["env_steps"] == 2 * 2 * 16 for r in rows)
    assert all("align/moved_fraction" in r for r in rows if r["method"] == "fleet_merge")


def test_an_interrupted_rl_run_resumes_to_the_same_numbers(tmp_path: Path) -> None:
    config = resolve_config("cartpole", "smoke", TINY)
    whole = run_rl_fleet(config, tmp_path / "whole")

    with pytest.raises(Interrupt):
        run_rl_fleet(config, tmp_path / "resumed", update_hook=crash_at("fleet_merge", 1))
    assert not (tmp_path / "resumed" / "summary.json").exists()
    resumed = run_rl_fleet(config, tmp_path / "resumed", resume=True)
    assert _scores(resumed) == _scores(whole)
    assert _metrics(tmp_path / "resumed") == _metrics(tmp_path / "whole")


def test_a_bad_update_is_rejected_and_the_round_goes_on(tmp_path: Path) -> None:
    config = resolve_config("cartpole", "smoke", {**TINY, "methods": ("fedavg",), "rounds": 1})

    def poison(method: str, r: int, updates: list[Update]) -> list[Update]:
        key = next(iter(updates[0].params))
        updates[0].params[key] = torch.full_like(updates[0].params[key], float("nan"))
        return updates

    run_rl_fleet(config, tmp_path / "run", update_hook=poison)
    row = _metrics(tmp_path / "run")[0]
    assert (
        row["accepted"] == [1]
        and row["rejected"][0]["robot"] == 0
        and "non-finite" in row["rejected"][0]["reason"]
    )


def test_unknown_rl_option_is_refused(tmp_path: Path) -> None:
    config = resolve_config("cartpole", "smoke", {"options": {"bogus": 1}})
    with pytest.raises(ValueError, match="bogus"):
        run_rl_fleet(config, tmp_path / "run")


def test_cli_smoke_preset_runs(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """``fleetmerge run --benchmark cartpole --preset smoke`` (the CI command)."""
    assert (
        main(["run", "--benchmark", "cartpole", "--preset", "smoke", "--out", str(tmp_path / "smoke")]) == 0
    )
    summary = json.loads((tmp_path / "smoke" / "summary.json").read_text())
    assert set(summary["methods"]) == {"local", "fedavg", "fleet_merge", "oneshot_fleet_merge"}
    assert "fleet_merge" in capsys.readouterr().out
