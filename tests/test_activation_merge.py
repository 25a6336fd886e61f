"""Activation matching and RegMean on recurrent cores (issue 28, items 1, 2 and 5).

Properties: the trace reproduces the core's forward; permuted copies of one core (LSTM or GRU, 1 or
2 layers, MLP or PointNet encoder) merge back to it by both mergers, in any order; the merge is
function-preserving where it should be; RegMean of one model's copies is that model; RegMean with
plain least squares recovers a linear map that every robot saw only part of.
"""

from __future__ import annotations

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from fleetmerge.merge import MERGERS, MergeInputError, fedavg
from fleetmerge.merge.activations import (
    Trace,
    activation_match,
    align_to_anchor,
    check_grams,
    gram,
    least_squares_merge,
    match_units,
    regmean,
)
from fleetmerge.merge.average import weighted_average
from fleetmerge.merge.result import normalise_weights
from fleetmerge.symmetry import apply_permutation, random_perms
from fleetmerge.symmetry.spec import PermutationSpec
from small_cores import CORE_CASES, TOLERANCE, output_gap, permuted_copies, probe_of, small_core

cases = st.fixed_dictionaries(CORE_CASES)


@settings(max_examples=30, deadline=None)
@given(case=cases)
def test_permuted_copies_of_one_core_merge_back_to_it(case: dict) -> None:  # type: ignore[type-arg]
    core, spec, theta, copies, probes = permuted_copies(case)
    for merger in (activation_match, regmean):
        result = merger(spec, copies, probes=probes)
        assert output_gap(core, result.params, theta) < TOLERANCE, merger.__name__


@settings(max_examples=12, deadline=None)
@given(case=cases)
def test_the_robots_halves_and_the_servers_solve_are_the_merger_around_the_anchor(case: dict) -> None:  # type: ignore[type-arg]
    """A fleet's round of activation matching or RegMean runs on the robots (each aligns its update
    to the broadcast on its own windows and computes its Gram matrices) and then on the server (the
    average, or the solve). Bit for bit, that is the merger run on the robots' probes around the
    anchor, for unrelated models as for permuted copies."""
    anchor = small_core(case["kind"], case["layers"], case["pointnet"], case["seed"]).state_dict()
    core = small_core(case["kind"], case["layers"], case["pointnet"], case["seed"] + 1)
    spec = core.permutation_spec()
    models = [
        small_core(case["kind"], case["layers"], case["pointnet"], case["seed"] + 2 + i).state_dict()
        for i in range(case["n"])
    ]
    probes = [probe_of(core, case["seed"] + i) for i in range(case["n"])]
    weights = [float(i + 1) for i in range(case["n"])]
    halves = [align_to_anchor(spec, m, anchor, p, grams=True) for m, p in zip(models, probes, strict=True)]
    assert all(check_grams(anchor, h.grams) is None and h.grams for h in halves)
    aligned, w = [h.params for h in halves], normalise_weights(weights, len(models))
    merged, solved = least_squares_merge(spec, aligned, [h.grams for h in halves], w)
    direct = regmean(spec, models, weights, probes=probes, anchor=anchor)
    assert solved == direct.info["least_squares"]
    assert all(torch.equal(merged[k], direct.params[k]) for k in direct.params)
    averaged = weighted_average(aligned, w)
    matched = activation_match(spec, models, weights, probes=probes, anchor=anchor)
    assert all(torch.equal(averaged[k], matched.params[k]) for k in matched.params)


def test_gram_matrices_a_least_squares_merge_cannot_use_are_named() -> None:
    core = small_core("lstm", 1, False, 0)
    anchor = core.state_dict()
    good = align_to_anchor(core.permutation_spec(), anchor, anchor, probe_of(core, 0), grams=True).grams
    key = "rnn.weight_hh_l0"
    side = anchor[key].shape[1] + 1
    for spoiled, words in (
        ({"rnn.bias_hh_l0": torch.eye(3, dtype=torch.float64)}, "no 2-D weight"),
        ({key: torch.eye(side, dtype=torch.float16)}, "expected float64"),
        ({key: torch.eye(side + 1, dtype=torch.float64)}, "expected float64"),
        ({key: torch.full((side, side), float("nan"), dtype=torch.float64)}, "NaN or inf"),
        ({key: torch.triu(torch.ones(side, side, dtype=torch.float64))}, "not symmetric"),
    ):
        wrong = check_grams(anchor, {**good, **spoiled})
        assert wrong is not None and words in wrong, (wrong, words)


def test_the_negative_control_plain_averaging_misses_the_same_copies() -> None:
    core = small_core("lstm", 2, False, 0)
    spec, theta = core.permutation_spec(), core.state_dict()
    generator = torch.Generator().manual_seed(1)
    copies = [theta] + [apply_permutation(spec, random_perms(spec, generator), theta) for _ in range(2)]
    assert output_gap(core, fedavg(spec, copies).params, theta) > 100 * TOLERANCE
    probes = [probe_of(core, i) for i in range(3)]
    assert output_gap(core, regmean(spec, copies, probes=probes).params, theta) < TOLERANCE


def test_the_trace_sees_every_permutation_and_every_map() -> None:
    for kind in ("lstm", "gru"):
        core = small_core(kind, 2, False, 0)
        trace = probe_of(core, 0)(core.state_dict())
        assert set(trace.units) == set(core.permutation_spec().sizes)
        assert len(trace.units["rnn.l0"]) == (2 if kind == "lstm" else 1)
        two_d = {k for k, v in core.state_dict().items() if v.dim() == 2}
        assert set(trace.inputs) == two_d
        assert all(len(x) == 16 * 6 - 4 * 2 for x in trace.inputs.values() if x.shape[-1] != 3)


def test_an_aligned_model_is_its_own_function_and_the_reference_keeps_its_order() -> None:
    core = small_core("lstm", 1, False, 3)
    spec = core.permutation_spec()
    other = small_core("lstm", 1, False, 4).state_dict()
    probes = [probe_of(core, 0), probe_of(core, 1)]
    result = activation_match(spec, [core.state_dict(), other], [3.0, 1.0], probes=probes)
    assert result.info["reference"] == 0
    assert all(torch.equal(p, torch.arange(len(p))) for p in result.perms[0].values())
    moved = apply_permutation(spec, result.perms[1], other)
    assert output_gap(core, moved, other) < 1e-5  # a permutation never changes what a model computes


def test_match_units_recovers_a_shuffle_of_noisy_signals() -> None:
    generator = torch.Generator().manual_seed(0)
    a = torch.randn(500, 9, generator=generator)
    shuffle = torch.randperm(9, generator=generator)
    b = a[:, shuffle] + 0.1 * torch.randn(500, 9, generator=generator)
    perm, score = match_units([a], [b])
    assert torch.equal(shuffle[perm], torch.arange(9)) and score > 0.99


def test_a_margin_keeps_the_order_where_matching_gains_less_and_matches_where_it_gains_more() -> None:
    generator = torch.Generator().manual_seed(0)
    a = torch.randn(500, 9, generator=generator)
    near = a.clone()
    near[:, [0, 1]] = 0.4 * a[:, [0, 1]] + 0.6 * a[:, [1, 0]]  # two units mostly swapped: a small gain
    swapped, gain = match_units([a], [near])
    kept, identity = match_units([a], [near], margin=gain - identity_of(a, near) + 1e-6)
    assert not torch.equal(swapped, torch.arange(9)) and torch.equal(kept, torch.arange(9))
    assert identity == pytest.approx(identity_of(a, near))
    shuffle = torch.randperm(9, generator=generator)  # a real shuffle gains far more than 0.3
    perm, _ = match_units([a], [a[:, shuffle]], margin=0.3)
    assert torch.equal(shuffle[perm], torch.arange(9))
    assert match_units([a], [near], margin=0.0)[0].tolist() == swapped.tolist()  # 0: the matching


def identity_of(a: torch.Tensor, b: torch.Tensor) -> float:
    """The mean correlation of each unit of ``a`` with the same unit of ``b``."""
    a, b = a - a.mean(0), b - b.mean(0)
    return float(((a * b).sum(0) / (a.norm(dim=0) * b.norm(dim=0))).mean())


def test_a_margin_keeps_a_robot_s_update_in_place_when_the_anchor_is_untrained() -> None:
    """The case the margin is for: an update trained a little from a random broadcast. Matching
    moves some of its units; a margin of 1 (more than any gain) keeps every one, so the aligned
    update is the update itself."""
    core = small_core("lstm", 1, False, 0)
    spec, anchor = core.permutation_spec(), core.state_dict()
    update = {k: v + 0.3 * torch.randn_like(v) for k, v in anchor.items()}
    probe = probe_of(core, 0)
    kept = align_to_anchor(spec, update, anchor, probe, margin=1.0)
    assert all(torch.equal(kept.params[k], update[k]) for k in update)
    assert all(torch.equal(p, torch.arange(len(p))) for p in kept.perms.values())


def test_regmean_with_plain_least_squares_recovers_a_map_each_robot_saw_in_part() -> None:
    """Two robots fit y = W x on inputs that span different halves of x: each fit is wrong off its
    half, their mean is wrong everywhere, the least-squares merge of the two on their Grams is W."""
    torch.manual_seed(0)
    true = torch.randn(3, 4)
    x0 = torch.cat([torch.randn(200, 2), torch.zeros(200, 2)], 1)
    x1 = torch.cat([torch.zeros(200, 2), torch.randn(200, 2)], 1)
    left, right = (
        torch.cat([true[:, :2], torch.zeros(3, 2)], 1),
        torch.cat([torch.zeros(3, 2), true[:, 2:]], 1),
    )
    fits = [{"w.weight": left}, {"w.weight": right}]  # the minimum-norm fit of each robot's data
    assert torch.allclose(x0 @ left.T, x0 @ true.T) and torch.allclose(x1 @ right.T, x1 @ true.T)
    spec = PermutationSpec({}, {"w.weight": (None, None)})
    probes = [lambda p, x=x: Trace(units={}, inputs={"w.weight": x}) for x in (x0, x1)]
    merged = regmean(spec, fits, probes=probes, align=False, alpha=1.0, ridge=1e-9).params["w.weight"]
    mean = fedavg(spec, fits).params["w.weight"]
    assert torch.allclose(merged, true, atol=1e-4)
    assert not torch.allclose(mean, true, atol=1e-1)


def test_gram_appends_the_constant_input() -> None:
    g = gram(torch.tensor([[1.0, 2.0], [3.0, 4.0]]))
    assert g.shape == (3, 3) and float(g[2, 2]) == 1.0 and float(g[0, 2]) == 2.0


def test_activation_mergers_are_registered_and_refuse_missing_probes() -> None:
    core = small_core("gru", 1, False, 0)
    spec, theta = core.permutation_spec(), core.state_dict()
    assert MERGERS["activation_match"] is activation_match and MERGERS["regmean"] is regmean
    with pytest.raises(MergeInputError, match="one probe per model"):
        activation_match(spec, [theta, theta])
    with pytest.raises(MergeInputError, match="no activations"):
        activation_match(spec, [theta, theta], probes=[lambda p: Trace({}), lambda p: Trace({})])


def test_a_fleet_merges_its_local_policies_by_the_probe_mergers(tmp_path) -> None:  # type: ignore[no-untyped-def]
    """The real path: digits robots train apart, each probes its own windows, and the one-shot
    merges are scored; RegMean's bytes count the Gram matrices on top of activation matching's."""
    from fleetmerge.benchmarks.presets import resolve_config
    from fleetmerge.benchmarks.registry import make_benchmark
    from fleetmerge.runs.run import run_fleet
    from tiny import TINY_FLEET

    methods = ("local", "oneshot_fedavg", "oneshot_activation_match", "oneshot_regmean")
    config = resolve_config("digits", "smoke", {**TINY_FLEET, "methods": methods})
    summary = run_fleet(config, make_benchmark(config), tmp_path / "run", cache_dir=tmp_path / "cache")
    got = summary["methods"]
    assert set(got) == set(methods)
    assert got["oneshot_regmean"]["comm_bytes"] > got["oneshot_activation_match"]["comm_bytes"]
    assert got["oneshot_activation_match"]["comm_bytes"] > got["oneshot_fedavg"]["comm_bytes"]
    assert all(0.0 <= got[m]["score_mean"] <= 1.0 for m in methods)


def test_rounds_of_fedavg_after_a_one_shot_merge_start_from_it_and_count_its_bytes(tmp_path) -> None:  # type: ignore[no-untyped-def]
    """Issue 28, item 4: ``--rounds-after-merge R`` runs R rounds of FedAvg from each one-shot merge;
    the method's bytes are the merge's plus the rounds', and the progress bar's total holds."""
    from fleetmerge.benchmarks.presets import resolve_config
    from fleetmerge.benchmarks.registry import make_benchmark
    from fleetmerge.cli.progress import expected_steps
    from fleetmerge.fleet.seed import Note
    from fleetmerge.fleet.store import RunStore
    from fleetmerge.runs.run import run_fleet
    from tiny import TINY_FLEET

    methods = ("local", "oneshot_fedavg", "oneshot_regmean")
    config = resolve_config("digits", "smoke", {**TINY_FLEET, "methods": methods, "rounds_after_merge": 2})
    labels: list[str] = []
    summary = run_fleet(config, make_benchmark(config), tmp_path / "run", cache_dir=tmp_path / "c",
                        progress=labels.append)  # fmt: skip
    got = summary["methods"]
    assert set(got) == {*methods, "oneshot_fedavg+fedavg2", "oneshot_regmean+fedavg2"}
    size = sum(v.numel() * 4 for v in RunStore(tmp_path / "run").params("seed_0/local/robot_0").values())
    per_round = 2 * config.robots * size  # every robot down and up
    for merger in ("oneshot_fedavg", "oneshot_regmean"):
        assert got[f"{merger}+fedavg2"]["comm_bytes"] == got[merger]["comm_bytes"] + 2 * per_round
    assert len([x for x in labels if not isinstance(x, Note)]) == expected_steps(config)
    store = RunStore(tmp_path / "run")
    assert store.record("seed_0/oneshot_regmean+fedavg2/round_0001") is not None


def test_the_probe_mergers_merge_a_fleets_rounds(tmp_path) -> None:  # type: ignore[no-untyped-def]
    """Issue 28: activation matching, RegMean and the zip as iterative methods from an independent
    start: round 0 is each merger's merge of policies trained apart, the next rounds merge updates
    from the broadcast on the robots' probes. In those rounds the robots hold the broadcast they are
    matched to, so activation matching moves no more than FedAvg; RegMean adds its Gram matrices, the
    zip its steps."""
    import json

    from fleetmerge.benchmarks.presets import resolve_config
    from fleetmerge.benchmarks.registry import make_benchmark
    from fleetmerge.runs.run import run_fleet
    from tiny import TINY_FLEET

    methods = ("fedavg", "activation_match", "regmean", "zip_merge")
    config = resolve_config("digits", "smoke", {**TINY_FLEET, "methods": methods, "start": "independent"})
    out = tmp_path / "run"
    summary = run_fleet(config, make_benchmark(config), out, cache_dir=tmp_path / "cache")
    got = summary["methods"]
    assert set(got) == set(methods)
    rows = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
    later = [r for r in rows if r["round"] > 0 and r["seed"] == config.seeds[0]]
    assert later
    up = {m: sum(r["comm/bytes_up"] for r in later if r["method"] == m) for m in methods}
    assert up["activation_match"] == up["fedavg"]
    # RegMean's robots send one float64 Gram matrix of each 2-D weight's inputs a round, as counted
    from fleetmerge.fleet.probes import gram_bytes
    from fleetmerge.policies import RecurrentCore

    weights = RecurrentCore(make_benchmark(config).policy_config()).state_dict().values()
    rounds = len({r["round"] for r in later})
    assert up["regmean"] - up["fedavg"] == rounds * gram_bytes(weights, config.robots)
    assert up["zip_merge"] > up["fedavg"]
    assert all(0.0 <= got[m]["score_mean"] <= 1.0 for m in methods)


def test_probe_mergers_are_refused_where_no_probe_can_run() -> None:
    from fleetmerge.fleet.config import FleetConfig

    with pytest.raises(ValueError, match="read the robots' demonstration windows"):
        FleetConfig(benchmark="cartpole", methods=("regmean",))
    with pytest.raises(ValueError, match="a zip is no permutation"):
        FleetConfig(methods=("zip_merge",), aggregate="median")
    with pytest.raises(ValueError, match="unknown methods"):
        FleetConfig(methods=("fleet_merge_regmean",))  # one-shot only
