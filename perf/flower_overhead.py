"""Wall time per round: the fleet on Flower's simulation engine against the in-process fleet.

Both run the same rounds (same seed, robots, local steps, merger) on the digits benchmark; the
Flower figure includes message encoding, the Ray actors and the engine's polling, not its
start-up (reported separately). Prints one JSON line with the per-round times and their ratio.

    python perf/flower_overhead.py --robots 3 --rounds 3 --local-steps 20
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import torch

from fleetmerge.benchmarks.presets import resolve_config
from fleetmerge.benchmarks.registry import make_benchmark
from fleetmerge.fleet.store import RunStore
from fleetmerge.flower.simulation import simulate_fleet
from fleetmerge.runs.run import run_fleet


def per_round(out: Path, method: str, rounds: int) -> float:
    """Mean recorded ``wall_s`` of a run's rounds (train + merge + checkpoint, both engines)."""
    store = RunStore(out)
    walls = [float(store.record(f"seed_0/{method}/round_{r:04d}")["wall_s"]) for r in range(rounds)]  # type: ignore[index]
    return sum(walls) / len(walls)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--robots", type=int, default=3)
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--local-steps", type=int, default=20)
    parser.add_argument("--method", default="fleet_merge")
    parser.add_argument("--threads", type=int, default=1, help="torch threads here (Ray gives each robot 1)")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    overrides = {"robots": args.robots, "rounds": args.rounds, "local_steps": args.local_steps,
                 "seeds": (0,), "methods": (args.method,), "device": "cpu", "eval_every": 10**6}  # fmt: skip
    config = resolve_config("digits", "smoke", overrides)
    with tempfile.TemporaryDirectory() as tmp:
        root, cache = Path(tmp), Path(tmp) / "cache"
        start = time.perf_counter()
        run_fleet(config, make_benchmark(config), root / "inproc", cache_dir=cache)
        inproc_total = time.perf_counter() - start
        start = time.perf_counter()
        simulate_fleet(config, make_benchmark(config), root / "flower", cache_dir=cache)
        flower_total = time.perf_counter() - start
        inproc, flower = (
            per_round(root / "inproc", args.method, args.rounds),
            per_round(root / "flower", args.method, args.rounds),
        )
    print(json.dumps({
        "robots": args.robots, "rounds": args.rounds, "local_steps": args.local_steps, "method": args.method,
        "threads": args.threads,
        "inproc_s_per_round": round(inproc, 3), "flower_s_per_round": round(flower, 3),
        "ratio_flower_over_inproc": round(flower / inproc, 2),
        "inproc_total_s": round(inproc_total, 1), "flower_total_s": round(flower_total, 1),
    }))  # fmt: skip


if __name__ == "__main__":
    main()
