"""``spec_for`` never silently wrong (issue 29, item 4): the numerical check runs by default, a
residual block is refused naming the problem, 2-D pooling and ``Flatten`` commute after a global
pool, subclasses of known layers take their parent's rule, and heads side by side (robomimic's
BC-RNN-GMM mean / scale / logits) are followed."""

from __future__ import annotations

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from torch import nn

from fleetmerge.symmetry import SpecError, apply_permutation, random_perms, spec_for


class MyLinear(nn.Linear):
    """A user's subclass of a known layer."""


class Residual(nn.Module):
    def __init__(self, width: int, depth: int) -> None:
        super().__init__()
        self.inp = nn.Linear(5, width)
        self.blocks = nn.ModuleList(nn.Sequential(nn.Linear(width, width), nn.ReLU(), nn.Linear(width, width))
                                    for _ in range(depth))  # fmt: skip
        self.out = nn.Linear(width, 3)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        h = self.inp(x)
        for block in self.blocks:
            h = torch.relu(h + block(h))  # the skip: no downsample
        out: torch.Tensor = self.out(h)
        return out


class ConvNet(nn.Module):
    def __init__(self, channels: int, pool: type[nn.Module]) -> None:
        super().__init__()
        self.conv = nn.Conv2d(3, channels, 3)
        self.pool = pool(1)  # type: ignore[call-arg]
        self.flat = nn.Flatten()
        self.head = MyLinear(channels, 2)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        out: torch.Tensor = self.head(self.flat(self.pool(torch.relu(self.conv(x)))))
        return out


class GMMPolicy(nn.Module):
    """robomimic's BC-RNN-GMM layout: encoder, LSTM, three heads reading the LSTM side by side."""

    def __init__(
        self, hidden: int, layers: int, kind: type[nn.RNNBase], modes: int = 5, act: int = 4
    ) -> None:
        super().__init__()
        self.encoder = nn.Sequential(nn.Linear(9, hidden), nn.ReLU())
        self.rnn = kind(hidden, hidden, num_layers=layers, batch_first=True)
        self.mean = nn.Linear(hidden, modes * act)
        self.scale = nn.Linear(hidden, modes * act)
        self.logits = nn.Linear(hidden, modes)

    def forward(self, x: torch.Tensor) -> tuple[tuple[torch.Tensor, ...], object]:
        h, state = self.rnn(self.encoder(x))
        return (self.mean(h), self.scale(h), self.logits(h)), state


def _same_outputs(model: nn.Module, x: torch.Tensor, seed: int) -> float:
    spec = spec_for(model)
    state = apply_permutation(
        spec, random_perms(spec, torch.Generator().manual_seed(seed)), model.state_dict()
    )
    from torch.func import functional_call

    def flat(out: object) -> list[torch.Tensor]:
        first = out[0] if isinstance(out, tuple) else out
        return list(first) if isinstance(first, tuple) else [first]  # type: ignore[list-item]

    with torch.no_grad():
        a, b = flat(model(x)), flat(functional_call(model, state, (x,)))
    return max(float((u - v).abs().max()) for u, v in zip(a, b, strict=True))


@settings(max_examples=12, deadline=None)
@given(width=st.sampled_from([4, 8]), depth=st.sampled_from([1, 2]), seed=st.integers(0, 1000))
def test_a_residual_block_is_refused_without_example_inputs(width: int, depth: int, seed: int) -> None:
    torch.manual_seed(seed)
    with pytest.raises(SpecError, match="changed the output of Residual"):
        spec_for(Residual(width, depth))


@settings(max_examples=12, deadline=None)
@given(channels=st.sampled_from([4, 6]), pool=st.sampled_from([nn.AdaptiveAvgPool2d, nn.AdaptiveMaxPool2d]),
       seed=st.integers(0, 1000))  # fmt: skip
def test_a_conv_net_with_global_pooling_flatten_and_a_subclassed_head(
    channels: int, pool: type[nn.Module], seed: int
) -> None:
    torch.manual_seed(seed)
    model = ConvNet(channels, pool)
    assert dict(spec_for(model).sizes) == {"conv": channels}
    assert _same_outputs(model, torch.randn(2, 3, 9, 9), seed) < 1e-5


@settings(max_examples=12, deadline=None)
@given(hidden=st.sampled_from([6, 10]), layers=st.sampled_from([1, 2]), kind=st.sampled_from([nn.LSTM, nn.GRU]),
       seed=st.integers(0, 1000))  # fmt: skip
def test_heads_side_by_side_are_followed(hidden: int, layers: int, kind: type[nn.RNNBase], seed: int) -> None:
    torch.manual_seed(seed)
    model = GMMPolicy(hidden, layers, kind)
    spec = spec_for(model)
    assert set(spec.sizes) == {"encoder.0", *(f"rnn.l{i}" for i in range(layers))}
    for head in ("mean", "scale", "logits"):  # every head's rows leave the model unpermuted
        assert spec.axes[f"{head}.weight"][0] is None and spec.axes[f"{head}.weight"][1] is not None
    assert _same_outputs(model, torch.randn(2, 4, 9), seed) < 1e-5


def test_a_flatten_of_a_map_is_refused_naming_the_layer() -> None:
    model = nn.Sequential(nn.Conv2d(3, 4, 3), nn.ReLU(), nn.Flatten(), nn.Linear(4 * 5 * 5, 2))
    with pytest.raises(SpecError, match="no earlier layer produces 100"):
        spec_for(model)


def test_a_model_that_cannot_run_on_a_made_input_warns_instead_of_checking(caplog) -> None:  # type: ignore[no-untyped-def]
    class TakesDict(nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.a, self.b = nn.Linear(3, 4), nn.Linear(4, 2)

        def forward(self, batch: dict) -> torch.Tensor:  # type: ignore[type-arg]
            out: torch.Tensor = self.b(torch.relu(self.a(batch.get("obs"))))
            return out

    import logging

    with caplog.at_level(logging.WARNING):
        spec = spec_for(TakesDict())
    assert dict(spec.sizes) == {"a": 4} and "pass example_inputs" in caplog.text
    spec_for(TakesDict(), example_inputs=({"obs": torch.randn(2, 3)},))  # checked, and right
