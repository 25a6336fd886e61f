"""Plots of a run, each a small function reading the run's summary or metrics and writing a PNG."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt

from fleetmerge.eval.order import ordered
from fleetmerge.policies.policy import write_atomic


def plot_scores(summary: Mapping[str, Any], path: Path) -> Path:
    """Bar chart: mean score per method (error bar = std over seeds), and per task."""
    methods = summary["methods"]
    names = ordered(methods)
    tasks = sorted(next(iter(methods.values()))["per_task"])
    fig, axes = plt.subplots(1, 2, figsize=(14, 4.2), gridspec_kw={"width_ratios": [1, 2]})
    means = [methods[m]["score_mean"] for m in names]
    stds = [methods[m]["score_std"] for m in names]
    axes[0].bar(range(len(names)), means, yerr=stds, color="tab:blue", capsize=3)
    axes[0].set_xticks(range(len(names)), names, rotation=45, ha="right")
    axes[0].set_ylabel("score (mean over tasks)")
    axes[0].set_ylim(0, 1.05)
    width = 0.8 / max(len(names), 1)
    for i, m in enumerate(names):
        xs = [j + i * width for j in range(len(tasks))]
        axes[1].bar(xs, [methods[m]["per_task"][t] for t in tasks], width=width, label=m)
    axes[1].set_xticks([j + 0.4 - width / 2 for j in range(len(tasks))], tasks, rotation=45, ha="right")
    axes[1].set_ylim(0, 1.05)
    axes[1].legend(fontsize=7, ncol=1, loc="upper left", bbox_to_anchor=(1.01, 1.0))  # outside the bars
    axes[1].set_title("per task")
    fig.suptitle(f"{summary['benchmark']} ({summary['preset']}), seeds {summary['seeds']}")
    return _save(fig, path)


def plot_rounds(metrics: Sequence[Mapping[str, Any]], path: Path) -> Path:
    """Score of the global policy over rounds, per iterative method (mean over seeds)."""
    fig, ax = plt.subplots(figsize=(6, 4))
    by_method: dict[str, dict[int, list[float]]] = {}
    for row in metrics:
        if "eval/score_mean" in row:
            by_method.setdefault(row["method"], {}).setdefault(int(row["round"]) + 1, []).append(
                row["eval/score_mean"]
            )
    for method, points in by_method.items():
        rounds = sorted(points)
        ax.plot(rounds, [sum(points[r]) / len(points[r]) for r in rounds], marker="o", label=method)
    ax.set_xlabel("round")
    ax.set_ylabel("score of the global policy")
    ax.set_ylim(0, 1.05)
    if by_method:
        ax.legend()
    return _save(fig, path)


def plot_barriers(barriers: Mapping[str, Any], path: Path) -> Path:
    """Loss and score along the linear paths of the first seed."""
    curves: Mapping[str, Any] = next(iter(barriers.values()), {})
    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    for name, curve in curves.items():
        ax = axes[0] if name.startswith("loss/") else axes[1]
        ax.plot(
            curve["lams"],
            curve["values"],
            marker=".",
            label=f"{name.split('/', 1)[1]} ({curve['barrier']:.3g})",
        )
    axes[0].set_title("loss along the linear path (barrier)")
    axes[1].set_title("score along the linear path (barrier)")
    for ax in axes:
        ax.set_xlabel("λ")
        if ax.get_lines():
            ax.legend(fontsize=7)
    return _save(fig, path)


def _save(fig: Any, path: Path) -> Path:
    """``fig`` as a PNG at ``path``, written atomically (a hard-linked copy of the run keeps its own)."""
    fig.tight_layout()
    write_atomic(path, lambda tmp: fig.savefig(tmp, dpi=110, format="png"))
    plt.close(fig)
    return path
