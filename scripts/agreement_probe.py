"""Issue 31's probe of the agreement rule (``--direction-rule agreement``) on validation seeds: how
often it would refuse honest robots, and a flipping one, on each of the robustness grid's fleets.

    python scripts/agreement_probe.py run --root /tmp/probe                       # every probe run
    python scripts/agreement_probe.py page --root /tmp/probe --out docs/results/robustness-agreement-probe.md

``run`` trains each fleet once per attack (``none``, and ``flip``: robot 1 sends its change sign-flipped
from round 1 on, as the grid's attack) on validation seed 100 with the defaults, and records every
round's matrix of cosines between the changes the robots sent (``fleet.direction.change_cosines``,
after the attack, before any screen) in ``<root>/<fleet>-<attack>-seed<seed>/cosines.json``. Nothing
is screened by direction, so one run serves every memory: ``page`` replays the recorded cosines
through the rule itself (``AgreementMemory`` and ``agreement_refusals``) at each candidate memory
and counts the updates it would have refused, robot by robot, under the ``agreement`` rule and under
``holders`` (each robot judged only by the robots that hold one of its tasks; the tasks are read
from the run's data). Runs are skipped when finished.
The fleets: the grid's three (``scripts/robustness.py``) and MT10, ten robots of one task each, at
10 x 120 and at its one-step FedAdam recipe.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent))

FLEETS = ("metaworld-pairs", "digits", "metaworld", "mt10-10x120", "mt10-onestep")
ATTACKS = {"metaworld-pairs": ("none", "flip"), "digits": ("none", "flip"), "metaworld": ("none", "flip"),
           "mt10-10x120": ("none",), "mt10-onestep": ("none",)}  # fmt: skip
"""MT10's runs are clean: whether the rule refuses an honest robot of the project's main fleet."""
SEED = 100
MEMORIES = (0.0, 0.5, 0.9, 0.99)
FLIPPED = 1
"""The robot that flips (the grid's one bad robot, ``robustness.BAD[1]``)."""


def fleet_config(fleet: str, seed: int) -> Any:
    """The robustness grid's fleet (``scripts/robustness.py``), or MT10 at 10 x 120 or one step."""
    import robustness

    from fleetmerge.benchmarks.presets import resolve_config

    if not fleet.startswith("mt10"):
        return robustness.fleet_config(fleet, (seed,))
    overrides: dict[str, Any] = {"methods": robustness.METHODS, "seeds": (seed,)}
    if fleet == "mt10-onestep":
        overrides |= robustness.one_step_recipe()
    else:
        overrides |= {"rounds": 10, "local_steps": 120, "eval_every": 10}
    return resolve_config("metaworld", "mt10", overrides)


def run_dir(root: Path, fleet: str, attack: str, seed: int = SEED) -> Path:
    return root / f"{fleet}-{attack}-seed{seed}"


def probe(root: Path, fleet: str, attack: str, seed: int = SEED) -> Path:
    """One probe run (skipped when its cosines are on disk); the path of its cosines."""
    import robustness
    import torch

    from fleetmerge.benchmarks.registry import make_benchmark
    from fleetmerge.fleet.direction import change_cosines
    from fleetmerge.fleet.robot import Update
    from fleetmerge.fleet.store import RunStore
    from fleetmerge.policies.policy import write_json_atomic
    from fleetmerge.runs.run import run_fleet

    out = run_dir(root, fleet, attack, seed)
    path = out / "cosines.json"
    if path.exists():
        return path
    if out.exists():  # an interrupted probe: its early rounds' cosines are lost with it, so again
        shutil.rmtree(out)
    torch.set_num_threads(1)
    config = fleet_config(fleet, seed)
    benchmark = make_benchmark(config)
    rows: list[dict[str, Any]] = []

    attacked = robustness.attack_hook(attack, robustness.BAD[1], out, seed)  # the grid's own attack

    def watch(method: str, r: int, updates: list[Update]) -> list[Update]:
        if attacked is not None:
            updates = attacked(method, r, updates)
        if r == 0:  # the model the robots started from is on disk from round 1 on
            return updates
        anchor = RunStore(out).params(f"seed_{seed}/{method}/round_{r - 1:04d}")
        cosines = change_cosines(anchor, updates)
        rows.append({"round": r, "robots": [u.robot for u in updates], "cosines": cosines.tolist()})
        return updates

    summary = run_fleet(config, benchmark, out, cache_dir=root / f"cache-{fleet}", update_hook=watch)
    score = summary["methods"]["fedavg"]["score_mean"]
    write_json_atomic({"fleet": fleet, "attack": attack, "seed": seed, "score": score, "rounds": rows}, path)
    return path


def replay(
    record: dict[str, Any], memory: float, holders: dict[int, frozenset[str]] | None = None
) -> dict[int, int]:
    """Robot -> rounds in which the agreement rule at ``memory`` would have refused it (with
    ``holders``, the ``holders`` rule: each robot judged by the robots that share a task with it)."""
    import torch

    from fleetmerge.fleet.direction import AgreementMemory, agreement_refusals, task_peers

    state = AgreementMemory(memory, holders=holders)
    refused: dict[int, int] = {}
    for row in record["rounds"]:
        robots = row["robots"]
        agree = state.remember(robots, torch.tensor(row["cosines"], dtype=torch.float64))
        if len(robots) >= 3:
            peers = None if holders is None else task_peers(holders, robots)
            for i, _ in agreement_refusals(agree, peers)[1]:
                refused[robots[i]] = refused.get(robots[i], 0) + 1
    return refused


def robot_tasks(root: Path, fleet: str, attack: str, seed: int = SEED) -> dict[int, frozenset[str]]:
    """Robot -> the tasks of its data in a probe run (from the probe's dataset cache)."""
    from fleetmerge.benchmarks.registry import make_benchmark
    from fleetmerge.runs.rundir import read_run_config

    config = read_run_config(run_dir(root, fleet, attack, seed))
    data = make_benchmark(config).prepare(root / f"cache-{fleet}", seed)
    return {d.robot: frozenset(d.tasks) for d in data.robots}


def mean_cosines(record: dict[str, Any]) -> dict[int, tuple[tuple[int, float], tuple[int, float]]]:
    """Robot -> (the robot its changes had the highest mean cosine with, and that mean; the lowest),
    over the rounds both took part in (``none`` runs: how the fleet's honest robots relate)."""
    import numpy as np

    sums: dict[tuple[int, int], list[float]] = {}
    for row in record["rounds"]:
        robots = row["robots"]
        for a, i in enumerate(robots):
            for b, j in enumerate(robots):
                if i != j:
                    sums.setdefault((i, j), []).append(row["cosines"][a][b])
    out = {}
    for i in sorted({i for i, _ in sums}):
        means = {j: float(np.mean(v)) for (k, j), v in sums.items() if k == i}
        high, low = max(means, key=means.__getitem__), min(means, key=means.__getitem__)
        out[i] = ((high, means[high]), (low, means[low]))
    return out


def command_run(args: argparse.Namespace) -> int:
    for fleet in args.fleets:
        for attack in ATTACKS[fleet]:
            print(f"{fleet}, {attack}: {probe(args.root, fleet, attack)}", file=sys.stderr)
    return 0


def command_page(args: argparse.Namespace) -> int:
    from fleetmerge.eval.report import markdown_table, plain_table
    from fleetmerge.policies.policy import write_text_atomic

    header = ["fleet", "attack", "rounds judged", "score", *(f"refused at β = {m:g}" for m in MEMORIES)]
    body, scoped = [], []
    for fleet in FLEETS:
        for attack in ATTACKS[fleet]:
            path = run_dir(args.root, fleet, attack) / "cosines.json"
            if not path.exists():
                body.append([fleet, attack, "(not run)", "–", *("–" for _ in MEMORIES)])
                continue
            record = json.loads(path.read_text())
            holders = robot_tasks(args.root, fleet, attack)
            first = [fleet, attack, str(len(record["rounds"])), f"{record['score']:.3f}"]
            body.append([*first, *(_cell(replay(record, memory)) for memory in MEMORIES)])
            scoped.append([*first, *(_cell(replay(record, memory, holders)) for memory in MEMORIES)])
    print(plain_table(header, body))
    print("\nthe holders rule:")
    print(plain_table(header, scoped))
    if args.out is None:
        return 0
    command = f"python scripts/agreement_probe.py page --root ROOT --out {args.out}"
    lines = [
        "# The agreement rule probed on validation seed 100 (issue 31; not results)",
        "",
        f"Generated by `{command}` from the run directories of `python scripts/agreement_probe.py run "
        "--root ROOT` (what they are: the script's docstring; the plan: `docs/robustness-plan.md`, "
        "'The agreement rule'). Do not edit by hand.",
        "",
        "Each fleet trained once per attack on validation seed 100 with the defaults and no direction "
        f"screen; *flip*: robot {FLIPPED} sends its change sign-flipped from round 1 on. Every round's "
        "cosines between the robots' changes were recorded and replayed through the rule "
        "(`fleet.direction.AgreementMemory`, `agreement_refusals`) at each memory β: each cell lists "
        "robot: rounds in which the rule would have refused it, of the rounds judged (round 0 is not "
        "judged). Honest robots refused are the rule's cost; the flipped robot refused, what it buys. "
        "*score*: the fleet's final success (the run was not screened, so it is the same for every β).",
        "",
        markdown_table(header, body),
        "",
        "## The holders rule",
        "",
        "The same rounds replayed through the `holders` rule (`--direction-rule holders`, added "
        "2026-12-25 after the agreement rule's grid, `docs/robustness-plan.md`, 'The holders rule'): "
        "each robot judged only by the robots whose data holds one of its tasks, and only when two or "
        "more of them are kept; a robot whose tasks no other robot holds is not judged. The tasks are "
        "read from each run's data.",
        "",
        markdown_table(header, scoped),
        "",
        "## How the clean fleets' robots move together",
        "",
        "Each robot's highest and lowest mean cosine with another robot's change over the rounds judged "
        "(the clean runs): where robots share tasks their changes agree even at one local step; where "
        "each robot holds its own task, one may pull against every other.",
        "",
    ]
    for fleet in FLEETS:
        path = run_dir(args.root, fleet, "none") / "cosines.json"
        if not path.exists():
            continue
        pairs = mean_cosines(json.loads(path.read_text()))
        rows = [
            [str(i), f"{hj} ({h:+.3f})", f"{lj} ({low:+.3f})"] for i, ((hj, h), (lj, low)) in pairs.items()
        ]
        lines += [f"`{fleet}`:", "", markdown_table(["robot", "highest with", "lowest with"], rows), ""]
    write_text_atomic("\n".join(lines), args.out)
    print(args.out)
    return 0


def _cell(refused: dict[int, int]) -> str:
    return ", ".join(f"{i}: {n}" for i, n in sorted(refused.items())) or "none"


def main() -> int:
    raw = argparse.RawDescriptionHelpFormatter
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=raw)
    sub = parser.add_subparsers(dest="command", required=True)
    run = sub.add_parser("run", help="the probe runs (skipped when finished)")
    run.add_argument("--root", type=Path, required=True)
    run.add_argument("--fleets", nargs="+", choices=FLEETS, default=list(FLEETS))
    page = sub.add_parser("page", help="replay the recorded cosines through the rule at each memory")
    page.add_argument("--root", type=Path, required=True)
    page.add_argument("--out", type=Path)
    args = parser.parse_args()
    return {"run": command_run, "page": command_page}[args.command](args)


if __name__ == "__main__":
    raise SystemExit(main())
