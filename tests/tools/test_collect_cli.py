"""``fleetmerge collect --benchmark tools``: into the cache the fleet reads, with clear errors."""

from __future__ import annotations

from pathlib import Path

import pytest

pytest.importorskip("pydrake")

from fleetmerge.benchmarks.tools import ToolsFleet, demo_dir
from fleetmerge.cli.main import main
from fleetmerge.data import read_episodes
from fleetmerge.envs.tools.demos import demo_path

pytestmark = pytest.mark.tools


def test_collect_fills_the_cache_that_a_fleet_run_reuses(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    # Execute
    code = main(["collect", "--benchmark", "tools", "--task", "wrench", "--tool-instance", "0,1",
                 "--episodes", "1", "--points", "32", "--seed", "3", "--cache", str(tmp_path)])  # fmt: skip
    out = capsys.readouterr().out
    files = [demo_path(demo_dir(tmp_path, "sampled", 32, 3), "wrench", k) for k in (0, 1)]
    stamps = [f.stat().st_mtime_ns for f in files]
    bench = ToolsFleet(robots=2, tools="0,1", episodes=1, points=16, demo_points=32, encoder="8", hidden=8)
    bench.prepare(tmp_path, seed=3)
    # Assert: two files of one episode, success printed, and the fleet's prepare collected nothing more
    assert code == 0
    assert "wrench/tool1 seed 3: 1 episodes (+1), expert success 1.00 over 1 attempts" in out
    assert "demos/min" in out
    assert [len(read_episodes(f)) for f in files] == [1, 1]
    assert [f.stat().st_mtime_ns for f in files] == stamps


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--task", "wrench", "--tool-instance", "5"], "valid tool instances: 0, 1, 2, 3, 4"),
        (["--task", "drill", "--tool-instance", "0"], "valid tasks: hammer, spatula, knife, wrench"),
        (["--task", "wrench", "--tool-instance", "one"], "comma-separated integers"),
    ],
)
def test_unknown_task_or_tool_instance_is_a_clear_error(
    tmp_path: Path, args: list[str], message: str
) -> None:
    with pytest.raises(SystemExit, match=message):
        main(["collect", "--benchmark", "tools", *args, "--episodes", "1", "--out", str(tmp_path)])
    assert not any(tmp_path.iterdir())  # nothing ran


_NO_DRAKE = """
import sys
sys.modules["pydrake"] = None  # behave as if Drake were not installed
from fleetmerge.cli.main import main
try:
    main(["collect", "--benchmark", "tools", "--task", "wrench", "--episodes", "1"])
except SystemExit as err:
    print(err)
"""


def test_collect_without_drake_names_the_install_command() -> None:
    import subprocess
    import sys

    out = subprocess.run([sys.executable, "-c", _NO_DRAKE], capture_output=True, text=True, check=True)
    assert "pip install -e '.[tools]'" in out.stdout


def test_noisy_collection_goes_to_its_own_directory_and_a_mixed_one_is_refused(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    base = ["collect", "--benchmark", "tools", "--task", "wrench", "--tool-instance", "0", "--episodes", "1",
            "--points", "32"]  # fmt: skip
    assert main([*base, "--action-noise", "0.3", "--cache", str(tmp_path)]) == 0
    assert "under action noise 0.3" in capsys.readouterr().out
    noisy = demo_path(demo_dir(tmp_path, "sampled", 32, 0, 0.3), "wrench", 0)
    assert len(read_episodes(noisy)) == 1
    assert not demo_dir(tmp_path, "sampled", 32, 0).exists()  # the clean cache is untouched
    with pytest.raises(SystemExit, match="other settings.*action_noise"):  # a clean call into the noisy file
        main([*base, "--out", str(noisy.parent)])
    with pytest.raises(SystemExit, match="action_noise >= 0"):
        main([*base, "--action-noise", "-1", "--out", str(tmp_path / "negative")])
    assert not (tmp_path / "negative").exists()  # refused before anything was written
