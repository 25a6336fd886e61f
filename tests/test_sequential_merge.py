"""Sequential RegMean (``fleetmerge.merge.sequential``, issue 28): RegMean, then every map solved
again on the merged policy's own inputs.

Properties: permuted copies of one core (LSTM or GRU, 1 or 2 layers, MLP or PointNet encoder) merge
back to it in any order; a map whose inputs the merged policy changes is fitted to those inputs,
which RegMean's solve on the robots' own inputs is not; its round trips are counted; and the real
path, a digits fleet's one-shot merge, is scored and pays for its steps in bytes.
"""

from __future__ import annotations

import random
from pathlib import Path

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from fleetmerge.merge import MERGERS, MergeInputError, regmean_sequential
from fleetmerge.merge.activations import Trace, regmean
from fleetmerge.merge.sequential import map_moments, solve_map
from fleetmerge.symmetry.spec import PermutationSpec
from small_cores import CORE_CASES, TOLERANCE, output_gap, permuted_copies, small_core

cases = st.fixed_dictionaries(CORE_CASES)


@settings(max_examples=25, deadline=None)
@given(case=cases)
def test_permuted_copies_of_one_core_merge_back_to_it(case: dict) -> None:  # type: ignore[type-arg]
    core, spec, theta, copies, probes = permuted_copies(case)
    result = regmean_sequential(spec, copies, probes=probes)
    assert output_gap(core, result.params, theta) < TOLERANCE
    assert result.info["sequential_maps"] == [k for k in probes[0](theta).inputs if k in spec.axes]


def _chain() -> tuple[PermutationSpec, list[dict[str, torch.Tensor]], list[torch.Tensor]]:
    """Two robots that compute one linear function ``T`` through different features: a map ``a_r``,
    then ``b_r = T a_r⁻¹``. No single ``a`` serves both, so RegMean's chain is off; on the merged
    ``a``'s outputs a ``b`` that gives ``T`` exists, and the sequential step finds it."""
    torch.manual_seed(0)
    spec = PermutationSpec({}, {"a.weight": (None, None), "b.weight": (None, None)})
    target = torch.randn(2, 3, dtype=torch.float64)
    a = [torch.randn(3, 3, dtype=torch.float64) + 2 * torch.eye(3, dtype=torch.float64) for _ in range(2)]
    models = [{"a.weight": ar, "b.weight": target @ torch.linalg.inv(ar)} for ar in a]
    xs = [torch.randn(300, 3, dtype=torch.float64) for _ in range(2)]
    return spec, models, xs


def _linear_probe(x: torch.Tensor):  # type: ignore[no-untyped-def]
    def probe(params: dict[str, torch.Tensor]) -> Trace:
        return Trace(units={}, inputs={"a.weight": x, "b.weight": x @ params["a.weight"].T})

    return probe


def test_a_later_map_is_fitted_to_what_the_merged_earlier_map_gives_it() -> None:
    """RegMean fits ``b`` on each robot's own ``a`` outputs; the sequential step fits it on the merged
    ``a``'s, and so recovers the function both robots compute."""
    spec, models, xs = _chain()
    probes = [_linear_probe(x) for x in xs]
    plain = regmean(spec, models, probes=probes, alpha=1.0, ridge=1e-9).params
    seq = regmean_sequential(spec, models, probes=probes, alpha=1.0, ridge=1e-9)

    def action_error(params: dict[str, torch.Tensor]) -> float:
        return sum(
            float(
                ((x @ p["a.weight"].T @ p["b.weight"].T - x @ m["a.weight"].T @ m["b.weight"].T) ** 2).sum()
            )
            for x, m, p in ((x, m, params) for x, m in zip(xs, models, strict=True))
        )

    assert action_error(plain) > 1.0  # no single first map serves both robots
    assert action_error(seq.params) < 1e-6 * action_error(plain)
    assert seq.info["sequential_maps"] == ["a.weight", "b.weight"]


def test_moments_and_solve_of_one_map_are_least_squares_with_a_bias() -> None:
    torch.manual_seed(1)
    w, b = torch.randn(2, 3), torch.randn(2)
    own = {"m.weight": w, "m.bias": b}
    x = torch.randn(500, 3)
    moments = map_moments("m.weight", own, x, x)  # the same inputs: the own map is the exact fit
    g, c = moments
    assert g.shape == (4, 4) and c.shape == (4, 2) and g.dtype == torch.float64
    start = {"m.weight": torch.zeros(2, 3), "m.bias": torch.zeros(2)}
    solved = solve_map("m.weight", start, [moments], [1.0], ridge=1e-9)
    assert torch.allclose(solved["m.weight"], w, atol=1e-5) and torch.allclose(solved["m.bias"], b, atol=1e-5)
    # a large ridge keeps the map where it was
    kept = solve_map("m.weight", start, [moments], [1.0], ridge=1e6)
    assert float(kept["m.weight"].abs().max()) < 1e-3
    # a map no robot's windows reach keeps its weights
    empty = (torch.zeros(4, 4, dtype=torch.float64), torch.zeros(4, 2, dtype=torch.float64))
    assert solve_map("m.weight", start, [empty], [1.0], ridge=1e-4) == {}


def test_its_steps_are_counted_in_bytes_and_bad_settings_are_refused() -> None:
    core = small_core("lstm", 1, False, 0)
    spec, theta = core.permutation_spec(), core.state_dict()
    _, _, _, copies, probes = permuted_copies(
        {"kind": "lstm", "layers": 1, "pointnet": False, "n": 2, "seed": 0, "order": random.Random(0)}
    )
    one = regmean_sequential(spec, copies, probes=probes)
    two = regmean_sequential(spec, copies, probes=probes, passes=2)
    policy = sum(v.numel() * v.element_size() for v in theta.values())
    maps = len(one.info["sequential_maps"])
    assert one.info["moved_bytes"] > 2 * maps * policy  # the policy down to both robots, each map
    assert two.info["moved_bytes"] == 2 * one.info["moved_bytes"]
    assert MERGERS["regmean_sequential"] is regmean_sequential
    with pytest.raises(MergeInputError, match="one probe per model"):
        regmean_sequential(spec, copies)
    with pytest.raises(ValueError, match="passes >= 1"):
        regmean_sequential(spec, copies, probes=probes, passes=0)


def test_a_fleet_merges_its_local_policies_sequentially_and_it_is_one_shot_only(tmp_path: Path) -> None:
    from fleetmerge.benchmarks.presets import resolve_config
    from fleetmerge.benchmarks.registry import make_benchmark
    from fleetmerge.fleet.config import FleetConfig
    from fleetmerge.runs.run import run_fleet
    from tiny import TINY_FLEET

    methods = ("local", "oneshot_regmean", "oneshot_regmean_sequential")
    config = resolve_config("digits", "smoke", {**TINY_FLEET, "methods": methods})
    summary = run_fleet(config, make_benchmark(config), tmp_path / "run", cache_dir=tmp_path / "cache")
    got = summary["methods"]
    assert 0.0 <= got["oneshot_regmean_sequential"]["score_mean"] <= 1.0
    assert got["oneshot_regmean_sequential"]["comm_bytes"] > got["oneshot_regmean"]["comm_bytes"]
    with pytest.raises(ValueError, match="unknown methods"):
        FleetConfig(methods=("regmean_sequential",))
