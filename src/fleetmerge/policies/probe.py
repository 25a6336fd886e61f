"""What a :class:`~fleetmerge.policies.core.RecurrentCore` computes inside, for the mergers that
look at activations (:mod:`fleetmerge.merge.activations`).

:func:`trace_core` runs the core layer by layer on a batch of windows and records, on the valid
steps only: every hidden unit's pre-activation output under its permutation's name (the spec's
names: ``encoder.0``, ``rnn.l0``, ``head.0``; an LSTM layer gives ``h`` and ``c`` at every step),
and the inputs of every 2-D weight (``rnn.weight_ih_l0`` sees ``x_t``, ``rnn.weight_hh_l0`` sees
``h_{t-1}``). The recurrent layers are stepped by hand with PyTorch's gate order (LSTM ``i, f, g, o``;
GRU ``r, z, n``); :func:`trace_core` checks its output against the core's own forward.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping

import torch
from torch import nn

from fleetmerge.merge.activations import Trace
from fleetmerge.policies.core import RecurrentCore
from fleetmerge.policies.pointnet import PointNetEncoder

__all__ = ["trace_core"]

Rows = Callable[[torch.Tensor], torch.Tensor]
"""A tensor ``(B, L, ..., d)`` as ``(valid samples, d)``."""


def trace_core(
    core: RecurrentCore,
    params: Mapping[str, torch.Tensor],
    obs: torch.Tensor,
    mask: torch.Tensor,
    *,
    check: bool = True,
) -> Trace:
    """The units and the maps' inputs of ``core`` with ``params`` on ``obs`` ``(B, L, obs_dim)``
    (``mask`` ``(B, L)``: the steps that count). ``core``'s weights are overwritten. ``check``
    compares the trace's output with the core's own forward (a check of the layout, which does not
    depend on ``params``: a caller that traces one core many times checks it once)."""
    core.load_state_dict(dict(params))
    core.eval()
    valid = mask.reshape(-1).bool()

    def rows(t: torch.Tensor) -> torch.Tensor:
        """``(B, L, ..., d)`` as ``(valid samples, d)``; the point axis of a point cloud is kept in
        the samples."""
        flat = t.reshape(valid.numel(), -1, t.shape[-1])[valid]
        return flat.reshape(-1, t.shape[-1])

    trace = Trace(units={}, inputs={})
    with torch.no_grad():
        x = _encoder(core.encoder, obs, trace, rows)
        x = _recurrent(core, x, trace, rows)
        out = _mlp(core.head, "head", x, trace, rows, last_is_output=True)
        if check and not torch.allclose(out, core(obs)[0], atol=1e-4, rtol=1e-4):
            raise RuntimeError("trace_core does not reproduce the core's forward: a layout it does not know")
    return trace


def _mlp(
    layers: nn.Module,
    prefix: str,
    x: torch.Tensor,
    trace: Trace,
    rows: Rows,
    *,
    last_is_output: bool = False,
) -> torch.Tensor:
    """Run ``layers`` (a ``Sequential`` of ``Linear`` and activations), recording each ``Linear``'s
    inputs and, but for an output layer, its outputs as units."""
    assert isinstance(layers, nn.Sequential)
    linears = [i for i, m in enumerate(layers) if isinstance(m, nn.Linear)]
    for i, module in enumerate(layers):
        if isinstance(module, nn.Linear):
            trace.inputs[f"{prefix}.{i}.weight"] = rows(x)
            x = module(x)
            if not (last_is_output and i == linears[-1]):
                trace.units[f"{prefix}.{i}"] = [rows(x)]
        else:
            x = module(x)
    return x


def _encoder(encoder: nn.Module, obs: torch.Tensor, trace: Trace, rows: Rows) -> torch.Tensor:
    if not isinstance(encoder, PointNetEncoder):
        return _mlp(encoder, "encoder", obs, trace, rows)
    split = encoder.points * encoder.channels
    lead = obs.shape[:-1]
    pts = obs[..., :split].reshape(*lead, encoder.points, encoder.channels)
    context = obs[..., split:].unsqueeze(-2).expand(*lead, encoder.points, encoder.context)
    features = _mlp(encoder.layers, "encoder.layers", torch.cat([pts, context], dim=-1), trace, rows)
    return features.amax(dim=-2)


def _recurrent(core: RecurrentCore, x: torch.Tensor, trace: Trace, rows: Rows) -> torch.Tensor:
    """Step every recurrent layer by hand, recording ``h`` (and an LSTM's ``c``) and the inputs."""
    lstm = core.config.core == "lstm"
    batch, steps, hidden = x.shape[0], x.shape[1], core.config.hidden
    weights = dict(core.rnn.named_parameters())
    for layer in range(core.config.layers):
        w_ih, w_hh = weights[f"weight_ih_l{layer}"], weights[f"weight_hh_l{layer}"]
        b_ih, b_hh = weights[f"bias_ih_l{layer}"], weights[f"bias_hh_l{layer}"]
        h = torch.zeros(batch, hidden, dtype=x.dtype, device=x.device)
        c = torch.zeros_like(h)
        hs, cs, previous = [], [], []
        for t in range(steps):
            previous.append(h)
            gi, gh = x[:, t] @ w_ih.T + b_ih, h @ w_hh.T + b_hh
            if lstm:
                i, f, g, o = (gi + gh).chunk(4, dim=-1)
                c = torch.sigmoid(f) * c + torch.sigmoid(i) * torch.tanh(g)
                h = torch.sigmoid(o) * torch.tanh(c)
                cs.append(c)
            else:
                r, z, n = gi.chunk(3, dim=-1)
                hr, hz, hn = gh.chunk(3, dim=-1)
                reset, update = torch.sigmoid(r + hr), torch.sigmoid(z + hz)
                h = (1 - update) * torch.tanh(n + reset * hn) + update * h
            hs.append(h)
        trace.inputs[f"rnn.weight_ih_l{layer}"] = rows(x)
        trace.inputs[f"rnn.weight_hh_l{layer}"] = rows(torch.stack(previous, dim=1))
        x = torch.stack(hs, dim=1)
        trace.units[f"rnn.l{layer}"] = [rows(x)] + ([rows(torch.stack(cs, dim=1))] if lstm else [])
    return x
