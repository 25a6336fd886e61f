"""Issue 28's merges of policies trained apart: RegMean's setting chosen on validation seeds, and the
results page with the issue's targets (``docs/trained-apart-plan.md``).

    python scripts/trained_apart.py validate --seeds 100,101,102 --alphas 0.5,0.9,1.0 --iterations 1,2 \\
        --root /work/runs/ta-validate --out docs/results/trained-apart-validation.md
    python scripts/trained_apart.py validate-zip --seeds 100,101,102 --root /work/runs/ta-validate \\
        --out docs/results/zip-validation.md
    python scripts/trained_apart.py validate-sequential --seeds 100,101,102 --root /work/runs/ta-validate \\
        --out docs/results/sequential-validation.md
    python scripts/trained_apart.py page --out docs/results/trained-apart.md RUN_DIR [RUN_DIR ...]

``validate`` trains each seed's local policies once (digits, default preset; stored under
``--root``, so a rerun reuses them), then scores FedAvg, activation matching and RegMean at every
candidate ``alpha`` on the held-out split, and writes the page with the choice the plan's rule
makes; ``validate-zip`` does the same for the partial zip's settings on the same local policies.
``page`` is ``fleetmerge results`` on the run directories, followed by the issue's targets, each
met or missed with the measured figure.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

MERGE_APART = ("fleet_merge", "fleet_merge_regmean")
"""Mergers scored through ``fleet.phases.merge_apart``, the one-shot merge's own code (FLEET-MERGE's
robots' losses and guards included)."""

TIE = 0.005
"""Candidates within this of the best mean tie; fewer iterations, then the larger alpha, win a tie
(the plan's rule)."""


@dataclass
class _Seed:
    """One validation seed's fleet (digits, default preset), its stored local policies, their merge
    weights and the robots' probes."""

    fleet: Any
    locals_: list[Any]
    weights: list[float]
    probes: list[Any]

    def score(self, params: Any) -> float:
        """Mean score on the held-out split."""
        return float(np.mean(list(self.fleet.evaluate(params).values())))


def _seed_fleet(seed: int, root: Path) -> _Seed:
    """The fleet of validation seed ``seed`` with its local policies (trained once and stored under
    ``root``, reused by every later validation)."""
    import torch

    from fleetmerge.benchmarks.presets import resolve_config
    from fleetmerge.benchmarks.registry import make_benchmark
    from fleetmerge.data.cache import default_cache
    from fleetmerge.fleet.phases import build_fleet, run_local
    from fleetmerge.fleet.probes import robot_probe
    from fleetmerge.fleet.robot import derive_seed
    from fleetmerge.fleet.store import RunStore

    torch.set_num_threads(1)
    config = resolve_config("digits", "default", {"seeds": (seed,), "methods": ("local",)})
    fleet = build_fleet(config, make_benchmark(config), seed, cache_dir=default_cache(),
                        store=RunStore(root / f"seed_{seed}"), device=torch.device("cpu"))  # fmt: skip
    config_core = fleet.benchmark.policy_config()
    probes = [robot_probe(r, config_core, fleet.device, derive_seed(seed, "oneshot", "probe", r.robot))
              for r in fleet.robots]  # fmt: skip
    return _Seed(fleet, run_local(fleet), [float(r.num_samples) for r in fleet.robots], probes)


def _validate_seed(seed: int, alphas: list[float], iterations: list[int], root: Path) -> dict[str, Any]:
    from fleetmerge.fleet.phases import local_result, merge_apart
    from fleetmerge.merge import activation_match, fedavg, regmean

    one = _seed_fleet(seed, root)
    fleet, locals_, weights, probes = one.fleet, one.locals_, one.weights, one.probes
    scores = {
        "local": float(local_result(fleet, locals_)["score_mean"]),
        "fedavg": one.score(fedavg(fleet.spec, locals_, weights).params),
        "activation_match": one.score(activation_match(fleet.spec, locals_, weights, probes=probes).params),
    }
    for method in MERGE_APART:  # the one-shot merge exactly as a run makes it
        scores[method] = one.score(
            merge_apart(fleet, method, locals_, fleet.robots, "oneshot", fleet.seed)[0].params
        )
    for passes in iterations:
        for alpha in alphas:
            merged = regmean(fleet.spec, locals_, weights, probes=probes, alpha=alpha, iterations=passes)
            scores[_name(alpha, passes)] = one.score(merged.params)
    print(f"seed {seed}: " + ", ".join(f"{k} {v:.3f}" for k, v in scores.items()), flush=True)
    return scores


def _score_table(seeds: list[int], names: list[str], per_seed: dict[int, dict[str, float]]) -> list[str]:
    """A validation page's table: each candidate's score per seed, mean and sample std (ddof = 1)."""
    lines = [
        "Score per seed, mean and sample standard deviation (ddof = 1):",
        "",
        "| method | " + " | ".join(f"seed {s}" for s in seeds) + " | mean | std |",
        "|---|" + "---|" * (len(seeds) + 2),
    ]
    for n in names:
        values = [per_seed[s][n] for s in seeds]
        std = float(np.std(values, ddof=1)) if len(values) > 1 else float("nan")
        mean = float(np.mean(values))
        lines.append(f"| {n} | " + " | ".join(f"{v:.3f}" for v in values) + f" | {mean:.3f} | {std:.3f} |")
    return lines


ZIP_CANDIDATES = tuple(
    {"within": within, "data": data, "renormalise": renormalise}
    for within in (True, False)
    for data in ("own", "all")
    for renormalise in (False, True)
)
"""The partial zip's candidate settings (``docs/trained-apart-plan.md``, item 3)."""


def _zip_name(options: dict[str, Any]) -> str:
    return (f"zip within={'on' if options['within'] else 'off'} data={options['data']} "
            f"renormalise={'on' if options['renormalise'] else 'off'}")  # fmt: skip


def _zip_seed(seed: int, root: Path) -> dict[str, float]:
    """Every zip candidate on one validation seed's stored local policies (trained by ``validate``
    if absent), scored on the held-out split, with activation matching as the reference."""
    from fleetmerge.merge import activation_match, zip_merge

    one = _seed_fleet(seed, root)
    spec, locals_, weights, probes = one.fleet.spec, one.locals_, one.weights, one.probes
    scores = {"activation_match": one.score(activation_match(spec, locals_, weights, probes=probes).params)}
    for options in ZIP_CANDIDATES:
        scores[_zip_name(options)] = one.score(
            zip_merge(spec, locals_, weights, probes=probes, **options).params
        )
    print(f"seed {seed}: " + ", ".join(f"{k} {v:.3f}" for k, v in scores.items()), flush=True)
    return scores


@dataclass
class _Choice:
    """A validation's scores per seed, their means, and the candidate its rule chose."""

    seeds: list[int]
    names: list[str]
    """The reference, then each candidate's name."""
    per_seed: dict[int, dict[str, float]]
    means: dict[str, float]
    chosen: dict[str, Any]


def _choose(
    args: argparse.Namespace,
    prefix: str,
    candidates: tuple[dict[str, Any], ...],
    name: Any,
    measure: Any,
    reference: str,
    tie_order: Any,
) -> _Choice:
    """Every candidate scored on each validation seed (``measure(seed, root)``, stored under
    ``root/<prefix>_scores_<seed>.json`` so a rerun reuses it), and the one with the best mean; a tie
    within :data:`TIE` goes to the smallest ``tie_order(candidate)``."""
    seeds = [int(s) for s in args.seeds.split(",")]
    root = Path(args.root)
    root.mkdir(parents=True, exist_ok=True)
    per_seed = {}
    for seed in seeds:
        path = root / f"{prefix}_scores_{seed}.json"
        scores = json.loads(path.read_text()) if path.exists() else {}
        if any(name(o) not in scores for o in candidates):
            scores = measure(seed, root)
            path.write_text(json.dumps(scores, indent=1))
        per_seed[seed] = scores
    names = [reference, *(name(o) for o in candidates)]
    means = {n: float(np.mean([per_seed[s][n] for s in seeds])) for n in names}
    best = max(means[name(o)] for o in candidates)
    chosen = min((o for o in candidates if means[name(o)] >= best - TIE), key=tie_order)
    return _Choice(seeds, names, per_seed, means, chosen)


def validate_zip(args: argparse.Namespace) -> int:
    # a tie goes to data=own (fewer bytes), then renormalise off, then within on
    choice = _choose(args, "zip", ZIP_CANDIDATES, _zip_name, _zip_seed, "activation_match",
                     lambda o: (o["data"] != "own", o["renormalise"], not o["within"]))  # fmt: skip
    seeds, names, per_seed = choice.seeds, choice.names, choice.per_seed
    means, chosen = choice.means, choice.chosen
    lines = [
        "# The partial zip's settings, chosen on validation seeds (issue 28, item 3)",
        "",
        f"Generated by `python scripts/trained_apart.py validate-zip --seeds {args.seeds} --root {args.root} "
        f"--out {args.out}`. Digits, default preset (5 robots, 400 local steps each), one merge of the "
        "independently trained local policies (the ones `validate` stored), scored on the held-out split. "
        "These seeds are never reported elsewhere; the rule (`docs/trained-apart-plan.md`): the best mean, "
        f"a tie within {TIE} to `data=own`, then to `renormalise` off, then to `within` on. Activation "
        "matching is the reference (the same probes, no partial slots).",
        "",
        *_score_table(seeds, names, per_seed),
    ]
    lines += ["", f"Chosen: **{_zip_name(chosen)}** (mean {means[_zip_name(chosen)]:.3f}).", ""]
    Path(args.out).write_text("\n".join(lines))
    print("\n".join(lines))
    return 0


SEQUENTIAL_CANDIDATES = tuple({"ridge": r, "passes": p} for p in (1, 2) for r in (1e-4, 1e-2, 1e-1))
"""Sequential RegMean's candidate settings (``docs/trained-apart-plan.md``, 'Sequential RegMean')."""


def _sequential_name(options: dict[str, Any]) -> str:
    return f"regmean_sequential ridge={options['ridge']:g} passes={options['passes']}"


def _sequential_seed(seed: int, root: Path) -> dict[str, float]:
    """Every sequential RegMean candidate on one validation seed's stored local policies (trained
    if absent), scored on the held-out split, with RegMean as the reference."""
    from fleetmerge.merge import regmean, regmean_sequential

    one = _seed_fleet(seed, root)
    spec, locals_, weights, probes = one.fleet.spec, one.locals_, one.weights, one.probes
    scores = {"regmean": one.score(regmean(spec, locals_, weights, probes=probes).params)}
    for options in SEQUENTIAL_CANDIDATES:
        merged = regmean_sequential(spec, locals_, weights, probes=probes, **options)
        scores[_sequential_name(options)] = one.score(merged.params)
    print(f"seed {seed}: " + ", ".join(f"{k} {v:.3f}" for k, v in scores.items()), flush=True)
    return scores


def validate_sequential(args: argparse.Namespace) -> int:
    # a tie goes to fewer passes (fewer round trips), then to the smaller ridge (RegMean's own first)
    choice = _choose(args, "sequential", SEQUENTIAL_CANDIDATES, _sequential_name, _sequential_seed, "regmean",
                     lambda o: (o["passes"], o["ridge"]))  # fmt: skip
    seeds, names, per_seed = choice.seeds, choice.names, choice.per_seed
    means, chosen = choice.means, choice.chosen
    lines = [
        "# Sequential RegMean's settings, chosen on validation seeds (issue 28)",
        "",
        f"Generated by `python scripts/trained_apart.py validate-sequential --seeds {args.seeds} --root "
        f"{args.root} --out {args.out}`. Digits, default preset (5 robots, 400 local steps each), one "
        "merge of the independently trained local policies, scored on the held-out split. These seeds are "
        "never reported elsewhere; the rule (`docs/trained-apart-plan.md`, 'Sequential RegMean'): the "
        f"best mean, a tie within {TIE} to fewer passes, then to the smaller ridge. RegMean (its chosen "
        "alpha, one pass) is the reference and every candidate's start.",
        "",
        *_score_table(seeds, names, per_seed),
    ]
    chosen_name = _sequential_name(chosen)
    lines += ["", f"Chosen: **{chosen_name}** (mean {means[chosen_name]:.3f}).", ""]
    Path(args.out).write_text("\n".join(lines))
    print("\n".join(lines))
    return 0


def _name(alpha: float, passes: int) -> str:
    return f"regmean alpha={alpha:g}" + (f" iterations={passes}" if passes > 1 else "")


def validate(args: argparse.Namespace) -> int:
    seeds = [int(s) for s in args.seeds.split(",")]
    alphas = [float(a) for a in args.alphas.split(",")]
    iterations = [int(i) for i in args.iterations.split(",")]
    root = Path(args.root)
    root.mkdir(parents=True, exist_ok=True)
    per_seed = {}
    for seed in seeds:
        path = root / f"scores_{seed}.json"
        if not path.exists():
            path.write_text(json.dumps({}))
        scores = json.loads(path.read_text())
        wanted = ["local", "fedavg", "activation_match", *MERGE_APART]
        wanted += [_name(a, i) for i in iterations for a in alphas]
        if any(n not in scores for n in wanted):
            scores |= _validate_seed(seed, alphas, iterations, root)
            path.write_text(json.dumps(scores, indent=1))
        per_seed[seed] = {n: scores[n] for n in wanted}
    names = list(per_seed[seeds[0]])
    means = {n: float(np.mean([per_seed[s][n] for s in seeds])) for n in names}
    candidates = {(a, i): means[_name(a, i)] for i in iterations for a in alphas}
    best = max(candidates.values())
    # a tie goes to fewer passes (cheaper), then to the larger alpha
    chosen = min((c for c, m in candidates.items() if m >= best - TIE), key=lambda c: (c[1], -c[0]))
    lines = [
        "# RegMean's alpha, chosen on validation seeds (issue 28)",
        "",
        f"Generated by `python scripts/trained_apart.py validate --seeds {args.seeds} --alphas {args.alphas} "
        f"--iterations {args.iterations} "
        f"--root {args.root} --out {args.out}`. Digits, default preset (5 robots, 400 local steps each), "
        "one merge of the independently trained local policies, scored on the held-out split. These "
        "seeds are never reported elsewhere; the rule (`docs/trained-apart-plan.md`): the best mean, "
        f"a tie within {TIE} to fewer iterations, then to the larger alpha.",
        "",
        *_score_table(seeds, names, per_seed),
    ]
    lines += [
        "",
        f"Chosen: **alpha = {chosen[0]:g}, iterations = {chosen[1]}** (mean {candidates[chosen]:.3f}).",
        "",
    ]
    Path(args.out).write_text("\n".join(lines))
    print("\n".join(lines))
    return 0


NEW = (
    "oneshot_activation_match", "oneshot_regmean", "oneshot_fleet_merge_regmean", "oneshot_zip_merge",
    "oneshot_regmean_sequential",
)  # fmt: skip
"""The probe mergers' one-shot methods (issue 28)."""

TARGETS = (
    ("digits", None, "local", 0.85, "merged / mean local"),
    ("metaworld", "mt10", "joint", 0.5, "merged / joint"),
    ("metaworld", "default", None, 0.3, "merged"),
    ("tools", None, None, 0.4, "merged"),
)
"""(benchmark, preset or any, reference or none, level, what): issue 28's one-merge targets, each
fleet's own: a share of a reference's score, or a score (the default Meta-World fleet, the wrench)."""


def _targets(run_dirs: list[Path]) -> list[str]:
    lines = ["", "## The issue's targets", ""]
    lines += ["| run | target | best method | measured | met |", "|---|---|---|---|---|"]
    for run in run_dirs:
        summary = json.loads((run / "summary.json").read_text())
        config = json.loads((run / "config.json").read_text())["config"]
        methods, benchmark, preset = summary["methods"], config["benchmark"], config.get("preset")
        news = [m for m in NEW if m in methods]
        if not news:
            continue
        best = max(news, key=lambda m: methods[m]["score_mean"])
        score = methods[best]["score_mean"]
        for bench, fleet, reference, level, what in TARGETS:
            if bench != benchmark or fleet not in (None, preset):
                continue
            if reference is not None and reference not in methods:
                continue
            measured = score / methods[reference]["score_mean"] if reference else score
            met = "yes" if measured >= level else "no"
            lines.append(f"| `{run.name}` | {what} ≥ {level} | {best} | {measured:.2f} | {met} |")
        after = [m for m in methods if "+fedavg" in m]
        if after and "joint" in methods:
            top = max(after, key=lambda m: methods[m]["score_mean"])
            ratio = methods[top]["score_mean"] / methods["joint"]["score_mean"]
            met = "yes" if ratio >= 0.9 else "no"
            what = "one merge and ≤ 3 rounds: merged / joint ≥ 0.9"
            lines.append(f"| `{run.name}` | {what} | {top} | {ratio:.2f} | {met} |")
        if "oneshot_zip_merge" in methods and "oneshot_activation_match" in methods:
            from fleetmerge.eval.paired import paired_difference, signed

            d = paired_difference(
                methods["oneshot_zip_merge"]["per_seed"], methods["oneshot_activation_match"]["per_seed"]
            )
            met = "yes" if d.low > 0 else "no"
            what = "the zip earns its place: zip − activation matching, 95 % CI above zero"
            interval = f"{signed(d.mean)} [{signed(d.low)}, {signed(d.high)}]"
            lines.append(f"| `{run.name}` | {what} | oneshot_zip_merge | {interval} | {met} |")
        if benchmark == "metaworld" and "oneshot_fedavg" in methods:
            gain = score - methods["oneshot_fedavg"]["score_mean"]
            met = "yes" if gain >= 0.15 else "no"
            lines.append(f"| `{run.name}` | ≥ FedAvg + 0.15 | {best} | {gain:+.3f} | {met} |")
    return lines


def _fedavg_curve(curve: Path) -> list[tuple[int, float, int]]:
    """``(round, mean score over seeds, mean bytes so far)`` of FedAvg scored every round."""
    rows = [json.loads(line) for line in (curve / "metrics.jsonl").read_text().splitlines()]
    rows = [r for r in rows if r["method"] == "fedavg"]
    seeds = sorted({r["seed"] for r in rows})
    out = []
    for r in sorted({r["round"] for r in rows}):
        upto = [x for x in rows if x["round"] <= r]
        scored = [x["eval/score_mean"] for x in rows if x["round"] == r and "eval/score_mean" in x]
        if len(scored) != len(seeds):
            continue
        sent = sum(int(x["comm/bytes_up"]) + int(x["comm/bytes_down"]) for x in upto) // len(seeds)
        out.append((r + 1, float(np.mean(scored)), sent))
    return out


def _against_fedavg(run_dirs: list[Path], curve: Path) -> list[str]:
    """Each one-merge-then-rounds method against the bytes FedAvg needs to reach its score."""
    points = _fedavg_curve(curve)
    lines = [
        "",
        f"## One merge and a few rounds against FedAvg's bytes (`{curve.name}`, scored every round)",
        "",
    ]
    lines += ["| run | method | score | bytes | FedAvg reaches it at round | FedAvg's bytes | fewer bytes |",
              "|---|---|---|---|---|---|---|"]  # fmt: skip
    for run in run_dirs:
        methods = json.loads((run / "summary.json").read_text())["methods"]
        for name, result in methods.items():
            if "+fedavg" not in name:
                continue
            score, sent = result["score_mean"], int(result["comm_bytes"])
            reached = next(((r, b) for r, m, b in points if m >= score), None)
            where = f"{reached[0]}" if reached else "never (within its rounds)"
            theirs = f"{reached[1] / 1e6:.1f} MB" if reached else "–"
            fewer = ("yes" if sent < reached[1] else "no") if reached else "yes"
            row = [f"`{run.name}`", name, f"{score:.3f}", f"{sent / 1e6:.1f} MB", where, theirs, fewer]
            lines.append("| " + " | ".join(row) + " |")
    return lines


TITLE = "Merging policies trained apart: activation matching and RegMean"


def page(args: argparse.Namespace) -> int:
    runs = [Path(r) for r in args.runs]
    command = [sys.executable, "-m", "fleetmerge.cli.main", "results", *map(str, runs), "--out", args.out,
               "--title", args.title]  # fmt: skip
    if args.append:
        command += ["--append", args.append]
    subprocess.run(command, check=True)
    text = Path(args.out).read_text()
    curve_flag = f"--curve {args.curve} " if args.curve else ""
    curve_flag = (f"--append {args.append} " if args.append else "") + curve_flag
    title = "" if args.title == TITLE else f"--title '{args.title}' "
    regenerate = f"python scripts/trained_apart.py page --out {args.out} {title}{curve_flag}" + " ".join(
        map(str, runs)
    )
    text = text.replace(
        "Generated by `fleetmerge results", f"Generated by `{regenerate}`, which runs `fleetmerge results", 1
    )
    from fleetmerge.eval.plots import plot_frontier

    out = Path(args.out)
    summaries = [(r.name, json.loads((r / "summary.json").read_text())) for r in runs]
    figure = plot_frontier(summaries, out.parent / out.stem / "frontier.png")
    frontier = ["", "## Score against bytes sent", "", f"![frontier]({out.stem}/{figure.name})", ""]
    curve = _against_fedavg(runs, Path(args.curve)) if args.curve else []
    out.write_text(text + "\n".join([*frontier, *_targets(runs), *curve]) + "\n")
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    sub = parser.add_subparsers(dest="command", required=True)
    v = sub.add_parser("validate", help="choose RegMean's alpha on validation seeds")
    v.add_argument("--seeds", default="100,101,102")
    v.add_argument("--alphas", default="0.5,0.9,1.0")
    v.add_argument("--iterations", default="1,2")
    v.add_argument("--root", required=True)
    v.add_argument("--out", required=True)
    z = sub.add_parser("validate-zip", help="choose the partial zip's settings on validation seeds")
    z.add_argument("--seeds", default="100,101,102")
    z.add_argument("--root", required=True)
    z.add_argument("--out", required=True)
    q = sub.add_parser("validate-sequential", help="choose sequential RegMean's settings on validation seeds")
    q.add_argument("--seeds", default="100,101,102")
    q.add_argument("--root", required=True)
    q.add_argument("--out", required=True)
    p = sub.add_parser("page", help="the results page, with the issue's targets")
    p.add_argument("runs", nargs="+")
    p.add_argument("--out", required=True)
    p.add_argument("--append", default=None)
    p.add_argument("--title", default=TITLE)
    p.add_argument("--curve", default=None, help="a FedAvg run scored every round (bytes to reach a level)")
    args = parser.parse_args(argv)
    commands = {"validate": validate, "validate-zip": validate_zip, "page": page}
    return {**commands, "validate-sequential": validate_sequential}[args.command](args)


if __name__ == "__main__":
    sys.exit(main())
