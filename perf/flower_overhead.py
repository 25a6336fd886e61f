"""Wall time per round: the fleet on Flower's simulation engine against the in-process fleet.

Both run the same rounds (same seed, robots, local steps, merger) on the digits benchmark; the
Flower figure includes message encoding, the Ray actors and the engine's polling, not its
start-up; the per-round figures are the rounds after the first (round 0 holds each fresh process's
first torch steps; it is reported on its own). Prints a table and one JSON line per local-step count.

    python perf/flower_overhead.py --robots 3 --rounds 4 --local-steps 1,5,20,50
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import time
from pathlib import Path

import torch

from fleetmerge.benchmarks.presets import resolve_config
from fleetmerge.benchmarks.registry import make_benchmark
from fleetmerge.fleet.store import RunStore
from fleetmerge.flower.simulation import simulate_fleet
from fleetmerge.runs.run import run_fleet


def round_walls(out: Path, method: str, rounds: int) -> list[float]:
    """The recorded ``wall_s`` of a run's rounds (train + merge + checkpoint, both engines)."""
    store = RunStore(out)
    return [float(store.record(f"seed_0/{method}/round_{r:04d}")["wall_s"]) for r in range(rounds)]  # type: ignore[index]


def steady(walls: list[float]) -> float:
    """The mean of the rounds after the first: round 0 holds each Ray actor's start (torch's first
    steps in a fresh process), which a long run pays once; it is reported on its own."""
    later = walls[1:] or walls
    return sum(later) / len(later)


def measure(args: argparse.Namespace, steps: int) -> dict[str, object]:
    """Both engines at ``steps`` local steps a round, one after the other."""
    overrides = {"robots": args.robots, "rounds": args.rounds, "local_steps": steps,
                 "seeds": (0,), "methods": (args.method,), "device": "cpu", "eval_every": 10**6}  # fmt: skip
    config = resolve_config("digits", "smoke", overrides)
    with tempfile.TemporaryDirectory() as tmp:
        root, cache = Path(tmp), Path(args.cache) if args.cache else Path(tmp) / "cache"
        start = time.perf_counter()
        run_fleet(config, make_benchmark(config), root / "inproc", cache_dir=cache)
        inproc_total = time.perf_counter() - start
        start = time.perf_counter()
        simulate_fleet(
            config,
            make_benchmark(config),
            root / "flower",
            cache_dir=cache,
            cpus_per_robot=args.cpus_per_robot,
        )
        flower_total = time.perf_counter() - start
        ours = round_walls(root / "inproc", args.method, args.rounds)
        theirs = round_walls(root / "flower", args.method, args.rounds)
    inproc, flower = steady(ours), steady(theirs)
    return {
        "robots": args.robots, "rounds": args.rounds, "local_steps": steps, "method": args.method,
        "threads": args.threads, "cpus_per_robot": args.cpus_per_robot, "load_average": os.getloadavg()[0],
        "inproc_s_per_round": round(inproc, 3), "flower_s_per_round": round(flower, 3),
        "ratio_flower_over_inproc": round(flower / inproc, 2),
        "inproc_round0_s": round(ours[0], 2), "flower_round0_s": round(theirs[0], 2),
        "inproc_total_s": round(inproc_total, 1), "flower_total_s": round(flower_total, 1),
    }  # fmt: skip


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--robots", type=int, default=3)
    parser.add_argument("--rounds", type=int, default=4)
    parser.add_argument("--local-steps", default="20", help="one count or a comma list (1,5,50)")
    parser.add_argument("--method", default="fleet_merge")
    parser.add_argument("--threads", type=int, default=1, help="torch threads here (Ray gives each robot 1)")
    parser.add_argument("--cache", help="dataset cache (default: a temporary one)")
    parser.add_argument("--cpus-per-robot", type=float, default=1.0, help="Ray's cores per robot (Flower)")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    rows = [measure(args, int(steps)) for steps in args.local_steps.split(",")]
    print("local steps | in process s/round | Flower s/round | Flower / in process  (rounds after the first)")
    for row in rows:
        cells = (row["local_steps"], row["inproc_s_per_round"], row["flower_s_per_round"])
        print(f"{cells[0]:>11} | {cells[1]:>18} | {cells[2]:>14} | {row['ratio_flower_over_inproc']:>5}")
    for row in rows:
        print(json.dumps(row))


if __name__ == "__main__":
    main()
