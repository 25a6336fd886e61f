"""Local BC training throughput: fleetmerge's ``train`` against a minimal plain-PyTorch loop.

Both train the same recurrent core (MLP encoder + LSTM + head) with AdamW on the same windows;
the plain loop indexes pre-made ``(B, L, D)`` tensors directly, fleetmerge samples windows from a
robot's dataset (``SequenceWindows``), computes the masked BC loss and clips gradients.

    python perf/train_throughput.py [--hidden 64,256] [--steps 100] [--window 10] [--threads 1]

Prints steps per second of each and the ratio (target: fleetmerge >= 0.9 of plain).
"""

from __future__ import annotations

import argparse
import platform
import time

import numpy as np
import torch

from fleetmerge.data import Episode
from fleetmerge.fleet.robot import TrainConfig, make_robot, train
from fleetmerge.policies import PolicyConfig, RecurrentCore


def _episodes(count: int, length: int, obs_dim: int, act_dim: int) -> list[Episode]:
    rng = np.random.default_rng(0)
    return [
        Episode(
            obs={"state": rng.normal(size=(length, obs_dim)).astype(np.float32)},
            actions=rng.normal(size=(length, act_dim)).astype(np.float32),
        )
        for _ in range(count)
    ]


def plain_loop(
    core: RecurrentCore, obs: torch.Tensor, actions: torch.Tensor, steps: int, batch: int
) -> float:
    """Steps/s of the simplest correct loop: random rows of pre-made windows, MSE, AdamW."""
    optimiser = torch.optim.AdamW(core.parameters(), lr=1e-3)
    generator = torch.Generator().manual_seed(0)
    start = time.perf_counter()
    for _ in range(steps):
        index = torch.randint(obs.shape[0], (batch,), generator=generator)
        out, _ = core(obs[index])
        loss = (out - actions[index]).square().mean()
        optimiser.zero_grad(set_to_none=True)
        loss.backward()
        optimiser.step()
    return steps / (time.perf_counter() - start)


def fleet_loop(core: RecurrentCore, episodes: list[Episode], window: int, steps: int, batch: int) -> float:
    robot = make_robot(0, episodes, window=window, window_starts="all", loss_kind="mse")
    generator = torch.Generator().manual_seed(0)
    start = time.perf_counter()
    train(core, robot, steps, TrainConfig(batch_size=batch), generator)
    return steps / (time.perf_counter() - start)


def measure(hidden: int, steps: int, window: int, batch: int, repeats: int) -> tuple[float, float]:
    obs_dim, act_dim = 39, 4
    episodes = _episodes(40, 100, obs_dim, act_dim)
    robot = make_robot(0, episodes, window=window, window_starts="all", loss_kind="mse")
    all_windows = robot.windows.gather(torch.arange(robot.windows.num_samples))
    obs, actions = all_windows.obs["state"].contiguous(), all_windows.actions.contiguous()
    config = PolicyConfig(obs_dim, act_dim, encoder=(hidden,), hidden=hidden, layers=2)
    plain, ours = [], []
    for _ in range(repeats):  # interleave so drifting machine load hits both alike
        torch.manual_seed(0)
        plain.append(plain_loop(RecurrentCore(config), obs, actions, steps, batch))
        torch.manual_seed(0)
        ours.append(fleet_loop(RecurrentCore(config), episodes, window, steps, batch))
    return float(np.median(plain)), float(np.median(ours))


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--hidden", default="64,256")
    parser.add_argument("--steps", type=int, default=100)
    parser.add_argument("--window", type=int, default=10)
    parser.add_argument("--batch", type=int, default=64)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--threads", type=int, default=1, help="torch threads (as fleetmerge run: 1)")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    cpu = platform.processor() or platform.machine()
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads, {cpu}")
    print(f"{'hidden':>6}  {'plain steps/s':>13}  {'fleetmerge steps/s':>18}  ratio  (target >= 0.9)")
    for hidden in (int(h) for h in args.hidden.split(",")):
        plain, ours = measure(hidden, args.steps, args.window, args.batch, args.repeats)
        verdict = "PASS" if ours / plain >= 0.9 else "FAIL"
        print(f"{hidden:>6}  {plain:>13.1f}  {ours:>18.1f}  {ours / plain:.3f}  {verdict}")


if __name__ == "__main__":
    main()
