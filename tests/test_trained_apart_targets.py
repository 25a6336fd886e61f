"""The targets table of ``scripts/trained_apart.py page``: each fleet is held to issue 28's own
target (a share of joint or local training, or a score of its own)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest

from script_module import load_script


@pytest.fixture(scope="module")
def trained_apart() -> Any:
    return load_script("scripts/trained_apart.py", "trained_apart_script")


def _run(root: Path, name: str, benchmark: str, preset: str, scores: dict[str, float]) -> Path:
    run = root / name
    run.mkdir()
    (run / "config.json").write_text(json.dumps({"config": {"benchmark": benchmark, "preset": preset}}))
    methods = {m: {"score_mean": v, "per_seed": [v]} for m, v in scores.items()}
    (run / "summary.json").write_text(json.dumps({"methods": methods}))
    return run


def test_each_fleet_meets_or_misses_its_own_target(trained_apart: Any, tmp_path: Path) -> None:
    default = _run(tmp_path, "mw-default", "metaworld", "default",
                   {"oneshot_regmean": 0.34, "oneshot_fedavg": 0.01, "joint": 0.68})  # fmt: skip
    mt10 = _run(tmp_path, "mt10", "metaworld", "mt10",
                {"oneshot_regmean": 0.36, "oneshot_fedavg": 0.10, "joint": 0.87})  # fmt: skip
    wrench = _run(tmp_path, "wrench", "tools", "dart", {"oneshot_regmean": 0.39, "joint": 0.57})
    rows = [line for line in trained_apart._targets([default, mt10, wrench]) if line.startswith("| `")]
    assert (
        "| `mw-default` | merged ≥ 0.3 | oneshot_regmean | 0.34 | yes |" in rows
    )  # a score, not 0.5 × joint
    assert "| `mt10` | merged / joint ≥ 0.5 | oneshot_regmean | 0.41 | no |" in rows
    assert "| `wrench` | merged ≥ 0.4 | oneshot_regmean | 0.39 | no |" in rows
    assert not any("mw-default` | merged / joint" in row for row in rows)


def test_a_validation_scores_each_seed_once_and_breaks_a_tie_by_its_rule(
    trained_apart: Any, tmp_path: Path
) -> None:
    import argparse

    candidates = trained_apart.SEQUENTIAL_CANDIDATES
    name = trained_apart._sequential_name
    calls = []

    def measure(seed: int, root: Path) -> dict[str, float]:
        calls.append(seed)
        # two passes score best by 0.003: a tie, which goes to one pass, then to the smaller ridge
        scores = {name(o): 0.8 + (0.003 if o["passes"] == 2 else 0.0) for o in candidates}
        return {"regmean": 0.7, **scores}

    args = argparse.Namespace(seeds="100,101", root=str(tmp_path))
    pick = lambda o: (o["passes"], o["ridge"])  # noqa: E731
    choice = trained_apart._choose(args, "sequential", candidates, name, measure, "regmean", pick)
    assert choice.chosen == {"ridge": 1e-4, "passes": 1} and calls == [100, 101]
    assert choice.means["regmean"] == pytest.approx(0.7)
    again = trained_apart._choose(args, "sequential", candidates, name, measure, "regmean", pick)
    assert again.chosen == choice.chosen and calls == [100, 101]  # read back, not scored again

    def clear(seed: int, root: Path) -> dict[str, float]:
        return {"regmean": 0.7, **{name(o): 0.8 + (0.01 if o["passes"] == 2 else 0.0) for o in candidates}}

    args = argparse.Namespace(seeds="100", root=str(tmp_path / "other"))
    assert trained_apart._choose(args, "sequential", candidates, name, clear, "regmean", pick).chosen == {
        "ridge": 1e-4, "passes": 2}  # fmt: skip
