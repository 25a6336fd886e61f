"""The Meta-World fleet through the real simulator, on a tiny budget."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

pytest.importorskip("metaworld")

from fleetmerge.cli.main import make_benchmark
from fleetmerge.fleet.config import resolve_config
from fleetmerge.fleet.robot import TrainConfig
from fleetmerge.fleet.run import run_fleet
from fleetmerge.merge import AlignConfig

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


def test_unknown_task_lists_the_valid_ones() -> None:
    config = resolve_config("metaworld", "smoke", {"options": {"tasks": "reach,flyy"}})
    with pytest.raises(ValueError, match="reach"):
        make_benchmark(config)
