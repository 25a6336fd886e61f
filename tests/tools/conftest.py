"""Shared fixtures of the FLEET-TOOLS tests (skipped cleanly without the tools extra)."""

from __future__ import annotations

import pytest

pytest.importorskip("pydrake", reason="needs the tools extra: pip install -e '.[tools]'")
pytest.importorskip("pybullet_data", reason="needs the tools extra: pip install -e '.[tools]'")
pytest.importorskip("gymnasium", reason="needs the tools extra: pip install -e '.[tools]'")


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    """Skip the slow expert-success measurements unless the run selects them (``-m slow``)."""
    if "slow" in (config.getoption("markexpr", default="") or ""):
        return
    skip = pytest.mark.skip(reason="slow expert-success measurement: select with -m slow")
    for item in items:
        if "slow" in item.keywords and "tools" in str(item.fspath):
            item.add_marker(skip)
