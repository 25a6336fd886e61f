"""``scripts/holders_grid.py`` (docs/robustness-plan.md, 'The holders rule'): its grid, and a page whose
verdict follows the plan's criterion and can fail on each part of it."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest

from script_module import load_script


@pytest.fixture(scope="module")
def holders() -> Any:
    return load_script("scripts/holders_grid.py", "holders_grid_script")


def _write(holders: Any, root: Path, cell: dict[str, Any], score: float, refused: int = 0) -> None:
    out = holders.robustness.cell_dir(root / cell["fleet"], cell)
    out.mkdir(parents=True)
    (out / "attack.json").write_text(json.dumps(cell))
    (out / "summary.json").write_text(json.dumps({"methods": {"fedavg": {"score_mean": score}}}))
    rows = [{"rejected": [{"robot": 1}] * refused}, {"rejected": []}]
    (out / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))


def _fleets(holders: Any, root: Path, score: Any) -> None:
    for fleet in holders.FLEETS:
        for cell in holders.grid(fleet):
            _write(holders, root, cell, score(cell), refused=int(cell["attack"] != "none"))


def _page(holders: Any, root: Path) -> str:
    import argparse

    out = root / "page.md"
    holders.command_page(argparse.Namespace(root=root, seeds=list(holders.SEEDS), out=out))
    return out.read_text()


def test_the_grid_runs_what_the_rule_buys_first_and_every_attack_under_the_rule(holders: Any) -> None:
    cells = holders.grid("metaworld-pairs")
    seeds = len(holders.SEEDS)
    assert len(cells) == (3 * 2 + 4) * seeds
    assert {c["attack"] for c in cells[: 6 * seeds]} == set(holders.BASELINE)
    assert {c["attack"] for c in cells if c.get("rule") == "holders"} == set(holders.robustness.ATTACKS)
    dirs = [holders.robustness.cell_dir(Path("r"), c) for c in cells]
    assert len(set(dirs)) == len(dirs)  # the rule's cells and the defaults' never share a directory
    assert all(c["bad"] == (c["attack"] != "none") for c in cells)


def test_the_page_gives_the_plans_verdict_and_each_part_can_fail(holders: Any, tmp_path: Path) -> None:
    _fleets(holders, tmp_path / "a", lambda c: 0.8 if c["attack"] == "none" else 0.75)
    page = _page(holders, tmp_path / "a")
    assert "the holders rule becomes a default" in page and "0.94×" in page
    # an attack under the rule below 0.9 x clean
    _fleets(holders, tmp_path / "b", lambda c: 0.6 if c.get("rule") and c["attack"] == "random" else 0.8)
    assert "the holders rule stays an option" in _page(holders, tmp_path / "b")
    # the clean fleet with the rule below the defaults' on every seed
    _fleets(
        holders, tmp_path / "c", lambda c: 0.7 + 0.01 * c["seed"] if c.get("rule") else 0.8 + 0.01 * c["seed"]
    )
    page = _page(holders, tmp_path / "c")
    assert "-0.100 [-0.100, -0.100]" in page and "stays an option" in page
    # a cell that has not run: no verdict
    _fleets(holders, tmp_path / "d", lambda c: 0.8)
    gone = holders.robustness.cell_dir(tmp_path / "d" / "digits", holders.grid("digits")[-1])
    for name in ("attack.json", "summary.json"):
        (gone / name).unlink()
    page = _page(holders, tmp_path / "d")
    assert "(4/5 seeds)" in page and "**Verdict: not yet**" in page
