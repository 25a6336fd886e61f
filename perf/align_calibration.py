"""Calibrate FLEET-MERGE's alignment settings on one-shot merging of independently trained policies.

Trains the local policies of a digits fleet (5 robots, Dirichlet α=1 label skew by default), then
merges them with FedAvg, Git Re-Basin and FLEET-MERGE under several anchor modes, objectives and
soft-permutation starts, and prints the merged policy's mean per-class accuracy and the seconds.

    python perf/align_calibration.py --seeds 0,1,2 [--robots 5] [--alpha 1.0]

These measurements chose the defaults written down in docs/merging.md.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from fleetmerge.benchmarks.digits import DigitsFleet
from fleetmerge.benchmarks.presets import resolve_config
from fleetmerge.fleet.phases import build_fleet, robot_loss_fns, run_local
from fleetmerge.fleet.store import RunStore
from fleetmerge.merge import AlignConfig, fedavg, fleet_merge, git_rebasin

SETTINGS = [  # (init_diag, steps, lr)
    (0.5, 100, 0.1),
    (0.1, 100, 0.1),
    (0.02, 100, 0.1),
]


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--seeds", default="0", help="comma-separated seeds")
    parser.add_argument("--robots", type=int, default=5)
    parser.add_argument("--alpha", type=float, default=1.0)
    args = parser.parse_args()
    torch.set_num_threads(max(1, torch.get_num_threads()))
    rows: dict[str, list[float]] = {}
    for seed in (int(s) for s in args.seeds.split(",")):
        for name, score in calibrate(seed, args.robots, args.alpha):
            rows.setdefault(name, []).append(score)
            print(f"seed {seed}  {name:<40} {score:.3f}", flush=True)
    print(f"\n{'method':<40} mean   std    (over {len(next(iter(rows.values())))} seeds)")
    for name, scores in rows.items():
        print(f"{name:<40} {np.mean(scores):.3f}  {np.std(scores):.3f}")


def calibrate(seed: int, robots: int, alpha: float) -> list[tuple[str, float]]:
    config = resolve_config("digits", "default", {"robots": robots, "seeds": (seed,)})
    with tempfile.TemporaryDirectory() as tmp:
        fleet = build_fleet(
            config,
            DigitsFleet(robots=robots, alpha=alpha),
            seed,
            cache_dir=Path(tmp) / "cache",
            store=RunStore(Path(tmp) / "run"),
            device=torch.device("cpu"),
        )
        locals_ = run_local(fleet)
        weights = [float(r.num_samples) for r in fleet.robots]

        def score(params: dict[str, torch.Tensor]) -> float:
            return float(np.mean(list(fleet.evaluate(params).values())))

        out = [
            ("fedavg", score(fedavg(fleet.spec, locals_, weights).params)),
            ("git_rebasin", score(git_rebasin(fleet.spec, locals_, weights).params)),
        ]
        for init_diag, steps, lr in SETTINGS:
            align = AlignConfig(steps=steps, lr=lr, init_diag=init_diag)
            tag = f"diag={init_diag} steps={steps} lr={lr}"
            for mode in ("anchor", "leave_one_out"):
                start = time.perf_counter()
                merged = fleet_merge(
                    fleet.spec,
                    locals_,
                    weights,
                    loss_fns=robot_loss_fns(fleet, "cal"),
                    config=align,
                    anchor_mode=mode,
                )
                out.append((f"fleet_merge data/{mode} {tag}", score(merged.params)))
                print(f"  ({time.perf_counter() - start:.1f} s)", flush=True)
            merged = fleet_merge(fleet.spec, locals_, weights, config=align)
            out.append((f"fleet_merge weights/leave_one_out {tag}", score(merged.params)))
        return out


if __name__ == "__main__":
    main()
