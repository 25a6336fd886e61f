"""A pure-numpy, float32, single-step inference path for :class:`RecurrentPolicy`.

Acting one step through torch (``nn.LSTM`` and ``nn.Sequential`` modules, one op dispatch of a few
µs each) costs ~0.13 ms per call for a 64-unit LSTM and ~0.3 ms for the Meta-World fleet's policy
(encoder 256, LSTM 128, head 256), batch 10, warm caches; inside the simulator loop about twice
that. :class:`NumpyPolicyActor` copies the weights once into numpy arrays and runs a step with a
few dozen numpy calls (~0.03 ms and ~0.12 ms warm for the same two policies): observation
normalisation, the encoder (MLP or PointNet), every recurrent layer (``nn.LSTM``, ``nn.GRU`` or
``nn.RNN``, PyTorch's gate order and formulas), the head and the action denormalisation (folded
into the head's last layer).

The actor is a **snapshot**: changing the policy's weights afterwards does not change it; build a new
one (``policy.actor()``) after training or merging. Its state has the torch state's layout, as numpy
float32: ``(h, c)`` for an LSTM, ``h`` otherwise, each ``(layers, E, hidden)``, so a caller may zero
the rows of finished episodes (``h[:, rows] = 0``); ``act`` never modifies the state it is given.
Torch states (from :meth:`RecurrentPolicy.initial_state`) and ``None`` (zeros) are accepted too.

:func:`try_numpy_actor` returns ``None`` for a configuration it cannot run (a module or activation it
does not know, non-float32 weights, a bidirectional or projected LSTM); ``RecurrentPolicy.actor``
then falls back to the torch adapter.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any, Protocol

import numpy as np
import torch
from scipy.special import erf
from torch import nn

from fleetmerge.policies.core import PolicyConfig, RecurrentCore
from fleetmerge.policies.normalizer import Normalizer
from fleetmerge.policies.pointnet import PointNetEncoder

__all__ = ["NormalisedCore", "NumpyPolicyActor", "NumpyState", "UnsupportedPolicy", "try_numpy_actor"]

NumpyState = np.ndarray | tuple[np.ndarray, np.ndarray]
"""LSTM: ``(h, c)``; GRU and RNN: ``h``; each ``(layers, E, hidden)`` float32."""

Array = np.ndarray
Step = Callable[[Array], Array]


class NormalisedCore(Protocol):
    """What the numpy actor reads of a policy: a recurrent core between its normalisers
    (:class:`fleetmerge.policies.policy.RecurrentPolicy` is one)."""

    @property
    def core(self) -> RecurrentCore: ...

    @property
    def config(self) -> PolicyConfig: ...

    @property
    def obs_norm(self) -> Normalizer: ...

    @property
    def act_norm(self) -> Normalizer | None: ...


class UnsupportedPolicy(ValueError):
    """The policy has a part the numpy path does not implement (use the torch actor)."""


def _array(t: torch.Tensor) -> Array:
    """A contiguous float32 *copy* (``Tensor.numpy`` shares the tensor's memory)."""
    return np.array(t.detach().cpu().numpy(), dtype=np.float32, order="C", copy=True)


def _activation(module: nn.Module, inplace: bool) -> Step:
    """``inplace``: the input is a temporary this step owns (a ``Linear``'s output), so overwrite it."""
    if isinstance(module, nn.ReLU):
        return (lambda x: np.maximum(x, 0, out=x)) if inplace else (lambda x: np.maximum(x, 0))
    if isinstance(module, nn.Tanh):
        return (lambda x: np.tanh(x, out=x)) if inplace else np.tanh
    if isinstance(module, nn.ELU):
        alpha = np.float32(module.alpha)
        return lambda x: np.where(x > 0, x, alpha * np.expm1(np.minimum(x, 0)))
    if isinstance(module, nn.GELU):
        if module.approximate == "tanh":
            k = np.float32(math.sqrt(2 / math.pi))
            return lambda x: 0.5 * x * (1 + np.tanh(k * (x + np.float32(0.044715) * x**3)))
        if module.approximate == "none":
            inv_sqrt2 = np.float32(1 / math.sqrt(2))
            return lambda x: (0.5 * x * (1 + erf(x * inv_sqrt2))).astype(np.float32, copy=False)
    raise UnsupportedPolicy(f"no numpy implementation of {type(module).__name__}")


def _linear(module: nn.Linear, affine: tuple[Array, Array] | None = None) -> Step:
    """``x @ W.T + b``; with ``affine = (scale, shift)``, ``(x @ W.T + b) * scale + shift`` folded
    into the weights (the action denormalisation after the head's last layer)."""
    w = _array(module.weight.T)
    b = _array(module.bias) if module.bias is not None else np.zeros(w.shape[1], np.float32)
    if affine is not None:
        w, b = w * affine[0], b * affine[0] + affine[1]

    def step(x: Array) -> Array:
        y = x @ w
        y += b
        return y

    return step


def _chain(module: nn.Module, owns_input: bool = False, affine: tuple[Array, Array] | None = None) -> Step:
    """An ``nn.Sequential`` of ``nn.Linear`` and activations as one numpy step, then ``affine``
    ``(scale, shift)`` if given. The input array is only overwritten with ``owns_input`` (it may be
    a view of the recurrent state)."""
    if not isinstance(module, nn.Sequential):
        raise UnsupportedPolicy(f"no numpy implementation of {type(module).__name__}")
    modules = list(module)
    fold = affine is not None and bool(modules) and isinstance(modules[-1], nn.Linear)
    steps, fresh = [], owns_input
    for k, m in enumerate(modules):
        if isinstance(m, nn.Linear):
            steps.append(_linear(m, affine if fold and k == len(modules) - 1 else None))
        else:
            steps.append(_activation(m, inplace=fresh))
        fresh = True  # every later input is an output of this chain
    if affine is not None and not fold:
        scale, shift = affine
        steps.append(lambda x: x * scale + shift)

    def step(x: Array) -> Array:
        for fn in steps:
            x = fn(x)
        return x

    return step


def _pointnet(module: PointNetEncoder) -> Step:
    """:class:`PointNetEncoder`: ``W_p p_i + (W_c context + b)``, the rest of the chain per point, max."""
    first = module.layers[0]
    if not isinstance(first, nn.Linear):
        raise UnsupportedPolicy("a PointNet encoder whose first layer is not nn.Linear")
    points, channels = module.points, module.channels
    split = points * channels
    w_point, w_context = _array(first.weight[:, :channels].T), _array(first.weight[:, channels:].T)
    bias = _array(first.bias) if first.bias is not None else np.zeros(w_point.shape[1], np.float32)
    rest = _chain(module.layers[1:], owns_input=True)

    def step(x: Array) -> Array:
        if x.shape[-1] != split + module.context:
            raise ValueError(
                f"PointNetEncoder expects {split} point features + {module.context} context features "
                f"per step, got {x.shape[-1]}"
            )
        pts = x[:, :split].reshape(x.shape[0], points, channels)
        per_step = x[:, split:] @ w_context
        per_step += bias
        features = rest(pts @ w_point + per_step[:, None, :])
        out: Array = features.max(axis=1)
        return out

    return step


def _encoder(module: nn.Module) -> Step:
    return _pointnet(module) if isinstance(module, PointNetEncoder) else _chain(module, owns_input=True)


def _halved(w: Array, rows: slice) -> Array:
    """``w`` with ``rows`` halved: ``sigmoid(x) = 0.5 * tanh(x / 2) + 0.5``, and numpy's ``tanh`` is
    vectorised (~1.5 µs for a 10 x 384 gate block, ~20 µs for ``scipy.special.expit``)."""
    w = w.copy()
    w[rows] *= 0.5
    return w


class _Layer:
    """One recurrent layer; ``step`` reads ``x`` ``(E, in)`` and the layer's state rows ``(E, H)``
    and writes the new ones into the given ``out`` arrays. Weights are stored ``(in, gates * H)``."""

    def __init__(self, w_ih: Array, w_hh: Array, b_ih: Array, b_hh: Array, hidden: int) -> None:
        self.w_ih, self.w_hh = np.ascontiguousarray(w_ih.T), np.ascontiguousarray(w_hh.T)
        self.b_ih, self.b_hh = b_ih, b_hh
        self.hidden = hidden


class _LSTMLayer(_Layer):
    """PyTorch's LSTM (gates ``i, f, g, o``; ``c' = f c + i g``, ``h' = o tanh(c')``). The gates are
    stored as ``i, f, o, g`` with the sigmoid gates' rows halved, so one ``tanh`` over all four
    gives ``tanh(x / 2)`` for ``i, f, o`` and ``tanh(x)`` for ``g``; the two biases are summed."""

    def __init__(self, w_ih: Array, w_hh: Array, b_ih: Array, b_hh: Array, hidden: int) -> None:
        order = np.r_[0 : 2 * hidden, 3 * hidden : 4 * hidden, 2 * hidden : 3 * hidden]
        ifo = slice(0, 3 * hidden)
        bias = _halved((b_ih + b_hh)[order], ifo)
        super().__init__(_halved(w_ih[order], ifo), _halved(w_hh[order], ifo), bias, b_hh[:0], hidden)

    def step(self, x: Array, h: Array, c: Array, h_out: Array, c_out: Array) -> None:
        hid = self.hidden
        z = x @ self.w_ih
        z += h @ self.w_hh
        z += self.b_ih
        np.tanh(z, out=z)
        ifo, g = z[:, : 3 * hid], z[:, 3 * hid :]
        ifo *= 0.5
        ifo += 0.5
        i, f, o = ifo[:, :hid], ifo[:, hid : 2 * hid], ifo[:, 2 * hid :]
        np.multiply(f, c, out=c_out)
        g *= i
        c_out += g
        np.tanh(c_out, out=h_out)
        h_out *= o


class _GRULayer(_Layer):
    """PyTorch's GRU (gates ``r, z, n``): ``n = tanh(W_in x + b_in + r * (W_hn h + b_hn))``,
    ``h' = (1 - z) n + z h = n + z (h - n)``. The ``r, z`` biases are summed into ``b_ih`` and their
    rows halved (the ``tanh`` form of the sigmoid, as in :class:`_LSTMLayer`)."""

    def __init__(self, w_ih: Array, w_hh: Array, b_ih: Array, b_hh: Array, hidden: int) -> None:
        rz = slice(0, 2 * hidden)
        b_ih, b_hh = b_ih.copy(), b_hh.copy()
        b_ih[rz] += b_hh[rz]
        b_hh[rz] = 0
        super().__init__(_halved(w_ih, rz), _halved(w_hh, rz), _halved(b_ih, rz), b_hh, hidden)

    def step(self, x: Array, h: Array, h_out: Array) -> None:
        hid = self.hidden
        gi = x @ self.w_ih
        gi += self.b_ih
        gh = h @ self.w_hh
        gh += self.b_hh
        rz, n = gi[:, : 2 * hid], gi[:, 2 * hid :]
        rz += gh[:, : 2 * hid]
        np.tanh(rz, out=rz)
        rz *= 0.5
        rz += 0.5
        r, z = rz[:, :hid], rz[:, hid:]
        hn = gh[:, 2 * hid :]
        hn *= r
        n += hn
        np.tanh(n, out=n)
        np.subtract(h, n, out=h_out)
        h_out *= z
        h_out += n


class _RNNLayer(_Layer):
    """``nn.RNN``: ``h' = tanh(W_ih x + b_ih + W_hh h + b_hh)`` (or ``relu``); one bias."""

    def __init__(self, w_ih: Array, w_hh: Array, b_ih: Array, b_hh: Array, hidden: int, relu: bool) -> None:
        super().__init__(w_ih, w_hh, b_ih + b_hh, b_hh[:0], hidden)
        self.relu = relu

    def step(self, x: Array, h: Array, h_out: Array) -> None:
        np.matmul(x, self.w_ih, out=h_out)
        h_out += h @ self.w_hh
        h_out += self.b_ih
        if self.relu:
            np.maximum(h_out, 0, out=h_out)
        else:
            np.tanh(h_out, out=h_out)


def _recurrent(rnn: nn.Module) -> tuple[str, list[_Layer], int]:
    if not isinstance(rnn, nn.LSTM | nn.GRU | nn.RNN):
        raise UnsupportedPolicy(f"no numpy implementation of the recurrent module {type(rnn).__name__}")
    if rnn.bidirectional or (isinstance(rnn, nn.LSTM) and rnn.proj_size > 0):
        raise UnsupportedPolicy("bidirectional or projected recurrent layers")
    if rnn.training and rnn.dropout > 0 and rnn.num_layers > 1:
        raise UnsupportedPolicy("recurrent dropout in training mode")
    hidden = rnn.hidden_size
    gates = 4 if isinstance(rnn, nn.LSTM) else 3 if isinstance(rnn, nn.GRU) else 1
    layers: list[_Layer] = []
    for k in range(rnn.num_layers):
        w_ih, w_hh = _array(getattr(rnn, f"weight_ih_l{k}")), _array(getattr(rnn, f"weight_hh_l{k}"))
        zeros = np.zeros(gates * hidden, np.float32)
        b_ih = _array(getattr(rnn, f"bias_ih_l{k}")) if rnn.bias else zeros
        b_hh = _array(getattr(rnn, f"bias_hh_l{k}")) if rnn.bias else zeros
        if isinstance(rnn, nn.LSTM):
            layers.append(_LSTMLayer(w_ih, w_hh, b_ih, b_hh, hidden))
        elif isinstance(rnn, nn.GRU):
            layers.append(_GRULayer(w_ih, w_hh, b_ih, b_hh, hidden))
        else:
            layers.append(_RNNLayer(w_ih, w_hh, b_ih, b_hh, hidden, relu=rnn.nonlinearity == "relu"))
    kind = "lstm" if isinstance(rnn, nn.LSTM) else "gru" if isinstance(rnn, nn.GRU) else "rnn"
    return kind, layers, hidden


def _numpy_array(state: Any) -> Array:
    if isinstance(state, torch.Tensor):
        state = state.detach().cpu().numpy()
    return np.asarray(state, dtype=np.float32)


class NumpyPolicyActor:
    """``RecurrentPolicy`` behind the numpy actor protocol, computed in numpy float32 (see module doc).

    ``act(obs (E, obs_dim), state) -> (action (E, action_dim) float32, next state)``: the policy's
    mean action (or logits without an action normaliser), as :meth:`RecurrentPolicy.act` gives.
    Raises :class:`UnsupportedPolicy` for a configuration it cannot run.
    """

    def __init__(self, policy: NormalisedCore) -> None:
        core = policy.core
        dtypes = {p.dtype for p in core.parameters()}
        if dtypes != {torch.float32}:
            raise UnsupportedPolicy(f"the numpy actor runs float32 weights, got {sorted(map(str, dtypes))}")
        self.obs_dim = policy.config.obs_dim
        self._obs_mean, self._obs_std = _array(policy.obs_norm.mean), _array(policy.obs_norm.std)
        norm = policy.act_norm
        denormalize = None if norm is None else (_array(norm.std), _array(norm.mean))
        self._encoder = _encoder(core.encoder)  # reads the normalised copy: may overwrite it
        self.kind, self._layers, self.hidden = _recurrent(core.rnn)
        self._mixture, self._action_dim = policy.config.mixture, policy.config.action_dim
        self._denormalize = denormalize
        self._head = _chain(core.head, affine=None if self._mixture else denormalize)

    @property
    def layers(self) -> int:
        return len(self._layers)

    def initial_state(self, batch_size: int) -> NumpyState:
        zeros = np.zeros((self.layers, batch_size, self.hidden), dtype=np.float32)
        return (zeros, zeros.copy()) if self.kind == "lstm" else zeros

    def act(self, obs: np.ndarray, state: Any) -> tuple[np.ndarray, NumpyState]:
        x = np.asarray(obs, dtype=np.float32)
        if x.ndim != 2 or x.shape[1] != self.obs_dim:
            raise ValueError(f"obs must be (E, {self.obs_dim}), got shape {x.shape}")
        if state is None:
            state = self.initial_state(x.shape[0])
        parts = state if isinstance(state, tuple) else (state,)
        if not all(isinstance(p, np.ndarray) and p.dtype == np.float32 for p in parts):
            parts = tuple(_numpy_array(p) for p in parts)  # torch tensors, other dtypes
            state = parts if isinstance(state, tuple) else parts[0]
        expected = (self.layers, x.shape[0], self.hidden)
        if len(parts) != (2 if self.kind == "lstm" else 1) or any(p.shape != expected for p in parts):
            shapes = [p.shape for p in parts]
            raise ValueError(
                f"a {self.kind} state is {'(h, c)' if self.kind == 'lstm' else 'h'} of shape {expected}; "
                f"got {shapes}"
            )
        x = (x - self._obs_mean) / self._obs_std  # not folded into the encoder: std may be ~eps
        x = self._encoder(x)
        if self.kind == "lstm":
            h, c = state
            h_new, c_new = np.empty_like(h), np.empty_like(c)
            for k, lstm in enumerate(self._layers):
                assert isinstance(lstm, _LSTMLayer)
                lstm.step(x, h[k], c[k], h_new[k], c_new[k])
                x = h_new[k]
            next_state: NumpyState = (h_new, c_new)
        else:
            h_new = np.empty_like(state)
            for k, layer in enumerate(self._layers):
                assert isinstance(layer, _GRULayer | _RNNLayer)
                layer.step(x, state[k], h_new[k])
                x = h_new[k]
            next_state = h_new
        out = self._head(x)
        if self._mixture:
            out = self._mixture_mode(out)
        return out, next_state

    def _mixture_mode(self, out: Array) -> Array:
        """The most likely component's mean (``fleetmerge.policies.core.mixture_mode``), denormalised."""
        k, a = self._mixture, self._action_dim
        best = out[:, :k].argmax(axis=1)
        action = out[:, k : k + k * a].reshape(len(out), k, a)[np.arange(len(out)), best]
        if self._denormalize is not None:
            scale, shift = self._denormalize
            action = action * scale + shift
        return np.ascontiguousarray(action, dtype=np.float32)


def try_numpy_actor(policy: NormalisedCore) -> NumpyPolicyActor | None:
    """The numpy actor of ``policy``, or ``None`` where it has a part the numpy path cannot run."""
    try:
        return NumpyPolicyActor(policy)
    except UnsupportedPolicy:
        return None
