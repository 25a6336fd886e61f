"""What glibc's fixed mmap threshold (``bound_cpu_heap``) costs a training step, per benchmark policy.

    python perf/heap_bound.py [--policies tools,metaworld] [--steps 200] [--repeats 2]

Each measurement runs in a fresh process with ``FLEETMERGE_MMAP_THRESHOLD`` set (``0``: glibc's
own adaptive threshold; ``1048576``: blocks above 1 MiB are mapped and unmapped per use) and trains
the benchmark's default policy with ``fleetmerge.fleet.robot.train`` on synthetic windows of its
observation size, one torch thread. Prints CPU seconds per 100 steps and the process's peak RSS.
The memory side (fragmentation in long runs) is in ``docs/fleet.md``, "Heap fragmentation".
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys

THRESHOLDS = {"glibc default": 0, "1 MiB (bound)": 1 << 20}

_CHILD = r"""
import json, resource, sys, time
import numpy as np, torch
from fleetmerge.runs.processes import bound_cpu_heap
bounded = bound_cpu_heap()
torch.set_num_threads(1)
from fleetmerge.data import Episode
from fleetmerge.fleet.robot import TrainConfig, make_robot, train
from fleetmerge.policies import RecurrentCore
policy, steps = sys.argv[1], int(sys.argv[2])
if policy == "tools":
    from fleetmerge.benchmarks.tools import ToolsFleet
    bench, batch = ToolsFleet(robots=5), 32
else:
    from fleetmerge.benchmarks.metaworld import MetaWorldFleet
    bench, batch = MetaWorldFleet(robots=5), 64
config = bench.policy_config()
rng = np.random.default_rng(0)
episodes = [
    Episode(obs={"state": rng.normal(size=(160, config.obs_dim)).astype(np.float32)},
            actions=rng.normal(size=(160, config.action_dim)).astype(np.float32))
    for _ in range(20)
]
robot = make_robot(0, episodes, window=bench.window, window_starts=bench.window_starts,
                   loss_kind=bench.loss_kind)
core = RecurrentCore(config)
train(core, robot, 10, TrainConfig(batch_size=batch), torch.Generator().manual_seed(0))  # warm-up
start = time.process_time()
train(core, robot, steps, TrainConfig(batch_size=batch), torch.Generator().manual_seed(1))
cpu = time.process_time() - start
peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
print(json.dumps({"bounded": bounded, "cpu_per_100": 100 * cpu / steps, "peak_mb": peak}))
"""


def measure(policy: str, threshold: int, steps: int) -> dict[str, float]:
    env = {**os.environ, "FLEETMERGE_MMAP_THRESHOLD": str(threshold), "OMP_NUM_THREADS": "1"}
    command = [sys.executable, "-c", _CHILD, policy, str(steps)]
    out = subprocess.run(command, env=env, capture_output=True, text=True, check=True)
    result: dict[str, float] = json.loads(out.stdout.strip().splitlines()[-1])
    return result


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--policies", default="tools,metaworld")
    parser.add_argument("--steps", type=int, default=200)
    parser.add_argument("--repeats", type=int, default=2, help="fresh processes per setting")
    args = parser.parse_args()
    rows = []
    for policy in args.policies.split(","):
        for label, threshold in THRESHOLDS.items():
            runs = [measure(policy, threshold, args.steps) for _ in range(args.repeats)]
            cpu = [r["cpu_per_100"] for r in runs]
            peak = max(r["peak_mb"] for r in runs)
            rows.append((policy, label, min(cpu), max(cpu), peak))
    print("| policy | mmap threshold | CPU s per 100 steps (min–max) | peak RSS MB |")
    print("|---|---|---|---|")
    for policy, label, lo, hi, peak in rows:
        print(f"| {policy} | {label} | {lo:.2f}–{hi:.2f} | {peak:.0f} |")
    for policy in args.policies.split(","):
        base = next(r for r in rows if r[0] == policy and r[1] == "glibc default")
        bound = next(r for r in rows if r[0] == policy and r[1] != "glibc default")
        ratio = bound[2] / base[2]
        print(f"{policy}: the bound costs {ratio:.2f}x the CPU time of glibc's default (min over runs)")


if __name__ == "__main__":
    main()
