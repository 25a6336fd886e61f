"""A fresh clone, the README's first command at the smoke preset, and what it must leave behind
(scripts/newcomer.sh). Slow: it installs the project into a new virtualenv (CI's slow tier)."""

from __future__ import annotations

import shutil
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.slow
@pytest.mark.skipif(
    shutil.which("git") is None or not (ROOT / ".git").exists(), reason="needs a git checkout"
)
def test_a_fresh_clone_runs_the_readmes_first_command_and_gets_a_table_report_and_plots() -> None:
    done = subprocess.run(
        ["bash", str(ROOT / "scripts" / "newcomer.sh")], capture_output=True, text=True, timeout=1700
    )
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
    assert "newcomer check passed" in done.stdout
