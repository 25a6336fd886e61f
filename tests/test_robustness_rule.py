"""The direction screen's rule in ``scripts/robustness.py`` (docs/robustness-plan.md, 'The direction
screen as a default?'): it turns the screen on only when every check passes, and each check can fail
on its own."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest

from script_module import load_script


@pytest.fixture(scope="module")
def robustness() -> Any:
    return load_script("scripts/robustness.py", "robustness_script")


def _run(score: float, honest_refused: int = 0, honest_sent: int = 1000) -> dict[str, Any]:
    return {"score": score, "honest_refused": honest_refused, "honest_sent": honest_sent,
            "faulty_refused": 0, "faulty_sent": 0, "min_cosine": 0.1}  # fmt: skip


def _passing(robustness: Any) -> dict[tuple[str, str, bool], list[dict[str, Any]]]:
    got = {}
    for fleet, rows in robustness.DIRECTION_VALIDATION.items():
        for attack, _ in rows:
            for direction in (False, True):
                got[(fleet, attack, direction)] = [_run(0.8 if attack == "none" else 0.78)] * 3
    for name in robustness.MT10_RUNS:
        got[(name, "none", True)] = [_run(0.8)]
    return got


def test_the_rule_turns_the_screen_on_only_when_every_check_passes(robustness: Any) -> None:
    on, checks = robustness.direction_verdict(_passing(robustness))
    assert on and all(line.startswith("- passes") for line in checks)
    # Each failure on its own keeps it off: honest MT10 robots refused over 1 %, ...
    got = _passing(robustness)
    got[("mt10-onestep", "none", True)] = [_run(0.8, honest_refused=11, honest_sent=1000)]
    on, checks = robustness.direction_verdict(got)
    assert not on and sum(line.startswith("- fails") for line in checks) == 1
    # ... a clean fleet that loses more than 0.02 where the screen refused anything, ...
    got = _passing(robustness)
    got[("metaworld-pairs", "none", True)] = [_run(0.7, honest_refused=1)] * 3
    assert not robustness.direction_verdict(got)[0]
    # ... while refusing nothing makes the clean run the defaults' own (a difference is not charged)
    got = _passing(robustness)
    got[("digits", "none", True)] = [_run(0.7)] * 3
    assert robustness.direction_verdict(got)[0]
    # ... and a flipping robot kept under 0.9 x clean on the pairs fleet
    got = _passing(robustness)
    got[("metaworld-pairs", "flip", True)] = [_run(0.7)] * 3
    assert not robustness.direction_verdict(got)[0]


def test_the_pairs_fleet_runs_two_bad_robots_and_every_task_keeps_an_honest_holder(robustness: Any) -> None:
    from fleetmerge.benchmarks.registry import make_benchmark

    every = robustness.cells((0,), "metaworld-pairs")
    pairs = [c for c in every if not c.get("rule")]
    assert {c["bad"] for c in pairs} == {0, 1, 2} and len(pairs) == 1 + 2 * (len(robustness.ATTACKS) - 1)
    # the agreement rule's cells, apart: clean, and each attack it could see with one and two bad robots
    ruled = [c for c in every if c.get("rule") == "agreement"]
    assert [(c["attack"], c["bad"]) for c in ruled] == [("none", 0), ("flip", 1), ("labels", 1), ("flip", 2),
                                                        ("labels", 2)]  # fmt: skip
    assert all(c["direction"] and c["memory"] == 0.9 for c in ruled)
    where = robustness.cell_dir(Path("/r"), ruled[1])
    assert where == Path("/r/flip-1/mean-screened-direction-agreement-memory0.9/seed_0")
    assert {c["bad"] for c in robustness.cells((0,), "metaworld")} == {0, 1}  # the five-task fleet: one
    fleet = make_benchmark(robustness.fleet_config("metaworld-pairs", (0,)))
    held = fleet.robot_tasks()
    for bad in robustness.BAD.values():
        honest = {task for robot, tasks in enumerate(held) if robot not in bad for task in tasks}
        assert honest == set(fleet.task_list), bad


def test_a_cell_that_fails_is_reported_and_does_not_end_the_grid(robustness: Any, tmp_path: Path) -> None:
    """Found when one cell's refusal ended the pool and killed the cell running beside it mid-write:
    a failing cell comes back as an error for the parent to report, not as an exception."""
    cell = robustness.cells((0,), "digits")[0]
    where = robustness.cell_dir(tmp_path, cell)
    where.parent.mkdir(parents=True)
    where.write_text("not a directory")  # a cell the run refuses at once
    back, wall, error = robustness.run_job((tmp_path, tmp_path / "cache", cell))
    assert back == cell and wall == 0.0
    assert (
        error is not None and error.startswith("RunDirError: ") and "is a file, not a run directory" in error
    )


def test_the_pairs_page_judges_the_agreement_rule_by_the_plans_criterion(robustness: Any) -> None:
    seeds, ruled = [0, 1, 2], robustness.RULED
    planned = {("none", 0, ruled, True), ("flip", 1, ruled, True)}

    def page(clean_rule: list[float], flip_rule: list[float]) -> str:
        scores = {("none", 0, "mean", True): dict(enumerate([0.80, 0.70, 0.75])),
                  ("flip", 1, "mean", True): dict(enumerate([0.50, 0.55, 0.60])),
                  ("none", 0, ruled, True): dict(enumerate(clean_rule)),
                  ("flip", 1, ruled, True): dict(enumerate(flip_rule))}  # fmt: skip
        return "\n".join(robustness.agreement_pairs(scores, seeds, 0.75, planned, {}))

    assert "keeps 0.907 × clean (needs ≥ 0.9: yes)" in page([0.80, 0.70, 0.76], [0.68, 0.68, 0.68])
    assert "the rule **earns its place** on this fleet" in page([0.80, 0.70, 0.76], [0.68, 0.68, 0.68])
    assert "(needs ≥ 0.9: no)" in page([0.80, 0.70, 0.76], [0.60, 0.68, 0.68])
    lower = page([0.70, 0.60, 0.66], [0.68, 0.68, 0.68])  # the rule costs the clean fleet 0.1 on every seed
    assert "lies above it: no" in lower and "**does not earn its place**" in lower
