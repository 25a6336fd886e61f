"""Expert success per task over many episodes (slow: about 1–2 minutes per task on one core)."""

from __future__ import annotations

import pytest

pytest.importorskip("pydrake")

from fleetmerge.envs.tools import TASKS
from fleetmerge.envs.tools.measure import expert_success

pytestmark = [pytest.mark.tools, pytest.mark.slow]


@pytest.mark.parametrize("task", list(TASKS))
def test_expert_reaches_80_percent_over_50_episodes(task: str) -> None:
    report = expert_success(task, episodes=50, seed0=500)
    assert report.episodes == 50
    assert report.success_rate >= 0.8, report.failures
    assert all(n == 10 for _, n in report.per_instance.values())  # every tool instance used
