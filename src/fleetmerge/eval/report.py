"""The terminal table and the Markdown report of a run, both generated from its files."""

from __future__ import annotations

import json
import textwrap
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from fleetmerge.eval.order import ordered
from fleetmerge.eval.plots import plot_barriers, plot_rounds, plot_scores
from fleetmerge.eval.reading import reading
from fleetmerge.policies.policy import write_text_atomic


def format_bytes(n: float) -> str:
    for unit in ("B", "KB", "MB", "GB", "TB"):
        if abs(n) < 1000 or unit == "TB":
            return f"{n:.0f} {unit}" if unit == "B" else f"{n:.1f} {unit}"
        n /= 1000
    return f"{n:.1f} TB"


def table_rows(summary: Mapping[str, Any]) -> list[list[str]]:
    """One row per method: name, score mean ± std over seeds, bytes communicated, seconds."""
    rows = []
    for name in ordered(summary["methods"]):
        m = summary["methods"][name]
        done = m.get("seeds")  # a partial run's method, finished on these seeds only
        rows.append(
            [
                name if done is None else f"{name} ({len(done)} of {len(summary['seeds'])} seeds)",
                f"{m['score_mean']:.3f} ± {m['score_std']:.3f}",
                format_bytes(m["comm_bytes"]),
                f"{m['wall_s']:.1f}",
            ]
        )
    return rows


HEADER = ["method", "score (mean ± std)", "bytes sent", "wall s"]


def plain_table(header: Sequence[str], rows: Sequence[Sequence[str]]) -> str:
    """A plain-text table for the terminal: columns padded to their widest cell."""
    rows = [header, *rows]
    widths = [max(len(r[i]) for r in rows) for i in range(len(header))]
    lines = ["  ".join(cell.ljust(w) for cell, w in zip(row, widths, strict=True)) for row in rows]
    lines.insert(1, "  ".join("-" * w for w in widths))
    return "\n".join(lines)


def partial_note(summary: Mapping[str, Any]) -> list[str]:
    """What a partial run's table leaves out (nothing for a finished run)."""
    partial = summary.get("partial")
    if not partial:
        return []
    missing = "; ".join(partial["missing"]) or "nothing"
    done = partial["seeds"]
    seeds = f"seed {done[0]} has" if len(done) == 1 else f"seeds {', '.join(map(str, done))} have"
    return [
        f"PARTIAL: the run has not finished; this is what {seeds} finished. Still to run: {missing}. "
        f"To finish it, {partial['resume']}."
    ]


def format_table(summary: Mapping[str, Any], *, explained: bool = True) -> str:
    """A plain-text table of a run's methods for the terminal, and the lines that say how to read it
    (:func:`fleetmerge.eval.reading.reading`) unless ``explained`` is false."""
    table = plain_table(HEADER, table_rows(summary))
    if not explained:
        return table
    notes = [textwrap.fill(line, width=100) for line in [*partial_note(summary), *reading(summary)]]
    return "\n\n".join([table, *notes])


def markdown_table(header: Sequence[str], rows: Sequence[Sequence[str]]) -> str:
    out = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    out += ["| " + " | ".join(row) + " |" for row in rows]
    return "\n".join(out)


def per_task_table(summary: Mapping[str, Any]) -> str:
    methods = summary["methods"]
    tasks = sorted(next(iter(methods.values()))["per_task"])
    rows = [
        [t, *(f"{m['per_task'][t]:.2f}±{m['per_task_std'][t]:.2f}" for m in methods.values())] for t in tasks
    ]
    return markdown_table(["task", *methods], rows)


def barrier_table(summary: Mapping[str, Any]) -> str:
    seeds = summary.get("barriers", {})
    names = sorted({n for curves in seeds.values() for n in curves})
    rows = []
    for name in names:
        values = [curves[name]["barrier"] for curves in seeds.values() if name in curves]
        mean = sum(values) / len(values)
        rows.append([name, f"{mean:.4f}", ", ".join(f"{v:.4f}" for v in values)])
    return markdown_table(["path", "barrier (mean)", "per seed"], rows)


def has_barriers(summary: Mapping[str, Any]) -> bool:
    """Whether any seed of the run measured a barrier (a run of joint training alone has none)."""
    return any(summary.get("barriers", {}).values())


def write_report(out: Path, summary: Mapping[str, Any], metrics: Sequence[Mapping[str, Any]]) -> Path:
    """``report.md`` with the tables and ``plots/*.png`` of the run in ``out``.

    The per-round and barrier sections and plots are left out when the run has nothing for them
    (no iterative method evaluated, no barrier measured); a stale plot from an earlier report of
    the same directory is removed, so ``fleetmerge results`` does not copy it.
    """
    plots = out / "plots"
    plot_scores(summary, plots / "scores.png")
    rounds = any("eval/score_mean" in row for row in metrics)
    barriers = has_barriers(summary)
    for shown, name in ((rounds, "rounds.png"), (barriers, "barriers.png")):
        if not shown:
            (plots / name).unlink(missing_ok=True)
    if rounds:
        plot_rounds(metrics, plots / "rounds.png")
    if barriers:
        plot_barriers(summary["barriers"], plots / "barriers.png")
    lines = [
        f"# fleetmerge run: {summary['benchmark']} ({summary['preset']})",
        "",
        f"Seeds {summary['seeds']}, device {summary.get('device')}, "
        f"total {summary.get('wall_s_total', 0):.0f} s."
        + (
            f" Pooling the raw data would send {format_bytes(summary['pooling_bytes'])}; "
            f"one policy is {format_bytes(summary.get('param_bytes', 0))}."
            if "pooling_bytes" in summary
            else ""
        ),
        "",
        *(line for note in partial_note(summary) for line in (f"**{note}**", "")),
        "## Methods",
        "",
        markdown_table(HEADER, table_rows(summary)),
        "",
        "± is the population standard deviation over seeds (ddof = 0); `fleetmerge results` adds paired "
        "differences with 95 % intervals.",
        "",
        *(line for note in reading(summary) for line in (note, "")),
        "![scores](plots/scores.png)",
        "",
        "## Per task (mean ± std over seeds)",
        "",
        per_task_table(summary),
        "",
    ]
    if rounds:
        lines += ["## Score of the global policy per round", "", "![rounds](plots/rounds.png)", ""]
    if barriers:
        lines += [
            "## Barriers along linear paths",
            "",
            barrier_table(summary),
            "",
            "![barriers](plots/barriers.png)",
            "",
        ]
    path = out / "report.md"
    write_text_atomic("\n".join(lines), path)
    return path


def finished_summary(run_dir: Path) -> Path:
    """``run_dir/summary.json``; ``FileNotFoundError`` says whether the directory is missing, is not a
    run, or is a run not finished yet (and how to finish it)."""
    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        raise FileNotFoundError(
            f"{run_dir} does not exist: give the directory a fleetmerge run wrote (its --out)"
        )
    if not (run_dir / "config.json").exists():
        raise FileNotFoundError(f"{run_dir} is not a fleetmerge run directory (it has no config.json)")
    summary = run_dir / "summary.json"
    if not summary.exists():
        raise FileNotFoundError(f"{run_dir} has not finished (no summary.json yet): {resume_hint(run_dir)}")
    return summary


def resume_hint(run_dir: Path) -> str:
    """The one way every message says to finish a run."""
    return (
        f"run the command that started it again with --resume (`fleetmerge run ... --out {run_dir} --resume`)"
    )


def regenerate_report(run_dir: Path) -> Path:
    """Rewrite the report and plots of a finished run from its ``summary.json`` and ``metrics.jsonl``."""
    path = finished_summary(run_dir)
    try:
        summary, rows = json.loads(path.read_text()), read_metrics(run_dir)
    except ValueError as err:  # not JSON, or not text at all
        raise ValueError(
            f"{path} or {path.with_name('metrics.jsonl')} is damaged, not readable JSON ({err}): "
            "restore it from a copy, or run the fleet again into a new --out"
        ) from None
    methods = summary.get("methods") if isinstance(summary, dict) else None
    if not isinstance(methods, dict) or not all(
        isinstance(m, dict) and "score_mean" in m for m in methods.values()
    ):
        raise ValueError(
            f"{path} is not a summary that fleetmerge wrote (no 'methods' table with scores): restore "
            "it from a copy, or run the fleet again into a new --out"
        )
    return write_report(run_dir, summary, rows)


def read_metrics(run_dir: Path) -> list[dict[str, Any]]:
    """The rows of a run's ``metrics.jsonl`` (none when the run has no such file)."""
    path = Path(run_dir) / "metrics.jsonl"
    if not path.exists():
        return []
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]
