"""``fleetmerge.eval.layer_gap``: each linear map's unreproduced share, one layer and propagated, and
``scripts/merge_limits.py`` (issue 28, 'What limits the missed targets') on a real digits fleet."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest
import torch

from fleetmerge.eval.layer_gap import layer_gaps
from fleetmerge.symmetry import apply_permutation, random_perms
from script_module import load_script
from small_cores import probe_of, small_core


@pytest.mark.parametrize("kind", ["lstm", "gru"])
def test_a_policy_against_itself_leaves_nothing_and_each_map_is_measured_in_order(kind: str) -> None:
    core = small_core(kind, 2, False, 0)
    theta = core.state_dict()
    gaps = layer_gaps(theta, theta, probe_of(core, 1))
    assert list(gaps) == [
        "encoder.0.weight", "rnn.weight_ih_l0", "rnn.weight_hh_l0", "rnn.weight_ih_l1", "rnn.weight_hh_l1",
        "head.0.weight", "head.2.weight",
    ]  # fmt: skip
    assert all(g.one_layer < 1e-12 and g.propagated < 1e-12 for g in gaps.values())


def _moved(theta: dict[str, torch.Tensor], key: str, scale: float = 0.5) -> dict[str, torch.Tensor]:
    out = {k: v.clone() for k, v in theta.items()}
    out[key] = out[key] + scale * torch.randn(out[key].shape, generator=torch.Generator().manual_seed(3))
    return out


def test_a_moved_head_shows_only_at_the_head_and_a_moved_encoder_is_handed_on() -> None:
    core = small_core("lstm", 1, False, 0)
    theta, probe = core.state_dict(), probe_of(core, 1)
    head = layer_gaps(theta, _moved(theta, "head.2.weight"), probe)
    assert all(g.one_layer < 1e-12 and g.propagated < 1e-12 for k, g in head.items() if k != "head.2.weight")
    assert head["head.2.weight"].one_layer > 0.01
    assert head["head.2.weight"].propagated == pytest.approx(head["head.2.weight"].one_layer)

    encoder = layer_gaps(theta, _moved(theta, "encoder.0.weight"), probe)
    assert encoder["encoder.0.weight"].one_layer > 0.01  # the observation is every policy's input
    assert encoder["encoder.0.weight"].propagated == pytest.approx(encoder["encoder.0.weight"].one_layer)
    for key in ("rnn.weight_ih_l0", "rnn.weight_hh_l0", "head.2.weight"):
        assert encoder[key].one_layer < 1e-12  # the later maps themselves are the robot's own
        assert encoder[key].propagated > 1e-4  # but they are fed what the moved encoder hands on


def test_units_in_another_order_are_a_gap_until_the_policy_is_aligned() -> None:
    core = small_core("gru", 1, False, 0)
    spec, theta, probe = core.permutation_spec(), core.state_dict(), probe_of(core, 1)
    permuted = apply_permutation(spec, random_perms(spec, torch.Generator().manual_seed(5)), theta)
    unaligned = layer_gaps(theta, permuted, probe)
    assert unaligned["rnn.weight_hh_l0"].one_layer > 0.1
    assert unaligned["head.2.weight"].propagated < 1e-10  # the same function: the actions agree
    assert all(g.one_layer < 1e-12 for g in layer_gaps(permuted, permuted, probe).values())


def test_two_architectures_are_refused() -> None:
    one, two = small_core("lstm", 1, False, 0), small_core("lstm", 2, False, 0)
    probes = [probe_of(one, 1), probe_of(two, 1)]

    def probe(params: dict[str, torch.Tensor]) -> Any:
        return probes[0 if len(params) == len(one.state_dict()) else 1](params)

    with pytest.raises(ValueError, match="not the same architecture"):
        layer_gaps(one.state_dict(), two.state_dict(), probe)


@pytest.fixture(scope="module")
def limits() -> Any:
    return load_script("scripts/merge_limits.py", "merge_limits_script")


def test_merge_limits_measures_a_digits_fleet_and_reads_it_by_the_plans_rule(
    limits: Any, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    monkeypatch.setenv("FLEETMERGE_CACHE", str(tmp_path / "cache"))
    args = ["run", "--name", "tiny", "--benchmark", "digits", "--preset", "smoke", "--seeds", "0",
            "--rounds", "1", "--local-steps", "30", "--methods",
            "local,oneshot_fedavg,oneshot_regmean", "--root", str(tmp_path / "limits")]  # fmt: skip
    assert limits.main(args) == 0
    assert "seed 0: action error share fedavg" in capsys.readouterr().out
    # the local policies are stored as a run directory's state, so a run can start from them
    assert (tmp_path / "limits" / "tiny" / "state" / "seed_0" / "local" / "robot_0.safetensors").exists()
    assert limits.main(args) == 0  # a second run measures nothing again
    assert "1 seeds done, 0 to measure" in capsys.readouterr().out
    out = tmp_path / "page.md"
    assert limits.main(["page", "--root", str(tmp_path / "limits"), "--out", str(out)]) == 0
    page = out.read_text()
    for merge in ("fedavg", "regmean", "aligned_average"):
        assert f"- {merge}: action error" in page
    assert "| `encoder.0.weight` |" in page and "limited by **" in page
    with pytest.raises(SystemExit, match="no one-shot merge"):
        limits.main([*args[:-4], "--methods", "local,fedavg", "--root", str(tmp_path / "other")])


def test_the_plans_rule_reads_compounding_and_interference(limits: Any) -> None:
    maps = {"a": {"one_layer": [0.1, 0.1], "propagated": [0.1, 0.1]},
            "head": {"one_layer": [0.05, 0.05], "propagated": [0.3, 0.3]}}  # fmt: skip
    assert limits.reading(maps)[0] == "compounding"
    maps["head"]["propagated"] = [0.15, 0.2]
    assert limits.reading(maps) == ("interference within a layer", pytest.approx(0.175), pytest.approx(0.1))
