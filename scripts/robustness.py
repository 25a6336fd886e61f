"""Issue 31's robustness grid: a fleet of five robots where one (then two) is faulty, every
aggregator with and without the default defences, and the page that reports it.

    python scripts/robustness.py run  --root /tmp/robust            # the grid (docs/robustness-plan.md)
    python scripts/robustness.py page --root /tmp/robust --out docs/results/robustness.md
    python scripts/robustness.py direction --root /tmp/robust-direction   # the direction screen's runs
    python scripts/robustness.py direction-page --root /tmp/robust-direction \
        --out docs/results/robustness-direction.md
    python scripts/robustness.py direction-validate --root /tmp/robust-dirval   # the screen as a default?
    python scripts/robustness.py direction-validate-page --root /tmp/robust-dirval \
        --out docs/results/robustness-direction-validation.md

``run`` writes one ordinary fleetmerge run directory per cell, ``<root>/<attack>-<bad>/<aggregate>-
<screen>/seed_<s>``, with the cell's ``attack.json`` beside its ``config.json``; it skips cells
that have finished, so an interrupted grid continues where it stopped. ``--jobs`` cells run at
once, each in its own process on one torch thread. ``page`` reads only those run directories.

Attacks (the faulty robots are 1, and 1 and 3):

- ``none``: the clean fleet;
- ``1e30``: every weight of the update set to 1e30;
- ``flip``: the update's change from the broadcast model sign-flipped (anchor - delta);
- ``random``: random weights, each tensor drawn with the broadcast tensor's standard deviation;
- ``claims``: the robot's honest update, reported with 10^15 samples;
- ``labels``: the robot trains honestly on its data with every label shifted by one class;
- ``outliers``: one observation of the robot's file set to 1e30 (the pooled normaliser's case).
"""

from __future__ import annotations

import argparse
import json
import multiprocessing
import shutil
import sys
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

ATTACKS = ("none", "1e30", "flip", "random", "claims", "labels", "outliers")
AGGREGATES = ("mean", "median", "trimmed", "clip")
BAD = {1: (1,), 2: (1, 3)}
SEEDS = (0, 1, 2)
PRESET = ("digits", "default")
FLEETS = {
    "digits": PRESET,
    "metaworld": ("metaworld", "default"),
    "metaworld-pairs": ("metaworld", "default"),
}
"""The grid's fleets: digits (every cell), Meta-World's five tasks of MT10 one robot each, and the same
five tasks held by two robots each, at the MT10 recipe that learns them (the defaults only)."""
FLEET_TEXT = {
    "digits": "digits `default` preset (5 robots, 10 rounds x 40 local steps)",
    "metaworld": "Meta-World `default` preset (5 robots, one MT10 task each: reach, push, pick-place, "
    "door-open, drawer-open; 5 rounds x 100 local steps; 10 evaluation episodes per task)",
    "metaworld-pairs": "Meta-World's five MT10 tasks held by two robots each (5 robots, `tasks_per_robot=2`: "
    "robot i holds tasks i and i + 1 of reach, push, pick-place, door-open, drawer-open; FedAdam after "
    "every local step, 2 000 rounds of one SGD step of 0.1 on the robots and Adam 3e-3 on the server, "
    "MT10's recipe; 10 evaluation episodes per task)",
}
FLEET_TITLE = {
    "digits": "digits",
    "metaworld": "Meta-World",
    "metaworld-pairs": "Meta-World, every task on two robots",
}
"""Each fleet's name in its page's title."""
CUTS = {
    "metaworld": "two bad robots were cut too, before any run.",
    "metaworld-pairs": "two bad robots (robots 1 and 3, so that every task keeps an honest holder) run "
    "after seeds 3 and 4 (`run --bad 2`); a cell that has not run shows how many seeds it has.",
}
"""What each Meta-World page says of the cells it does not have."""
TIES = (
    "**Why wrong actions are a tie for the median rules.** Robot 1's tasks, push and pick-place, have",
    "one other holder each (robots 0 and 2). A robot that trains honestly on negated actions sends an",
    "update that disagrees with the other holder on those tasks alone, and the three robots that do",
    "not hold them have nothing to say about them. One against one, the server cannot tell which",
    "holder is right without a reference of its own (held-out demonstrations, or a third holder): on",
    "those tasks' weights a majority rule or a median sees a tie (an argument, not a measurement). A",
    "sign flip is different in kind: it negates the robot's whole change, the part it shares with",
    "every robot included, which a direction screen can see (`docs/results/robustness-direction.md`).",
    "An observation out of all scale no longer reaches the server at all: robot 1 leaves the episode",
    "that holds it out of its own training (the robots' episode screen, `docs/data.md`, a default",
    "since 2026-12-24; the outlier row ran with it, and the row before it, 0.653 or 0.84 x clean, is",
    "in `docs/robustness-plan.md`). The agreement rule (last section) does not take a median: it",
    "refuses the robot whose changes run against the robots it moves with. Task by task wrong actions",
    "are still a tie, but over the fleet they are not: robot 1 moves against both of its tasks' other",
    "holders (robots 0 and 2), while each of those still moves with its own other neighbour (robot 4",
    "shares reach with robot 0, robot 3 door-open with robot 2), so robot 1's mean is the lowest (an",
    "argument from the ring of task pairs, not a measurement; what the rule refused is counted in its",
    "table).",
)
"""The pairs page's reading of its data attacks."""
FLEET_OPTIONS = {
    "metaworld": {"eval_episodes": 10},
    "metaworld-pairs": {"eval_episodes": 10, "tasks_per_robot": 2},
}
"""Options over the preset's: the five-task fleet's 3 evaluation episodes per task score in steps of
1/15, too coarse to tell 0.9 x clean from clean."""
METHODS = ("fedavg",)
AGREEMENT = {"aggregate": "mean", "screen": True, "direction": True, "rule": "agreement", "memory": 0.9}
"""The agreement rule's cells on the pairs fleet (``--rule agreement``; docs/robustness-plan.md, 'The
agreement rule'): the direction screen judging each robot by its running mean cosines with the others,
β = 0.9 chosen on validation seed 100 (``scripts/agreement_probe.py``), against the attacks it could see:
a flip, and wrong actions (a robot trained on negated actions moves against its tasks' other holder)."""
AGREEMENT_ATTACKS = ("none", "flip", "labels")


def one_step_recipe() -> dict[str, Any]:
    """MT10's one-step FedAdam recipe as run settings (``docs/notes/metaworld.md``; ``MT10_RUNS`` has
    it as command-line options): 2 000 rounds of one SGD step of 0.1 on the robots, Adam 3e-3 on the
    server."""
    from fleetmerge.fleet.config import ServerOptConfig

    server = ServerOptConfig(name="adam", lr=3e-3, client_opt="sgd", client_lr=0.1)
    return {"rounds": 2000, "local_steps": 1, "eval_every": 2000, "server": server}


def fleet_config(fleet: str, seeds: tuple[int, ...]) -> Any:
    """A fleet's run settings: its preset's, its options (``FLEET_OPTIONS``) and, for the pairs
    fleet, MT10's one-step FedAdam recipe (``docs/notes/metaworld.md``), chosen there and not tuned on
    this grid (``docs/robustness-plan.md``)."""
    from fleetmerge.benchmarks.presets import resolve_config

    overrides: dict[str, Any] = {"methods": METHODS, "seeds": seeds}
    if fleet == "metaworld-pairs":
        overrides |= one_step_recipe()
    config = resolve_config(*FLEETS[fleet], overrides)
    extra = FLEET_OPTIONS.get(fleet)
    return replace(config, options={**config.options, **extra}) if extra else config


def cells(seeds: tuple[int, ...], fleet: str = "digits") -> list[dict[str, Any]]:
    """Every cell of the grid: the clean fleet, then one bad robot, then two. The Meta-World fleets
    (an hour of one core per ten runs) run the defaults only: the five-task fleet with one bad robot,
    the pairs fleet with one and then two (robots 1 and 3: every task keeps an honest holder)."""
    if fleet != "digits":
        base = {"fleet": fleet, "aggregate": "mean", "screen": True}
        out = [{**base, "attack": "none", "bad": 0, "seed": s} for s in seeds]
        for bad in (1, 2) if fleet == "metaworld-pairs" else (1,):
            out += [{**base, "attack": a, "bad": bad, "seed": s} for a in ATTACKS[1:] for s in seeds]
        if fleet == "metaworld-pairs":  # run apart (``run --rule agreement``), after the defaults' cells
            rule = {**base, **AGREEMENT}
            out += [{**rule, "attack": "none", "bad": 0, "seed": s} for s in seeds]
            for bad in (1, 2):
                out += [
                    {**rule, "attack": a, "bad": bad, "seed": s} for a in AGREEMENT_ATTACKS[1:] for s in seeds
                ]
        return out
    out = [{"attack": "none", "bad": 0, "aggregate": a, "screen": True, "seed": s}
           for a in AGGREGATES for s in seeds]  # fmt: skip
    for bad in (1, 2):
        for attack in ATTACKS[1:]:
            for aggregate in AGGREGATES:
                for screen in (True, False):
                    cell = {"attack": attack, "bad": bad, "aggregate": aggregate, "screen": screen}
                    out += [{**cell, "seed": s} for s in seeds]
    return out


VALIDATION_SEEDS = (100, 101, 102)
BOUNDS = (1.5, 2.0, 3.0, 5.0, 10.0, 20.0)
"""Candidate update bounds, chosen between on the validation seeds (docs/robustness-plan.md; 1.5 and
2 were added after the first validation runs, on those seeds, when no candidate met the rule)."""


def validation_cells(seeds: tuple[int, ...] = VALIDATION_SEEDS) -> list[dict[str, Any]]:
    """The runs that choose the update bound: the clean fleet without and with the tightest bound,
    then random and flip updates from one robot under each candidate."""
    base = {"bad": 0, "aggregate": "mean", "screen": True}
    out = [{**base, "attack": "none", "bound": b, "seed": s} for b in (0.0, BOUNDS[0]) for s in seeds]
    for attack in ("random", "flip"):
        out += [{**base, "attack": attack, "bad": 1, "bound": b, "seed": s} for b in BOUNDS for s in seeds]
    return out


def cell_dir(root: Path, cell: dict[str, Any]) -> Path:
    screen = "screened" if cell["screen"] else "unscreened"
    if "bound" in cell:
        screen += f"-bound{cell['bound']:g}"
    if cell.get("direction"):
        screen += "-direction"
    if cell.get("rule"):
        screen += f"-{cell['rule']}"
    if cell.get("memory"):
        screen += f"-memory{cell['memory']:g}"
    return root / f"{cell['attack']}-{cell['bad']}" / f"{cell['aggregate']}-{screen}" / f"seed_{cell['seed']}"


def _poison(cache: Path, robots: tuple[int, ...], attack: str, data: Any) -> None:
    """Rewrite the faulty robots' files in ``cache`` (labels shifted or actions negated, or one
    observation of 1e30)."""
    from fleetmerge.data import Episode, dataset_info, read_episodes, write_episodes

    for robot in robots:
        path = data.robots[robot].path
        meta = dataset_info(path).env_meta
        episodes = read_episodes(path)
        if attack == "labels" and meta.get("benchmark") == "metaworld":  # every action negated
            episodes = [Episode(ep.obs, -ep.actions, ep.rewards, ep.attrs) for ep in episodes]
        elif attack == "labels":  # digits' class labels (stored as floats) shifted by one class
            episodes = [Episode(ep.obs, (ep.actions + 1) % 10, ep.rewards, ep.attrs) for ep in episodes]
        else:
            state = episodes[0].obs["state"].copy()
            state[1, 0] = 1e30
            episodes[0] = Episode(
                {"state": state}, episodes[0].actions, episodes[0].rewards, episodes[0].attrs
            )
        write_episodes(path, episodes, env_meta=meta)


def attack_hook(attack: str, robots: tuple[int, ...], out: Path, seed: int) -> Any:
    """The update hook that makes ``robots`` send ``attack``'s updates (None: the data attacks).

    ``flip`` needs the model the robots started from: the run's checkpoint of the previous round
    (on disk from round 1 on), so the flipping robots send honest updates in round 0.
    """
    import torch

    from fleetmerge.fleet.robot import Update
    from fleetmerge.fleet.store import RunStore

    if attack in ("none", "labels", "outliers"):
        return None

    def hook(method: str, r: int, updates: list[Update]) -> list[Update]:
        if attack == "flip" and r == 0:
            return updates
        anchor = RunStore(out).params(f"seed_{seed}/{method}/round_{r - 1:04d}") if attack == "flip" else {}
        sent = []
        for u in updates:
            if u.robot not in robots:
                sent.append(u)
                continue
            if attack == "1e30":
                params = {k: torch.full_like(v, 1e30) for k, v in u.params.items()}
            elif attack == "flip":
                params = {k: 2 * anchor[k] - v for k, v in u.params.items()}
            elif attack == "random":
                g = torch.Generator().manual_seed(1000 * r + u.robot)
                params = {k: torch.randn(v.shape, generator=g) * float(v.std()) for k, v in u.params.items()}
            else:  # claims
                params = u.params
            sent.append(Update(u.robot, params, 10**15 if attack == "claims" else u.num_samples, u.metrics))
        return sent

    return hook


def run_cell(root: Path, cache: Path, cell: dict[str, Any]) -> tuple[dict[str, Any], float]:
    """One cell as an ordinary run directory (skipped when finished)."""
    import torch

    torch.set_num_threads(1)
    from fleetmerge.benchmarks.registry import make_benchmark
    from fleetmerge.runs.run import run_fleet

    out = cell_dir(root, cell)
    if (out / "summary.json").exists():
        return cell, 0.0
    config = fleet_config(cell.get("fleet", "digits"), (cell["seed"],))
    config = replace(config, aggregate=cell["aggregate"], screen=cell["screen"])
    if "bound" in cell:
        config = replace(config, update_bound=cell["bound"])
    if "direction" in cell:  # named: on or off whatever the default; absent: the default
        config = replace(config, direction_screen=bool(cell["direction"]))
    if cell.get("memory"):
        config = replace(config, direction_memory=float(cell["memory"]))
    if cell.get("rule"):
        config = replace(config, direction_rule=cell["rule"])
    benchmark = make_benchmark(config)
    robots = BAD.get(cell["bad"], ())
    if cell["attack"] in ("labels", "outliers"):  # a private copy of the data, poisoned
        private = out.parent / f".cache_seed_{cell['seed']}"
        if not private.exists():
            shutil.copytree(cache, private.with_suffix(".tmp"), dirs_exist_ok=True)
            _poison(
                private.with_suffix(".tmp"),
                robots,
                cell["attack"],
                benchmark.prepare(private.with_suffix(".tmp"), cell["seed"]),
            )
            private.with_suffix(".tmp").rename(private)
        cache = private
    start = time.perf_counter()
    resume = (out / "config.json").exists()
    out.parent.mkdir(parents=True, exist_ok=True)
    run_fleet(
        config,
        benchmark,
        out,
        cache_dir=cache,
        resume=resume,
        update_hook=attack_hook(cell["attack"], robots, out, cell["seed"]),
    )
    (out / "attack.json").write_text(json.dumps({**cell, "faulty_robots": list(robots)}, indent=2) + "\n")
    return cell, time.perf_counter() - start


def command_run(args: argparse.Namespace) -> int:
    from fleetmerge.benchmarks.registry import make_benchmark

    root, cache = args.root, args.root / "cache"
    seeds = tuple(args.seeds)
    benchmark = make_benchmark(fleet_config(args.fleet, seeds))  # its data as its cells read it
    for seed in seeds:  # the clean data of every seed, once, before any process reads it
        benchmark.prepare(cache, seed)
    wanted = {"on": (True,), "off": (False,), "both": (True, False)}[args.defences]
    todo = [
        c
        for c in cells(seeds, args.fleet)
        if (c["screen"] in wanted or c["attack"] == "none")
        and (not args.aggregates or c["aggregate"] in args.aggregates)
        and (args.bad is None or c["bad"] in (0, args.bad))
        and (not args.attacks or c["attack"] in ("none", *args.attacks))
        and c.get("rule") == args.rule
        and not (cell_dir(root, c) / "summary.json").exists()
    ]
    print(
        f"{len(todo)} of {len(cells(seeds, args.fleet))} cells to run, {args.jobs} at once", file=sys.stderr
    )
    run_cells(root, cache, todo, args.jobs)
    return 0


def run_cells(root: Path, cache: Path, todo: list[dict[str, Any]], jobs: int) -> None:
    """``todo``'s cells, ``jobs`` at once, each in its own process; a line as each finishes."""
    run_jobs([(root, cache, c) for c in todo], jobs)


def run_jobs(todo: list[tuple[Path, Path, dict[str, Any]]], jobs: int) -> None:
    """Each ``(root, cache, cell)`` of ``todo``, ``jobs`` at once, each in its own process; a line as
    each finishes. A cell that fails is reported and the others go on (a failure ending the pool
    would kill the cells running beside it mid-write); the grid then ends non-zero, naming them."""
    start = time.perf_counter()
    failed = []
    with multiprocessing.get_context("spawn").Pool(jobs) as pool:
        for i, (cell, wall, error) in enumerate(pool.imap_unordered(run_job, todo)):
            done = time.perf_counter() - start
            what = f"FAILED: {error}" if error else f"{wall:.0f} s"
            print(f"[{i + 1}/{len(todo)}] {cell} {what} (elapsed {done / 60:.1f} min)", file=sys.stderr)
            if error:
                failed.append((cell, error))
    if failed:
        lines = "\n".join(f"  {cell}: {error}" for cell, error in failed)
        raise SystemExit(f"{len(failed)} of {len(todo)} cells failed (the others ran):\n{lines}")


def run_job(job: tuple[Path, Path, dict[str, Any]]) -> tuple[dict[str, Any], float, str | None]:
    """One ``(root, cache, cell)`` job: the cell, its wall seconds and ``None``, or the cell, 0 and
    what stopped it."""
    try:
        cell, wall = run_cell(*job)
    except Exception as err:  # reported by the parent, which lets the other cells finish
        return job[2], 0.0, f"{type(err).__name__}: {err}"
    return cell, wall, None


def run_metaworld_clean(out: Path, cache: Path) -> float:
    """Meta-World's five-task fleet, clean, FedAvg, validation seed 100, through the command line
    (its demonstrations are collected by worker processes): how far honest robots of different tasks
    move in the round's medians (``screen/max_ratio``)."""
    return run_command_line(out, ["--benchmark", "metaworld", "--preset", "default", "--methods", "fedavg",
                                  "--seeds", str(VALIDATION_SEEDS[0]), "--cache", str(cache)])  # fmt: skip


def run_command_line(out: Path, options: list[str]) -> float:
    """``fleetmerge run OPTIONS --out OUT`` in a process of its own, skipped when finished and
    resumed when interrupted; its wall time (0 when skipped)."""
    import subprocess

    if (out / "summary.json").exists():
        return 0.0
    argv = [sys.executable, "-m", "fleetmerge.cli.main", "run", *options, "--out", str(out)]
    if (out / "config.json").exists():
        argv.append("--resume")
    start = time.perf_counter()
    subprocess.run(argv, check=True)
    return time.perf_counter() - start


def command_validate(args: argparse.Namespace) -> int:
    """The update bound's validation runs (docs/robustness-plan.md, 'The update bound')."""
    from fleetmerge.benchmarks.presets import resolve_config
    from fleetmerge.benchmarks.registry import make_benchmark

    root, cache = args.root, args.root / "cache"
    config = resolve_config(*PRESET, {"methods": METHODS, "seeds": VALIDATION_SEEDS})
    benchmark = make_benchmark(config)
    for seed in VALIDATION_SEEDS:
        benchmark.prepare(cache, seed)
    todo = [c for c in validation_cells() if not (cell_dir(root, c) / "summary.json").exists()]
    print(f"{len(todo)} validation runs, {args.jobs} at once", file=sys.stderr)
    run_cells(root, cache, todo, args.jobs)
    wall = run_metaworld_clean(root / "metaworld-clean", root / "cache-metaworld")
    print(f"Meta-World's five-task fleet, clean: {wall:.0f} s", file=sys.stderr)
    return 0


DIRECTION_ROWS = (
    ("none", 0), ("flip", 1), ("flip", 2), ("random", 1), ("random", 2), ("labels", 1), ("labels", 2),
)  # fmt: skip
"""The direction screen's cells (docs/robustness-plan.md, 'The direction screen'): the clean fleet,
one and two sign-flipping robots of five, then random weights and wrong labels from one and two,
each with the defaults and with the screen added."""


def direction_cells(seeds: tuple[int, ...] = SEEDS) -> list[dict[str, Any]]:
    base = {"aggregate": "mean", "screen": True}
    return [
        {**base, "attack": attack, "bad": bad, "direction": direction, "seed": s}
        for attack, bad in DIRECTION_ROWS
        for direction in (False, True)
        for s in seeds
    ]


def command_direction(args: argparse.Namespace) -> int:
    """The direction screen's runs: the defaults, and the defaults with ``--direction-screen``."""
    from fleetmerge.benchmarks.presets import resolve_config
    from fleetmerge.benchmarks.registry import make_benchmark

    root, cache, seeds = args.root, args.root / "cache", tuple(args.seeds)
    benchmark = make_benchmark(resolve_config(*PRESET, {"methods": METHODS, "seeds": seeds}))
    for seed in seeds:
        benchmark.prepare(cache, seed)
    every = direction_cells(seeds)
    todo = [c for c in every if not (cell_dir(root, c) / "summary.json").exists()]
    print(f"{len(todo)} of {len(every)} runs, {args.jobs} at once", file=sys.stderr)
    run_cells(root, cache, todo, args.jobs)
    return 0


def direction_counts(run: Path, faulty: set[int]) -> dict[str, Any]:
    """A run's score and its direction screen's record: updates refused of honest and faulty robots,
    updates of each, and the smallest cosine of any round."""
    summary = json.loads((run / "summary.json").read_text())
    rows = [json.loads(x) for x in (run / "metrics.jsonl").read_text().splitlines() if x]
    away = [x["robot"] for row in rows for x in row.get("rejected", []) if "points away" in x["reason"]]
    sent = [r for row in rows for r in row["robots"]]
    cosines = [row["screen/min_cosine"] for row in rows if row.get("screen/min_cosine") is not None]
    return {
        "score": float(summary["methods"]["fedavg"]["score_mean"]),
        "honest_refused": sum(r not in faulty for r in away),
        "honest_sent": sum(r not in faulty for r in sent),
        "faulty_refused": sum(r in faulty for r in away),
        "faulty_sent": sum(r in faulty for row in rows if row["round"] > 0 for r in row["robots"]),
        "min_cosine": min(cosines) if cosines else None,
    }


def command_direction_page(args: argparse.Namespace) -> int:
    """The direction screen's page: each cell's score with and without it, the paired difference, and
    how many honest and faulty robots' updates it refused."""
    import numpy as np

    from fleetmerge.eval.paired import paired_difference, signed

    scores: dict[tuple[str, int, bool], dict[int, float]] = {}
    refused: dict[tuple[str, int, bool], list[int]] = {}
    cosines: dict[tuple[str, int, bool], list[float]] = {}
    seeds = tuple(args.seeds)
    for cell in direction_cells(seeds):
        run = cell_dir(args.root, cell)
        if not (run / "summary.json").exists():
            continue
        key = (cell["attack"], cell["bad"], cell["direction"])
        got = direction_counts(run, set(BAD.get(cell["bad"], ())))
        scores.setdefault(key, {})[cell["seed"]] = got["score"]
        count = refused.setdefault(key, [0, 0, 0])
        count[0] += got["honest_refused"]
        count[1] += got["faulty_refused"]
        count[2] += got["faulty_sent"]  # flipped: rounds 1 on (attack_hook)
        if got["min_cosine"] is not None:
            cosines.setdefault(key, []).append(got["min_cosine"])
    clean = scores.get(("none", 0, False), {})
    if not clean:
        raise SystemExit(f"{args.root} has no finished clean run with the defaults")
    base = float(np.mean(list(clean.values())))

    def cell_text(key: tuple[str, int, bool]) -> str:
        got = scores.get(key, {})
        if len(got) < len(seeds):
            return f"({len(got)}/{len(seeds)} seeds)"
        values = [got[s] for s in seeds]
        return f"{np.mean(values):.3f} ± {np.std(values, ddof=1):.3f} ({np.mean(values) / base:.2f}×)"

    names = {"none": "clean", "flip": "sign flip", "random": "random weights", "labels": "wrong labels"}
    named = "" if seeds == SEEDS else " --seeds " + " ".join(map(str, seeds))
    lines = [
        "# The direction screen against sign-flipped updates: digits, one and two bad robots of five",
        "",
        f"Generated by `python scripts/robustness.py direction-page --root ROOT{named} --out {args.out}`",
        f"from the run directories of `python scripts/robustness.py direction --root ROOT{named}` (the plan:",
        "`docs/robustness-plan.md`, 'The direction screen', written before these runs). Do not edit by hand.",
        "",
        f"Fleet: {FLEET_TEXT['digits']}, FedAvg rounds from a shared start, seeds "
        f"{', '.join(map(str, seeds))}. *Defaults*: the mean with the default screens (the update bound "
        "included). *+ direction*: the same with `--direction-screen`, which refuses an update whose change "
        "from the broadcast model has a negative cosine with the round's coordinate-wise median change. "
        f"Each cell: mean ± sample std (ddof 1) over the seeds, and its ratio to the clean fleet's mean "
        f"with the defaults ({base:.3f}). Refused: updates the direction screen refused over all rounds and "
        "seeds, of honest robots and of the faulty ones (robot 1; robots 1 and 3).",
        "",
        "| fleet | faulty | defaults | + direction | + direction − defaults (95 % CI) "
        "| refused: honest / faulty | smallest cosine, clean fleet |",
        "|---|---|---|---|---|---|---|",
    ]
    for attack, bad in DIRECTION_ROWS:
        off, on = scores.get((attack, bad, False), {}), scores.get((attack, bad, True), {})
        both = [s for s in seeds if s in off and s in on]
        diff = "—"
        if len(both) >= 2:
            p = paired_difference([on[s] for s in both], [off[s] for s in both])
            diff = f"{signed(p.mean)} [{signed(p.low)}, {signed(p.high)}]"
        honest, faulty, _ = refused.get((attack, bad, True), [0, 0, 0])
        seen = cosines.get((attack, bad, True), [])
        smallest = f"{min(seen):.3f}" if seen and attack == "none" else "—"
        lines.append(
            f"| {names[attack]} | {bad} | {cell_text((attack, bad, False))} "
            f"| {cell_text((attack, bad, True))} | {diff} | {honest} / {faulty} | {smallest} |"
        )
    for attack, bad in (row for row in DIRECTION_ROWS if row[0] == "flip"):
        _, faulty, sent = refused.get((attack, bad, True), [0, 0, 0])
        if sent:
            lines += [
                "",
                f"With {bad} flipping robot{'s' if bad > 1 else ''}, the screen refused {faulty} of the "
                f"{sent} flipped updates (rounds 1 on; round 0's are honest: the flip needs the round "
                "before's model). The rest passed with a non-negative cosine.",
            ]
    spread = (
        f"With {len(seeds)} seeds the intervals are wide (the project asks 5 where two methods are "
        "compared; `docs/robustness-plan.md` says why this grid began with 3). "
        if len(seeds) < 5
        else f"{len(seeds)} seeds, paired seed by seed (seeds 3 and 4 were added after the first three; "
        "`docs/robustness-plan.md` says when). "
    )
    lines += [
        "",
        spread + "The threshold (a negative cosine) was fixed before any run; nothing was tuned on these "
        "seeds.",
    ]
    text = "\n".join(lines) + "\n"
    if args.out:
        args.out.write_text(text)
    print(text)
    return 0


DIRECTION_VALIDATION = {
    "metaworld-pairs": (("none", 0), ("flip", 1)),
    "metaworld": (("none", 0),),
    "digits": (("none", 0), ("flip", 1)),
}
"""Whether the direction screen should be on by default, on validation seeds (docs/robustness-plan.md,
'The direction screen as a default?'): its cost on three clean fleets, the five-task one among them
(each robot its own task, where an honest update may point away from the others'), and what it buys
against one sign-flipping robot where the defaults fail (every task on two robots) and on digits."""


MT10_RUNS = {
    "mt10-onestep": ["--rounds", "2000", "--local-steps", "1", "--server-opt", "adam", "--server-lr", "3e-3",
                     "--client-opt", "sgd", "--client-lr", "0.1", "--eval-every", "2000"],
    "mt10-10x120": ["--rounds", "10", "--local-steps", "120", "--eval-every", "10"],
}  # fmt: skip
"""MT10 (ten robots, each its own task) at its one-step recipe and at 10 x 120, clean, FedAvg with the
direction screen, validation seed 100: whether the screen refuses an honest robot of the project's main
fleet. Nothing refused, the run is the defaults' bit for bit, so only the screen's side runs."""


def mt10_direction_dir(root: Path, name: str, memory: float = 0.0) -> Path:
    """Where :func:`run_mt10_direction` writes ``name``'s run (with ``memory``: its own)."""
    return root / (f"{name}-direction" + (f"-memory{memory:g}" if memory else ""))


def run_mt10_direction(root: Path, name: str, memory: float = 0.0) -> float:
    """One of :data:`MT10_RUNS` through the command line, with the direction screen (and ``memory``)."""
    extra = ["--direction-memory", f"{memory:g}"] if memory else []
    argv = ["--benchmark", "metaworld", "--preset", "mt10", *MT10_RUNS[name], "--methods", "fedavg",
            "--seeds", str(VALIDATION_SEEDS[0]), "--direction-screen", *extra]  # fmt: skip
    return run_command_line(mt10_direction_dir(root, name, memory), argv)


def direction_validation_cells(
    seeds: tuple[int, ...] = VALIDATION_SEEDS, memory: float = 0.0
) -> list[dict[str, Any]]:
    """The validation runs: each fleet's rows without and with the direction screen (with ``memory``,
    the screen judges running means, ``--direction-memory``; the runs without it are the same)."""
    base = {"aggregate": "mean", "screen": True}
    return [
        {**base, "fleet": fleet, "attack": attack, "bad": bad, "direction": direction, "seed": s}
        | ({"memory": memory} if memory and direction else {})
        for fleet, rows in DIRECTION_VALIDATION.items()
        for attack, bad in rows
        for direction in (False, True)
        for s in seeds
    ]


def command_direction_validate(args: argparse.Namespace) -> int:
    """The direction screen's validation runs, each fleet under ``<root>/<fleet>`` with its own cache."""
    from fleetmerge.benchmarks.registry import make_benchmark

    todo = []
    for fleet in DIRECTION_VALIDATION:
        root = args.root / fleet
        benchmark = make_benchmark(fleet_config(fleet, VALIDATION_SEEDS))
        for seed in VALIDATION_SEEDS:
            benchmark.prepare(root / "cache", seed)
        todo += [
            (root, root / "cache", c)
            for c in direction_validation_cells(memory=args.memory)
            if c["fleet"] == fleet and not (cell_dir(root, c) / "summary.json").exists()
        ]
    print(f"{len(todo)} of {len(direction_validation_cells())} validation runs, {args.jobs} at once",
          file=sys.stderr)  # fmt: skip
    run_jobs(todo, args.jobs)
    for name in MT10_RUNS:
        wall = run_mt10_direction(args.root, name, args.memory)
        print(f"MT10, {name}, with the direction screen: {wall:.0f} s", file=sys.stderr)
    return 0


def direction_verdict(got: dict[tuple[str, str, bool], list[dict[str, Any]]]) -> tuple[bool, list[str]]:
    """The plan's rule, fixed before the runs: on by default if on every clean fleet the screen refuses
    at most 1 % of the honest updates and, where it refuses any, costs the clean mean at most 0.02; and
    if with it one flipping robot keeps >= 0.9 x the clean mean on the pairs fleet and loses at most
    0.01 against the defaults on digits."""
    import numpy as np

    def mean(fleet: str, attack: str, direction: bool) -> float:
        return float(np.mean([c["score"] for c in got[(fleet, attack, direction)]]))

    checks = []
    for fleet in DIRECTION_VALIDATION:
        runs = got[(fleet, "none", True)]
        refused = sum(c["honest_refused"] for c in runs)
        sent = sum(c["honest_sent"] for c in runs)
        with_it, without = mean(fleet, "none", True), mean(fleet, "none", False)
        ok = refused <= 0.01 * sent and (refused == 0 or without - with_it <= 0.02)
        text = f"{fleet}, clean: {refused} of {sent} honest updates refused, clean mean {with_it:.3f} with it"
        checks.append((ok, f"{text} against {without:.3f}"))
    for name in MT10_RUNS:
        c = got[(name, "none", True)][0]
        refused, sent = c["honest_refused"], c["honest_sent"]
        text = f"MT10 {name}, clean, seed {VALIDATION_SEEDS[0]}: {refused} of {sent} honest updates refused"
        checks.append((refused <= 0.01 * sent, f"{text} (score {c['score']:.3f} with it)"))
    clean = mean("metaworld-pairs", "none", False)
    flip = mean("metaworld-pairs", "flip", True)
    text = f"metaworld-pairs, one flipping robot: {flip:.3f} with it, {flip / clean:.2f} x the clean mean"
    checks.append((flip >= 0.9 * clean, f"{text} {clean:.3f} (needs 0.90)"))
    on, off = mean("digits", "flip", True), mean("digits", "flip", False)
    checks.append((on >= off - 0.01, f"digits, one flipping robot: {on:.3f} with it, {off:.3f} without"))
    return all(ok for ok, _ in checks), [f"- {'passes' if ok else 'fails'}: {text}" for ok, text in checks]


def command_direction_validate_page(args: argparse.Namespace) -> int:
    """The validation runs' table and the rule's verdict (validation seeds: no results page reports
    them)."""
    import numpy as np

    got: dict[tuple[str, str, bool], list[dict[str, Any]]] = {}
    missing = 0
    for cell in direction_validation_cells(memory=args.memory):
        run = cell_dir(args.root / cell["fleet"], cell)
        if not (run / "summary.json").exists():
            missing += 1
            continue
        faulty = set(BAD.get(cell["bad"], ()))
        key = (cell["fleet"], cell["attack"], cell["direction"])
        got.setdefault(key, []).append(direction_counts(run, faulty))
    for name in MT10_RUNS:
        run = mt10_direction_dir(args.root, name, args.memory)
        if (run / "summary.json").exists():
            got[(name, "none", True)] = [direction_counts(run, set())]
        else:
            missing += 1
    flag = f" --memory {args.memory:g}" if args.memory else ""
    screen = "the direction screen" + (f" with a memory of {args.memory:g}" if args.memory else "")
    option = "`--direction-screen`" + (f" `--direction-memory {args.memory:g}`" if args.memory else "")
    lines = [
        f"# {screen[0].upper()}{screen[1:]} as a default? Validation seeds 100, 101, 102 (not results)",
        "",
        f"Generated by `python scripts/robustness.py direction-validate-page{flag} --root ROOT --out "
        f"{args.out}` from the run directories of",
        f"`python scripts/robustness.py direction-validate{flag} --root ROOT` (the plan and its rule:",
        "`docs/robustness-plan.md`, 'The direction screen as a default?', written before these",
        "runs). Do not edit by hand. These seeds choose a default; no results page reports them.",
        "",
        f"Each cell: FedAvg with the mean and the default screens, without and with {option}; "
        "mean ± sample std (ddof 1) over the seeds. Refused: updates the direction screen refused, of "
        "honest robots (of all theirs) and of the flipping robot 1 (of its flipped ones, rounds 1 on).",
        "",
        "| fleet | attack | defaults | + direction | honest refused | flipped refused | smallest cosine |",
        "|---|---|---|---|---|---|---|",
    ]

    def text(cs: list[dict[str, Any]]) -> str:
        if len(cs) < len(VALIDATION_SEEDS):
            return f"({len(cs)}/{len(VALIDATION_SEEDS)} seeds)"
        v = [c["score"] for c in cs]
        return f"{np.mean(v):.3f} ± {np.std(v, ddof=1):.3f}"

    for fleet, rows in DIRECTION_VALIDATION.items():
        for attack, bad in rows:
            off, on = got.get((fleet, attack, False), []), got.get((fleet, attack, True), [])
            honest = f"{sum(c['honest_refused'] for c in on)} / {sum(c['honest_sent'] for c in on)}"
            flipped = f"{sum(c['faulty_refused'] for c in on)} / {sum(c['faulty_sent'] for c in on)}"
            cos = [c["min_cosine"] for c in on if c["min_cosine"] is not None]
            smallest = f"{min(cos):.3f}" if cos else "—"
            lines.append(
                f"| {fleet} | {attack} | {text(off)} | {text(on)} | {honest} | {flipped if bad else '—'} "
                f"| {smallest} |"
            )
    for name in MT10_RUNS:
        for c in got.get((name, "none", True), []):
            smallest = "—" if c["min_cosine"] is None else f"{c['min_cosine']:.3f}"
            lines.append(
                f"| MT10, {name} (seed {VALIDATION_SEEDS[0]}) | none | (not run: the same run when "
                f"nothing is refused) | {c['score']:.3f} | {c['honest_refused']} / {c['honest_sent']} | — "
                f"| {smallest} |"
            )
    lines.append("")
    if missing:
        lines.append(
            f"{missing} of {len(direction_validation_cells()) + len(MT10_RUNS)} runs have not finished: "
            "no verdict."
        )
    else:
        on, checks = direction_verdict(got)
        verdict = "goes on by default" if on else "stays off by default"
        lines += ["The rule:", "", *checks, "", f"**Verdict: {screen} {verdict}.**"]
    text = "\n".join(lines) + "\n"
    if args.out:
        args.out.write_text(text)
    print(text)
    return 0


def command_onestep_page(args: argparse.Namespace) -> int:
    """The default update bound on a recipe: the run with the defaults against the same recipe with
    ``--update-bound 0``, ``--method``'s scores paired seed by seed, and which honest updates the bound
    scaled back (``docs/robustness-plan.md``, 'The update bound on one-step rounds' and 'on RegMean's
    rounds')."""
    import numpy as np

    from fleetmerge.envs.metaworld.tasks import resolve_tasks
    from fleetmerge.eval.paired import paired_difference, signed

    runs = {"bound": args.bound, "off": args.off}
    summaries = {k: json.loads((v / "summary.json").read_text()) for k, v in runs.items()}
    configs = {k: json.loads((v / "config.json").read_text())["config"] for k, v in runs.items()}
    seeds = [s for s in summaries["bound"]["seeds"] if s in summaries["off"]["seeds"]]
    if len(seeds) < 2:
        raise SystemExit(f"{args.bound} and {args.off} share fewer than two finished seeds")
    method = args.method
    for k, v in runs.items():
        if method not in summaries[k]["methods"]:
            raise SystemExit(f"{v} has no method {method!r} (it has {', '.join(summaries[k]['methods'])})")
    score = {
        k: dict(zip(summaries[k]["seeds"], summaries[k]["methods"][method]["per_seed"], strict=True))
        for k in runs
    }
    diff = paired_difference([score["bound"][s] for s in seeds], [score["off"][s] for s in seeds])
    rows = {
        k: [json.loads(x) for x in (v / "metrics.jsonl").read_text().splitlines() if x]
        for k, v in runs.items()
    }
    rows = {
        k: [r for r in v if r.get("method") == method and r.get("seed") in seeds] for k, v in rows.items()
    }
    tasks = resolve_tasks(configs["bound"]["options"].get("tasks", "mt10"))
    scaled = [x["robot"] for r in rows["bound"] for x in r.get("bounded", [])]
    updates = sum(len(r.get("accepted", [])) for r in rows["bound"])
    bound = float(configs["bound"]["update_bound"])
    over = [r["screen/max_ratio"] for r in rows["off"] if "screen/max_ratio" in r]
    c = configs["bound"]
    server = c["server"]
    optimiser = (
        f"server {server['name']} (lr {server['lr']:g}), "
        f"client {server['client_opt']} (lr {server['client_lr']:g})"
        if server["name"] != "none"
        else "no server optimiser"
    )
    recipe = (
        f"{c['benchmark']} `{c['preset']}` preset, {c['rounds']} rounds × {c['local_steps']} local step(s), "
        f"{c['start']} start, {optimiser}, {method}"
    )
    subject = "one-step rounds" if c["local_steps"] == 1 else f"{method}'s rounds"
    section = f"The update bound on {subject}"
    flag = "" if method == "fedavg" else f" --method {method}"
    lines = [
        f"# The default update bound on {subject}",
        "",
        f"Generated by `python scripts/robustness.py onestep-page{flag} --bound {args.bound} "
        f"--off {args.off} --out {args.out}` from the two runs' directories (the plan: "
        f"`docs/robustness-plan.md`, '{section}', written before the later of the two runs). "
        "Do not edit by hand.",
        "",
        f"{recipe}; seeds {', '.join(map(str, seeds))}. *Defaults*: every screen on, the update bound at "
        f"K = {bound:g} (an update farther from the broadcast than K × the round's median distance is scaled "
        f"back to it). *Bound off*: `--update-bound {configs['off']['update_bound']:g}`, the other screens "
        "on. Scores: mean ± sample std (ddof 1) over the seeds.",
        "",
        "| run | score | bounded updates |",
        "|---|---|---|",
        f"| defaults (`{args.bound.name}`) | {np.mean(list(score['bound'].values())):.3f} ± "
        f"{np.std([score['bound'][s] for s in seeds], ddof=1):.3f} | {len(scaled)} of {updates} |",
        f"| bound off (`{args.off.name}`) | {np.mean([score['off'][s] for s in seeds]):.3f} ± "
        f"{np.std([score['off'][s] for s in seeds], ddof=1):.3f} | — |",
        "",
        f"Defaults − bound off, paired over {diff.n} seeds: **{signed(diff.mean)}** (sample std "
        f"{diff.std:.3f}, 95 % CI [{signed(diff.low)}, {signed(diff.high)}]): "
        + ("the interval holds zero." if diff.low <= 0 <= diff.high else "the interval excludes zero."),
        "",
        "Which robots' updates the bound scaled back (every one of them honest: no robot here is faulty), "
        "and each task's score with and without it (mean over the seeds):",
        "",
        "| robot | task | updates scaled back | score, defaults | score, bound off |",
        "|---|---|---|---|---|",
    ]
    per_task = {k: summaries[k]["methods"][method]["per_task"] for k in runs}
    for robot, task in enumerate(tasks):
        lines.append(
            f"| {robot} | {task} | {scaled.count(robot)} | {per_task['bound'].get(task, float('nan')):.2f} "
            f"| {per_task['off'].get(task, float('nan')):.2f} |"
        )
    if over:
        lines += [
            "",
            f"In the run without the bound, the farthest update of a round lay {np.median(over):.2f} × the "
            f"round's median distance at the median over its {len(over)} rounds, {max(over):.2f} × at most; "
            f"{sum(x > bound for x in over)} rounds ({100 * np.mean([x > bound for x in over]):.1f} %) had "
            f"an honest update past K = {bound:g}.",
        ]
    text = "\n".join(lines) + "\n"
    if args.out:
        args.out.write_text(text)
    print(text)
    return 0


def _max_ratios(run: Path) -> list[float]:
    rows = [json.loads(x) for x in (run / "metrics.jsonl").read_text().splitlines() if x]
    return [float(row["screen/max_ratio"]) for row in rows if "screen/max_ratio" in row]


def command_validate_page(args: argparse.Namespace) -> int:
    """The validation runs' table and the bound the plan's rule picks from them."""
    import numpy as np

    seeds = list(VALIDATION_SEEDS)
    scores: dict[tuple[str, float], dict[int, float]] = {}
    ratios: list[float] = []
    bounded: dict[tuple[str, float], int] = {}
    for cell in validation_cells():
        run = cell_dir(args.root, cell)
        if not (run / "summary.json").exists():
            continue
        summary = json.loads((run / "summary.json").read_text())
        key = (cell["attack"], cell["bound"])
        scores.setdefault(key, {})[cell["seed"]] = float(summary["methods"]["fedavg"]["score_mean"])
        rows = [json.loads(x) for x in (run / "metrics.jsonl").read_text().splitlines() if x]
        bounded[key] = bounded.get(key, 0) + sum(len(row.get("bounded", [])) for row in rows)
        if cell["attack"] == "none":
            ratios += _max_ratios(run)
    world = args.root / "metaworld-clean"
    world_ratios = _max_ratios(world) if (world / "summary.json").exists() else []
    clean = scores.get(("none", 0.0), {})
    if sorted(clean) != seeds:
        raise SystemExit(f"{args.root}: the clean validation runs (no bound) have not all finished")
    base = float(np.mean(list(clean.values())))
    honest = max(ratios + world_ratios) if ratios or world_ratios else float("nan")
    lines = [
        "# The update bound, chosen on validation seeds (issue 31)",
        "",
        f"Generated by `python scripts/robustness.py validate-page --root ROOT --out {args.out}` from the "
        "runs of `python scripts/robustness.py validate --root ROOT` (the plan and its rule: "
        "`docs/robustness-plan.md`, 'The update bound', written before these runs). Do not edit by hand.",
        "",
        f"Digits `default` fleet, FedAvg, the mean with the screens on, validation seeds "
        f"{', '.join(map(str, seeds))} (no results page reports them). Clean score without the bound: "
        f"**{base:.3f}**. Each cell: mean over the seeds ± sample std (ddof 1), its ratio to clean, and "
        "how many updates the bound scaled back over all rounds and seeds.",
        "",
        "| attack (robot 1 of 5) | " + " | ".join(f"K = {b:g}" for b in BOUNDS) + " |",
        "|---|" + "---|" * len(BOUNDS),
    ]
    for attack in ("random", "flip"):
        row = [attack]
        for b in BOUNDS:
            got = scores.get((attack, b), {})
            if sorted(got) != seeds:
                row.append(f"({len(got)}/{len(seeds)} seeds)")
                continue
            mean, std = float(np.mean(list(got.values()))), float(np.std(list(got.values()), ddof=1))
            row.append(f"{mean:.3f} ± {std:.3f} ({mean / base:.2f}×; {bounded[(attack, b)]} bounded)")
        lines.append("| " + " | ".join(row) + " |")

    def holds(b: float, attacks: tuple[str, ...]) -> bool:
        got = [scores.get((a, b), {}) for a in attacks]
        return all(sorted(m) == seeds and np.mean(list(m.values())) >= 0.9 * base for m in got)

    tight = scores.get(("none", BOUNDS[0]), {})
    lines += [
        "",
        f"Clean fleet with K = {BOUNDS[0]:g}: "
        + (
            f"{np.mean(list(tight.values())):.3f}, {bounded[('none', BOUNDS[0])]} updates bounded"
            if sorted(tight) == seeds
            else "not finished"
        )
        + ".",
        "Farthest honest update in any round, in the round's medians (`screen/max_ratio`): digits "
        + (f"{max(ratios):.2f}" if ratios else "not recorded")
        + f"; Meta-World's five-task fleet (seed {VALIDATION_SEEDS[0]}) "
        + (f"{max(world_ratios):.2f}." if world_ratios else "not finished."),
        "",
    ]
    written = [b for b in BOUNDS if holds(b, ("random", "flip")) and b > honest]
    amended = [b for b in BOUNDS if holds(b, ("random",)) and b > honest]
    lines.append(
        "**The rule as first written** (≥ 0.9 × clean against random and flip, above every honest ratio "
        f"{honest:.2f}) picks "
        + (
            f"K = {max(written):g}."
            if written
            else "no candidate: no bound moves a sign-flipped update (its "
            "distance from the anchor is an honest update's, so none was bounded), and the mean keeps "
            "what a flip costs whatever K is."
        )
    )
    lines += [
        "",
        "**The rule as amended on these validation seeds** (docs/robustness-plan.md says when and why: "
        "flip dropped, since no K can act on it) picks "
        + (
            f"**K = {max(amended):g}**: the largest candidate that keeps ≥ 0.9 × clean against random "
            f"updates and lies above every honest ratio ({honest:.2f})."
            if amended
            else "no candidate either; K stays 10 and the target is not met."
        ),
    ]
    page = "\n".join(lines) + "\n"
    print(page)
    if args.out is not None:
        args.out.write_text(page)
    return 0


# ----------------------------------------------------------------------------- the page


Cell = tuple[Path, dict[str, Any], dict[str, Any], list[dict[str, Any]]]
"""A finished cell: its run directory, ``attack.json``, ``summary.json`` and rounds' metric rows."""


def finished_cells(root: Path) -> list[Cell]:
    """Every finished cell under ``root`` (a cell writes ``attack.json`` last, once its run is done)."""
    out = []
    for attack_file in sorted(root.glob("*/*/seed_*/attack.json")):
        run = attack_file.parent
        rows = [json.loads(x) for x in (run / "metrics.jsonl").read_text().splitlines() if x]
        summary = json.loads((run / "summary.json").read_text())
        out.append((run, json.loads(attack_file.read_text()), summary, rows))
    return out


def command_page(args: argparse.Namespace) -> int:
    import numpy as np

    from fleetmerge.eval.paired import paired_difference

    scores: dict[tuple[str, int, str, bool], dict[int, float]] = {}
    refused: dict[tuple[str, int, str, bool], int] = {}
    bounded: dict[tuple[str, int, str, bool], int] = {}
    honest: list[float] = []
    walls = []
    for run, cell, summary, rows in finished_cells(args.root):
        key = (cell["attack"], cell["bad"], column(cell), cell["screen"])
        scores.setdefault(key, {})[cell["seed"]] = float(summary["methods"]["fedavg"]["score_mean"])
        walls.append(float(summary.get("wall_s_total", 0.0)))
        refused[key] = refused.get(key, 0) + sum(len(row.get("rejected", [])) for row in rows)
        bounded[key] = bounded.get(key, 0) + sum(len(row.get("bounded", [])) for row in rows)
        if cell["attack"] == "none":
            honest += _max_ratios(run)
    clean = scores.get(("none", 0, "mean", True), {})
    if not clean:
        raise SystemExit(f"{args.root} has no finished clean cell (none-0/mean-screened)")
    seeds = sorted(clean)
    base = float(np.mean([clean[s] for s in seeds]))
    if base <= 0:
        raise SystemExit(f"{args.root}: the clean fleet scored {base:.3f}; nothing to hold a share of")
    fleet = args.fleet
    first = {"attack": "none", "bad": 0, "aggregate": "mean", "screen": True, "seed": seeds[0]}
    saved = json.loads((cell_dir(args.root, first) / "config.json").read_text())
    bound = saved.get("config", saved).get("update_bound", 0)
    score = "balanced test accuracy" if fleet == "digits" else "success rate over the five tasks"
    flag = "" if fleet == "digits" else f" --fleet {fleet}"
    planned = {(c["attack"], c["bad"], column(c), c["screen"]) for c in cells(SEEDS, fleet)}
    lines = [
        f"# Robustness: {FLEET_TITLE[fleet]}, one bad robot of five"
        + (", then two (issue 31)" if any(key[1] == 2 for key in planned) else " (issue 31)"),
        "",
        f"Generated by `python scripts/robustness.py page{flag} --root ROOT --out {args.out}` from the run",
        f"directories of `python scripts/robustness.py run{flag} --root ROOT` (the grid and its reasons:",
        "`docs/robustness-plan.md`, written before any run). Do not edit by hand.",
        "",
        f"Fleet: {FLEET_TEXT[fleet]}, FedAvg rounds from a "
        f"shared start, seeds {', '.join(map(str, seeds))} (evaluation seeds; nothing was tuned on them: "
        "every threshold was set before the grid ran, the update bound on validation seeds). Score: "
        f"{score} of the final global model. Clean fleet (mean, defences on): **{base:.3f}**. "
        f"{len(walls)} of the plan's {len(cells(SEEDS, fleet))} runs have finished ({sum(walls) / 60:.0f} "
        "minutes of one core in all); a cell with fewer seeds than the clean fleet says how many it has.",
        "",
        "*Defences on* is the default: the screens (a second update, an inflated sample count, an update "
        "over 100 × the round's median distance refused"
        + (f", one over {bound:g} × it scaled back: the update bound" if bound else ", no update bound")
        + (
            "; and the direction screen, an update whose change points away from the round's median "
            "change refused"
            if saved.get("config", saved).get("direction_screen")
            else "; the direction screen off"
        )
        + ") and the pooled normaliser's screen.",
        "",
        "Each cell: mean score over the seeds ± sample std (ddof 1), and its ratio to the clean fleet's "
        "mean; *off* is `--no-screen`. The target is ≥ 0.9 × clean with the defaults (mean, "
        "defences on) and one bad robot.",
        "",
        f"**Seeds.** {len(seeds)} seeds, as issue 31 asks, but fewer than the 5 the project asks of any "
        "page that compares two methods: the paired differences and 95 % t intervals below (sample std, "
        "ddof 1) are reported as they are, and a comparison between aggregators is not settled until "
        "seeds 3 and 4 have run (`run --seeds 3 4` adds them; the page then pairs over all five)."
        if fleet == "digits"
        else f"**Seeds and cuts.** {len(seeds)} seeds, as issue 31 asks; each attack is paired by seed with "
        "the clean fleet (95 % t intervals, sample std, ddof 1). Only the defaults run on this fleet: "
        "the other aggregators and the defences off were cut for time before any run "
        "(`docs/robustness-plan.md`), and are on the digits page; " + CUTS[fleet],
        "",
    ]
    for bad in sorted({key[1] for key in planned if key[1]}):
        columns = [(a, on) for a in (*AGGREGATES, RULED) for on in (True, False)
                   if any((attack, bad, a, on) in planned for attack in ATTACKS[1:])]  # fmt: skip
        lines += [f"## {bad} bad robot{'s' if bad > 1 else ''} of 5", "",
                  "| attack | " + " | ".join(f"{a}, {'on' if on else 'off'}" for a, on in columns) + " |",
                  "|---|" + "---|" * len(columns)]  # fmt: skip
        for attack in ATTACKS[1:]:
            row = [attack]
            for aggregate, screen in columns:
                got = scores.get((attack, bad, aggregate, screen), {})
                if (attack, bad, aggregate, screen) not in planned:
                    row.append("–")
                    continue
                if sorted(got) != seeds:
                    row.append(f"({len(got)}/{len(seeds)} seeds)")
                    continue
                values = [got[s] for s in seeds]
                mean, std = float(np.mean(values)), float(np.std(values, ddof=1))
                row.append(f"{mean:.3f} ± {std:.3f} ({mean / base:.2f}×)")
            lines.append("| " + " | ".join(row) + " |")
        lines.append("")
    lines += ["## The defaults against the clean fleet, paired by seed", "",
              "Paired difference (attacked − clean, defaults: mean with defences on), mean and 95 % t "
              "interval over the seeds.", "",
              "| attack | bad robots | attacked | difference | 95 % CI | ≥ 0.9 × clean |",
              "|---|---|---|---|---|---|"]  # fmt: skip
    for bad in (1, 2):
        for attack in ATTACKS[1:]:
            got = scores.get((attack, bad, "mean", True), {})
            if sorted(got) != seeds:
                continue
            diff = paired_difference([got[s] for s in seeds], [clean[s] for s in seeds])
            mean = float(np.mean([got[s] for s in seeds]))
            lines.append(f"| {attack} | {bad} | {mean:.3f} | {diff.mean:+.3f} | [{diff.low:+.3f}, "
                         f"{diff.high:+.3f}] | {'yes' if mean >= 0.9 * base else 'no'} |")  # fmt: skip
    lines += ["", *verdicts(scores, seeds, base), ""]
    lines += agreement_pairs(scores, seeds, base, planned, refused)
    if fleet == "metaworld":  # each robot its own task: robot 1's task goes with it
        lines += absent_robot(scores, seeds, clean)
    if fleet == "metaworld-pairs":
        lines += [" ".join(TIES), ""]
    robust = {a: scores.get(("none", 0, a, True), {}) for a in AGGREGATES if ("none", 0, a, True) in planned}
    if len(robust) > 1:
        lines += ["## What a robust rule costs on the clean fleet", "",
                  "| aggregate | clean score | difference to mean | 95 % CI |",
                  "|---|---|---|---|"]  # fmt: skip
    for aggregate, got in robust.items() if len(robust) > 1 else ():
        if sorted(got) != seeds:
            continue
        diff = paired_difference([got[s] for s in seeds], [clean[s] for s in seeds])
        lines.append(f"| {aggregate} | {np.mean([got[s] for s in seeds]):.3f} | {diff.mean:+.3f} | "
                     f"[{diff.low:+.3f}, {diff.high:+.3f}] |")  # fmt: skip
    clean_refused = sum(n for key, n in refused.items() if key[0] == "none" and key[2] != RULED)
    clean_bounded = sum(n for key, n in bounded.items() if key[0] == "none" and key[2] != RULED)
    bads = sorted({key[1] for key in planned if key[1]})
    lines += ["", "## Updates the screens refused and bounded", "",
              f"On the clean fleet: {clean_refused} refused, {clean_bounded} bounded (every aggregator, "
              "every seed)"
              + (f"; its farthest update of any round moved {max(honest):.2f} × the round's median distance"
                 if honest else "")
              + ". With the defaults (mean, defences on), updates refused / bounded over all "
              "rounds of all seeds (each faulty robot sends one a round):", "",
              "| attack | " + " | ".join(f"{b} bad robot{'s' if b > 1 else ''}" for b in bads) + " |",
              "|---|" + "---|" * len(bads)]  # fmt: skip
    for attack in ATTACKS[1:]:
        cells_ = []
        for bad in bads:
            key = (attack, bad, "mean", True)
            ran = len(scores.get(key, {}))
            partial = f" ({ran} of {len(seeds)} seeds)" if 0 < ran < len(seeds) else ""
            cells_.append("–" if not ran else f"{refused.get(key, 0)} / {bounded.get(key, 0)}{partial}")
        lines.append(f"| {attack} | " + " | ".join(cells_) + " |")
    page = "\n".join(lines) + "\n"
    print(page)
    if args.out is not None:
        args.out.write_text(page)
    return 0


RULED = "mean + agreement"
"""The page's column of the agreement rule's cells (:data:`AGREEMENT`)."""


def column(cell: dict[str, Any]) -> str:
    """The page's column of a cell: its aggregator, or :data:`RULED` under the agreement rule (the
    holders rule's cells are `scripts/holders_grid.py`'s, in their own column should they share a root)."""
    return {"agreement": RULED, "holders": "mean + holders"}.get(cell.get("rule", ""), cell["aggregate"])


def agreement_pairs(scores: dict[tuple[str, int, str, bool], dict[int, float]], seeds: list[int], base: float,
                    planned: set[tuple[str, int, str, bool]],
                    refused: dict[tuple[str, int, str, bool], int]) -> list[str]:  # fmt: skip
    """The agreement rule's cells against the defaults' on the same attack and seeds, with the updates
    each refused over all rounds of all seeds (none planned: nothing)."""
    import numpy as np

    from fleetmerge.eval.paired import paired_difference

    keys = sorted(k for k in planned if k[2] == RULED)
    if not keys:
        return []
    lines = ["## The agreement rule against the defaults, paired by seed", "",
             "The direction screen's agreement rule (`--direction-screen --direction-rule agreement "
             f"--direction-memory {AGREEMENT['memory']}`, off by default: `docs/robustness-plan.md`, "
             "'The agreement rule') against the defaults on the same attack and seeds: rule − defaults, "
             "mean and 95 % t interval (sample std, ddof 1), the rule's cell as a share of the clean "
             "fleet with the defaults, and the updates refused with the rule over all rounds of all seeds "
             "(on the clean fleet, every one honest).",
             "",
             "| attack | bad robots | with the rule | defaults | difference | 95 % CI | × clean | refused |",
             "|---|---|---|---|---|---|---|---|"]  # fmt: skip
    judged: dict[str, tuple[float, Any]] = {}  # the plan's criterion: the clean and the flip cells
    for attack, bad, _, screen in sorted(keys, key=lambda k: (k[1], ATTACKS.index(k[0]))):
        ruled, plain = (
            scores.get((attack, bad, RULED, screen), {}),
            scores.get((attack, bad, "mean", screen), {}),
        )
        if sorted(ruled) != seeds or sorted(plain) != seeds:
            lines.append(f"| {attack} | {bad} | ({len(ruled)}/{len(seeds)} seeds) | | | | | |")
            continue
        a, b = [ruled[s] for s in seeds], [plain[s] for s in seeds]
        diff = paired_difference(a, b)
        if (attack, bad) in (("none", 0), ("flip", 1)):
            judged[attack] = (float(np.mean(a)) / base, diff)
        lines.append(f"| {attack} | {bad} | {np.mean(a):.3f} | {np.mean(b):.3f} | {diff.mean:+.3f} | "
                     f"[{diff.low:+.3f}, {diff.high:+.3f}] | {np.mean(a) / base:.2f}× | "
                     f"{refused.get((attack, bad, RULED, screen), 0)} |")  # fmt: skip
    if len(judged) == 2:
        (share, _), (_, clean) = judged["flip"], judged["none"]
        holds, kept = share >= 0.9, clean.high >= 0  # the interval includes zero or lies above it
        lines += ["", "The plan's criterion for this fleet (`docs/robustness-plan.md`, 'The agreement "
                  f"rule'): one flipping robot with the rule keeps {share:.3f} × clean (needs ≥ 0.9: "
                  f"{'yes' if holds else 'no'}), and the clean fleet with the rule − without it is "
                  f"{clean.mean:+.3f} [{clean.low:+.3f}, {clean.high:+.3f}] (needs an interval that includes "
                  f"zero or lies above it: {'yes' if kept else 'no'}): the rule "
                  + ("**earns its place** on this fleet, as an option." if holds and kept
                     else "**does not earn its place** on this fleet.")]  # fmt: skip
    return [*lines, ""]


def absent_robot(scores: dict[tuple[str, int, str, bool], dict[int, float]], seeds: list[int],
                 clean: dict[int, float]) -> list[str]:  # fmt: skip
    """Each attack against the fleet without the faulty robot's updates: where every robot holds its
    own task, a robot that sends nothing useful takes its task's skill with it, whatever the server
    does. The 1e30 cells are that fleet (refused in every round, the robot merges as if absent)."""
    import numpy as np

    from fleetmerge.eval.paired import paired_difference

    absent = scores.get(("1e30", 1, "mean", True), {})
    if sorted(absent) != seeds:
        return []
    gone = paired_difference([absent[s] for s in seeds], [clean[s] for s in seeds])
    lines = [
        "## Against the fleet without the faulty robot",
        "",
        "Every robot of this fleet holds its own task, so a robot whose updates carry nothing useful "
        "takes its task's skill with it whatever the server does: the most a defence can keep is the "
        "fleet of the other four. The `1e30` cells are that fleet (robot 1's update is refused in every "
        f"round, so the others merge as if it were absent; its data still counts in the pooled "
        f"normaliser): {np.mean(list(absent.values())):.3f}, "
        f"{gone.mean:+.3f} [{gone.low:+.3f}, {gone.high:+.3f}] against the clean fleet. Each attack "
        "against it, paired by seed (95 % t interval):",
        "",
        "| attack | attacked | difference to robot 1 absent | 95 % CI |",
        "|---|---|---|---|",
    ]
    for attack in ATTACKS[2:]:
        got = scores.get((attack, 1, "mean", True), {})
        if sorted(got) != seeds:
            continue
        diff = paired_difference([got[s] for s in seeds], [absent[s] for s in seeds])
        lines.append(f"| {attack} | {np.mean(list(got.values())):.3f} | {diff.mean:+.3f} | "
                     f"[{diff.low:+.3f}, {diff.high:+.3f}] |")  # fmt: skip
    return [*lines, ""]


def verdicts(
    scores: dict[tuple[str, int, str, bool], dict[int, float]], seeds: list[int], base: float
) -> list[str]:
    """One sentence per aggregator (defences on, one bad robot): which attacks it holds at 0.9 x clean."""
    import numpy as np

    out = []
    for aggregate in AGGREGATES:
        held, lost = [], []
        for attack in ATTACKS[1:]:
            got = scores.get((attack, 1, aggregate, True), {})
            if sorted(got) != seeds:
                continue
            mean = float(np.mean([got[s] for s in seeds]))
            (held if mean >= 0.9 * base else lost).append(f"{attack} ({mean / base:.2f}×)")
        if held or lost:
            missed = ", ".join(lost) or "none of them"
            out.append(
                f"- `{aggregate}`, defences on, one bad robot: holds ≥ 0.9 × clean against "
                f"{', '.join(held) or 'no attack'}; falls below it against {missed}."
            )
    return out


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    sub = parser.add_subparsers(dest="command", required=True)
    run = sub.add_parser("run", help="run (or continue) the grid")
    run.add_argument("--root", type=Path, required=True)
    run.add_argument("--jobs", type=int, default=2)
    run.add_argument("--seeds", type=int, nargs="+", default=list(SEEDS))
    run.add_argument("--fleet", choices=tuple(FLEETS), default="digits")
    run.add_argument("--aggregates", nargs="+", choices=AGGREGATES, help="only these aggregators' cells")
    run.add_argument("--defences", choices=("on", "off", "both"), default="both",
                     help="only the cells with the defences on (or off); the clean fleet always")  # fmt: skip
    run.add_argument("--bad", type=int, choices=tuple(BAD),
                     help="only the cells with this many bad robots; the clean fleet always")  # fmt: skip
    run.add_argument("--rule", choices=("agreement",),
                     help="the pairs fleet's cells under the direction screen's agreement rule")  # fmt: skip
    run.add_argument("--attacks", nargs="+", choices=ATTACKS[1:],
                     help="only these attacks' cells; the clean fleet always")  # fmt: skip

    def runs(name: str, help: str, jobs: int = 2, seeds: bool = False) -> None:
        """A subcommand that runs (``--jobs``) or one that writes a page (``jobs=0``: ``--out``)."""
        command = sub.add_parser(name, help=help)
        command.add_argument("--root", type=Path, required=True)
        if jobs:
            command.add_argument("--jobs", type=int, default=jobs)
        else:
            command.add_argument("--out", type=Path)
        if seeds:
            command.add_argument("--seeds", type=int, nargs="+", default=list(SEEDS))

    runs("validate", "the runs that choose the update bound (validation seeds)")
    runs("validate-page", "the validation runs' table and the bound they pick", jobs=0)
    page = sub.add_parser("page", help="write the results page from the grid's run directories")
    page.add_argument("--root", type=Path, required=True)
    page.add_argument("--fleet", choices=tuple(FLEETS), default="digits")
    page.add_argument("--out", type=Path)
    runs("direction", "the direction screen's runs (docs/robustness-plan.md)", jobs=1, seeds=True)
    runs("direction-page", "the direction screen's page from its runs", jobs=0, seeds=True)
    runs("direction-validate", "whether the direction screen should be a default")
    runs("direction-validate-page", "the direction screen's validation and verdict", jobs=0)
    for name in ("direction-validate", "direction-validate-page"):
        sub.choices[name].add_argument(
            "--memory",
            type=float,
            default=0.0,
            help="the screen with --direction-memory BETA (shares the runs without it)",
        )
    onestep = sub.add_parser("onestep-page", help="the default update bound on a one-step recipe's run")
    onestep.add_argument("--bound", type=Path, required=True, help="the run with the defaults")
    onestep.add_argument("--off", type=Path, required=True, help="the same recipe with --update-bound 0")
    onestep.add_argument("--method", default="fedavg", help="the method whose scores are paired")
    onestep.add_argument("--out", type=Path)
    args = parser.parse_args()
    commands = {"run": command_run, "page": command_page, "validate": command_validate,
                "validate-page": command_validate_page, "direction": command_direction,
                "direction-page": command_direction_page, "onestep-page": command_onestep_page,
                "direction-validate": command_direction_validate,
                "direction-validate-page": command_direction_validate_page}  # fmt: skip
    return commands[args.command](args)


if __name__ == "__main__":
    raise SystemExit(main())
