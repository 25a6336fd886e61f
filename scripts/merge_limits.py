"""Issue 28: what limits a one-shot merge of policies trained apart, measured map by map
(``docs/trained-apart-plan.md``, 'What limits the missed targets', written before any run).

    python scripts/merge_limits.py run --name digits --benchmark digits --num-seeds 5 \\
        --methods local,oneshot_fedavg,oneshot_regmean,oneshot_fleet_merge_regmean --root /work/runs/limits
    python scripts/merge_limits.py run --name mt10 --benchmark metaworld --preset mt10 --rounds 1 \\
        --local-steps 1200 --num-seeds 5 --methods local,oneshot_fedavg,oneshot_regmean \\
        --root /work/runs/limits
    python scripts/merge_limits.py page --root /work/runs/limits --out docs/results/trained-apart-limits.md

``run`` takes ``fleetmerge run``'s fleet options and builds each seed's fleet as that run would,
trains its local policies (stored under ``<root>/<name>/state`` as a run directory's state, so a
rerun reuses them and a run can start from them), merges them once with each method exactly as a
run's one-shot merge does (``fleet.phases.merge_apart``: the same probes and seeds), and, for every
robot on 256 windows of its own data drawn apart from the merge's, gives every linear map's
unreproduced share of its output variance, one layer and propagated
(:mod:`fleetmerge.eval.layer_gap`). With RegMean among the methods, the *aligned average* (RegMean's
alignment, the weights averaged) is measured too. No episode is played. ``page`` writes the tables
and the plan's reading of each merge.
"""

from __future__ import annotations

import argparse
import json
import sys
from concurrent.futures import ProcessPoolExecutor
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

COMPOUNDING = 2.0
"""The plan's rule: a merge is limited by *compounding* where its propagated share at the head is
more than this many times the largest one-layer share of any map; by *interference within a layer*
otherwise."""
ALIGNED_AVERAGE = "aligned_average"
RULED = ("fedavg", ALIGNED_AVERAGE, "regmean", "fleet_merge_regmean", "activation_match")
"""The merges the plan's rule reads: each fits (or averages) every map on the robots' own inputs.
``regmean_sequential`` fits each map to the merged policy's own inputs by design, so its one-layer
share is not what it minimises; its action error is given without a reading."""


def measure_seed(args: argparse.Namespace, seed: int) -> dict[str, Any]:
    """One seed's shares, per merge and map (each a mean over the robots, and per robot)."""
    import torch

    from fleetmerge.benchmarks.registry import make_benchmark
    from fleetmerge.cli.options import config_from_args
    from fleetmerge.data.cache import default_cache
    from fleetmerge.eval.layer_gap import layer_gaps
    from fleetmerge.fleet.phases import build_fleet, merge_apart, run_local
    from fleetmerge.fleet.probes import robot_probe
    from fleetmerge.fleet.robot import derive_seed
    from fleetmerge.fleet.store import RunStore
    from fleetmerge.merge import fedavg
    from fleetmerge.symmetry import apply_permutation

    torch.set_num_threads(1)
    config = replace(config_from_args(args), seeds=(seed,))
    store = RunStore(args.root / args.name)  # <name>/state laid out as a run directory's
    fleet = build_fleet(config, make_benchmark(config), seed, cache_dir=default_cache(), store=store,
                        device=torch.device("cpu"))  # fmt: skip
    locals_ = run_local(fleet)
    weights = [float(r.num_samples) for r in fleet.robots]
    policy = fleet.benchmark.policy_config()
    probes = [robot_probe(r, policy, fleet.device, derive_seed(seed, "limits", "probe", r.robot))
              for r in fleet.robots]  # fmt: skip
    merges: dict[str, tuple[Any, list[Any]]] = {}
    for method in oneshot_merges(config.methods):
        result, _ = merge_apart(fleet, method, locals_, fleet.robots, "oneshot", seed)
        merges[method] = (result.params, result.perms)
        if method == "regmean":
            aligned = [
                apply_permutation(fleet.spec, p, m) for p, m in zip(result.perms, locals_, strict=True)
            ]
            merges[ALIGNED_AVERAGE] = (fedavg(fleet.spec, aligned, weights).params, result.perms)
    out: dict[str, Any] = {"seed": seed, "config": config.to_json(), "robots": len(locals_), "merges": {}}
    for name, (merged, perms) in merges.items():
        per_robot = [
            layer_gaps(apply_permutation(fleet.spec, p, own), merged, probe)
            for own, p, probe in zip(locals_, perms, probes, strict=True)
        ]
        keys = [k for k in per_robot[0] if all(k in g for g in per_robot)]  # a flat map is not measured
        out["merges"][name] = {
            key: {
                "one_layer": float(np.mean([g[key].one_layer for g in per_robot])),
                "propagated": float(np.mean([g[key].propagated for g in per_robot])),
                "per_robot": [[g[key].one_layer, g[key].propagated] for g in per_robot],
            }
            for key in keys
        }
    return out


def oneshot_merges(methods: tuple[str, ...]) -> list[str]:
    """The mergers of ``methods``' one-shot merges (``oneshot_regmean`` -> ``regmean``), in order."""
    merges = [m.removeprefix("oneshot_") for m in methods if m.startswith("oneshot_")]
    if not merges:
        raise SystemExit("merge_limits.py: --methods names no one-shot merge (oneshot_fedavg, ...)")
    return merges


def _seed_file(root: Path, name: str, seed: int) -> Path:
    return root / name / f"limits_seed_{seed}.json"


def command_run(args: argparse.Namespace) -> int:
    from fleetmerge.cli.options import config_from_args
    from fleetmerge.policies.policy import write_json_atomic

    config = config_from_args(args)
    oneshot_merges(config.methods)
    todo = [s for s in config.seeds if not _seed_file(args.root, args.name, s).exists()]
    (args.root / args.name).mkdir(parents=True, exist_ok=True)
    (args.root / args.name / "command.json").write_text(json.dumps(sys.argv))
    print(f"{args.name}: {len(config.seeds) - len(todo)} seeds done, {len(todo)} to measure", flush=True)
    with ProcessPoolExecutor(max_workers=max(1, min(args.jobs, len(todo) or 1))) as pool:
        for seed, result in zip(todo, pool.map(measure_seed, [args] * len(todo), todo), strict=True):
            write_json_atomic(result, _seed_file(args.root, args.name, seed))
            head = {n: m[list(m)[-1]]["propagated"] for n, m in result["merges"].items()}
            print(f"seed {seed}: action error share " + ", ".join(f"{n} {v:.3f}" for n, v in head.items()),
                  flush=True)  # fmt: skip
    return 0


def _load(root: Path) -> dict[str, list[dict[str, Any]]]:
    """Run name -> its seeds' measurements, by seed."""
    runs: dict[str, list[dict[str, Any]]] = {}
    for path in sorted(root.glob("*/limits_seed_*.json")):
        runs.setdefault(path.parent.name, []).append(json.loads(path.read_text()))
    for seeds in runs.values():
        seeds.sort(key=lambda s: s["seed"])
    return runs


def _stat(values: list[float]) -> str:
    mean = float(np.mean(values))
    return f"{mean:.3f} ± {float(np.std(values, ddof=1)):.3f}" if len(values) > 1 else f"{mean:.3f}"


def reading(maps: dict[str, dict[str, list[float]]]) -> tuple[str, float, float]:
    """The plan's reading of one merge from its maps' per-seed shares: the limit, the head's
    propagated share and the largest one-layer share (means over seeds)."""
    head = float(np.mean(maps[list(maps)[-1]]["propagated"]))
    widest = max(float(np.mean(m["one_layer"])) for m in maps.values())
    limit = "compounding" if head > COMPOUNDING * widest else "interference within a layer"
    return limit, head, widest


def _section(name: str, seeds: list[dict[str, Any]]) -> list[str]:
    config = seeds[0]["config"]
    lines = [f"## `{name}`: {config['benchmark']} / {config['preset']}, {config['rounds']} × "
             f"{config['local_steps']} local steps, {seeds[0]['robots']} robots, seeds "
             f"{', '.join(str(s['seed']) for s in seeds)}", ""]  # fmt: skip
    merges = list(seeds[0]["merges"])
    per: dict[str, dict[str, dict[str, list[float]]]] = {}
    for merge in merges:
        keys = list(seeds[0]["merges"][merge])
        per[merge] = {k: {f: [s["merges"][merge][k][f] for s in seeds] for f in ("one_layer", "propagated")}
                      for k in keys}  # fmt: skip
    lines += ["| map | " + " | ".join(f"{m}: one layer | {m}: propagated" for m in merges) + " |",
              "|---|" + "---|---|" * len(merges)]  # fmt: skip
    for key in per[merges[0]]:
        cells = [f"{_stat(per[m][key]['one_layer'])} | {_stat(per[m][key]['propagated'])}" for m in merges]
        lines.append(f"| `{key}` | " + " | ".join(cells) + " |")
    lines += ["", "Read by the plan's rule (the head's propagated share is the action error):", ""]
    for merge in merges:
        limit, head, widest = reading(per[merge])
        if merge not in RULED:
            lines.append(f"- {merge}: action error {head:.3f} of the actions' variance (its maps are fitted "
                         "to the merged policy's own inputs: the rule does not read it).")  # fmt: skip
            continue
        lines.append(f"- {merge}: action error {head:.3f} of the actions' variance; the largest one-layer "
                     f"share {widest:.3f}; limited by **{limit}**.")  # fmt: skip
    return [*lines, ""]


def command_page(args: argparse.Namespace) -> int:
    runs = _load(args.root)
    if not runs:
        print(f"error: no measurements under {args.root}; run `merge_limits.py run` first", file=sys.stderr)
        return 1
    lines = [
        "# What limits a one-shot merge of policies trained apart (issue 28)",
        "",
        f"Generated by `python scripts/merge_limits.py page --root {args.root} --out {args.out}` from the "
        "measurements of `scripts/merge_limits.py run` (each run's command is in its `command.json`; "
        "the plan is `docs/trained-apart-plan.md`, 'What limits the missed targets', written before "
        "any run).",
        "",
        "Every cell is the share of a linear map's output variance on a robot's own data that the merged "
        "policy does not reproduce (`fleetmerge.eval.layer_gap`: 0 is the robot's own map, 1 is as far "
        "off as predicting the map's mean), averaged over the fleet's robots, then mean ± sample "
        "standard deviation (ddof = 1) over seeds. *One layer* feeds the merged map the inputs the "
        "robot's own policy gives it (what RegMean's least squares minimises); *propagated* feeds it "
        "the merged policy's own inputs, and at the head (the last row) is the action error. The maps "
        "are in the order the policy applies them; `rnn.weight_ih_l0` is the first recurrent layer on "
        "its input, `rnn.weight_hh_l0` on its previous hidden state, each with its bias. FedAvg merges "
        "without alignment; the aligned average uses RegMean's alignment with the weights averaged. "
        f"The plan's rule: a merge is limited by *compounding* where its action error is more than "
        f"{COMPOUNDING:g} × the largest one-layer share of any map, by *interference within a layer* "
        "otherwise; it reads the merges that fit each map on the robots' own inputs, not "
        "`regmean_sequential`, which fits each map to the merged policy's own inputs (added after the "
        "plan, as the merge this measurement led to; `docs/trained-apart-plan.md`, 'Sequential RegMean'). "
        "The scores of these merges are on `docs/results/trained-apart.md` and "
        "`docs/results/trained-apart-sequential.md`; no episode is played here.",
        "",
    ]
    for name, seeds in runs.items():
        lines += _section(name, seeds)
    args.out.write_text("\n".join(lines))
    print("\n".join(lines))
    return 0


def main(argv: list[str] | None = None) -> int:
    from fleetmerge.cli.options import add_fleet_options

    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    sub = parser.add_subparsers(dest="command", required=True)
    r = sub.add_parser("run", help="train the local policies, merge them, measure every map")
    add_fleet_options(r)  # the fleet as `fleetmerge run` takes it: --methods names the one-shot merges
    r.add_argument("--name", required=True, help="the measurement's directory under --root")
    r.add_argument("--root", type=Path, required=True)
    r.add_argument("--jobs", type=int, default=1, help="seeds measured at once, one process each")
    p = sub.add_parser("page", help="the page, with the plan's reading of each merge")
    p.add_argument("--root", type=Path, required=True)
    p.add_argument("--out", type=Path, required=True)
    args = parser.parse_args(argv)
    return command_run(args) if args.command == "run" else command_page(args)


if __name__ == "__main__":
    raise SystemExit(main())
