"""Drake stays out of ``import fleetmerge``; without it the subpackage says how to install it."""

from __future__ import annotations

import subprocess
import sys

import pytest

pytestmark = pytest.mark.tools

_PROBE = """
import sys
sys.modules["pydrake"] = None  # behave as if Drake were not installed
import fleetmerge, fleetmerge.envs
assert not any(m.startswith("pydrake") for m, v in sys.modules.items() if v is not None)
try:
    import fleetmerge.envs.tools
except ImportError as err:
    print(err)
"""


def test_missing_drake_gives_an_actionable_import_error() -> None:
    out = subprocess.run([sys.executable, "-c", _PROBE], capture_output=True, text=True, check=True)
    assert "pip install -e '.[tools]'" in out.stdout
