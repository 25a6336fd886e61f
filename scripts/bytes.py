"""Issue 32's bytes frontier: the grid of ``docs/bytes-plan.md`` and its results page.

    python scripts/bytes.py run --root /work/runs            # the grid, one run directory per codec
    python scripts/bytes.py page --out docs/results/bytes.md /work/runs/bytes-mt10-none \\
        /work/runs/bytes-mt10-int8 /work/runs/bytes-mt10-topk [/work/runs/bytes-mt10-int4] \\
        [--wrench /work/runs/a29-wrench-headline /work/runs/a32-wrench-int8]

``run`` starts the plan's runs one after the other (each resumable: rerun with the same arguments
and it adds ``--resume`` where a run directory exists). ``page`` reads the run directories: every
seed's score and bytes (up and down, from ``metrics.jsonl``: the encoded sizes the rounds recorded),
joint training's score and the pooled data's bytes from the uncompressed run, each codec's paired
difference to the uncompressed rounds, the issue's target, and a plot of score against bytes.
``--wrench`` adds the second fleet (the wrench over five tools, FedAvg at the ``dart`` recipe; its
uncompressed run first): the same table against the issue's wrench target, the pooled data's bytes
being the ones that run recorded.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np

from fleetmerge.eval.paired import mean_interval, paired_difference, signed
from fleetmerge.eval.report import format_bytes, markdown_table

RECIPE = [
    "--benchmark", "metaworld", "--preset", "mt10", "--rounds", "2000", "--local-steps", "1",
    "--server-opt", "adam", "--server-lr", "3e-3", "--client-opt", "sgd", "--client-lr", "0.1",
    "--update-bound", "0", "--eval-every", "2000", "--num-seeds", "5", "--jobs", "2",
]  # fmt: skip
"""The MT10 recipe that reached 0.99 x joint (docs/notes/metaworld.md), scored at its last round."""

GRID = {
    "none": ["--methods", "fedavg,joint"],
    "int8": ["--methods", "fedavg", "--compress", "int8"],
    "topk": ["--methods", "fedavg", "--compress", "topk", "--compress-topk", "0.01"],
    "int4": ["--methods", "fedavg", "--compress", "int4"],
}
"""The plan's codecs in order (``int4`` if time is left); the uncompressed run holds joint training."""

TARGET_SHARE, TARGET_BYTES = 0.9, 1 / 20
"""Issue 32: >= 0.9 x joint with <= 1/20 of the uncompressed recipe's bytes."""

WRENCH_RECIPE = "--benchmark tools --preset dart --option episodes=160 --methods fedavg --num-seeds 5"
WRENCH_SCHEDULE, WRENCH_TARGET = (10, 120), 0.73
"""Issue 32's wrench: today's best merged level (0.73, FedAvg at the ``dart`` recipe with 160
demonstrations a tool, 10 rounds x 120 steps) with fewer bytes than pooling the data."""


def run(args: argparse.Namespace) -> int:
    root = Path(args.root)
    for codec in args.codecs.split(","):
        out = root / f"bytes-mt10-{codec}"
        resume = ["--resume"] if (out / "config.json").exists() else []
        command = ["nice", "-n", "19", sys.executable, "-m", "fleetmerge.cli.main", "run", *RECIPE,
                   *GRID[codec], "--out", str(out), *resume]  # fmt: skip
        print(" ".join(command), flush=True)
        subprocess.run(command, check=True)
    return 0


def seed_bytes(run_dir: Path, method: str) -> dict[int, tuple[int, int]]:
    """Seed -> (bytes up, bytes down) of ``method``'s rounds, from the run's ``metrics.jsonl``."""
    out: dict[int, tuple[int, int]] = {}
    for line in (run_dir / "metrics.jsonl").read_text().splitlines():
        row = json.loads(line)
        if row.get("method") != method or "comm/bytes_up" not in row:
            continue
        up, down = out.get(int(row["seed"]), (0, 0))
        out[int(row["seed"])] = (up + int(row["comm/bytes_up"]), down + int(row["comm/bytes_down"]))
    return out


def load(spec: str, grid: tuple[int, int] = (2000, 1)) -> dict[str, Any]:
    """One run, ``DIR`` (its FedAvg) or ``DIR:METHOD``: its label, seeds, the method's scores and
    bytes by seed, joint training's result if the run has it, and the pooled data's bytes it
    recorded. A run of another method or schedule than the grid's (``grid``: rounds, local steps)
    is labelled with them."""
    path, _, method = spec.partition(":") if ":" in Path(spec).name else (spec, "", "")
    run_dir, method = Path(path), method or "fedavg"
    summary = json.loads((run_dir / "summary.json").read_text())
    config = json.loads((run_dir / "config.json").read_text())["config"]
    compress = config.get("compress", {})
    label = compress.get("codec", "none")
    if label == "topk":
        label = f"topk {compress['topk']:g}"
    schedule = (int(config["rounds"]), int(config["local_steps"]))
    if method != "fedavg" or schedule != grid:
        label = f"{method}, {schedule[0]} × {schedule[1]}, {config.get('start', 'shared')} start, {label}"
    seeds = list(config["seeds"])
    if method not in summary["methods"]:
        raise SystemExit(f"{run_dir} has no {method} result; its methods: {sorted(summary['methods'])}")
    result = summary["methods"][method]
    by_seed = seed_bytes(run_dir, method)
    missing = [s for s in seeds if s not in by_seed]
    if missing:
        raise SystemExit(
            f"{run_dir}: metrics.jsonl has no {method} rounds of seeds {missing}; rerun it with --resume"
        )
    return {
        "name": run_dir.name, "label": label, "seeds": seeds, "scores": list(result["per_seed"]),
        "up": [by_seed[s][0] for s in seeds], "down": [by_seed[s][1] for s in seeds],
        "joint": summary["methods"].get("joint"), "grid": method == "fedavg" and schedule == grid,
        "pooling_bytes": summary.get("pooling_bytes"), "options": config.get("options", {}),
    }  # fmt: skip


def joint_of(run: dict[str, Any], joint: float) -> float:
    """The joint training ``run`` is measured against: its own where it has it (a run of another
    schedule scores with its own evaluation episodes), else the uncompressed grid run's."""
    return float(np.mean(run["joint"]["per_seed"])) if run["joint"] is not None else joint


def against(r: dict[str, Any], base: dict[str, Any]) -> str:
    """``r``'s score less the uncompressed run's, paired by seed, with its 95 % t interval."""
    if r is base:
        return "–"
    if r["seeds"] != base["seeds"]:
        raise SystemExit(f"{r['name']} has seeds {r['seeds']}, the uncompressed run {base['seeds']}")
    d = paired_difference(r["scores"], base["scores"])
    return f"{signed(d.mean)} [{signed(d.low)}, {signed(d.high)}]"


def rows_of(runs: list[dict[str, Any]], joint: float, base: dict[str, Any]) -> list[list[str]]:
    """The table: one row per codec."""
    rows = []
    base_total = float(np.mean(np.add(base["up"], base["down"])))
    for r in runs:
        scores, total = np.array(r["scores"]), np.add(r["up"], r["down"])
        std = float(scores.std(ddof=1)) if len(scores) > 1 else float("nan")
        diff = against(r, base)
        share, fewer = scores.mean() / joint_of(r, joint), base_total / total.mean()
        met = share >= TARGET_SHARE and total.mean() <= TARGET_BYTES * base_total
        up, down = format_bytes(float(np.mean(r["up"]))), format_bytes(float(np.mean(r["down"])))
        rows.append([
            r["label"], f"{scores.mean():.3f} ± {std:.3f}", f"{share:.2f}", up, down,
            format_bytes(float(total.mean())), f"{fewer:.1f} ×", diff, "yes" if met else "no",
        ])  # fmt: skip
    return rows


def verdict(runs: list[dict[str, Any]], joint: float, base: dict[str, Any]) -> list[str]:
    """The target in words: which codecs reach the score, which the bytes, and whether one does both."""
    base_total = float(np.mean(np.add(base["up"], base["down"])))

    def fewer(r: dict[str, Any]) -> float:
        return base_total / float(np.mean(np.add(r["up"], r["down"])))

    skilled = [r for r in runs if np.mean(r["scores"]) >= TARGET_SHARE * joint_of(r, joint)]
    lean = [r for r in runs if fewer(r) >= 1 / TARGET_BYTES]
    both = [r for r in skilled if r in lean]
    said = ", ".join(f"`{r['label']}` (1/{fewer(r):.1f} of the bytes)" for r in skilled) or "none"
    lean_said = (
        ", ".join(f"`{r['label']}` ({np.mean(r['scores']) / joint_of(r, joint):.2f} × joint)" for r in lean)
        or "none"
    )
    names = ", ".join("`" + r["label"] + "`" for r in both)
    met = f"**Met** by {names}." if both else "**Not met**: no run does both."
    sure = []
    for r in both:  # how far the seeds place the level: the mean's 95 % t interval, in joint's units
        scores, share = np.asarray(r["scores"], dtype=float), joint_of(r, joint)
        level = mean_interval(scores)
        low, high = level.low / share, level.high / share
        resolved = "above" if low >= TARGET_SHARE else "not resolved above"
        sure.append(
            f"`{r['label']}`: its {len(scores)} seeds put the mean at {scores.mean() / share:.3f} × joint, "
            f"95 % t interval [{low:.2f}, {high:.2f}] × joint: {resolved} {TARGET_SHARE} × joint."
        )
    return [
        f"Target: {met} At ≥ {TARGET_SHARE} × joint: {said}. At ≤ 1/{round(1 / TARGET_BYTES)} of the "
        f"uncompressed bytes: {lean_said}." + (" " + " ".join(sure) if sure else "")
    ]


def codec_pairs(runs: list[dict[str, Any]]) -> list[str]:
    """Each compressed run of another method or schedule against its uncompressed twin (the same
    label up to the codec), paired by seed."""
    lines = []
    for r in runs:
        stem, _, codec = r["label"].rpartition(", ")
        twin = next((t for t in runs if stem and t["label"] == f"{stem}, none"), None)
        if twin is None or r is twin or codec == "none" or twin["seeds"] != r["seeds"]:
            continue
        d = paired_difference(r["scores"], twin["scores"])
        fewer = np.sum(np.add(twin["up"], twin["down"])) / np.sum(np.add(r["up"], r["down"]))
        lines.append(
            f"`{r['label']}` − `{twin['label']}`, paired over {d.n} seeds: {signed(d.mean)} (95 % CI "
            f"[{signed(d.low)}, {signed(d.high)}]), at 1/{fewer:.1f} of its bytes."
        )
    return ["", *lines] if lines else []


def plot(
    runs: list[dict[str, Any]],
    levels: list[tuple[float, str, str]],
    pooled: float,
    path: Path,
    fleet: str = "MT10's tasks",
) -> None:
    """Score against total bytes per seed, one point per codec, with the pooled data's bytes and the
    ``levels`` (score, label, line style) drawn across."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.5, 4.4))
    for i, r in enumerate(runs):
        total = np.add(r["up"], r["down"])
        ax.errorbar(total.mean(), np.mean(r["scores"]), yerr=np.std(r["scores"], ddof=1), fmt="o", capsize=3,
                    color=f"C{i}", label=f"FedAvg, {r['label']}" if r["grid"] else r["label"])  # fmt: skip
    for level, name, style in levels:
        ax.axhline(level, color="gray", linestyle=style, linewidth=1)
        ax.annotate(name, (0.01, level), xycoords=("axes fraction", "data"), fontsize=7,
                    va="bottom" if style == "--" else "top")  # fmt: skip
    ax.axvline(pooled, color="gray", linewidth=1)
    ax.annotate("pooled data", (pooled, 0.98), xycoords=("data", "axes fraction"), fontsize=7, rotation=90,
                ha="right", va="top")  # fmt: skip
    ax.set_xscale("log")
    totals = [float(np.mean(np.add(r["up"], r["down"]))) for r in runs] + [pooled]
    ax.set_xlim(min(totals) / 2, max(totals) * 2)
    ax.xaxis.set_minor_formatter(matplotlib.ticker.NullFormatter())
    ax.set_xlabel("bytes per seed (all robots, up and down; encoded sizes)")
    ax.set_ylabel(f"success rate (mean over {fleet})")
    ax.set_ylim(-0.02, 1.05)
    ax.legend(fontsize=7, loc="best")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)


def page(args: argparse.Namespace) -> int:
    if not args.runs:  # the wrench's page alone
        if not args.wrench:
            raise SystemExit("give the MT10 runs, the wrench's runs (--wrench DIR ...), or both")
        out = Path(args.out)
        command = f"python scripts/bytes.py page --out {args.out} --wrench {' '.join(args.wrench)}"
        lines = [
            "# Fewer bytes per skill: compressed rounds on the wrench over five tools (issue 32)",
            "",
            f"Generated by `{command}` from the run directories (the grid and its reasons: "
            "`docs/bytes-plan.md`, 'The wrench half', written before any run of it; the codecs: "
            "`docs/compression.md`; MT10's half: `bytes.md`). Do not edit by hand.",
            "",
            *wrench_section(args.wrench, out, heading=False),
        ]
        out.write_text("\n".join(lines))
        return 0
    runs = [load(r) for r in args.runs]
    base = next((r for r in runs if r["label"] == "none"), None)
    if base is None or base["joint"] is None:
        raise SystemExit("the first run must be the uncompressed one, with joint training (bytes-mt10-none)")
    joint = float(np.mean(base["joint"]["per_seed"]))
    pooled = float(base["joint"]["comm_bytes"])
    out = Path(args.out)
    figure = out.parent / out.stem / "frontier.png"
    plot(runs, [(joint, "joint", "--"), (TARGET_SHARE * joint, "0.9 × joint", ":")], pooled, figure)
    header = ["codec", "score (mean ± sample std)", "× joint", "up", "down", "total", "fewer bytes",
              "− uncompressed, 95 % CI", "target"]  # fmt: skip
    ran = ", ".join(f"`{r['label']}`" for r in runs)
    absent = [c for c in GRID if not any(r["name"] == f"bytes-mt10-{c}" for r in runs)]
    lines = [
        "# Fewer bytes per skill: compressed rounds on MT10 (issue 32)",
        "",
        f"Generated by `python scripts/bytes.py page --out {args.out} {' '.join(args.runs)}` from the run "
        "directories of `python scripts/bytes.py run --root /work/runs` (the grid and its reasons: "
        "`docs/bytes-plan.md`, written before any compressed run; the codecs: `docs/compression.md`). "
        "Do not edit by hand.",
        "",
        "Fleet: the `mt10` preset (10 robots, one MT10 task each, 20 demonstrations, hidden 64), FedAvg "
        "merging after every step, 2 000 rounds × 1 step, SGD 0.1 on the robots and FedAdam 3e-3 on the "
        "server (`" + " ".join(RECIPE[:-4]) + "`), each codec with error feedback on the robots and on "
        f"the broadcast. Seeds {base['seeds']} (evaluation seeds; nothing was tuned on them), 10 episodes "
        "per task, the final global model scored.",
        "",
        f"Joint training on the pooled data (the uncompressed run's): **{joint:.3f}**; pooling the "
        f"demonstrations moves {format_bytes(pooled)}. Codecs run: {ran}"
        + (f"; not run: {', '.join(f'`{c}`' for c in absent)} (see the plan)." if absent else "."),
        "",
        "Bytes are per seed, the mean over seeds: the encoded sizes of every round's messages (up: the "
        "robots' updates; down: the broadcasts), as the rounds recorded them. *Fewer bytes* is the "
        "uncompressed run's total over the codec's. The difference is the codec's score less the "
        "uncompressed run's, paired by seed, with a 95 % t interval (sample std, ddof 1). *Target*: "
        f"≥ {TARGET_SHARE} × joint with ≤ 1/{round(1 / TARGET_BYTES)} of the uncompressed bytes. A row "
        "named with another merger and schedule is that method of another run on the same seeds "
        "(`DIR:METHOD`; `docs/bytes-plan.md` says why it is here), scored against its own run's joint "
        "training (20 evaluation episodes per task) and paired with the uncompressed FedAvg rounds.",
        "",
        table := markdown_table(header, rows_of(runs, joint, base)),
        "",
        *verdict(runs, joint, base),
        *codec_pairs(runs),
        "",
        f"![score against bytes]({out.stem}/{figure.name})",
        "",
        "Per seed:",
        "",
        markdown_table(
            ["codec", *(f"seed {s}" for s in base["seeds"])],
            [[r["label"], *(f"{x:.2f}" for x in r["scores"])] for r in runs]
            + [["joint", *(f"{x:.2f}" for x in base["joint"]["per_seed"])]],
        ),
        "",
    ]
    if args.wrench:
        lines += wrench_section(args.wrench, out)
    out.write_text("\n".join(lines))
    print(table)
    return 0


def wrench_rows(runs: list[dict[str, Any]], pooled: float) -> list[list[str]]:
    """The wrench's table: one row per codec, paired with the first (uncompressed) run."""
    base = runs[0]
    rows = []
    for r in runs:
        scores, total = np.array(r["scores"]), np.add(r["up"], r["down"])
        diff = against(r, base)
        level = mean_interval(scores)
        met = scores.mean() >= WRENCH_TARGET and total.mean() < pooled
        rows.append([
            r["label"], f"{scores.mean():.3f} ± {scores.std(ddof=1):.3f}",
            f"[{level.low:.3f}, {level.high:.3f}]", format_bytes(float(np.mean(r["up"]))),
            format_bytes(float(np.mean(r["down"]))), format_bytes(float(total.mean())),
            f"{pooled / total.mean():.1f} ×", diff, "yes" if met else "no",
        ])  # fmt: skip
    return rows


def wrench_section(specs: list[str], out: Path, heading: bool = True) -> list[str]:
    """The page's second fleet: the wrench over five tools, each codec against the issue's target
    (``heading``: under a heading of its own, as a section of MT10's page)."""
    runs = [load(s, WRENCH_SCHEDULE) for s in specs]
    base = runs[0]
    if base["label"] != "none":
        raise SystemExit(f"--wrench: the uncompressed run comes first; {base['name']} is {base['label']}")
    if len({r["label"] for r in runs}) != len(runs):
        raise SystemExit("--wrench: two runs have the same codec; give each codec's run once")
    pooled = float(base["pooling_bytes"])
    figure = out.parent / out.stem / "frontier-wrench.png"
    plot(runs, [(WRENCH_TARGET, f"target {WRENCH_TARGET}", ":")], pooled, figure, fleet="the five tools")
    header = ["codec", "score (mean ± sample std)", "mean's 95 % CI", "up", "down", "total",
              "fewer than pooling", "− uncompressed, 95 % CI", "target"]  # fmt: skip
    rows = wrench_rows(runs, pooled)
    both = [r["label"] for r, row in zip(runs, rows, strict=True) if row[-1] == "yes"]
    lean = [r["label"] for r in runs if np.mean(np.add(r["up"], r["down"])) < pooled]
    skilled = [r["label"] for r in runs if np.mean(r["scores"]) >= WRENCH_TARGET]
    said = ", ".join(f"`{x}`" for x in skilled) or "no run"
    lean_said = ", ".join(f"`{x}`" for x in lean) or "no run"
    met = f"**Met** by {', '.join(f'`{x}`' for x in both)}." if both else "**Not met**: no run does both."
    if not skilled and len(lean) == len(runs):  # every codec is lean enough: the score is what limits
        level = mean_interval(np.asarray(base["scores"], dtype=float))
        met += (
            " What limits it is the score, not the bytes: every run sends fewer bytes than pooling, and "
            f"the uncompressed run's mean, {level.mean:.3f} (95 % t interval [{level.low:.3f}, "
            f"{level.high:.3f}]), is below {WRENCH_TARGET}."
        )
    names = ", ".join("`" + r["name"] + "`" for r in runs)
    print(markdown_table(header, rows))
    return [
        *(["## The wrench over five tools", ""] if heading else []),
        f"Fleet: the wrench over five tools, one tool a robot, FedAvg at the `dart` recipe "
        f"(`{WRENCH_RECIPE}`; {WRENCH_SCHEDULE[0]} rounds × {WRENCH_SCHEDULE[1]} local steps, shared start), "
        f"each codec with error feedback on the robots and on the broadcast. Runs: {names}. "
        f"Seeds {base['seeds']} (evaluation seeds; nothing was tuned on them); each seed scored as the run "
        "scored it, on its own 10 evaluation episodes a tool (the scoring the issue's 0.73 was reported "
        "with; `docs/bytes-plan.md`, 'The wrench half', says why not 0–19).",
        "",
        f"Pooling the robots' demonstrations moves {format_bytes(pooled)} (the uncompressed run's record "
        f"of its data files: {base['options'].get('episodes')} demonstrations a tool at "
        f"{base['options'].get('points')} points; the issue's 99.9 MB was joint "
        "training's data at 80 demonstrations and 128 points). *Target* (issue 32): a mean of ≥ "
        f"{WRENCH_TARGET} with fewer bytes than pooling. *Fewer than pooling* is the pooled data's bytes "
        "over the run's total. Bytes are per seed, the mean over seeds: the encoded sizes of every "
        "round's messages (up: the robots' updates; down: the broadcasts), as the rounds recorded them. "
        "The difference is the codec's score less the uncompressed run's, paired by seed, with a 95 % t "
        "interval (sample std, ddof 1); the mean's interval is the 95 % t interval over seeds. A "
        "compressed run's first broadcast is the whole float32 model (no robot holds one yet to apply a "
        "delta to, `docs/compression.md`), so its bytes down exceed its bytes up.",
        "",
        markdown_table(header, rows),
        "",
        f"Target: {met} At ≥ {WRENCH_TARGET}: {said}. Fewer bytes than pooling: {lean_said}.",
        "",
        f"![score against bytes, the wrench (bars: sample std over seeds)]({out.stem}/{figure.name})",
        "",
        "Per seed:",
        "",
        markdown_table(
            ["codec", *(f"seed {s}" for s in base["seeds"])],
            [[r["label"], *(f"{x:.2f}" for x in r["scores"])] for r in runs],
        ),
        "",
    ]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    sub = parser.add_subparsers(dest="command", required=True)
    r = sub.add_parser("run", help="the grid of docs/bytes-plan.md")
    r.add_argument("--root", default="/work/runs")
    r.add_argument("--codecs", default="none,int8,topk,int4")
    p = sub.add_parser("page", help="the results page from the run directories")
    p.add_argument("--out", default="docs/results/bytes.md")
    p.add_argument("runs", nargs="*", help="MT10's runs, the uncompressed one (with joint training) first")
    p.add_argument("--wrench", nargs="+", metavar="DIR", help="the wrench's runs, the uncompressed one first")
    args = parser.parse_args(argv)
    return run(args) if args.command == "run" else page(args)


if __name__ == "__main__":
    sys.exit(main())
