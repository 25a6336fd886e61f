"""The README's example runs as written."""

from __future__ import annotations

import runpy
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def test_quickstart_runs(capsys: pytest.CaptureFixture[str]) -> None:
    runpy.run_path(str(ROOT / "examples" / "quickstart.py"), run_name="__main__")
    assert "torch.Size([1, 4, 2])" in capsys.readouterr().out


def test_readme_shows_the_quickstart_code() -> None:
    readme = (ROOT / "README.md").read_text()
    for line in (ROOT / "examples" / "quickstart.py").read_text().splitlines():
        if line.startswith(("policies =", "spec =", "merged =", "baseline =")):
            assert line.split("#")[0].strip() in readme
