"""The partial zip (issue 28, item 3): ZipIt!-style merging within the robots' width.

Properties: permuted copies of one core (LSTM or GRU, 1 or 2 layers, MLP or PointNet encoder,
N in {2, 3, 5}, any order, every option) zip back to it; a unit that one model has twice and the
other lacks shares one slot with its partner, and the unit only the other model has keeps a slot of
its own with its weights, where activation matching averages it away; bad input is refused; and in
a fleet the zip's step-by-step bytes are counted.
"""

from __future__ import annotations

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from fleetmerge.merge import MERGERS, MergeInputError, activation_match, zip_merge
from fleetmerge.merge.activations import Trace
from fleetmerge.symmetry import apply_permutation, random_perms
from small_cores import CORE_CASES, TOLERANCE, output_gap, permuted_copies, probe_of, small_core

cases = st.fixed_dictionaries(
    {
        **CORE_CASES,
        "data": st.sampled_from(["own", "all"]),
        "within": st.booleans(),
        "renormalise": st.booleans(),
    }
)


@settings(max_examples=25, deadline=None)
@given(case=cases)
def test_permuted_copies_of_one_core_zip_back_to_it(case: dict) -> None:  # type: ignore[type-arg]
    core, spec, theta, copies, probes = permuted_copies(case)
    options = {k: case[k] for k in ("data", "within", "renormalise")}
    result = zip_merge(spec, copies, probes=probes, **options)
    assert output_gap(core, result.params, theta) < TOLERANCE
    for step in result.info["steps"]:  # every slot matched: nothing kept apart, nothing joined within
        assert all(kinds["merge_only"] == kinds["model_only"] == 0 for kinds in step["slots"].values())


def _duplicate_unit(core_params: dict[str, torch.Tensor], spec, name: str) -> dict[str, torch.Tensor]:  # type: ignore[no-untyped-def]
    """The model with unit 1 of permutation ``name`` replaced by a copy of unit 0 (same inputs),
    the two sharing unit 0's outgoing weights half and half."""
    out = {k: v.clone() for k, v in core_params.items()}
    for key, entries in spec.axes.items():
        for axis, entry in enumerate(entries):
            if entry is None or entry.name != name:
                continue
            size = spec.sizes[name]
            view = out[key].movedim(axis, 0)
            for b in range(entry.blocks):
                zero, one = b * size, b * size + 1
                if axis == 0:
                    view[one] = view[zero]
                else:
                    view[zero] = view[zero] / 2
                    view[one] = view[zero]
    return out


def test_a_unit_one_model_lacks_keeps_its_own_slot_where_activation_matching_averages_it_away() -> None:
    core = small_core("lstm", 1, False, 7)
    spec, base = core.permutation_spec(), core.state_dict()
    doubled = _duplicate_unit(base, spec, "encoder.0")  # has base's unit 0 twice, lacks unit 1
    shuffled = apply_permutation(spec, random_perms(spec, torch.Generator().manual_seed(3)), base)
    probes = [probe_of(core, 11), probe_of(core, 12)]
    zipped = zip_merge(spec, [doubled, shuffled], probes=probes, within=True)
    assert zipped.info["steps"][0]["slots"]["encoder.0"] == {"matched": 5, "merge_only": 0, "model_only": 1}
    # the encoder's first layer is base's: unit 0 from both models, unit 1 from the model that has it
    torch.testing.assert_close(zipped.params["encoder.0.weight"], base["encoder.0.weight"])
    torch.testing.assert_close(zipped.params["encoder.0.bias"], base["encoder.0.bias"])
    matched = activation_match(spec, [doubled, shuffled], probes=probes).params["encoder.0.weight"]
    assert (matched - base["encoder.0.weight"]).abs().max() > 1e-2


def test_zip_merge_is_registered_and_refuses_bad_input() -> None:
    assert MERGERS["zip_merge"] is zip_merge
    core = small_core("gru", 1, False, 0)
    spec, theta = core.permutation_spec(), core.state_dict()
    with pytest.raises(MergeInputError, match="one probe per model"):
        zip_merge(spec, [theta, theta])
    with pytest.raises(MergeInputError, match="no activations"):
        zip_merge(spec, [theta, theta], probes=[lambda p: Trace({}), lambda p: Trace({})])
    with pytest.raises(ValueError, match="data must be one of"):
        zip_merge(spec, [theta, theta], probes=[probe_of(core, 0)] * 2, data="pooled")  # type: ignore[arg-type]


def test_a_fleet_zips_its_local_policies_and_counts_the_steps_bytes(tmp_path) -> None:  # type: ignore[no-untyped-def]
    """The real path: digits robots train apart, the zip reads every robot's windows through its
    probe at every step, and its bytes (the merge and the model down, the moments up) are counted
    on top of one upload and one download per robot."""
    from fleetmerge.benchmarks.presets import resolve_config
    from fleetmerge.benchmarks.registry import make_benchmark
    from fleetmerge.runs.run import run_fleet
    from tiny import TINY_FLEET

    methods = ("local", "oneshot_fedavg", "oneshot_zip_merge")
    config = resolve_config("digits", "smoke", {**TINY_FLEET, "methods": methods})
    summary = run_fleet(config, make_benchmark(config), tmp_path / "run", cache_dir=tmp_path / "cache")
    got = summary["methods"]
    assert set(got) == set(methods)
    robots, size = config.robots, summary["param_bytes"]
    steps = robots - 1
    models_down = (
        steps * (2 * robots - 1) * size
    )  # data "all": the merge to every robot, the model to the others
    assert got["oneshot_zip_merge"]["comm_bytes"] > got["oneshot_fedavg"]["comm_bytes"] + models_down
    assert 0.0 <= got["oneshot_zip_merge"]["score_mean"] <= 1.0
