"""Merging saved policies (issue 29, item 1): a run's policies on disk, ``fleetmerge merge``, and the
exact re-expression of a policy in another normalisation."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from fleetmerge.cli.main import main
from fleetmerge.policies import (
    Normalizer,
    PolicyConfig,
    RecurrentCore,
    RecurrentPolicy,
    load_policy,
    save_policy,
)
from fleetmerge.policies.merging import PolicyMergeError, merge_policies, renormalised
from fleetmerge.symmetry import apply_permutation, random_perms


def _policy(seed: int = 0, **kw: object) -> RecurrentPolicy:
    torch.manual_seed(seed)
    core = RecurrentCore(PolicyConfig(5, 3, **kw))  # type: ignore[arg-type]
    obs = Normalizer(torch.randn(5), torch.rand(5) + 0.5, 10 + seed)
    act = Normalizer(torch.randn(3), torch.rand(3) + 0.5, 10 + seed)
    return RecurrentPolicy(core, obs, act)


def _acts(policy: RecurrentPolicy, obs: torch.Tensor) -> torch.Tensor:
    state = policy.initial_state(obs.shape[0])
    out = []
    for t in range(obs.shape[1]):
        action, state = policy.act(obs[:, t], state)
        out.append(action)
    return torch.stack(out, 1)


OBS = torch.randn(4, 6, 5, generator=torch.Generator().manual_seed(7)) * 3


@pytest.mark.parametrize(
    "kw", [{}, {"core": "gru", "layers": 2, "head": (8,)}, {"encoder": ()}, {"gaussian": True}]
)
def test_a_policy_re_expressed_in_other_moments_acts_exactly_as_before(kw: dict) -> None:  # type: ignore[type-arg]
    policy = _policy(**kw)
    obs_norm = Normalizer(torch.randn(5), torch.rand(5) + 0.1, 99)
    act_norm = Normalizer(torch.randn(3), torch.rand(3) + 0.1, 99)
    moved = renormalised(policy, obs_norm, act_norm)
    before_weights, after_weights = policy.core.state_dict(), moved.core.state_dict()
    assert moved.obs_norm is obs_norm and any(
        not torch.equal(before_weights[k], after_weights[k]) for k in before_weights
    )
    assert torch.allclose(_acts(moved, OBS), _acts(policy, OBS), atol=1e-4)
    if kw.get("gaussian"):  # the spread in raw action units is unchanged too
        before = policy.core.log_std.exp() * policy.act_norm.std  # type: ignore[union-attr]
        after = moved.core.log_std.exp() * act_norm.std
        assert torch.allclose(before, after, atol=1e-5)


def test_permuted_copies_with_their_own_normalisers_merge_back_to_the_policy() -> None:
    policy = _policy()
    spec = policy.core.permutation_spec()
    generator = torch.Generator().manual_seed(3)
    copies = [policy]
    for i in range(2):
        core = RecurrentCore(policy.config)
        core.load_state_dict(apply_permutation(spec, random_perms(spec, generator), policy.core.state_dict()))
        other = RecurrentPolicy(core, policy.obs_norm, policy.act_norm)
        own = Normalizer(torch.randn(5), torch.rand(5) + 0.5, 20 + i)
        copies.append(renormalised(other, own, Normalizer(torch.randn(3), torch.rand(3) + 0.5, 20 + i)))
    merged = merge_policies(copies, "git_rebasin")
    assert merged.info["renormalised"] == 3
    assert torch.allclose(_acts(merged.policy, OBS), _acts(policy, OBS), atol=1e-3)
    averaged = merge_policies(copies, "fedavg")  # the negative control: no alignment, no recovery
    assert not torch.allclose(_acts(averaged.policy, OBS), _acts(policy, OBS), atol=1e-2)


def test_policies_that_cannot_be_merged_are_refused_with_the_reason() -> None:
    with pytest.raises(PolicyMergeError, match="at least two"):
        merge_policies([_policy()])
    with pytest.raises(PolicyMergeError, match="another architecture"):
        merge_policies([_policy(), _policy(core="gru")])
    with pytest.raises(PolicyMergeError, match="reads each robot's data"):
        merge_policies([_policy(), _policy(1)], "regmean")


def test_a_run_writes_its_policies_and_fleetmerge_merge_merges_them(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "run"
    assert main(["run", "--benchmark", "digits", "--preset", "smoke", "--methods", "local,oneshot_fedavg,fedavg",
                 "--seeds", "0", "--rounds", "2", "--jobs", "1", "--cache", str(tmp_path / "c"),
                 "--out", str(out)]) == 0  # fmt: skip
    root = out / "policies" / "seed_0"
    assert {p.name for p in root.iterdir()} == {"local", "oneshot_fedavg", "fedavg"}
    robots = sorted((root / "local").iterdir())
    assert len(robots) == 3 and all((r / "model.safetensors").exists() for r in robots)
    # the one-shot FedAvg on disk is the merge of the local policies on disk
    assert main(["merge", *map(str, robots), "--method", "fedavg", "--out", str(tmp_path / "m")]) == 0
    merged, saved = load_policy(tmp_path / "m"), load_policy(root / "oneshot_fedavg")
    assert torch.allclose(_acts(merged, OBS[..., :1].expand(4, 6, merged.config.obs_dim).contiguous()),
                          _acts(saved, OBS[..., :1].expand(4, 6, saved.config.obs_dim).contiguous()),
                          atol=1e-5)  # fmt: skip
    assert "merged 3 policies by fedavg" in capsys.readouterr().out
    # the merged file scores on the run's benchmark what the run's one-shot FedAvg scored
    assert main(["evaluate", str(out), "--policy", str(tmp_path / "m"), "--cache", str(tmp_path / "c")]) == 0
    printed = capsys.readouterr().out
    import json

    expected = json.loads((out / "summary.json").read_text())["methods"]["oneshot_fedavg"]["per_seed"][0]
    assert f"{expected:.3f}" in printed.split("mean ± std")[0]
    assert main(["merge", *map(str, robots), "--out", str(tmp_path / "m2")]) == 0  # data-free FLEET-MERGE
    save_policy(_policy(), tmp_path / "other")
    with pytest.raises(SystemExit, match="another architecture"):
        main(["merge", str(robots[0]), str(tmp_path / "other"), "--out", str(tmp_path / "m3")])
    (tmp_path / "broken").mkdir()
    with pytest.raises(SystemExit, match="not a readable fleetmerge policy"):
        main(["merge", str(robots[0]), str(tmp_path / "broken"), "--out", str(tmp_path / "m4")])
    assert not (tmp_path / "m3").exists() and not (tmp_path / "m4").exists()


def test_a_run_logs_its_records_for_tensorboard(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """Issue 29, item 6: ``--log tensorboard`` writes the rows of metrics.jsonl as TensorBoard
    scalars, read back here by TensorBoard's own reader."""
    import json

    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    out = tmp_path / "run"
    assert main(["run", "--benchmark", "digits", "--preset", "smoke", "--methods", "local,fedavg", "--seeds", "0",
                 "--rounds", "2", "--eval-every", "1", "--jobs", "1", "--cache", str(tmp_path / "c"),
                 "--out", str(out), "--log", "tensorboard"]) == 0  # fmt: skip
    assert "tensorboard --logdir" in capsys.readouterr().out
    events = EventAccumulator(str(out / "tensorboard" / "seed_0"))
    events.Reload()
    rows = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
    for row in rows:
        logged = {e.step: e.value for e in events.Scalars("fedavg/eval/score_mean")}
        assert logged[row["round"] + 1] == pytest.approx(row["eval/score_mean"], rel=1e-6)
    final = events.Scalars("final/local/score_mean")[0].value
    assert final == pytest.approx(
        json.loads((out / "summary.json").read_text())["methods"]["local"]["per_seed"][0]
    )
    with pytest.raises(SystemExit, match="choose one of"):
        main(["run", "--preset", "smoke", "--out", str(tmp_path / "x"), "--log", "nope"])
