"""``fleetmerge.merge``'s names are its functions, whichever of its modules was imported first."""

from __future__ import annotations

import subprocess
import sys

import pytest


@pytest.mark.parametrize("module", ["sinkhorn", "fleet_merge", "barrier"])
def test_a_function_named_as_its_module_stays_the_function_after_that_module_is_imported(module: str) -> None:
    code = (
        f"import fleetmerge.merge.{module}, fleetmerge.merge.alignment\n"
        "from fleetmerge.merge import barrier, fleet_merge, sinkhorn\n"
        "import fleetmerge.merge as m\n"
        "assert all(callable(f) and not isinstance(f, type(m)) for f in (barrier, fleet_merge, sinkhorn))\n"
        "assert m.MERGERS['fleet_merge'] is fleet_merge\n"
    )
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr[-2000:]
