"""Grouped training (``--grouped-robots``) against robot-by-robot training: wall time and agreement.

``R`` robots, each with its own synthetic windows (Meta-World's widths by default: 39 observation
features, 4 actions), train ``K`` steps each from one start, first robot by robot with
``fleetmerge.fleet.robot.train`` (what a round does without the option), then all at once with
``fleetmerge.fleet.grouped.train_grouped``. Prints the wall of each, their ratio and the largest
weight difference between the two results (rounding only: the training is the same).

    python perf/grouped_training.py [--robots 10,50] [--steps 1,50] [--hidden 64] [--batch 64] [--repeats 3]

One torch thread (as every fleet process here); timings on a shared CPU are noisy, so the load
average is printed with them.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time

import numpy as np
import torch

from fleetmerge.data import Episode
from fleetmerge.fleet.config import TrainConfig
from fleetmerge.fleet.grouped import train_grouped
from fleetmerge.fleet.robot import Robot, make_robot, train
from fleetmerge.policies import PolicyConfig, RecurrentCore


def _robots(count: int, obs_dim: int, act_dim: int, window: int) -> list[Robot]:
    rng = np.random.default_rng(0)
    robots = []
    for r in range(count):
        episodes = [
            Episode(
                obs={"state": rng.normal(size=(200, obs_dim)).astype(np.float32)},
                actions=rng.normal(size=(200, act_dim)).astype(np.float32),
            )
            for _ in range(5)
        ]
        robots.append(make_robot(r, episodes, window=window, window_starts="all", loss_kind="mse"))
    return robots


def measure(
    robots: list[Robot], config: PolicyConfig, train_config: TrainConfig, steps: int, repeats: int
) -> dict[str, float]:
    start = dict(RecurrentCore(config).state_dict())
    core = RecurrentCore(config)
    plain_walls, grouped_walls = [], []
    for _ in range(repeats):
        clock = time.perf_counter()
        plain = []
        for robot in robots:
            core.load_state_dict(start)
            train(core, robot, steps, train_config, torch.Generator().manual_seed(robot.robot))
            plain.append({k: v.clone() for k, v in core.state_dict().items()})
        plain_walls.append(time.perf_counter() - clock)
        clock = time.perf_counter()
        generators = [torch.Generator().manual_seed(r.robot) for r in robots]
        grouped = train_grouped(config, [start] * len(robots), robots, steps, train_config, generators)
        grouped_walls.append(time.perf_counter() - clock)
    gap = max(float((g[k] - p[k]).abs().max()) for (g, _), p in zip(grouped, plain, strict=True) for k in p)
    a, b = float(np.median(plain_walls)), float(np.median(grouped_walls))
    return {"robot_by_robot_s": a, "grouped_s": b, "speedup": a / b, "max_abs_weight_gap": gap}


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--robots", default="10,50")
    parser.add_argument("--steps", default="1,50")
    parser.add_argument("--hidden", type=int, default=64)
    parser.add_argument("--batch", type=int, default=64, help="windows per step (Meta-World's presets: 64)")
    parser.add_argument("--window", type=int, default=10)
    parser.add_argument("--obs-dim", type=int, default=39)
    parser.add_argument("--act-dim", type=int, default=4)
    parser.add_argument("--optimizer", choices=["sgd", "adamw"], default="sgd")
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    torch.set_num_threads(1)
    config = PolicyConfig(obs_dim=args.obs_dim, action_dim=args.act_dim, hidden=args.hidden)
    train_config = TrainConfig(
        batch_size=args.batch, lr=0.1 if args.optimizer == "sgd" else 1e-3, optimizer=args.optimizer
    )
    print(f"torch {torch.__version__}, 1 thread, {platform.processor() or platform.machine()}, "
          f"load average {os.getloadavg()[0]:.2f}; hidden {args.hidden}, batch {args.batch}, window "
          f"{args.window}, {args.optimizer}; medians of {args.repeats}")  # fmt: skip
    print("| robots | steps each | robot by robot (s) | grouped (s) | speed-up | largest weight gap |")
    print("|---|---|---|---|---|---|")
    for count in (int(x) for x in args.robots.split(",")):
        robots = _robots(count, args.obs_dim, args.act_dim, args.window)
        for steps in (int(x) for x in args.steps.split(",")):
            m = measure(robots, config, train_config, steps, args.repeats)
            print(f"| {count} | {steps} | {m['robot_by_robot_s']:.3f} | {m['grouped_s']:.3f} | "
                  f"{m['speedup']:.2f}x | {m['max_abs_weight_gap']:.1e} |")  # fmt: skip
            print(json.dumps({"robots": count, "steps": steps, **m}), flush=True)


if __name__ == "__main__":
    main()
