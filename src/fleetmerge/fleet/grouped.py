"""Many robots' local training as one batched computation (``--grouped-robots``).

A round of the in-process fleet trains every chosen robot from its start for the same number of
steps, with the same policy architecture; robot by robot that is ``robots × steps`` small forward
and backward passes (MT50 merging after every step: 50 of them a round, about 13 ms each on a
shared core), each paying its own per-call overhead. Here the robots' weights are
stacked along a leading robot axis and one batched pass (``bmm`` per layer and time step) computes
every robot's loss; each robot's loss depends on its own slice alone, so the gradient of their sum
is each robot's own gradient. Clipping is applied per robot, as ``clip_grad_norm_`` applies it
to one; the optimiser is torch's own SGD or AdamW (``fleetmerge.fleet.robot.optimiser_for``, the
one :func:`~fleetmerge.fleet.robot.train` makes), whose updates are element by element, so each
robot's slice moves as its own optimiser would move it; and every robot draws its batches from
its own generator in the same order as :func:`fleetmerge.fleet.robot.train`.

The results equal robot-by-robot training up to floating-point rounding (a batched matrix product
sums in another order), not bit for bit, and the gain is modest on a quiet core (1.2–1.8 ×: at
these sizes the matrix products themselves are most of the work); ``tests/test_grouped.py``
holds them to that and ``perf/grouped_training.py`` measures the speed. So it is an option, off by
default, and in-process only: a Flower node is one robot. Architectures it does not cover (a PointNet encoder)
train robot by robot as before (:func:`supported`).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence

import torch

from fleetmerge.data import WindowBatch
from fleetmerge.fleet.benchmark import LossKind, bc_loss
from fleetmerge.fleet.config import TrainConfig
from fleetmerge.fleet.robot import Robot, optimiser_for
from fleetmerge.policies import PolicyConfig
from fleetmerge.policies.core import ACTIVATIONS
from fleetmerge.symmetry.spec import Params

CLIP_EPS = 1e-6
"""``clip_grad_norm_``'s guard: the clip factor is ``max_norm / (norm + 1e-6)``, at most 1."""


def supported(config: PolicyConfig) -> bool:
    """Whether :func:`train_grouped` covers this architecture (an MLP encoder, or none)."""
    return config.encoder_type == "mlp"


def _mlp(
    x: torch.Tensor,
    params: Mapping[str, torch.Tensor],
    prefix: str,
    layers: int,
    activation: Callable[[torch.Tensor], torch.Tensor],
    final_activation: bool,
) -> torch.Tensor:
    """``x`` ``(R, N, d)`` through the stacked Linear layers ``prefix.{0,2,4…}`` (an activation
    between them, as ``policies.core._mlp`` builds them)."""
    for i in range(layers):
        weight, bias = params[f"{prefix}.{2 * i}.weight"], params[f"{prefix}.{2 * i}.bias"]
        x = torch.baddbmm(bias[:, None, :], x, weight.transpose(1, 2))
        if final_activation or i < layers - 1:
            x = activation(x)
    return x


def grouped_forward(
    config: PolicyConfig, params: Mapping[str, torch.Tensor], obs: torch.Tensor
) -> torch.Tensor:
    """The outputs ``(R, B, L, output_dim)`` of ``R`` stacked policies (every tensor of ``params``
    with a leading robot axis) on ``obs`` ``(R, B, L, obs_dim)``, from the zero state: what
    :class:`fleetmerge.policies.RecurrentCore` computes for each robot."""
    if not supported(config):
        raise ValueError(f"grouped training covers MLP encoders, not {config.encoder_type!r}")
    robots, batch, length, _ = obs.shape
    x = obs.reshape(robots, batch * length, -1)
    act = ACTIVATIONS[config.activation]()  # one module for every layer (they hold no weights)
    x = _mlp(x, params, "encoder", len(config.encoder), act, final_activation=True)
    x = x.reshape(robots, batch, length, -1)
    for layer in range(config.layers):
        w_ih, w_hh = params[f"rnn.weight_ih_l{layer}"], params[f"rnn.weight_hh_l{layer}"]
        b_ih, b_hh = params[f"rnn.bias_ih_l{layer}"], params[f"rnn.bias_hh_l{layer}"]
        inputs = torch.baddbmm(b_ih[:, None, :], x.reshape(robots, batch * length, -1), w_ih.transpose(1, 2))
        # one tensor per step (unbind: its backward stacks the steps' gradients once; indexing each
        # step would fill a zero gradient of the whole sequence per step)
        per_step = inputs.reshape(robots, batch, length, -1).unbind(2)
        h = obs.new_zeros(robots, batch, config.hidden)
        c = obs.new_zeros(robots, batch, config.hidden)
        steps = []
        for t in range(length):
            hidden = torch.baddbmm(b_hh[:, None, :], h, w_hh.transpose(1, 2))
            if config.core == "lstm":
                i, f, g, o = (per_step[t] + hidden).chunk(4, dim=-1)
                c = torch.sigmoid(f) * c + torch.sigmoid(i) * torch.tanh(g)
                h = torch.sigmoid(o) * torch.tanh(c)
            else:  # GRU, in nn.GRU's gate order (reset, update, new)
                x_r, x_z, x_n = per_step[t].chunk(3, dim=-1)
                h_r, h_z, h_n = hidden.chunk(3, dim=-1)
                reset, update = torch.sigmoid(x_r + h_r), torch.sigmoid(x_z + h_z)
                new = torch.tanh(x_n + reset * h_n)
                h = (1 - update) * new + update * h
            steps.append(h)
        x = torch.stack(steps, dim=2)
    out = _mlp(x.reshape(robots, batch * length, -1), params, "head", len(config.head) + 1,
               act, final_activation=False)  # fmt: skip
    return out.reshape(robots, batch, length, -1)


def _losses(out: torch.Tensor, batches: Sequence[WindowBatch], kind: LossKind) -> torch.Tensor:
    """Each robot's :func:`~fleetmerge.fleet.benchmark.bc_loss` ``(R,)``: the mean squared error
    of all robots at once, the other losses robot by robot."""
    if kind != "mse":
        return torch.stack([bc_loss(out[r], b.actions, b.mask, kind) for r, b in enumerate(batches)])
    actions = torch.stack([b.actions for b in batches])
    weights = torch.stack([b.mask for b in batches]).to(out.dtype)[..., None]
    return ((out - actions).square() * weights).sum((1, 2, 3)) / (weights.sum((1, 2, 3)) * out.shape[-1])


def _clip(grads: list[torch.Tensor], max_norm: float) -> None:
    """Each robot's gradient (row ``r`` of every tensor) scaled as ``clip_grad_norm_`` scales one."""
    norms = torch.stack([g.flatten(1).square().sum(1) for g in grads]).sum(0).sqrt()
    factor = torch.clamp(max_norm / (norms + CLIP_EPS), max=1.0)
    for g in grads:
        g.mul_(factor.view(-1, *([1] * (g.dim() - 1))))


def train_grouped(
    config: PolicyConfig,
    starts: Sequence[Mapping[str, torch.Tensor]],
    robots: Sequence[Robot],
    steps: int,
    train: TrainConfig,
    generators: Sequence[torch.Generator],
) -> list[tuple[Params, dict[str, float]]]:
    """``steps`` behaviour-cloning steps of every robot from its start, batched over the robots:
    per robot its trained weights and the loss metrics :func:`fleetmerge.fleet.robot.train`
    returns. Robot ``r`` samples with ``generators[r]``, as it would alone."""
    if not (len(starts) == len(robots) == len(generators)) or not robots:
        raise ValueError(
            f"one start and generator per robot, got {len(starts)}, {len(robots)}, {len(generators)}"
        )
    if len({robot.loss_kind for robot in robots}) != 1:
        raise ValueError("grouped training needs one loss for every robot")
    keys = list(starts[0])
    stacked = {k: torch.stack([s[k].detach() for s in starts]).clone().requires_grad_(True) for k in keys}
    tensors = [stacked[k] for k in keys]
    # torch's own optimiser (as train makes it): SGD and AdamW update element by element with one
    # step count, so on stacked tensors every robot's slice moves as its own optimiser would move it
    optimiser = optimiser_for(tensors, train)
    losses = torch.empty(steps, len(robots))
    kind = robots[0].loss_kind
    for i in range(steps):
        batches = [robot.sample(train.batch_size, g) for robot, g in zip(robots, generators, strict=True)]
        obs = torch.stack([b.obs["state"] for b in batches])
        out = grouped_forward(config, stacked, obs)
        each = _losses(out, batches, kind)
        optimiser.zero_grad(set_to_none=True)
        each.sum().backward()  # each robot's slice gets its own loss's gradient
        if train.grad_clip > 0:
            _clip([t.grad for t in tensors if t.grad is not None], train.grad_clip)
        optimiser.step()  # a tensor the loss does not use (no grad) is left alone, as in train
        losses[i] = each.detach().cpu()
    out_params: list[tuple[Params, dict[str, float]]] = []
    for r in range(len(robots)):
        params = {k: stacked[k][r].detach().clone() for k in keys}
        if steps == 0:
            out_params.append((params, {}))
            continue
        tail = losses[-max(1, steps // 10) :, r]
        metrics = {"train/loss_first": float(losses[0, r]), "train/loss": float(tail.mean())}
        out_params.append((params, metrics))
    return out_params


__all__ = ["grouped_forward", "supported", "train_grouped"]
