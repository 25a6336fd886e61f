"""The lines under a run's table that say how to read it, written from the run's own numbers.

A newcomer who sees three merges score alike, or every one-shot merge at zero, should not have to
find the explanation in the docs: what the score is, what ``local`` and ``joint`` are for, how
close the best merge came to joint training, and whether aligning lifted a merge above plain
averaging — or, where the run cannot show that, where it does.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

__all__ = ["reading"]

ALIGNMENT_PAGE = "docs/results/alignment.md"
"""The page that measures where alignment pays (named where a run cannot show it)."""

ALIGNERS = ("fleet_merge", "git_rebasin")
PROBE_MERGERS = ("activation_match", "regmean", "zip_merge", "fleet_merge_regmean", "regmean_sequential")
"""The mergers that read each robot's data (opt-in): they count among the merges a run compares."""
NAMES = {
    "fleet_merge": "FLEET-MERGE",
    "git_rebasin": "Git Re-Basin",
    "fedavg": "FedAvg",
    "activation_match": "activation matching",
    "regmean": "RegMean",
    "zip_merge": "the zip",
    "fleet_merge_regmean": "FLEET-MERGE + RegMean",
    "regmean_sequential": "sequential RegMean",
}


def reading(summary: Mapping[str, Any]) -> list[str]:
    """Plain sentences explaining the run's table (empty where the run has too little to say)."""
    methods: Mapping[str, Mapping[str, Any]] = summary["methods"]
    seeds = len(summary.get("seeds", [])) or 1
    score = summary.get("score") or "the benchmark's score per task (1 is best)"
    lines = [
        f"score: {score}, averaged over the fleet's tasks; ± is the std over "
        + ("the one seed (0 by construction). " if seeds == 1 else f"the {seeds} seeds. ")
        + "local: each robot's own policy on its own task; joint: one policy trained on every "
        "robot's data pooled, the level a merge aims for."
    ]
    mean = {name: float(m["score_mean"]) for name, m in methods.items()}
    iterative = [m for m in ("fedavg", *ALIGNERS) if m in mean]
    merges = [*iterative, *(m for m in PROBE_MERGERS if m in mean)]
    if merges and "joint" in mean and mean["joint"] > 0:
        best = max(merges, key=lambda m: mean[m])
        lines.append(
            f"Merging every round, the best merge ({NAMES[best]}) scores {mean[best]:.3f}: "
            f"{mean[best] / mean['joint']:.0%} of joint training's {mean['joint']:.3f}, without pooling "
            "any data."
        )
    lines += _one_shot(mean)
    lines += _shared_start(summary, methods, iterative)
    for seed, notes in summary.get("data_notes", {}).items():  # what the data checks changed
        lines += [f"Seed {seed}: {note}." for note in notes]
    return lines


def _one_shot(mean: Mapping[str, float]) -> list[str]:
    """Policies trained apart and merged once: does aligning lift the merge above averaging?"""
    if "oneshot_fedavg" not in mean:
        return []
    aligned = [m for m in (*ALIGNERS, *PROBE_MERGERS) if f"oneshot_{m}" in mean]
    if not aligned:
        return []
    best = max(aligned, key=lambda m: mean[f"oneshot_{m}"])
    lifted, plain = mean[f"oneshot_{best}"], mean["oneshot_fedavg"]
    head = (
        f"Merged once after training apart (one-shot), {NAMES[best]} scores {lifted:.3f} against "
        f"plain averaging's {plain:.3f}"
    )
    if lifted > plain:
        return [f"{head}: aligning the hidden units first lifts the merge by {lifted - plain:+.3f}."]
    return [
        f"{head}: here aligning does not lift it. Where it does (policies trained apart on other "
        f"fleets) is measured on {ALIGNMENT_PAGE}."
    ]


def _shared_start(
    summary: Mapping[str, Any], methods: Mapping[str, Mapping[str, Any]], iterative: list[str]
) -> list[str]:
    """Iterative merges from one shared start that scored alike, seed by seed."""
    if len(iterative) < 2 or summary.get("start") != "shared":
        return []
    per_seed = {tuple(methods[m].get("per_seed", [])) for m in iterative}
    if len(per_seed) != 1:
        return []
    names = ", ".join(NAMES[m] for m in iterative)
    return [
        f"{names} score alike on every seed: robots that start each round from the broadcast model "
        f"have nothing to align, so the aligning merges return the average ({ALIGNMENT_PAGE})."
    ]
