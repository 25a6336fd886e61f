"""Derive a :class:`PermutationSpec` from a PyTorch model, with no hand-written spec.

The model is read as a chain of layers in registration order (``named_modules``): every layer that
produces features (``Linear``, ``Conv1d``/``Conv2d``, each layer of an ``LSTM``/``GRU``/``RNN``)
opens a new permutation of its output units; the next layer that consumes them takes the same
permutation on its input axis; norm layers follow the permutation of the channels they normalise;
elementwise activations, dropout and channel-wise pooling pass it through. The features that leave
the last layer are the model's output and are never permuted.

Heads side by side (robomimic's GMM mean, scale and logits, each reading the recurrent layer) are
followed: a layer that consumes fewer or more features than the previous one produced reads the
latest earlier layer of that width, and the previous head's features leave the model. A subclass
of a known layer takes its parent's rule.

A model that is not such a chain is caught where it can be: a consumer whose input width no layer
produced, an unknown layer, bidirectional or projected RNNs, grouped convolutions and stray
parameters all raise :class:`SpecError` naming the module and the parameter. Every derived spec is
then checked numerically, by default: a random permutation must leave every output tensor
unchanged on ``example_inputs``, or on a small random input built from the first layer (a residual
connection, which the walk cannot see, fails here with a clear error).
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import torch
from torch import nn

from fleetmerge.symmetry.spec import (
    AxisEntry,
    AxisPerm,
    PermutationSpec,
    SpecError,
    apply_permutation,
    random_perms,
    validate_spec,
)

PASSTHROUGH: tuple[type[nn.Module], ...] = (
    nn.Identity,
    nn.ReLU,
    nn.ReLU6,
    nn.LeakyReLU,
    nn.ELU,
    nn.SELU,
    nn.CELU,
    nn.GELU,
    nn.SiLU,
    nn.Mish,
    nn.Tanh,
    nn.Sigmoid,
    nn.Softplus,
    nn.Hardtanh,
    nn.Hardswish,
    nn.Dropout,
    nn.Dropout1d,
    nn.Dropout2d,
    nn.AdaptiveMaxPool1d,
    nn.AdaptiveAvgPool1d,
    nn.MaxPool1d,
    nn.AvgPool1d,
    nn.AdaptiveMaxPool2d,
    nn.AdaptiveAvgPool2d,
    nn.MaxPool2d,
    nn.AvgPool2d,
    nn.Flatten,
)
"""Parameter-free layers that act per channel, so a channel permutation commutes with them.
``Flatten`` does only where it flattens one value per channel (after a global pooling); where it
flattens a map of several, the next layer consumes more features than the channels, and the walk
refuses it."""

log = logging.getLogger(__name__)

GATE_BLOCKS: Mapping[type[nn.Module], int] = {nn.LSTM: 4, nn.GRU: 3, nn.RNN: 1}


@dataclass
class _Trace:
    """What the walk has seen so far: the permutation on the features flowing out, and the axes."""

    current: str | None = None
    width: int | None = None
    producer: str = "the model input"
    sizes: dict[str, int] = field(default_factory=dict)
    axes: dict[str, list[str | tuple[str, int] | None]] = field(default_factory=dict)

    history: list[tuple[str, int, str]] = field(default_factory=list)
    """Every producer so far: its permutation, width and name."""
    outputs: set[str] = field(default_factory=set)
    """Permutations of features that leave the model beside the last layer's (parallel heads)."""
    first: nn.Module | None = None
    """The first layer that reads the model's input (to build inputs for the numerical check)."""

    def consume(self, module_name: str, in_width: int) -> str | None:
        if self.width is not None and in_width != self.width:
            earlier = [h for h in self.history[:-1] if h[1] == in_width]
            if not earlier:
                raise SpecError(
                    f"module {module_name!r} consumes {in_width} features but the layer before it "
                    f"({self.producer}) produces {self.width}, and no earlier layer produces "
                    f"{in_width}: spec_for handles chains of layers in registration order and heads "
                    "that read one earlier layer side by side; write the spec by hand for this model"
                )
            # a head beside the previous one (robomimic's GMM mean / scale / logits): the previous
            # head's features leave the model, and this one reads the layer they both read
            assert self.current is not None
            self.outputs.add(self.current)
            self.current, self.width, self.producer = earlier[-1]
        return self.current

    def produce(self, module_name: str, perm_name: str, width: int) -> str:
        self.sizes[perm_name] = width
        self.current, self.width, self.producer = perm_name, width, repr(module_name)
        self.history.append((perm_name, width, repr(module_name)))
        return perm_name


Rule = Callable[[nn.Module, str, _Trace], None]


def _key(prefix: str, name: str) -> str:
    return f"{prefix}.{name}" if prefix else name


def _linear_rule(module: nn.Module, prefix: str, trace: _Trace) -> None:
    assert isinstance(module, nn.Linear)
    inp = trace.consume(prefix, module.in_features)
    out = trace.produce(prefix, prefix or "linear", module.out_features)
    trace.axes[_key(prefix, "weight")] = [out, inp]
    if module.bias is not None:
        trace.axes[_key(prefix, "bias")] = [out]


def _conv_rule(module: nn.Module, prefix: str, trace: _Trace) -> None:
    assert isinstance(module, nn.Conv1d | nn.Conv2d)
    if module.groups != 1:
        raise SpecError(f"module {prefix!r}: grouped convolutions (groups={module.groups}) are not supported")
    inp = trace.consume(prefix, module.in_channels)
    out = trace.produce(prefix, prefix or "conv", module.out_channels)
    kernel_axes: list[str | tuple[str, int] | None] = [None] * (module.weight.dim() - 2)
    trace.axes[_key(prefix, "weight")] = [out, inp, *kernel_axes]
    if module.bias is not None:
        trace.axes[_key(prefix, "bias")] = [out]


def _rnn_rule(module: nn.Module, prefix: str, trace: _Trace) -> None:
    assert isinstance(module, nn.RNNBase)
    if module.bidirectional:
        raise SpecError(f"module {prefix!r}: bidirectional RNNs are not supported (weight_ih_l0_reverse)")
    if getattr(module, "proj_size", 0):
        raise SpecError(f"module {prefix!r}: LSTM with proj_size (weight_hr_l0) is not supported")
    blocks = next(b for t, b in GATE_BLOCKS.items() if isinstance(module, t))
    for layer in range(module.num_layers):
        inp = trace.consume(prefix, module.input_size if layer == 0 else module.hidden_size)
        out = trace.produce(prefix, f"{prefix or 'rnn'}.l{layer}", module.hidden_size)
        trace.axes[_key(prefix, f"weight_ih_l{layer}")] = [(out, blocks), inp]
        trace.axes[_key(prefix, f"weight_hh_l{layer}")] = [(out, blocks), out]
        if module.bias:
            trace.axes[_key(prefix, f"bias_ih_l{layer}")] = [(out, blocks)]
            trace.axes[_key(prefix, f"bias_hh_l{layer}")] = [(out, blocks)]


def _layer_norm_rule(module: nn.Module, prefix: str, trace: _Trace) -> None:
    assert isinstance(module, nn.LayerNorm)
    if len(module.normalized_shape) != 1:
        raise SpecError(f"module {prefix!r}: LayerNorm over {module.normalized_shape} is not supported")
    channel = trace.consume(prefix, module.normalized_shape[0])
    for name, _ in module.named_parameters(recurse=False):
        trace.axes[_key(prefix, name)] = [channel]


def _batch_norm_rule(module: nn.Module, prefix: str, trace: _Trace) -> None:
    assert isinstance(module, nn.BatchNorm1d | nn.BatchNorm2d)
    channel = trace.consume(prefix, module.num_features)
    for name, tensor in [*module.named_parameters(recurse=False), *module.named_buffers(recurse=False)]:
        trace.axes[_key(prefix, name)] = [channel] if tensor.dim() == 1 else [None] * tensor.dim()


DEFAULT_RULES: Mapping[type[nn.Module], Rule] = {
    nn.Linear: _linear_rule,
    nn.Conv1d: _conv_rule,
    nn.Conv2d: _conv_rule,
    nn.LSTM: _rnn_rule,
    nn.GRU: _rnn_rule,
    nn.RNN: _rnn_rule,
    nn.LayerNorm: _layer_norm_rule,
    nn.BatchNorm1d: _batch_norm_rule,
    nn.BatchNorm2d: _batch_norm_rule,
}


def _own_tensors(module: nn.Module) -> list[str]:
    named = [*module.named_parameters(recurse=False), *module.named_buffers(recurse=False)]
    return [name for name, tensor in named if tensor is not None]


def _walk(
    model: nn.Module,
    rules: Mapping[type[nn.Module], Rule],
    passthrough: tuple[type[nn.Module], ...],
    fixed: set[str],
) -> _Trace:
    trace = _Trace()
    for prefix, module in model.named_modules():
        # a subclass of a known layer (class MyLinear(nn.Linear)) takes its parent's rule
        rule = next((rules[t] for t in type(module).__mro__ if t in rules), None)
        if rule is not None:
            trace.first = trace.first or module
            rule(module, prefix, trace)
            continue
        stray = [_key(prefix, n) for n in _own_tensors(module) if _key(prefix, n) not in fixed]
        if stray:
            raise SpecError(
                f"module {prefix or type(model).__name__!r} ({type(module).__name__}) holds "
                f"parameters {stray} that spec_for has no rule for: pass fixed=[...] if they are "
                "never permuted (e.g. an action log-std), or rules={Type: rule}"
            )
        is_leaf = next(module.children(), None) is None
        containers = (nn.Sequential, nn.ModuleList, nn.ModuleDict)
        if is_leaf and not isinstance(module, (*passthrough, *containers)):
            raise SpecError(
                f"module {prefix!r} ({type(module).__name__}) is not known to commute with a "
                "channel permutation: pass passthrough=(YourType,) if it acts elementwise or per "
                "channel, or rules={YourType: rule}"
            )
    return trace


def _resolve(trace: _Trace) -> PermutationSpec:
    pinned = {trace.current, *trace.outputs}  # features that leave the model: never permuted
    sizes = {n: s for n, s in trace.sizes.items() if n not in pinned}
    axes: dict[str, tuple[AxisEntry, ...]] = {}
    for key, raw in trace.axes.items():
        entries: list[AxisEntry] = []
        for item in raw:
            name, blocks = (item, 1) if not isinstance(item, tuple) else item
            entries.append(None if name is None or name in pinned else AxisPerm(name, blocks))
        axes[key] = tuple(entries)
    return PermutationSpec(sizes, axes)


def spec_for(
    model: nn.Module,
    *,
    fixed: Sequence[str] = (),
    rules: Mapping[type[nn.Module], Rule] | None = None,
    passthrough: Sequence[type[nn.Module]] = (),
    example_inputs: tuple[Any, ...] | None = None,
) -> PermutationSpec:
    """The permutation spec of ``model``, derived from its layers.

    Args:
        model: a chain of supported layers (see the module docstring), possibly nested in containers.
        fixed: full state-dict keys of parameters that are never permuted (e.g. ``"log_std"``).
        rules: extra or overriding ``{layer type: rule}`` entries.
        passthrough: extra parameter-free layer types that commute with channel permutations.
        example_inputs: the inputs on which ``model`` is compared before and after a random
            permutation (a mismatch raises :class:`SpecError`); by default a small random input
            built from the first layer, and a warning where the model does not run on it. Of a
            tuple output the first element is compared (the rest is state), of a dict every value.

    Returns:
        A spec covering every key of ``model.state_dict()``, validated against it.
    """
    all_rules = {**DEFAULT_RULES, **(rules or {})}
    fixed_set = set(fixed)
    trace = _walk(model, all_rules, (*PASSTHROUGH, *passthrough), fixed_set)
    state = model.state_dict()
    for key in fixed_set:
        if key not in state:
            raise SpecError(f"fixed key {key!r} is not in the model's state_dict")
        trace.axes[key] = [None] * state[key].dim()
    spec = _resolve(trace)
    validate_spec(spec, state)
    inputs = example_inputs if example_inputs is not None else _made_inputs(trace.first)
    if inputs is None:
        log.warning(
            "spec_for(%s): no input could be built to check the spec numerically; pass "
            "example_inputs=(...) to check it", type(model).__name__,
        )  # fmt: skip
        return spec
    try:
        check_invariance(model, spec, inputs)
    except (RuntimeError, TypeError, ValueError, IndexError, KeyError, AttributeError) as err:
        if example_inputs is not None or isinstance(err, SpecError):
            raise
        log.warning(
            "spec_for(%s): the model did not run on an input built from its first layer (%s); pass "
            "example_inputs=(...) to check the spec numerically", type(model).__name__, err,
        )  # fmt: skip
    return spec


def _made_inputs(first: nn.Module | None) -> tuple[torch.Tensor] | None:
    """A small random input for the layer that reads the model's input: ``(2, 3, in)`` for a linear
    or recurrent layer (batch first, or time first), ``(2, C, 16)`` or ``(2, C, 8, 8)`` for a
    convolution; ``None`` for another first layer."""
    generator = torch.Generator().manual_seed(0)
    if isinstance(first, nn.Linear):
        return (torch.randn(2, 3, first.in_features, generator=generator),)
    if isinstance(first, nn.RNNBase):
        shape = (2, 3, first.input_size) if first.batch_first else (3, 2, first.input_size)
        return (torch.randn(*shape, generator=generator),)
    if isinstance(first, nn.Conv1d):
        return (torch.randn(2, first.in_channels, 16, generator=generator),)
    if isinstance(first, nn.Conv2d):
        return (torch.randn(2, first.in_channels, 8, 8, generator=generator),)
    return None


def _tensors(output: Any, top: bool = True) -> list[torch.Tensor]:
    """The tensors of a model's output that a permutation must leave unchanged: all of a dict's
    values; of a tuple or list, its first element (the rest is state, such as an RNN's final hidden
    state, which lives in the permuted basis), and all of it when that first element is itself a
    tuple, list or dict (heads side by side)."""
    if isinstance(output, torch.Tensor):
        return [output]
    if isinstance(output, dict):
        return [t for item in output.values() for t in _tensors(item, top=False)]
    if isinstance(output, tuple | list) and output:
        items = output[:1] if top else output
        return [t for item in items for t in _tensors(item, top=False)]
    return []


def check_invariance(
    model: nn.Module,
    spec: PermutationSpec,
    example_inputs: tuple[Any, ...],
    *,
    seed: int = 0,
    atol: float = 1e-4,
) -> None:
    """Raise :class:`SpecError` unless a random permutation of ``model`` computes the same output."""
    from torch.func import functional_call

    state = model.state_dict()
    perms = random_perms(spec, torch.Generator().manual_seed(seed))
    permuted = apply_permutation(spec, perms, state)
    with torch.no_grad():
        before = _tensors(functional_call(model, state, example_inputs))
        after = _tensors(functional_call(model, permuted, example_inputs))
    if not before:
        raise SpecError(f"{type(model).__name__} returned no tensor to compare")
    worst = max(float((a - b).abs().max()) if a.shape == b.shape else float("inf")
                for a, b in zip(before, after, strict=True))  # fmt: skip
    if not worst <= atol + 1e-4 * max(float(a.abs().max()) for a in before):
        raise SpecError(
            f"a random permutation changed the output of {type(model).__name__} by {worst:.3g}: "
            "the model is not a chain of layers in registration order; write its spec by hand"
        )
