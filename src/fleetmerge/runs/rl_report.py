"""What an RL run adds to the fleet report: returns beside the scores, and the training curves.

``returns.md`` (append it to a results page: ``fleetmerge results RUN --append RUN/returns.md``) holds
each method's mean return per task and over tasks (mean ± std over seeds); ``plots/returns.png`` the
global policy's evaluation return and the robots' training return over rounds, and for tasks with a
success signal the robots' training success rate. Both are written from ``summary.json`` and
``metrics.jsonl`` data, never typed.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from fleetmerge.eval.order import ordered
from fleetmerge.eval.report import markdown_table
from fleetmerge.policies.policy import write_atomic, write_text_atomic


def returns_markdown(summary: Mapping[str, Any], title: str) -> str:
    """A Markdown section: return per task and mean, per method (mean ± std over seeds)."""
    methods = summary["methods"]
    names = ordered(methods)
    tasks = sorted(methods[names[0]]["per_task_return"])
    rows = [
        [
            t,
            *(
                f"{methods[m]['per_task_return'][t]:.1f} ± {methods[m]['per_task_return_std'][t]:.1f}"
                for m in names
            ),
        ]
        for t in tasks
    ]
    rows.append(
        ["**mean**", *(f"{methods[m]['return_mean']:.1f} ± {methods[m]['return_std']:.1f}" for m in names)]
    )
    lines = [
        f"### {title}",
        "",
        "Mean return of the evaluation episodes behind the scores above (unscaled reward, greedy "
        f"actions), mean ± std over seeds {summary['seeds']}:",
        "",
        markdown_table(["task", *names], rows),
        "",
    ]
    return "\n".join(lines)


def _curve(metrics: Sequence[Mapping[str, Any]], key: str) -> dict[str, tuple[list[int], list[float]]]:
    """Per method: rounds and the mean over seeds (and robots, for per-robot dicts) of ``key``."""
    points: dict[str, dict[int, list[float]]] = {}
    for row in metrics:
        value = row.get(key)
        if value is None:
            continue
        values = list(value.values()) if isinstance(value, dict) else [value]
        if values:
            points.setdefault(row["method"], {}).setdefault(int(row["round"]) + 1, []).extend(values)
    return {m: (sorted(p), [float(np.mean(p[r])) for r in sorted(p)]) for m, p in points.items()}


def plot_returns(metrics: Sequence[Mapping[str, Any]], path: Path) -> Path:
    """Evaluation return of the global policy, training return (and success) of the robots, per round."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    keys = [
        ("eval/return_mean", "global policy: evaluation return"),
        ("robot/episode_return", "robots: training return"),
        ("robot/success", "robots: training success rate"),
    ]
    curves = [(title, _curve(metrics, key)) for key, title in keys]
    curves = [(title, c) for title, c in curves if c]
    fig, axes = plt.subplots(1, max(len(curves), 1), figsize=(5 * max(len(curves), 1), 3.8), squeeze=False)
    for ax, (title, curve) in zip(axes[0], curves, strict=False):
        for method, (rounds, values) in curve.items():
            ax.plot(rounds, values, marker="o", label=method)
        ax.set_title(title, fontsize=10)
        ax.set_xlabel("round")
        ax.legend(fontsize=7)
    fig.tight_layout()
    write_atomic(path, lambda tmp: fig.savefig(tmp, dpi=110, format="png"))
    plt.close(fig)
    return path


def write_rl_report(out: Path, summary: Mapping[str, Any], metrics: Sequence[Mapping[str, Any]]) -> None:
    """``out/returns.md`` and ``out/plots/returns.png``."""
    name = f"{summary['benchmark']} / {summary['preset']} — `{Path(out).name}`: returns"
    write_text_atomic(returns_markdown(summary, name), Path(out) / "returns.md")
    plot_returns(metrics, Path(out) / "plots" / "returns.png")


def regenerate_rl_report(run_dir: Path) -> None:
    """:func:`write_rl_report` from a finished run's ``summary.json`` and ``metrics.jsonl``."""
    import json

    summary = json.loads((Path(run_dir) / "summary.json").read_text())
    lines = (Path(run_dir) / "metrics.jsonl").read_text().splitlines()
    write_rl_report(Path(run_dir), summary, [json.loads(line) for line in lines])
