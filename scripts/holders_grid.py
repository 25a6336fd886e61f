"""Issue 31: whether the direction screen's ``holders`` rule should be a default, measured on fresh
evaluation seeds (``docs/robustness-plan.md``, 'The holders rule', where the grid and the criterion
were written before any run).

    python scripts/holders_grid.py run --root /tmp/holders --fleet metaworld-pairs   # seeds 5-9
    python scripts/holders_grid.py run --root /tmp/holders --fleet digits
    python scripts/holders_grid.py page --root /tmp/holders --out docs/results/robustness-holders.md

Each fleet is the robustness grid's (``scripts/robustness.py``: five robots, robot 1 faulty, the
attacks there). ``run`` runs, under ``<root>/<fleet>``, the defaults' clean, flip and wrong-data
cells (the paired baseline) and the ``holders`` rule's cells (the defaults with ``--direction-screen
--direction-rule holders --direction-memory 0.9``) on the clean fleet and every attack, each cell an
ordinary run directory laid out as the robustness grid's; finished cells are skipped. ``page``
pairs each of the rule's cells with the defaults' (rule − defaults, 95 % t interval), gives every
cell as a share of the clean fleet with the defaults, and the plan's verdict.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent))

import robustness

FLEETS = ("metaworld-pairs", "digits")
SEEDS = (5, 6, 7, 8, 9)
"""Fresh evaluation seeds: no robustness run had used them when the rule was designed (the grids ran
0-4, the probes validation seeds 100-102)."""
HOLDERS = {"aggregate": "mean", "screen": True, "direction": True, "rule": "holders", "memory": 0.9}
"""The rule's cells: β = 0.9 as the agreement rule's, chosen on validation seed 100."""
BASELINE = ("none", "flip", "labels")
"""The defaults' cells run beside the rule's: the clean fleet and the two attacks that pass them."""


def grid(fleet: str, seeds: tuple[int, ...] = SEEDS) -> list[dict[str, Any]]:
    """The cells in the order they run: the rule's and the defaults' clean, flip and wrong-data
    cells first (what the rule buys), then the rule's other attacks (what it costs there)."""
    base: dict[str, Any] = {"fleet": fleet, "aggregate": "mean", "screen": True}
    rule = {**base, **HOLDERS}

    def cell(kind: dict[str, Any], attack: str, seed: int) -> dict[str, Any]:
        return {**kind, "attack": attack, "bad": 0 if attack == "none" else 1, "seed": seed}

    first = [cell(kind, a, s) for a in BASELINE for kind in (rule, base) for s in seeds]
    rest = [cell(rule, a, s) for a in robustness.ATTACKS if a not in BASELINE for s in seeds]
    return first + rest


def command_run(args: argparse.Namespace) -> int:
    from fleetmerge.benchmarks.registry import make_benchmark

    root = args.root / args.fleet
    cache = root / "cache"
    seeds = tuple(args.seeds)
    benchmark = make_benchmark(robustness.fleet_config(args.fleet, seeds))
    for seed in seeds:  # the clean data of every seed, once, before any process reads it
        benchmark.prepare(cache, seed)
    cells = grid(args.fleet, seeds)
    todo = [c for c in cells if not (robustness.cell_dir(root, c) / "summary.json").exists()]
    print(f"{len(todo)} of {len(cells)} cells to run, {args.jobs} at once", file=sys.stderr)
    robustness.run_cells(root, cache, todo, args.jobs)
    return 0


def read_cells(root: Path) -> dict[tuple[str, bool], dict[int, tuple[float, int]]]:
    """(attack, under the rule) -> seed -> (score, updates refused over the run's rounds)."""
    out: dict[tuple[str, bool], dict[int, tuple[float, int]]] = {}
    for _, cell, summary, rows in robustness.finished_cells(root):
        refused = sum(len(row.get("rejected", [])) for row in rows)
        score = float(summary["methods"]["fedavg"]["score_mean"])
        out.setdefault((cell["attack"], cell.get("rule") == "holders"), {})[cell["seed"]] = (score, refused)
    return out


def fleet_section(root: Path, fleet: str, seeds: list[int]) -> tuple[list[str], bool | None]:
    """A fleet's table and the plan's verdict on it (``None`` while a cell it needs has not run)."""
    import numpy as np

    from fleetmerge.eval.paired import paired_difference

    got = read_cells(root / fleet)
    title = robustness.FLEET_TITLE[fleet]
    lines = [f"## {title[0].upper()}{title[1:]}", ""]
    clean = got.get(("none", False), {})
    if sorted(clean) != seeds:
        return [
            *lines,
            f"The defaults' clean cell has {len(clean)} of {len(seeds)} seeds: nothing to compare.",
            "",
        ], None
    base = float(np.mean([clean[s][0] for s in seeds]))
    lines += [
        f"Clean fleet with the defaults: **{base:.3f}** (mean over seeds {', '.join(map(str, seeds))}).",
        "",
        "| attack (robot 1) | holders rule | × clean | defaults | rule − defaults, 95 % CI "
        "| refused by the rule |",
        "|---|---|---|---|---|---|",
    ]
    shares, clean_gap, complete = [], None, True
    for attack in robustness.ATTACKS:
        ruled, plain = got.get((attack, True), {}), got.get((attack, False), {})
        if sorted(ruled) != seeds:
            lines.append(f"| {attack} | ({len(ruled)}/{len(seeds)} seeds) | | | | |")
            complete = False
            continue
        a = [ruled[s][0] for s in seeds]
        mean, std = float(np.mean(a)), float(np.std(a, ddof=1))
        shares.append(mean / base)
        versus, defaults = "–", "–"
        if attack in BASELINE and sorted(plain) == seeds:
            b = [plain[s][0] for s in seeds]
            diff = paired_difference(a, b)
            defaults = f"{np.mean(b):.3f} ± {np.std(b, ddof=1):.3f}"
            versus = f"{diff.mean:+.3f} [{diff.low:+.3f}, {diff.high:+.3f}]"
            clean_gap = diff if attack == "none" else clean_gap
        elif attack in BASELINE:
            complete = False
        refused = sum(ruled[s][1] for s in seeds)
        lines.append(
            f"| {attack} | {mean:.3f} ± {std:.3f} | {mean / base:.2f}× | {defaults} | {versus} | {refused} |"
        )
    if not complete or clean_gap is None:
        return [*lines, "", "Not every cell has run: no verdict yet.", ""], None
    holds = min(shares) >= 0.9
    kept = clean_gap.high >= 0
    lines += [
        "",
        f"The plan's criterion on this fleet: every attack with the rule ≥ 0.9 × clean (lowest "
        f"{min(shares):.3f} ×: {'yes' if holds else 'no'}); the clean fleet with the rule − with the "
        f"defaults {clean_gap.mean:+.3f} [{clean_gap.low:+.3f}, {clean_gap.high:+.3f}], an interval that "
        f"includes zero or lies above it: {'yes' if kept else 'no'}.",
        "",
    ]
    return lines, holds and kept


def command_page(args: argparse.Namespace) -> int:
    from fleetmerge.policies.policy import write_text_atomic

    seeds = sorted(args.seeds)
    lines = [
        "# The holders rule as a default? Fresh evaluation seeds (issue 31)",
        "",
        f"Generated by `python scripts/holders_grid.py page --root ROOT --out {args.out}` from the run "
        "directories of `python scripts/holders_grid.py run --root ROOT --fleet F` for each fleet (the "
        "grid and its criterion: `docs/robustness-plan.md`, 'The holders rule', written before any run). "
        "Do not edit by hand.",
        "",
        "The direction screen's `holders` rule (`--direction-screen --direction-rule holders "
        f"--direction-memory {HOLDERS['memory']}`): each robot judged by the running mean cosines of its "
        "changes with those of the robots that hold one of its tasks, refused worst first while that "
        "mean is negative, and not judged when fewer than two such robots are kept. Robot 1 is the faulty "
        "robot of five (the attacks: `scripts/robustness.py`). Each cell: mean ± sample std (ddof 1) over "
        "the seeds, its share of the clean fleet with the defaults, the defaults' cell on the same "
        "seeds where it ran, the paired difference with its 95 % t interval, and the updates the run "
        "refused over all rounds of all seeds (every screen; on the clean fleet each one honest).",
        "",
    ]
    verdicts = []
    for fleet in FLEETS:
        section, verdict = fleet_section(args.root, fleet, seeds)
        lines += section
        verdicts.append(verdict)
    if None in verdicts:
        lines.append("**Verdict: not yet** (a fleet's cells have not all run).")
    elif all(verdicts):
        lines.append("**Verdict: the criterion holds on both fleets: the holders rule becomes a default.**")
    else:
        lines.append("**Verdict: the criterion fails; the holders rule stays an option.**")
    page = "\n".join(lines) + "\n"
    print(page)
    if args.out is not None:
        write_text_atomic(page, args.out)
    return 0


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    sub = parser.add_subparsers(dest="command", required=True)
    run = sub.add_parser("run", help="run (or continue) one fleet's cells")
    run.add_argument("--root", type=Path, required=True)
    run.add_argument("--fleet", choices=FLEETS, required=True)
    run.add_argument("--seeds", type=int, nargs="+", default=list(SEEDS))
    run.add_argument("--jobs", type=int, default=2)
    page = sub.add_parser("page", help="the page from both fleets' run directories")
    page.add_argument("--root", type=Path, required=True)
    page.add_argument("--seeds", type=int, nargs="+", default=list(SEEDS))
    page.add_argument("--out", type=Path)
    args = parser.parse_args()
    return {"run": command_run, "page": command_page}[args.command](args)


if __name__ == "__main__":
    raise SystemExit(main())
