"""Plots of a run, each a small function reading the run's summary or metrics and writing a PNG."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
from matplotlib.ticker import MaxNLocator

from fleetmerge.eval.order import label, ordered, path_label
from fleetmerge.policies.policy import write_atomic

STYLES = ("-", "--", ":", "-.")
"""Line styles in turn, so that methods with identical curves (FedAvg and the aligning merges from a
shared start) are still told apart."""

KIND_COLOURS = {"reference": "tab:gray", "one-shot": "tab:orange", "iterative": "tab:blue"}


def _kind(method: str) -> str:
    if method in ("local", "joint"):
        return "reference"
    return "one-shot" if method.startswith("oneshot_") else "iterative"


def plot_scores(summary: Mapping[str, Any], path: Path) -> Path:
    """Bar chart: mean score per method (error bar = std over seeds, value written on top), and per
    task. A score of 0 still shows: a marker on the axis and its value."""
    methods = summary["methods"]
    names = ordered(methods)
    tasks = sorted(next(iter(methods.values()))["per_task"])
    fig, axes = plt.subplots(1, 2, figsize=(14, 4.6), gridspec_kw={"width_ratios": [1, 2]})
    means = [methods[m]["score_mean"] for m in names]
    stds = [methods[m]["score_std"] for m in names]
    colours = [KIND_COLOURS[_kind(m)] for m in names]
    xs = range(len(names))
    axes[0].bar(xs, means, yerr=stds, color=colours, capsize=3)
    axes[0].scatter(xs, means, color=colours, marker="_", s=200, zorder=3)  # a zero bar stays visible
    for x, mean, std in zip(xs, means, stds, strict=True):
        axes[0].annotate(f"{mean:.2f}", (x, mean + std), textcoords="offset points", xytext=(0, 3),
                         ha="center", fontsize=7)  # fmt: skip
    axes[0].set_xticks(list(xs), [label(m) for m in names], rotation=45, ha="right")
    axes[0].set_ylabel("score (mean over tasks)")
    axes[0].set_ylim(-0.02, 1.1)
    handles = [plt.Rectangle((0, 0), 1, 1, color=c) for c in KIND_COLOURS.values()]
    axes[0].legend(handles, ["reference", "merged once", "merged every round"], fontsize=7, loc="upper left")
    width = 0.8 / max(len(names), 1)
    for i, m in enumerate(names):
        bars = [j + i * width for j in range(len(tasks))]
        values = [methods[m]["per_task"][t] for t in tasks]
        drawn = axes[1].bar(bars, values, width=width, label=label(m))
        axes[1].scatter(bars, values, color=drawn.patches[0].get_facecolor(), marker="_", s=30, zorder=3)
    axes[1].set_xticks([j + 0.4 - width / 2 for j in range(len(tasks))], tasks, rotation=45, ha="right")
    axes[1].set_ylim(-0.02, 1.05)
    axes[1].legend(fontsize=7, ncol=1, loc="upper left", bbox_to_anchor=(1.01, 1.0))  # outside the bars
    axes[1].set_title("per task")
    fig.suptitle(f"{summary['benchmark']} ({summary['preset']}), seeds {summary['seeds']}")
    return _save(fig, path)


def plot_rounds(metrics: Sequence[Mapping[str, Any]], path: Path) -> Path:
    """Per iterative method, over the rounds (mean over seeds): the robots' training loss at every
    round, and the global policy's score at the rounds where it was scored (one point when a run
    scores only its final policy, so the loss panel carries the curve for every preset)."""
    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    series: dict[str, dict[str, dict[int, list[float]]]] = {"train/loss": {}, "eval/score_mean": {}}
    for row in metrics:
        for key, by_method in series.items():
            if key in row:
                by_method.setdefault(row["method"], {}).setdefault(int(row["round"]) + 1, []).append(row[key])
    for ax, by_method in zip(axes, series.values(), strict=True):
        for i, (method, points) in enumerate(by_method.items()):
            rounds = sorted(points)
            values = [sum(points[r]) / len(points[r]) for r in rounds]
            ax.plot(
                rounds,
                values,
                marker="os^"[i % 3] if len(rounds) < 30 else None,
                label=label(method),
                linestyle=STYLES[i % len(STYLES)],
                markersize=8 - 2 * (i % 3),
            )  # identical ones show
        ax.set_xlabel("round")
        ax.xaxis.set_major_locator(MaxNLocator(integer=True))
        if by_method:
            ax.legend(fontsize=7)
    last = max((r for by_method in series.values() for pts in by_method.values() for r in pts), default=1)
    for ax in axes:  # both panels over every round, a single scored round included
        ax.set_xlim(0.5, last + 0.5)
    axes[0].set_ylabel("robots' training loss (mean over the round)")
    axes[0].set_title("local training, every round")
    axes[1].set_ylabel("score of the global policy")
    axes[1].set_ylim(-0.02, 1.05)
    axes[1].set_title("global policy, rounds where it was scored")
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
            label=f"{path_label(name)} (barrier {curve['barrier']:.3g})",
        )
    axes[0].set_title("loss on the way from one policy to another")
    axes[1].set_title("score on the way from one policy to another")
    for ax in axes:
        ax.set_xlabel("λ (0: the first policy, 1: the second)")
        if ax.get_lines():
            ax.legend(fontsize=7)
    return _save(fig, path)


def _save(fig: Any, path: Path) -> Path:
    """``fig`` as a PNG at ``path``, written atomically (a hard-linked copy of the run keeps its own)."""
    fig.tight_layout()
    write_atomic(path, lambda tmp: fig.savefig(tmp, dpi=110, format="png"))
    plt.close(fig)
    return path


def plot_frontier(runs: Sequence[tuple[str, Mapping[str, Any]]], path: Path) -> Path:
    """Score against bytes sent (log scale), one panel per run: every method a point with its std
    over seeds, and joint training's bytes (the pooled data) as a vertical line: the choice a fleet
    operator makes between bytes and skill."""
    fig, axes = plt.subplots(1, len(runs), figsize=(6.5 * len(runs), 4.6), squeeze=False)
    for ax, (name, summary) in zip(axes[0], runs, strict=True):
        methods = summary["methods"]
        for i, m in enumerate(ordered(methods)):
            if m in ("local", "joint") or not methods[m]["comm_bytes"]:
                continue
            result = methods[m]
            ax.errorbar(result["comm_bytes"], result["score_mean"], yerr=result["score_std"], fmt="o",
                        capsize=3, label=label(m), color=f"C{i % 10}")  # fmt: skip
        for ref, style in (("joint", "--"), ("local", ":")):
            if ref in methods:
                ax.axhline(methods[ref]["score_mean"], color="gray", linestyle=style, linewidth=1)
                ax.annotate(ref, (0.01, methods[ref]["score_mean"]), xycoords=("axes fraction", "data"),
                            fontsize=7, va="bottom")  # fmt: skip
        if "joint" in methods and methods["joint"]["comm_bytes"]:
            ax.axvline(methods["joint"]["comm_bytes"], color="gray", linewidth=1)
            ax.annotate("pooled data", (methods["joint"]["comm_bytes"], 0.02), fontsize=7, rotation=90)
        ax.set_xscale("log")
        ax.set_xlabel("bytes sent (all robots, up and down)")
        ax.set_ylabel("score (mean over tasks)")
        ax.set_ylim(-0.02, 1.05)
        ax.set_title(name, fontsize=9)
        ax.legend(fontsize=6, loc="lower right")
    return _save(fig, path)
