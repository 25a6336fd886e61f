"""``docs/results`` pages generated from finished run directories (never typed by hand)."""

from __future__ import annotations

import json
import shutil
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from fleetmerge.eval.paired import (
    STD_NOTE,
    alignment_cost,
    cost_table,
    identical_groups,
    identical_weights,
    paired_table,
    plain_words,
    same_fleet,
    signed,
)
from fleetmerge.eval.report import (
    HEADER,
    barrier_table,
    finished_summary,
    has_barriers,
    markdown_table,
    partial_note,
    per_task_table,
    table_rows,
)
from fleetmerge.fleet.config import FleetConfig
from fleetmerge.policies.policy import write_text_atomic

PAPER = "Wang et al., *Robot Fleet Learning via Policy Merging*, ICLR 2024"
PAPER_FIGURES: dict[str, tuple[str, list[tuple[str, str, tuple[str, ...]]]]] = {
    "tools": (
        "FLEET-TOOLS wrench success rates, as quoted in SPEC §4 from the paper's discussion",
        [
            ("FLEET-MERGE", "0.65", ("fleet_merge", "oneshot_fleet_merge")),
            (
                "best baseline",
                "0.44",
                ("local", "fedavg", "git_rebasin", "oneshot_fedavg", "oneshot_git_rebasin"),
            ),
            ("joint training", "≈0.82", ("joint",)),
        ],
    ),
}
"""Per benchmark: the paper's figures (label, the paper's number, our methods it is compared with).
They are the paper's numbers, printed as such beside ours; nothing here is one of our results."""
PAPER_TASKS: dict[str, str] = {"tools": "wrench/"}
"""Per benchmark: the task prefix the paper's figures are for; a run with other tasks gets no table."""


def paper_comparison(summary: dict[str, Any]) -> list[str]:
    """Markdown lines setting the paper's figures beside this run's (empty for other benchmarks)."""
    if summary["benchmark"] not in PAPER_FIGURES:
        return []
    what, rows = PAPER_FIGURES[summary["benchmark"]]
    methods = summary["methods"]
    prefix = PAPER_TASKS.get(summary["benchmark"], "")
    tasks = {t for m in methods.values() for t in m.get("per_task", {})}
    if any(not t.startswith(prefix) for t in tasks):
        return [
            f"The paper's figures ({what}) are for `{prefix.rstrip('/')}` alone; this run has other "
            "tasks, so they are not set beside it.",
            "",
        ]
    table = []
    for label, paper, ours in rows:
        present = [m for m in ours if m in methods]
        best = max(present, key=lambda m: methods[m]["score_mean"], default=None)
        if best is None:
            table.append([label, paper, "—"])
            continue
        m = methods[best]
        others = ", ".join(f"{n} {methods[n]['score_mean']:.2f}" for n in present if n != best)
        table.append(
            [
                label,
                paper,
                f"{m['score_mean']:.2f} ± {m['score_std']:.2f} ({best})" + (f"; {others}" if others else ""),
            ]
        )
    return [
        f"Next to the paper's figures ({PAPER}; {what}). The paper column holds the paper's numbers; "
        "this run's column is its mean over tasks and seeds, for the best of the methods named:",
        "",
        markdown_table(["", "paper", "this run"], table),
        "",
    ]


def _load(run_dir: Path) -> tuple[dict[str, Any], dict[str, Any]]:
    summary_path = finished_summary(run_dir)
    return json.loads(summary_path.read_text()), json.loads((run_dir / "config.json").read_text())


def _align_variants(c: dict[str, Any]) -> list[str]:
    """Labels of FLEET-MERGE settings that differ from the paper's (older runs recorded neither)."""
    labels = []
    if c.get("align", {}).get("init", "identity") != "identity":
        labels.append(f"align init {c['align']['init']}")
    if not c.get("align_on_robot", True):
        labels.append("align data-free")
    align = c.get("align", {})
    for key, label in (("guard", "guard off"), ("hard", "soft merge"), ("skip_matched", "no align skip")):
        if align.get(key, True) is False:
            labels.append(label)
    if c.get("round_anchor", "broadcast") != "broadcast":
        labels.append(f"round anchor {c['round_anchor']}")
    if align.get("match_margin", 0.0):  # the probe mergers' margin (older runs: none)
        labels.append(f"match margin {align['match_margin']:g}")
    return labels


def _settings(config: dict[str, Any]) -> str:
    c = config["config"]
    keys = ("robots", "rounds", "local_steps", "fraction", "oneshot_steps", "joint_steps", "finetune_steps")
    parts = [f"{k}={c[k]}" for k in keys if k in c]
    if c.get("start", "shared") != "shared":  # older runs did not record it: they started shared
        parts.append(f"start={c['start']}")
    align = f"align steps={c['align']['steps']}"
    if "round_align_steps" in c:  # older runs did not record it
        align += f" (per round {c['round_align_steps']})"
    parts.append(f"{align} init_diag={c['align']['init_diag']}")
    parts += _align_variants(c)
    if "train" in c:
        train = c["train"]
        optimizer = train.get("optimizer", "adamw")
        parts.append(f"training {optimizer} lr={train['lr']} batch={train['batch_size']}")
    if (c.get("server") or {}).get("name", "none") != "none":  # older runs have no "server"
        resolved = FleetConfig.from_json(c)
        rounds = resolved.round_train
        parts.append(
            f"server {resolved.server.name} lr={resolved.server.lr}"
            f"{'' if resolved.server.schedule == 'constant' else ' ' + resolved.server.schedule}"
            f"{''.join(f', from round {r} lr={lr}' for r, lr in resolved.server.lr_after)}, "
            f"robots in rounds {rounds.optimizer} {rounds.lr}"
        )
    if c.get("options"):
        parts.append(f"options={c['options']}")
    return ", ".join(parts)


SOLVED = 0.5
"""The success a task needs to count as solved in :func:`solved_table` (the MT50 target's 0.5)."""
SUCCESS_BENCHMARKS = ("metaworld", "tools")
"""Benchmarks whose per-task scores are success rates (digits' are accuracies, linear's costs)."""


def solved_table(run_dir: Path, summary: dict[str, Any], threshold: float = SOLVED) -> list[str]:
    """Lines counting, per method, the tasks at success >= ``threshold``: on the mean over seeds and
    on each seed (read from the run's per-seed records). Only for benchmarks scored by success
    rates (Meta-World, FLEET-TOOLS) and runs of 10 tasks or more."""
    methods = summary["methods"]
    tasks = max((len(m.get("per_task", {})) for m in methods.values()), default=0)
    if tasks < 10 or summary.get("benchmark") not in SUCCESS_BENCHMARKS:
        return []
    rows = []
    for method, result in methods.items():
        per_seed = []
        for seed in summary["seeds"]:
            record = Path(run_dir) / "state" / f"seed_{seed}" / method / "result.json"
            scores = json.loads(record.read_text())["per_task"] if record.exists() else None
            per_seed.append("–" if scores is None else str(sum(v >= threshold for v in scores.values())))
        on_mean = sum(v >= threshold for v in result["per_task"].values())
        rows.append([method, f"{on_mean} / {tasks}", ", ".join(per_seed)])
    header = ["method", f"tasks at >= {threshold} (mean over seeds)", f"per seed {summary['seeds']}"]
    return [f"Tasks solved (success >= {threshold}):", "", markdown_table(header, rows), ""]


OVERVIEW_METHODS = ("local", "fedavg", "git_rebasin", "fleet_merge", "fleet_merge+finetune", "joint")
"""The methods an overview of several runs sets side by side (each robot alone, the mergers, the merge
fine-tuned on each robot, the upper bound); a column only when some run on the page has it."""


def _paired_gain(result: dict[str, Any], base: dict[str, Any]) -> str:
    """``result − base`` seed by seed (both lists follow the run's seeds): mean ± std of the gains."""
    gains = np.subtract(result["per_seed"], base["per_seed"])
    return f"{signed(float(gains.mean()))} ± {gains.std():.3f}"


def _fedavg_for(
    runs: Sequence[tuple[str, dict[str, Any], dict[str, Any]]], config: dict[str, Any]
) -> tuple[str, dict[str, Any]] | None:
    """A run on the page whose FedAvg is ``config``'s (the same :data:`FEDAVG_KEYS`), and that FedAvg."""
    for name, summary, other in runs:
        fedavg = summary["methods"].get("fedavg", {})
        if "per_seed" in fedavg and same_fleet(config, other):
            return name, fedavg
    return None


def overview(runs: Sequence[tuple[str, dict[str, Any], dict[str, Any]]]) -> tuple[list[str], list[list[str]]]:
    """Header and rows of one table over several runs: a row per run with its budget (rounds ×
    local steps, fraction, start), each merger's and joint training's score, and FLEET-MERGE's gain
    over FedAvg paired by seed. A run without FedAvg (a FLEET-MERGE variant) is paired with the
    FedAvg of a run on the page with the same fleet, budget and seeds, which the cell names. No rows
    for fewer than two runs, or when no run has one of the methods."""
    present = [m for m in OVERVIEW_METHODS if any(m in summary["methods"] for _, summary, _ in runs)]
    header = ["run", "seeds", "rounds × local steps", "fraction", "start", *present, "fleet_merge − fedavg"]
    if len(runs) < 2 or not present:
        return header, []
    rows = []
    for name, summary, config in runs:
        c, methods = config["config"], summary["methods"]
        budget = [
            f"{c.get('rounds', '?')} × {c.get('local_steps', '?')}",
            str(c.get("fraction", "?")),
            c.get("start", "shared"),  # older runs did not record it: they started shared
        ]
        budget[-1] = ", ".join([budget[-1], *_align_variants(c)])
        scores = [
            f"{methods[m]['score_mean']:.3f} ± {methods[m]['score_std']:.3f}" if m in methods else "–"
            for m in present
        ]
        gain = "–"
        if "per_seed" in methods.get("fleet_merge", {}):
            if "per_seed" in methods.get("fedavg", {}):
                gain = _paired_gain(methods["fleet_merge"], methods["fedavg"])
            elif (sibling := _fedavg_for(runs, config)) is not None:
                gain = f"{_paired_gain(methods['fleet_merge'], sibling[1])} (FedAvg of `{sibling[0]}`)"
        rows.append([name, str(len(summary["seeds"])), *budget, *scores, gain])
    return header, rows


def overview_table(runs: Sequence[tuple[str, dict[str, Any], dict[str, Any]]]) -> list[str]:
    """The Markdown lines of :func:`overview` (empty when it has no rows)."""
    header, rows = overview(runs)
    if not rows:
        return []
    return [
        "All runs on this page (score: mean ± std over seeds; the last column is FLEET-MERGE's score "
        "minus FedAvg's, seed by seed, mean ± std):",
        "",
        markdown_table(header, [[f"`{row[0]}`", *row[1:]] for row in rows]),
        "",
    ]


def _combined_from(config: dict[str, Any]) -> list[str]:
    """A line naming the runs a ``fleetmerge combine`` run was made of (none for any other run)."""
    sources = config.get("combined_from")
    if not sources:
        return []
    parts = [
        f"`{Path(s['run']).name}` (seeds {s['seeds']}, {s.get('device')}, "
        f"fleetmerge {s.get('versions', {}).get('fleetmerge', '?')}, {s.get('wall_s_total') or 0:.0f} s)"
        for s in sources
    ]
    return [f"Combined (`fleetmerge combine`) from {', '.join(parts)}.", ""]


def load_runs(run_dirs: Sequence[Path]) -> list[tuple[str, dict[str, Any], dict[str, Any]]]:
    """``(name, summary, config)`` of each finished run directory."""
    return [(Path(run_dir).name, *_load(Path(run_dir))) for run_dir in run_dirs]


def page_header(title: str, command: str) -> list[str]:
    """The first lines of every generated page: its title and the command that wrote it."""
    return [f"# {title}", "", f"Generated by `{command}` from the run directories below.", ""]


def write_results(
    run_dirs: Sequence[Path],
    out: Path,
    title: str,
    command: str,
    append: Sequence[Path] = (),
    runs: Sequence[tuple[str, dict[str, Any], dict[str, Any]]] | None = None,
) -> Path:
    """Write ``out`` (Markdown) from the runs, copying their plots next to it; then ``append``'s
    Markdown files verbatim (e.g. the scene pictures a benchmark script wrote). ``runs``: the
    directories' :func:`load_runs`, when the caller has already read them."""
    images = out.parent / out.stem
    images.mkdir(parents=True, exist_ok=True)
    lines = page_header(title, command)
    runs = load_runs(run_dirs) if runs is None else runs
    costs = [alignment_cost(Path(d), summary) for d, (_, summary, _) in zip(run_dirs, runs, strict=True)]
    identical = identical_groups(run_dirs, runs)
    lines += [*plain_words(runs, costs, identical), STD_NOTE, "", *overview_table(runs)]
    lines += [*paired_table(runs), *cost_table(runs, costs), *identical_weights(identical)]
    for run_dir, (name, summary, config) in zip(run_dirs, runs, strict=True):
        lines += [
            f"## {summary['benchmark']} / {summary['preset']} — `{name}`",
            "",
            f"Seeds {summary['seeds']}; {_settings(config)}; device {summary.get('device')}; "
            f"fleetmerge {config['versions']['fleetmerge']}, torch {config['versions']['torch']}; "
            f"total {summary.get('wall_s_total', 0):.0f} s.",
            "",
            *_combined_from(config),
            *(line for note in partial_note(summary) for line in (f"**{note}**", "")),
            markdown_table(HEADER, table_rows(summary)),
            "",
            *paper_comparison(summary),
            "Per task (mean ± std over seeds):",
            "",
            per_task_table(summary),
            "",
            *solved_table(Path(run_dir), summary),
        ]
        if has_barriers(summary):
            lines += ["Barriers along linear paths:", "", barrier_table(summary), ""]
        for plot in sorted((Path(run_dir) / "plots").glob("*.png")):
            target = images / f"{name}-{plot.name}"
            shutil.copyfile(plot, target)
            lines += [f"![{plot.stem}]({images.name}/{target.name})", ""]
    for extra in append:
        lines += [Path(extra).read_text().rstrip(), ""]
    write_text_atomic("\n".join(lines), out)
    return out
