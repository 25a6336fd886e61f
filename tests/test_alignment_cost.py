"""No cost without a reason (issue 26, item 1), and the paired comparisons the results pages print.

A robot that trained from the broadcast model keeps the identity without the soft alignment when
weight matching finds the identity; the full path (``--no-align-skip``) gives the same weights on the
tests' fleet. The results page pairs methods seed by seed with 95 % intervals and reads the cost of
FLEET-MERGE against FedAvg from the run directory.
"""

from __future__ import annotations

import json
import math
from dataclasses import replace
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file

from fleetmerge.benchmarks.presets import resolve_config
from fleetmerge.benchmarks.registry import make_benchmark
from fleetmerge.eval.paired import alignment_cost, paired_difference, paired_rows
from fleetmerge.merge import AlignConfig, soft_align
from fleetmerge.runs.run import run_fleet
from fleetmerge.symmetry import apply_permutation, random_perms, spec_for
from tiny import TINY_FLEET

from zoo import make_case


def test_paired_difference_matches_the_hand_computed_interval() -> None:
    # Prepare: gains 1, 2, 3: mean 2, sample std 1, t(0.975, 2) = 4.3027, half-width 4.3027 / sqrt 3
    a, b = [1.0, 2.0, 3.0], [0.0, 0.0, 0.0]
    # Execute
    d = paired_difference(a, b)
    # Assert
    half = 4.302652729911275 / math.sqrt(3)
    assert (d.n, d.mean, d.std) == (3, 2.0, 1.0)
    assert d.low == pytest.approx(2.0 - half) and d.high == pytest.approx(2.0 + half)
    assert d.verdict == "not resolved"  # the interval [-0.484, 4.484] holds zero
    assert paired_difference([1.0, 1.1, 0.9, 1.0, 1.0], [0.0] * 5).verdict == "higher"
    assert paired_difference([0.0] * 5, [1.0, 1.1, 0.9, 1.0, 1.0]).verdict == "lower"
    single = paired_difference([0.5], [0.25])
    assert single.mean == 0.25 and math.isnan(single.low) and single.verdict == "one seed: no interval"
    with pytest.raises(ValueError, match="same seeds"):
        paired_difference([1.0], [1.0, 2.0])


def test_paired_rows_name_every_pair_a_run_has() -> None:
    summary = {
        "methods": {
            "fedavg": {"per_seed": [0.5, 0.6]},
            "fleet_merge": {"per_seed": [0.7, 0.6]},
            "joint": {"per_seed": [0.9, 0.9]},
        }
    }
    rows = paired_rows([("r", summary, {})])
    assert [row[1] for row in rows] == ["fleet_merge − fedavg"]
    assert rows[0][3] == "+0.100" and rows[0][2] == "2"


def test_a_model_at_the_anchor_skips_the_soft_alignment_and_a_permuted_one_does_not() -> None:
    c = make_case("lstm", [5, 8, 4], 1, 3)
    spec = spec_for(c.model)
    theta = c.model.state_dict()
    nudged = {k: v + 1e-3 * torch.randn_like(v) for k, v in theta.items()}  # trained a little from it
    skipped = soft_align(spec, theta, nudged)
    assert skipped.info["skipped"] == "weight matching found the identity" and skipped.info["steps"] == 0
    full = soft_align(spec, theta, nudged, config=AlignConfig(skip_matched=False))
    assert full.info["skipped"] is None and full.info["steps"] == 100
    assert all(torch.equal(skipped.perms[n], full.perms[n]) for n in full.perms)  # both the identity
    permuted = apply_permutation(spec, random_perms(spec, torch.Generator().manual_seed(0)), nudged)
    moved = soft_align(spec, theta, permuted)
    assert moved.info["skipped"] is None and moved.info["start_fraction"] > 0


def test_iterative_fleet_merge_skips_where_nothing_moves_and_equals_the_full_path(tmp_path: Path) -> None:
    """On the tiny digits fleet (shared start) every robot's matching start is the identity: the
    rounds record it, and the weights equal those of the full path and of FedAvg bit for bit."""
    base = resolve_config("digits", "smoke", {**TINY_FLEET, "methods": ("fedavg", "fleet_merge")})
    runs = {}
    for name, skip in (("skip", True), ("full", False)):
        config = replace(base, align=replace(base.align, skip_matched=skip))
        runs[name] = run_fleet(config, make_benchmark(config), tmp_path / name, cache_dir=tmp_path / "cache")
    records = [json.loads(line) for line in (tmp_path / "skip" / "metrics.jsonl").read_text().splitlines()]
    skipped = [r["align/skipped"] for r in records if r["method"] == "fleet_merge"]
    assert skipped == [1.0] * base.rounds
    full = [json.loads(line) for line in (tmp_path / "full" / "metrics.jsonl").read_text().splitlines()]
    assert [r["align/skipped"] for r in full if r["method"] == "fleet_merge"] == [0.0] * base.rounds
    last = f"state/seed_0/fleet_merge/round_{base.rounds - 1:04d}.safetensors"
    a, b = load_file(str(tmp_path / "skip" / last)), load_file(str(tmp_path / "full" / last))
    assert all(torch.equal(a[k], b[k]) for k in a)
    cost = alignment_cost(tmp_path / "skip", runs["skip"])
    assert cost is not None and cost["identical"] is True and cost["skipped"] == 1.0


def test_flower_refuses_a_fresh_round_anchor_it_would_not_honour() -> None:
    from fleetmerge.flower.settings import FlowerSettings

    config = resolve_config("digits", "smoke", {"align_on_robot": False, "round_anchor": "fresh"})
    with pytest.raises(ValueError, match="round-anchor fresh runs in-process"):
        FlowerSettings(config, 0, "fleet_merge", "out", "cache")


def test_the_opening_paragraph_sorts_each_comparison_with_fedavg_by_its_interval(tmp_path: Path) -> None:
    from fleetmerge.eval.paired import plain_words

    summary = {
        "seeds": [0, 1, 2],
        "methods": {
            "fedavg": {"per_seed": [0.5, 0.5, 0.5], "wall_s": 1.0},
            "fleet_merge": {"per_seed": [0.7, 0.71, 0.69], "wall_s": 1.0},  # +0.2 on every seed: higher
            "git_rebasin": {"per_seed": [0.5, 0.6, 0.4], "wall_s": 1.0},  # +0.0 ± 0.1: not resolved
        },
    }
    text = "\n".join(plain_words([("r", summary, {})], [alignment_cost(tmp_path, summary)]))
    assert "above zero): fleet_merge in `r` (+0.200, 95 % CI [" in text
    assert "holds zero): git_rebasin in `r` (+0.000" in text
    assert "below zero): none." in text
    assert "bit for bit in no run on this page." in text  # the run has no round checkpoints


def test_a_variant_run_is_paired_with_the_fedavg_and_the_default_of_a_same_fleet_run() -> None:
    from fleetmerge.eval.paired import FEDAVG_KEYS

    fleet = {"config": dict.fromkeys(FEDAVG_KEYS, 1)}
    other = {"config": {**fleet["config"], "rounds": 2}}  # another fleet: never paired
    base = {
        "methods": {
            "oneshot_fedavg": {"per_seed": [0.2, 0.3]},
            "oneshot_fleet_merge": {"per_seed": [0.7, 0.8]},
        }
    }
    variant = {"methods": {"oneshot_fleet_merge": {"per_seed": [0.6, 0.7]}}}
    rows = paired_rows([("base", base, fleet), ("variant", variant, fleet), ("far", variant, other)])
    labels = {(row[0], row[1]): row[3] for row in rows}
    assert labels == {
        ("`base`", "oneshot_fleet_merge − oneshot_fedavg"): "+0.500",
        ("`variant`", "oneshot_fleet_merge − oneshot_fedavg of `base`"): "+0.400",
        ("`variant`", "oneshot_fleet_merge − oneshot_fleet_merge of `base`"): "-0.100",
    }


def test_a_variant_that_returned_another_mergers_weights_is_named_with_it(tmp_path: Path) -> None:
    """Row 4's fresh anchor returned the base run's Git Re-Basin weights bit for bit on every seed:
    the page says so, across runs of one fleet, and leaves the FedAvg every run of it shares alone."""
    from safetensors.torch import save_file

    from fleetmerge.eval.paired import FEDAVG_KEYS, identical_groups, identical_weights, plain_words

    fleet = {"config": dict.fromkeys(FEDAVG_KEYS, 1)}
    g = torch.Generator().manual_seed(0)
    weights = {m: [{"w": torch.randn(3, 2, generator=g)} for _ in range(2)] for m in ("fedavg", "git", "fm")}
    layout = {"base": {"fedavg": "fedavg", "git_rebasin": "git", "fleet_merge": "fm"},
              "variant": {"fedavg": "fedavg", "fleet_merge": "git"}}  # fmt: skip
    runs = []
    for name, methods in layout.items():
        for method, source in methods.items():
            for seed in (0, 1):
                folder = tmp_path / name / "state" / f"seed_{seed}" / method
                folder.mkdir(parents=True)
                save_file(weights[source][seed], str(folder / "round_0001.safetensors"))
        runs.append((name, {"seeds": [0, 1], "methods": {key: {} for key in methods}}, fleet))
    same = identical_groups([tmp_path / "base", tmp_path / "variant"], runs)
    assert same == ["`base` git_rebasin = `variant` fleet_merge"]
    assert "- `base` git_rebasin = `variant` fleet_merge" in identical_weights(same)
    summaries = [(name, {"seeds": [0, 1], "methods": {}}, config) for name, _, config in runs]
    opening = "\n".join(plain_words(summaries, [None, None], same))
    assert (
        "One merge under several names (the same final weights on every seed): `base` git_rebasin" in opening
    )
    other = {"config": {**fleet["config"], "rounds": 2}}  # another fleet: never the same merge
    assert identical_groups([tmp_path / "base", tmp_path / "variant"], [runs[0], (*runs[1][:2], other)]) == []
    assert identical_weights([]) == []
