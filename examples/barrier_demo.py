"""Evidence that alignment matters: the loss barrier between two independently trained recurrent models.

Two GRU classifiers (``Linear(8→E)`` + tanh encoder, ``GRU(E→H)``, ``Linear(H→10)`` head on the last
step) are trained on the same data — sklearn's 8×8 digits read as 8-step sequences of pixel rows — from
different initialisations. Along the straight line ``(1-λ)·a + λ·b`` between them the test loss rises
well above the line joining its ends (a *loss barrier*): their hidden units mean different things.
Permuting ``b``'s hidden units to match ``a`` first (``weight_matching``), or aligning both to each
other with data-free ``fleet_merge``, lowers the barrier; a permutation leaves each model's own loss
unchanged, so only the path moves.

Run: ``python examples/barrier_demo.py`` (seeded; well under a minute on 2 CPU cores). It prints, for
each alignment, the loss of both ends, the loss at the midpoint, the midpoint barrier
``f(½) - (f(0) + f(1))/2`` and the full barrier ``max_λ f(λ) - ((1-λ) f(0) + λ f(1))``.
``tests/test_evidence.py`` runs the same experiment, smaller, with a measured threshold.
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass

import numpy as np
import torch
from sklearn.datasets import load_digits
from sklearn.model_selection import train_test_split
from torch import nn
from torch.func import functional_call

from fleetmerge.merge import BarrierCurve, barrier, fleet_merge, weight_matching
from fleetmerge.symmetry import PermutationSpec, apply_permutation, spec_for

Params = dict[str, torch.Tensor]
NUM_CLASSES = 10


@dataclass(frozen=True)
class DemoConfig:
    """Everything that sets the experiment's numbers."""

    embed: int = 32
    """Width of the encoder ``Linear(8→embed)``."""
    hidden: int = 64
    """GRU hidden size."""
    epochs: int = 40
    """Passes over the training set per model."""
    batch_size: int = 64
    """Minibatch size."""
    lr: float = 3e-3
    """Adam learning rate."""
    seeds: tuple[int, int] = (0, 1)
    """Initialisation (and minibatch-order) seeds of model a and model b."""
    data_seed: int = 0
    """Seed of the stratified train/test split."""
    points: int = 11
    """Evaluation points along the path (odd, so that λ = ½ is one of them)."""

    def __post_init__(self) -> None:
        if self.points < 3 or self.points % 2 == 0:
            raise ValueError(f"points must be odd and >= 3 so that λ=0.5 is evaluated, got {self.points}")
        if self.seeds[0] == self.seeds[1]:
            raise ValueError("the two models need different seeds")


@dataclass(frozen=True)
class Digits:
    """Digits as row sequences: ``x`` ``(N, 8, 8)`` float32 in [0, 1] (time first), ``y`` ``(N,)`` int64."""

    x_train: torch.Tensor
    y_train: torch.Tensor
    x_test: torch.Tensor
    y_test: torch.Tensor


class DigitsGRU(nn.Module):
    """``Linear(8→E)`` + tanh per step, ``GRU(E→H)``, ``Linear(H→10)`` on the last step's output.

    ``forward(x)``: x ``(B, 8, 8)`` (batch, step = pixel row, pixels) -> logits ``(B, 10)``.
    """

    def __init__(self, embed: int, hidden: int) -> None:
        super().__init__()
        self.encoder = nn.Sequential(nn.Linear(8, embed), nn.Tanh())
        self.core = nn.GRU(embed, hidden, batch_first=True)
        self.head = nn.Linear(hidden, NUM_CLASSES)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        features, _ = self.core(self.encoder(x))
        logits: torch.Tensor = self.head(features[:, -1])
        return logits


@dataclass(frozen=True)
class PathResult:
    """One alignment's linear path between the two (possibly permuted) models."""

    method: str
    curve: BarrierCurve
    midpoint_accuracy: float

    @property
    def midpoint_barrier(self) -> float:
        """``f(½) - (f(0) + f(1)) / 2`` on the test loss."""
        values = self.curve.values
        return values[len(values) // 2] - 0.5 * (values[0] + values[-1])


def load_data(seed: int) -> Digits:
    """sklearn's digits (bundled, no download), pixels scaled to [0, 1], a stratified 75/25 split."""
    digits = load_digits()
    x = (digits.images / 16.0).astype(np.float32)
    y = digits.target.astype(np.int64)
    x_tr, x_te, y_tr, y_te = train_test_split(x, y, test_size=0.25, stratify=y, random_state=seed)
    return Digits(*(torch.from_numpy(a) for a in (x_tr, y_tr, x_te, y_te)))


def train(config: DemoConfig, data: Digits, seed: int) -> Params:
    """Train one model from initialisation ``seed`` with Adam; its state dict."""
    torch.manual_seed(seed)
    model = DigitsGRU(config.embed, config.hidden)
    optimiser = torch.optim.Adam(model.parameters(), lr=config.lr)
    order = torch.Generator().manual_seed(seed)
    for _ in range(config.epochs):
        for batch in torch.randperm(len(data.y_train), generator=order).split(config.batch_size):
            loss = nn.functional.cross_entropy(model(data.x_train[batch]), data.y_train[batch])
            optimiser.zero_grad()
            loss.backward()
            optimiser.step()
    return {k: v.detach().clone() for k, v in model.state_dict().items()}


def evaluator(
    module: nn.Module, x: torch.Tensor, y: torch.Tensor
) -> Callable[[Mapping[str, torch.Tensor]], float]:
    """Mean cross-entropy of ``module`` with the given parameters on ``(x, y)``."""

    def evaluate(params: Mapping[str, torch.Tensor]) -> float:
        with torch.no_grad():
            return float(nn.functional.cross_entropy(functional_call(module, dict(params), (x,)), y))

    return evaluate


def accuracy(
    module: nn.Module, params: Mapping[str, torch.Tensor], x: torch.Tensor, y: torch.Tensor
) -> float:
    """Fraction of ``x`` classified correctly by ``module`` with ``params``."""
    with torch.no_grad():
        return float((functional_call(module, dict(params), (x,)).argmax(dim=1) == y).float().mean())


def aligned_pairs(spec: PermutationSpec, a: Params, b: Params) -> dict[str, tuple[Params, Params]]:
    """The two ends of the path for every alignment: none, weight matching, data-free fleet_merge.

    ``weight_matching`` permutes ``b`` towards ``a``; ``fleet_merge`` returns one permutation per model
    (each aligned to the other, leave-one-out), and its merged model is the midpoint of that path.
    """
    matched = apply_permutation(spec, weight_matching(spec, a, b), b)
    merged = fleet_merge(spec, [a, b])
    a_fm, b_fm = (apply_permutation(spec, p, m) for p, m in zip(merged.perms, (a, b), strict=True))
    return {"none": (a, b), "weight_matching": (a, matched), "fleet_merge": (a_fm, b_fm)}


def run_experiment(config: DemoConfig = DemoConfig()) -> list[PathResult]:
    """Train the two models and evaluate every alignment's path on the test set."""
    data = load_data(config.data_seed)
    a, b = (train(config, data, seed) for seed in config.seeds)
    module = DigitsGRU(config.embed, config.hidden)
    spec = spec_for(module, example_inputs=(data.x_test[:4],))
    evaluate = evaluator(module, data.x_test, data.y_test)
    results = []
    for method, (start, end) in aligned_pairs(spec, a, b).items():
        curve = barrier(evaluate, start, end, points=config.points, kind="loss")
        middle = {k: torch.lerp(v, end[k], 0.5) for k, v in start.items()}
        results.append(PathResult(method, curve, accuracy(module, middle, data.x_test, data.y_test)))
    return results


def format_results(results: list[PathResult]) -> str:
    """The results as a plain-text table, then each path's curve."""
    names = ("loss a", "loss b", "loss ½", "mid barrier", "barrier", "acc ½")
    widths = (8, 8, 8, 12, 9, 7)
    header = f"{'alignment':<16} " + " ".join(f"{n:>{w}}" for n, w in zip(names, widths, strict=True))
    lines = [header, "-" * len(header)]
    for r in results:
        v = r.curve.values
        mid = v[len(v) // 2]
        lines.append(
            f"{r.method:<16} {v[0]:8.4f} {v[-1]:8.4f} {mid:8.4f} {r.midpoint_barrier:12.4f} "
            f"{r.curve.barrier:9.4f} {r.midpoint_accuracy:7.3f}"
        )
    lines += ["", "test loss along the path, λ = " + " ".join(f"{lam:.1f}" for lam in results[0].curve.lams)]
    lines += [f"{r.method:<16} " + " ".join(f"{x:.2f}" for x in r.curve.values) for r in results]
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description="Loss barrier between two GRUs, with and without alignment.")
    parser.add_argument("--seeds", type=int, nargs=2, default=[0, 1], help="init seeds of the two models")
    parser.add_argument("--hidden", type=int, default=DemoConfig.hidden)
    parser.add_argument("--epochs", type=int, default=DemoConfig.epochs)
    args = parser.parse_args()
    # One thread: these ops are tiny, and on 2 shared cores a second thread costs more than it gains
    # (measured: a training step took ~5x longer with 2 threads while other jobs ran).
    torch.set_num_threads(1)
    config = DemoConfig(hidden=args.hidden, epochs=args.epochs, seeds=(args.seeds[0], args.seeds[1]))
    start = time.perf_counter()
    results = run_experiment(config)
    print(format_results(results))
    print(f"\n{config}\n{time.perf_counter() - start:.1f} s")


if __name__ == "__main__":
    main()
