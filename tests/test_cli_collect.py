"""``fleetmerge collect --benchmark metaworld``: into the cache that the Meta-World fleet reads."""

from __future__ import annotations

from pathlib import Path

import pytest

pytest.importorskip("metaworld")

from fleetmerge.benchmarks.metaworld import MetaWorldFleet, demo_dir
from fleetmerge.cli.main import main
from fleetmerge.envs.metaworld import demo_path

pytestmark = pytest.mark.metaworld


def test_metaworld_collect_fills_the_cache_that_the_fleet_reuses(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    code = main(["collect", "--benchmark", "metaworld", "--tasks", "reach", "--episodes", "1",
                 "--max-steps", "150", "--cache", str(tmp_path)])  # fmt: skip
    out = capsys.readouterr().out
    path = demo_path(demo_dir(tmp_path, False, 0), "reach-v3")
    stamp = path.stat().st_mtime_ns
    MetaWorldFleet(robots=1, tasks="reach", episodes=1, max_steps=150, workers=1).prepare(tmp_path, 0)
    assert code == 0
    assert "reach-v3 seed 0: 1 episodes (+1), expert success 1.00" in out
    assert path.stat().st_mtime_ns == stamp  # prepare found the demonstrations and collected nothing


def test_unknown_metaworld_task_is_a_clear_error(tmp_path: Path) -> None:
    with pytest.raises(SystemExit, match="reach"):
        main(
            [
                "collect",
                "--benchmark",
                "metaworld",
                "--tasks",
                "reachh",
                "--episodes",
                "1",
                "--out",
                str(tmp_path),
            ]
        )


def test_action_noise_is_refused_where_it_means_nothing(tmp_path: Path) -> None:
    base = ["collect", "--tasks", "reach", "--episodes", "1", "--out", str(tmp_path)]
    with pytest.raises(SystemExit, match="only for --benchmark tools"):
        main([*base, "--benchmark", "metaworld", "--action-noise", "0.3"])
    assert not any(tmp_path.iterdir())  # refused before anything ran
