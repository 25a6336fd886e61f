"""The order in which tables and plots list a run's methods (shared by reports and plots)."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

ORDER = (
    "local",
    "oneshot_fedavg",
    "oneshot_git_rebasin",
    "oneshot_fleet_merge",
    "fedavg",
    "git_rebasin",
    "fleet_merge",
    "fleet_merge+finetune",
    "joint",
)
"""Reading order: each robot alone, the one-shot merges, the iterative merges, pooled data."""


def ordered(methods: Mapping[str, Any]) -> list[str]:
    """Method names in reading order (references first, then one-shot, iterative, joint)."""
    rank = {name: i for i, name in enumerate(ORDER)}
    return sorted(methods, key=lambda name: (rank.get(name, len(ORDER)), name))
