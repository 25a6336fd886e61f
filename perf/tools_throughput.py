"""FLEET-TOOLS throughput: simulated real-time factor and expert demonstrations per minute.

    python perf/tools_throughput.py --episodes 4 --tasks wrench hammer spatula knife

For each point-cloud mode (``sampled`` geometry points, ``rendered`` depth cameras) and task it
runs expert episodes in one process (one core) and prints the real-time factor (simulated
seconds per wall second, including observations and the expert's IK planning) and successful
demonstrations per minute. Env construction is excluded (done once per task and mode).
"""

from __future__ import annotations

import argparse
import json
import time

from fleetmerge.envs.tools import CONTROL_DT, ToolsEnv, collect_episode


def measure(task: str, mode: str, episodes: int, num_points: int) -> dict[str, float]:
    """Run ``episodes`` expert episodes; return wall time, sim time and successes."""
    env = ToolsEnv(task, 0, point_cloud=mode, num_points=num_points)
    successes, sim = 0, 0.0
    start = time.perf_counter()
    for seed in range(episodes):
        arrays, ok, _ = collect_episode(task, 0, seed, env=env)
        successes += ok
        sim += len(arrays["action"]) * CONTROL_DT
    wall = time.perf_counter() - start
    return {
        "task": task,
        "mode": mode,
        "episodes": episodes,
        "successes": successes,
        "sim_s": sim,
        "wall_s": wall,
        "real_time_factor": sim / wall,
        "demos_per_minute": 60.0 * successes / wall,
    }


def main() -> None:
    """Print one line per (mode, task) and a JSON summary."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--tasks", nargs="+", default=["wrench", "hammer", "spatula", "knife"])
    parser.add_argument("--modes", nargs="+", default=["sampled", "rendered"])
    parser.add_argument("--episodes", type=int, default=4)
    parser.add_argument("--num-points", type=int, default=512)
    args = parser.parse_args()
    rows = []
    for mode in args.modes:
        for task in args.tasks:
            row = measure(task, mode, args.episodes, args.num_points)
            rows.append(row)
            print(
                f"{mode:8s} {task:8s} RTF {row['real_time_factor']:5.2f}  "
                f"demos/min {row['demos_per_minute']:6.1f}  "
                f"({row['successes']}/{row['episodes']} ok, {row['wall_s']:.1f} s)",
                flush=True,
            )
    print(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
