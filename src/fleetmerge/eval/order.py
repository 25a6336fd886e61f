"""The order in which tables and plots list a run's methods (shared by reports and plots)."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

ORDER = (
    "local",
    "oneshot_fedavg",
    "oneshot_git_rebasin",
    "oneshot_fleet_merge",
    "oneshot_activation_match",
    "oneshot_regmean",
    "oneshot_fleet_merge_regmean",
    "oneshot_zip_merge",
    "oneshot_regmean_sequential",
    "fedavg",
    "git_rebasin",
    "fleet_merge",
    "fleet_merge+finetune",
    "activation_match",
    "regmean",
    "zip_merge",
    "joint",
)
"""Reading order: each robot alone, the one-shot merges, the iterative merges, pooled data."""


def ordered(methods: Mapping[str, Any]) -> list[str]:
    """Method names in reading order (references first, then one-shot, iterative, joint)."""
    rank = {name: i for i, name in enumerate(ORDER)}

    def key(name: str) -> tuple[float, str]:
        base = name.split("+")[0]  # oneshot_regmean+fedavg3 follows oneshot_regmean
        return (rank.get(name, rank.get(base, len(ORDER)) + 0.5), name)

    return sorted(methods, key=key)


LABELS = {
    "local": "local (each robot alone)",
    "oneshot_fedavg": "FedAvg, one-shot",
    "oneshot_git_rebasin": "Git Re-Basin, one-shot",
    "oneshot_fleet_merge": "FLEET-MERGE, one-shot",
    "oneshot_activation_match": "activation matching, one-shot",
    "oneshot_regmean": "RegMean, one-shot",
    "oneshot_fleet_merge_regmean": "FLEET-MERGE + RegMean, one-shot",
    "oneshot_zip_merge": "partial zip, one-shot",
    "oneshot_regmean_sequential": "sequential RegMean, one-shot",
    "fedavg": "FedAvg",
    "git_rebasin": "Git Re-Basin",
    "fleet_merge": "FLEET-MERGE",
    "fleet_merge+finetune": "FLEET-MERGE + fine-tuning",
    "activation_match": "activation matching",
    "regmean": "RegMean",
    "zip_merge": "zip",
    "joint": "joint (pooled data)",
}
"""The plain names plots give the methods (tables keep the names the command line takes)."""


def label(method: str) -> str:
    """The plain name of ``method`` (itself when it has none)."""
    return LABELS.get(method, method)


def path_label(name: str) -> str:
    """A barrier path's plain name: ``loss/local0-local1/aligned`` -> ``robot 0 to robot 1, aligned``."""
    path = name.split("/", 1)[-1]
    ends, _, variant = path.partition("/")
    a, _, b = ends.partition("-")
    words = [label(end) if not end.startswith("local") else f"robot {end[5:]}" for end in (a, b)]
    return f"{words[0]} to {words[1]}" + (f", {variant}" if variant else "")
