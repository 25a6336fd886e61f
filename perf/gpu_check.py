"""The CUDA paths against the CPU: one short, prepared check for a machine with a GPU (issue 29).

    python perf/gpu_check.py [--out DIR]

1. The same small fleet (digits ``smoke``: 3 robots, FedAvg and FLEET-MERGE, 3 rounds x 20 local
   steps) with ``--device cpu`` and ``--device cuda``: the final global weights within tolerance of
   each other (CUDA's LSTM kernels sum in another order, so not bit for bit) and the scores within
   0.05.
2. The training step's speed on both devices: ``fleet.robot.train`` on the MT10 policy's size
   (hidden 64 and 256, batch 64, window 10).
3. A merge on the GPU: FLEET-MERGE and Git Re-Basin of 5 LSTM(256 x 2) models, against the CPU.

Prints a table and one JSON line; exits 1 when a check fails. Without CUDA it says so and runs the
CPU halves only, so the script itself is tested here.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from fleetmerge.benchmarks.presets import resolve_config
from fleetmerge.benchmarks.registry import make_benchmark
from fleetmerge.data import Episode
from fleetmerge.fleet.robot import TrainConfig, make_robot, train
from fleetmerge.fleet.store import RunStore
from fleetmerge.merge import MERGERS
from fleetmerge.policies import PolicyConfig, RecurrentCore
from fleetmerge.runs.run import run_fleet

WEIGHT_TOLERANCE = 1e-3
SCORE_TOLERANCE = 0.05


def fleet(device: str, root: Path) -> tuple[dict[str, float], dict[str, dict[str, torch.Tensor]]]:
    """The small fleet's scores and final global weights on ``device``."""
    methods = ("fedavg", "fleet_merge")
    overrides = {
        "robots": 3,
        "rounds": 3,
        "local_steps": 20,
        "seeds": (0,),
        "methods": methods,
        "device": device,
    }
    config = resolve_config("digits", "smoke", overrides)
    summary = run_fleet(config, make_benchmark(config), root / device, cache_dir=root / "cache")
    store = RunStore(root / device)
    weights = {m: store.params(f"seed_0/{m}/round_0002") for m in methods}
    return {m: summary["methods"][m]["score_mean"] for m in weights}, weights


def steps_per_second(device: str, hidden: int, steps: int = 100) -> float:
    """``train``'s steps per second on ``device`` (a robot of 40 random 50-step episodes)."""
    rng = np.random.default_rng(0)
    episodes = [
        Episode(
            obs={"state": rng.normal(size=(50, 39)).astype(np.float32)},
            actions=rng.normal(size=(50, 4)).astype(np.float32),
        )
        for _ in range(40)
    ]
    robot = make_robot(
        0, episodes, window=10, window_starts="all", loss_kind="mse", device=torch.device(device)
    )
    core = RecurrentCore(PolicyConfig(39, 4, encoder=(hidden,), hidden=hidden)).to(device)
    generator = torch.Generator().manual_seed(0)
    train(core, robot, 10, TrainConfig(), generator)  # warm-up
    if device == "cuda":
        torch.cuda.synchronize()
    start = time.perf_counter()
    train(core, robot, steps, TrainConfig(), generator)
    if device == "cuda":
        torch.cuda.synchronize()
    return steps / (time.perf_counter() - start)


def merge_seconds(device: str, name: str) -> tuple[float, dict[str, torch.Tensor]]:
    """Seconds of ``name`` on 5 LSTM(256 x 2) models on ``device``, and its merge (on the CPU)."""
    torch.manual_seed(0)
    config = PolicyConfig(39, 4, encoder=(256,), hidden=256, layers=2)
    models = [{k: v.to(device) for k, v in RecurrentCore(config).state_dict().items()} for _ in range(5)]
    spec = RecurrentCore(config).permutation_spec()
    start = time.perf_counter()
    result = MERGERS[name](spec, models, seed=0) if name == "git_rebasin" else MERGERS[name](spec, models)
    if device == "cuda":
        torch.cuda.synchronize()
    return time.perf_counter() - start, {k: v.detach().cpu() for k, v in result.params.items()}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, help="keep the run directories here (default: a temporary one)")
    args = parser.parse_args()
    torch.set_num_threads(1)
    cuda = torch.cuda.is_available()
    devices = ["cpu", "cuda"] if cuda else ["cpu"]
    report: dict[str, Any] = {"cuda": cuda, "device_name": torch.cuda.get_device_name(0) if cuda else None}
    failures = []
    with tempfile.TemporaryDirectory() as tmp:
        root = args.out or Path(tmp)
        runs = {d: fleet(d, root) for d in devices}
    for hidden in (64, 256):
        report[f"train_steps_per_s_h{hidden}"] = {d: round(steps_per_second(d, hidden), 1) for d in devices}
    for name in ("fleet_merge", "git_rebasin"):
        timed = {d: merge_seconds(d, name) for d in devices}
        report[f"merge_s_{name}"] = {d: round(t, 2) for d, (t, _) in timed.items()}
        if cuda:
            gap = max(float((timed["cuda"][1][k] - timed["cpu"][1][k]).abs().max()) for k in timed["cpu"][1])
            report[f"merge_gap_{name}"] = gap
            if gap > WEIGHT_TOLERANCE:
                failures.append(f"{name} on the GPU differs from the CPU by {gap:.2e}")
    report["scores"] = {d: scores for d, (scores, _) in runs.items()}
    if cuda:
        for method in runs["cpu"][0]:
            cpu, gpu = runs["cpu"][1][method], runs["cuda"][1][method]
            gap = max(float((cpu[k].float() - gpu[k].float()).abs().max()) for k in cpu)
            report[f"fleet_weight_gap_{method}"] = gap
            if gap > WEIGHT_TOLERANCE:
                failures.append(f"{method}'s final weights on the GPU differ from the CPU's by {gap:.2e}")
            if abs(runs["cpu"][0][method] - runs["cuda"][0][method]) > SCORE_TOLERANCE:
                failures.append(
                    f"{method}'s score differs: {runs['cpu'][0][method]} vs {runs['cuda'][0][method]}"
                )
    else:
        print("no CUDA device here: the CPU halves only (run this on a machine with a GPU)")
    for key, value in report.items():
        print(f"{key:32} {value}")
    report["failures"] = failures
    print(json.dumps(report))
    for failure in failures:
        print("FAILED:", failure)
    return 1 if failures else 0


if __name__ == "__main__":
    sys.exit(main())
