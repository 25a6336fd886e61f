"""The README's example runs as written."""

from __future__ import annotations

import runpy
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def test_quickstart_runs(capsys: pytest.CaptureFixture[str]) -> None:
    runpy.run_path(str(ROOT / "examples" / "quickstart.py"), run_name="__main__")
    assert "actions for 4 steps: (1, 4, 2)" in capsys.readouterr().out


def test_readme_shows_the_quickstart_code() -> None:
    readme = (ROOT / "README.md").read_text()
    for line in (ROOT / "examples" / "quickstart.py").read_text().splitlines():
        if line.startswith(("policies =", "spec =", "merged =", "baseline =")):
            assert line.split("#")[0].strip() in readme


def test_every_fleetmerge_run_line_of_the_readme_parses_to_a_configuration(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import shlex

    from fleetmerge.cli.main import build_parser, config_from_args
    from robomimic_files import robomimic_file

    text = (ROOT / "README.md").read_text().replace("\\\n", " ")
    lines = [line.split("#")[0] for line in text.splitlines() if line.startswith("fleetmerge run")]
    assert len(lines) >= 5
    monkeypatch.chdir(tmp_path)  # the README's own demonstrations (--data demos/): two robots' files
    (tmp_path / "demos").mkdir()
    for robot in range(2):
        robomimic_file(tmp_path / "demos" / f"robot_{robot}.hdf5", robot)
    for line in lines:
        args = build_parser().parse_args(shlex.split(line)[1:])
        if not args.resume:
            config_from_args(args)  # raises SystemExit on a bad combination
