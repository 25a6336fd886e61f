"""Defaults that always find an alignment that exists (issue 26, item 2).

N models that are hidden-unit permutations of one plain PyTorch ``Linear -> LSTM/GRU/RNN -> Linear``
model, in any order: FLEET-MERGE with its default settings, data-free and with the data objective,
and Git Re-Basin's MergeMany return that model's function. The negative control (FedAvg) does not.

Measured before the fix (``docs/merging.md``, "Exact alignments"): from the identity start, 40 of 72
such merges missed by 2e-2 to 2e-1; with the weight-matching start and MergeMany's starts for the
leave-one-out targets, all 72 within 1.2e-7.
"""

from __future__ import annotations

import random

import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from torch import nn
from torch.func import functional_call

from fleetmerge.merge import fedavg, fleet_merge, git_rebasin
from fleetmerge.symmetry import apply_permutation, random_perms, spec_for

RNN_TYPES = {"lstm": nn.LSTM, "gru": nn.GRU, "rnn": nn.RNN}
TOLERANCE = 1e-4


class Plain(nn.Module):
    """What a user writes: a linear encoder, a recurrent core, a linear head."""

    def __init__(self, kind: str, hidden: int, layers: int) -> None:
        super().__init__()
        self.encoder = nn.Linear(6, 12)
        self.core = RNN_TYPES[kind](12, hidden, num_layers=layers, batch_first=True)
        self.head = nn.Linear(hidden, 3)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        features, _ = self.core(self.encoder(x))
        out: torch.Tensor = self.head(features)
        return out


fleets = st.fixed_dictionaries(
    {
        "kind": st.sampled_from(sorted(RNN_TYPES)),
        "layers": st.sampled_from([1, 2]),
        "n": st.sampled_from([2, 3, 5]),
        "hidden": st.sampled_from([8, 16, 32]),
        "seed": st.integers(0, 10_000),
        "order": st.randoms(use_true_random=False),
    }
)


def _fleet(case: dict):  # type: ignore[no-untyped-def]
    """The model, its N permuted copies (one of them the model itself) in a drawn order, inputs."""
    torch.manual_seed(case["seed"])
    model = Plain(case["kind"], case["hidden"], case["layers"])
    spec = spec_for(model)
    theta = model.state_dict()
    generator = torch.Generator().manual_seed(case["seed"] + 1)
    copies = [theta] + [
        apply_permutation(spec, random_perms(spec, generator), theta) for _ in range(case["n"] - 1)
    ]
    case["order"].shuffle(copies)
    inputs = torch.randn(8, 10, 6, generator=generator)
    return model, spec, copies, inputs


def _gap(model: nn.Module, params: dict, reference: dict, inputs: torch.Tensor) -> float:
    with torch.no_grad():
        return float(
            (functional_call(model, params, (inputs,)) - functional_call(model, reference, (inputs,)))
            .abs()
            .max()
        )


def _imitation_losses(model: nn.Module, copies: list, inputs: torch.Tensor) -> list:  # type: ignore[type-arg]
    """Each robot's data objective: imitate its own policy's outputs on its own sequences."""

    def loss_for(params: dict):  # type: ignore[no-untyped-def]
        with torch.no_grad():
            target = functional_call(model, params, (inputs,))
        return lambda candidate: (functional_call(model, candidate, (inputs,)) - target).square().mean()

    return [loss_for(p) for p in copies]


@settings(max_examples=14, deadline=None)
@given(fleets, st.sampled_from(["weights", "data"]))
def test_fleet_merge_defaults_recover_the_function_of_permuted_copies(case: dict, objective: str) -> None:
    # Prepare
    model, spec, copies, inputs = _fleet(case)
    losses = _imitation_losses(model, copies, inputs) if objective == "data" else None
    # Execute
    merged = fleet_merge(spec, copies, loss_fns=losses).params
    # Assert
    assert _gap(model, merged, model.state_dict(), inputs) < TOLERANCE


@settings(max_examples=20, deadline=None)
@given(fleets)
def test_git_rebasin_merge_many_recovers_the_function_of_permuted_copies(case: dict) -> None:
    model, spec, copies, inputs = _fleet(case)
    merged = git_rebasin(spec, copies).params
    assert _gap(model, merged, model.state_dict(), inputs) < TOLERANCE


def test_the_negative_control_naive_averaging_misses_it() -> None:
    """The same fleet averaged without alignment is far from the model (so the property can fail)."""
    case = {"kind": "lstm", "layers": 1, "n": 3, "hidden": 16, "seed": 0, "order": random.Random(0)}
    model, spec, copies, inputs = _fleet(case)
    assert _gap(model, fedavg(spec, copies).params, model.state_dict(), inputs) > 1e-2
