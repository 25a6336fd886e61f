"""Robust aggregation (issue 31): median, trimmed mean and norm clipping after alignment, by hand."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest
import torch

from fleetmerge.benchmarks.presets import resolve_config
from fleetmerge.fleet.robot import Update
from fleetmerge.fleet.server import merge_updates, screen_updates
from fleetmerge.merge import fedavg, git_rebasin
from fleetmerge.merge.robust import aligned_models, robust_average
from fleetmerge.policies import PolicyConfig, RecurrentCore
from fleetmerge.symmetry import apply_permutation, random_perms


def _models(values: list[float]) -> list[dict[str, torch.Tensor]]:
    return [{"w": torch.full((2, 3), v), "steps": torch.tensor([7])} for v in values]


def test_the_median_and_the_trimmed_mean_ignore_one_model_of_1e30() -> None:
    models = _models([1.0, 2.0, 3.0, 4.0, 1e30])
    median, _ = robust_average(models, rule="median")
    trimmed, info = robust_average(models, rule="trimmed", trim=0.2)
    mean, _ = robust_average(models, [1, 1, 1, 1, 1], rule="mean")
    assert torch.equal(median["w"], torch.full((2, 3), 3.0))
    assert torch.equal(trimmed["w"], torch.full((2, 3), 3.0)) and info["trimmed_each_side"] == 1
    assert mean["w"][0, 0] > 1e29  # the mean is what one bad model moves
    assert torch.equal(median["steps"], torch.tensor([7]))  # non-float tensors from the first model
    even, _ = robust_average(_models([1.0, 2.0, 4.0, 1e30]), rule="median")
    assert torch.equal(even["w"], torch.full((2, 3), 3.0))  # the mean of the two middle values


def test_clipping_bounds_each_update_by_the_rounds_median_norm() -> None:
    anchor = {"w": torch.zeros(4)}
    models = [{"w": torch.tensor([1.0, 0, 0, 0])}, {"w": torch.tensor([0, 1.0, 0, 0])},
              {"w": torch.tensor([0, 0, 1.0, 0])}, {"w": torch.tensor([0, 0, 0, 100.0])}]  # fmt: skip
    clipped, info = robust_average(models, rule="clip", anchor=anchor)
    assert info["bound"] == pytest.approx(1.0) and info["clipped"] == 1
    assert torch.allclose(clipped["w"], torch.full((4,), 0.25))
    with pytest.raises(ValueError, match="needs the anchor"):
        robust_average(models, rule="clip")
    with pytest.raises(ValueError, match="unknown aggregation rule 'mode'"):
        robust_average(models, rule="mode")


def test_alignment_comes_first_so_the_median_of_permuted_copies_is_the_model() -> None:
    # Prepare: five hidden-unit permutations of one model, and one copy of 1e30
    torch.manual_seed(0)
    core = RecurrentCore(PolicyConfig(3, 2, encoder=(6,), hidden=5))
    spec, model = core.permutation_spec(), core.state_dict()
    g = torch.Generator().manual_seed(1)
    copies = [apply_permutation(spec, random_perms(spec, g), model) for _ in range(5)]
    # Execute: align with Git Re-Basin, then the coordinate-wise median
    result = git_rebasin(spec, copies)
    aligned = aligned_models(spec, copies, result)
    median, _ = robust_average(aligned, rule="median")
    # Assert: the aligned copies are one model, so their median is it (averaging unaligned is not)
    for key in model:
        assert torch.allclose(median[key], aligned[0][key], atol=1e-6)
    naive, _ = robust_average(copies, rule="median")
    assert max(float((naive[k] - median[k]).abs().max()) for k in model) > 1e-2


def test_merge_updates_combines_the_aligned_updates_by_the_rule() -> None:
    core = RecurrentCore(PolicyConfig(3, 2, encoder=(4,), hidden=5))
    spec, anchor = core.permutation_spec(), core.state_dict()
    honest = [Update(i, {k: v + 0.01 * (i + 1) for k, v in anchor.items()}, 10) for i in range(4)]
    # sign-flipped and scaled; the screens' update bound off, to see what the rules alone do
    flipped = Update(4, {k: v - 20 * 0.01 for k, v in anchor.items()}, 10)
    mean = merge_updates("fedavg", spec, anchor, [*honest, flipped], bound=0)
    median = merge_updates("fedavg", spec, anchor, [*honest, flipped], aggregate="median", bound=0)
    assert median.accepted == [0, 1, 2, 3, 4] and median.info["aggregate"]["rule"] == "median"
    key = next(iter(anchor))
    assert torch.allclose(median.params[key], anchor[key] + 0.02)  # the middle of -0.2, .01, .02, .03, .04
    assert torch.allclose(mean.params[key], fedavg(spec, [u.params for u in [*honest, flipped]]).params[key])
    assert float((mean.params[key] - anchor[key]).mean()) < 0  # the flip drags the mean backwards


def test_the_aggregation_is_a_checked_setting() -> None:
    assert resolve_config("digits", "smoke", {}).aggregate == "mean"
    with pytest.raises(ValueError, match="unknown aggregation 'mode'"):
        resolve_config("digits", "smoke", {"aggregate": "mode"})


def _fleet_round(core: RecurrentCore) -> tuple[dict[str, torch.Tensor], list[Update]]:
    """An anchor and four honest updates that moved 0.01-0.04 from it in every weight."""
    anchor = core.state_dict()
    return anchor, [Update(i, {k: v + 0.01 * (i + 1) for k, v in anchor.items()}, 10) for i in range(4)]


def test_an_update_far_beyond_the_round_is_scaled_back_to_the_bound_and_the_rest_pass_untouched() -> None:
    """Issue 31: random weights passed every screen (they are not 100x farther than an honest update)
    and the mean took them in; the default bound scales such an update back to 2x the round's median."""
    core = RecurrentCore(PolicyConfig(3, 2, encoder=(4,), hidden=5))
    spec, (anchor, honest) = core.permutation_spec(), _fleet_round(core)
    g = torch.Generator().manual_seed(0)
    noise = Update(4, {k: torch.randn(v.shape, generator=g) for k, v in anchor.items()}, 10)
    screened = screen_updates(spec, anchor, [*honest, noise])
    assert [u.robot for u in screened.good] == [0, 1, 2, 3, 4] and screened.rejected == []
    assert [x.robot for x in screened.bounded] == [4]
    assert "over 2x the round's median" in screened.bounded[0].reason
    for sent, kept in zip(honest, screened.good[:4], strict=True):
        assert all(torch.equal(sent.params[k], kept.params[k]) for k in anchor)

    def distance(params: dict[str, torch.Tensor]) -> float:
        return float(sum(((params[k] - anchor[k]) ** 2).sum() for k in anchor)) ** 0.5

    median = distance(honest[2].params)  # the middle of the five distances (0.01 ... 0.04, noise)
    assert distance(screened.good[4].params) == pytest.approx(2 * median, rel=1e-5)
    assert screened.max_ratio == pytest.approx(distance(noise.params) / median, rel=1e-5)
    moved = {k: screened.good[4].params[k] - anchor[k] for k in anchor}  # along the noise's own direction
    sent = {k: noise.params[k] - anchor[k] for k in anchor}
    cos = sum(float((moved[k] * sent[k]).sum()) for k in anchor) / (
        distance(screened.good[4].params) * distance(noise.params)
    )
    assert cos == pytest.approx(1.0, abs=1e-5)
    # the bound is part of the screens: off with them, or on its own with bound=0
    assert screen_updates(spec, anchor, [*honest, noise], screen=False).bounded == []
    assert screen_updates(spec, anchor, [*honest, noise], bound=0).bounded == []


def test_an_honest_round_within_the_bound_merges_bit_for_bit_as_without_it() -> None:
    core = RecurrentCore(PolicyConfig(3, 2, encoder=(4,), hidden=5))
    spec, (anchor, honest) = core.permutation_spec(), _fleet_round(core)
    bounded = merge_updates("fedavg", spec, anchor, honest)
    unbounded = merge_updates("fedavg", spec, anchor, honest, bound=0)
    assert bounded.bounded == [] and all(torch.equal(bounded.params[k], unbounded.params[k]) for k in anchor)
    assert bounded.max_ratio == pytest.approx(0.04 / 0.025, rel=1e-4)  # the farthest, in the round's medians


def test_the_update_bound_is_a_checked_setting() -> None:
    assert resolve_config("digits", "smoke", {}).update_bound == 2.0
    for bad in (0.5, -1.0, float("inf"), float("nan")):
        with pytest.raises(ValueError, match=r"update_bound \(--update-bound\) must be 0"):
            resolve_config("digits", "smoke", {"update_bound": bad})


def test_a_robot_the_bound_holds_back_in_many_rounds_is_named_with_the_remedy(
    caplog: pytest.LogCaptureFixture,
) -> None:
    import logging

    from fleetmerge.fleet.rounds import warn_bounded

    records = [
        {"robots": [0, 1, 2], "bounded": [{"robot": 1, "reason": "far"}] if r % 2 else []} for r in range(10)
    ]
    records[0]["bounded"] = [{"robot": 2, "reason": "far"}]  # once: an outlier round, not a pattern
    with caplog.at_level(logging.WARNING):
        assert warn_bounded("fedavg", records) == {"1": 5}
    assert "robot 1 in 5 of 10 rounds" in caplog.text and "--update-bound" in caplog.text
    assert warn_bounded("fedavg", records[:1]) == {}


def test_the_direction_screen_refuses_sign_flipped_updates_and_keeps_the_honest_ones() -> None:
    """Issue 31: a sign-flipped update (anchor - delta) is as far from the anchor as an honest one, so
    no distance screen sees it; two of five flipped took digits to 0.55 x clean. With
    ``direction=True`` an update pointing away from the round's median change is refused, by name."""
    core = RecurrentCore(PolicyConfig(3, 2, encoder=(4,), hidden=5))
    spec, anchor = core.permutation_spec(), core.state_dict()
    g = torch.Generator().manual_seed(1)
    shared = {k: torch.randn(v.shape, generator=g) for k, v in anchor.items()}
    honest = [  # a shared direction and each robot's own part
        Update(
            i, {k: v + 0.01 * (shared[k] + torch.randn(v.shape, generator=g)) for k, v in anchor.items()}, 10
        )
        for i in range(3)
    ]
    flipped = [Update(i, {k: 2 * anchor[k] - honest[i - 3].params[k] for k in anchor}, 10) for i in (3, 4)]
    screened = screen_updates(spec, anchor, [*honest, *flipped], direction=True)
    assert [u.robot for u in screened.good] == [0, 1, 2]
    assert [x.robot for x in screened.rejected] == [3, 4]
    assert all("points away from the round's median change" in x.reason for x in screened.rejected)
    assert screened.min_cosine is not None and screened.min_cosine < 0
    # off by default, and part of the screens: nothing refused without it or with the screens off
    assert screen_updates(spec, anchor, [*honest, *flipped]).rejected == []
    assert screen_updates(spec, anchor, [*honest, *flipped], screen=False, direction=True).rejected == []
    kept = screen_updates(spec, anchor, honest, direction=True)
    assert kept.rejected == [] and kept.min_cosine is not None and kept.min_cosine > 0
    merged = merge_updates("fedavg", spec, anchor, [*honest, *flipped], direction=True)
    assert merged.accepted == [0, 1, 2] and merged.info["min_cosine"] == screened.min_cosine


def _noisy_rounds(rounds: int, noise: float) -> tuple[object, dict[str, torch.Tensor], list[list[Update]]]:
    """Rounds of five robots' one-step-like updates: a small shared direction under much larger noise
    of each robot's own, robot 4 sending its honest update sign-flipped every round."""
    core = RecurrentCore(PolicyConfig(3, 2, encoder=(4,), hidden=5))
    spec, anchor = core.permutation_spec(), core.state_dict()
    g = torch.Generator().manual_seed(3)
    shared = {k: torch.randn(v.shape, generator=g) for k, v in anchor.items()}
    out = []
    for _ in range(rounds):
        changes = [{k: 0.01 * (shared[k] + noise * torch.randn(v.shape, generator=g)) for k, v in anchor.items()}
                   for _ in range(5)]  # fmt: skip
        changes[4] = {k: -v for k, v in changes[4].items()}
        out.append([Update(i, {k: anchor[k] + c[k] for k in anchor}, 10) for i, c in enumerate(changes)])
    return spec, anchor, out


def _saved_and_resumed(make: Any, spec: object, anchor: dict[str, torch.Tensor], rounds: list[list[Update]],
                       tmp_path: Path) -> tuple[Any, Any]:  # fmt: skip
    """A memory ``make(store, key)`` that judged ``rounds`` and was checkpointed after each (only the
    last two rounds' states are kept), and a second one resumed from its checkpoint."""
    from fleetmerge.fleet.store import RunStore

    store = RunStore(tmp_path / "run")
    saved = make(store, lambda r: f"direction_{r:04d}")
    for r, updates in enumerate(rounds):
        screen_updates(spec, anchor, updates, direction=True, memory=saved)
        saved.save(r)
    last = len(rounds) - 1
    assert (
        store.record(f"direction_{last - 2:04d}") is None
        and store.record(f"direction_{last:04d}") is not None
    )
    resumed = make(store, lambda r: f"direction_{r:04d}")
    resumed.resume(len(rounds))
    return saved, resumed


def test_the_direction_memory_tells_a_robot_that_flips_every_round_from_noisy_honest_ones(
    tmp_path: Path,
) -> None:
    """Issue 31: at one local step a round an honest change is noise around a small shared direction,
    and a flipped one passes the direction screen (its own noise outweighs the shared part; on the
    pairs fleet it caught 1 043 of 5 997). Judged by its running mean of changes, the robot that
    flips every round points away from the median of the means: the noise averages out."""
    from fleetmerge.fleet.direction import DirectionMemory

    spec, anchor, rounds = _noisy_rounds(60, noise=8.0)
    alone = [screen_updates(spec, anchor, u, direction=True) for u in rounds]
    memory = DirectionMemory(0.97)
    judged = [screen_updates(spec, anchor, u, direction=True, memory=memory) for u in rounds]
    late = judged[20:]  # after some rounds of memory
    assert sum(any(x.robot == 4 for x in s.rejected) for s in alone) < 10  # alone: the flipper passes
    assert all([x.robot for x in s.rejected] == [4] for s in late)  # every round: the flipper, only
    assert not any(x.robot != 4 for s in judged for x in s.rejected)  # no honest update, ever
    assert all("its running mean of changes points away" in s.rejected[0].reason for s in late)
    # checkpointed and resumed: the memory after round 29 judges round 30 as the uninterrupted one did
    _, resumed = _saved_and_resumed(
        lambda *at: DirectionMemory(0.97, *at), spec, anchor, rounds[:30], tmp_path
    )
    assert resumed.counts == {i: 30 for i in range(5)}
    again = screen_updates(spec, anchor, rounds[30], direction=True, memory=resumed)
    assert again.min_cosine == judged[30].min_cosine


def _shared_task_rounds(
    rounds: int, flipped: tuple[int, ...] = (1,), loner: bool = False
) -> tuple[object, dict[str, torch.Tensor], list[list[Update]]]:
    """Rounds of five robots of the pairs fleet's kind: robot i's change is its two tasks' directions
    (tasks i and i + 1 of five, which share a small common part, as Meta-World's tasks do: small
    positive mean cosines between robots with no task in common on the pairs fleet, +0.01 to +0.02
    at the lowest) under noise as
    large, new every round; ``flipped`` robots send theirs sign-flipped. ``loner``: robot 0's change
    is instead one of its own, against every other task."""
    core = RecurrentCore(PolicyConfig(3, 2, encoder=(4,), hidden=5))
    spec, anchor = core.permutation_spec(), core.state_dict()
    g = torch.Generator().manual_seed(5)
    common = {k: torch.randn(v.shape, generator=g) for k, v in anchor.items()}
    tasks = [{k: 0.2 * common[k] + torch.randn(v.shape, generator=g) for k, v in anchor.items()}
             for _ in range(5)]  # fmt: skip
    out = []
    for _ in range(rounds):
        changes = []
        for i in range(5):
            own = (
                {k: -sum(t[k] for t in tasks[1:]) / 2 for k in anchor}
                if loner and i == 0
                else {k: tasks[i][k] + tasks[(i + 1) % 5][k] for k in anchor}
            )
            change = {k: 0.01 * (v + 1.5 * torch.randn(v.shape, generator=g)) for k, v in own.items()}
            changes.append({k: -v for k, v in change.items()} if i in flipped else change)
        out.append([Update(i, {k: anchor[k] + c[k] for k in anchor}, 10) for i, c in enumerate(changes)])
    return spec, anchor, out


def test_the_agreement_rule_refuses_a_robot_that_moves_against_the_robots_sharing_its_tasks(
    tmp_path: Path,
) -> None:
    """Issue 31, the pairs fleet (every task on two robots): a flipped robot cancels its tasks'
    other holders, and neither the median rule nor its memory sees it (0.69 x clean). Under the
    agreement rule the robots judge each other: the flipped one's running cosines with the robots
    sharing its tasks are negative, and once it is refused, the honest neighbour it dragged down is
    kept. Checkpointed and resumed, the memory judges as an uninterrupted one."""
    from fleetmerge.fleet.direction import AgreementMemory

    spec, anchor, rounds = _shared_task_rounds(40)
    median = [screen_updates(spec, anchor, u, direction=True) for u in rounds]
    assert sum(any(x.robot == 1 for x in s.rejected) for s in median) < 10  # the median rule misses it
    memory = AgreementMemory(0.9)
    judged = [screen_updates(spec, anchor, u, direction=True, memory=memory) for u in rounds]
    assert all([x.robot for x in s.rejected] == [1] for s in judged[3:])  # the flipper, only
    assert not any(x.robot != 1 for s in judged for x in s.rejected)  # no honest update, ever
    assert "point away from the other robots'" in judged[-1].rejected[0].reason
    assert all(s.min_cosine is not None and s.min_cosine < 0 for s in judged[3:])
    clean = AgreementMemory(0.9)
    spec, start, honest = _shared_task_rounds(40, flipped=())
    assert not any(screen_updates(spec, start, u, direction=True, memory=clean).rejected for u in honest)
    # two flipped robots of five (1 and 3, agreeing with each other): both refused, the rest kept
    spec, start, two = _shared_task_rounds(40, flipped=(1, 3))
    pair = AgreementMemory(0.9)
    late = [screen_updates(spec, start, u, direction=True, memory=pair) for u in two][5:]
    assert all(sorted(x.robot for x in s.rejected) == [1, 3] for s in late)
    # checkpointed and resumed: the memory after round 19 judges round 20 as the uninterrupted one did
    saved, resumed = _saved_and_resumed(
        lambda *at: AgreementMemory(0.9, *at), spec, anchor, rounds[:20], tmp_path
    )
    assert torch.equal(resumed.counts, saved.counts) and int(resumed.counts[0, 1]) == 20
    again = screen_updates(spec, anchor, rounds[20], direction=True, memory=resumed)
    assert again.min_cosine == judged[20].min_cosine and again.rejected == judged[20].rejected


def test_the_agreement_rule_refuses_an_honest_robot_unlike_every_other_so_it_is_not_a_default() -> None:
    """What the agreement rule cannot tell apart: an honest robot whose task pulls against every other
    robot's (Meta-World's five-task fleet: reach against the other four, cosines -0.03 to -0.11 at
    100 local steps, validation seed 100) is refused as a flipped one would be. Hence off by default
    and for fleets whose robots share tasks (``docs/robustness-plan.md``)."""
    from fleetmerge.fleet.direction import AgreementMemory

    spec, anchor, rounds = _shared_task_rounds(20, flipped=(), loner=True)
    memory = AgreementMemory(0.9)
    judged = [screen_updates(spec, anchor, u, direction=True, memory=memory) for u in rounds]
    assert all([x.robot for x in s.rejected] == [0] for s in judged[3:])


RING = {i: frozenset({f"task_{i}", f"task_{(i + 1) % 5}"}) for i in range(5)}
"""The pairs fleet's tasks: robot i holds tasks i and i + 1 of five."""


def test_the_holders_rule_judges_each_robot_by_the_robots_that_hold_its_tasks() -> None:
    """``--direction-rule holders``: on the pairs fleet the flipped robot is refused by the two
    robots that share its tasks, every round, and no honest robot ever is. The reason names the
    judges. Two flipped robots (1 and 3, every task keeping an honest holder) are both refused in
    most rounds, but not all: robot 2's only judges are the two flippers, so its mean is as low as
    theirs, and when worst-first refuses it first, the flippers are left with one judge each and
    go unjudged (2 of these 35 rounds; the agreement rule, judging by every robot, does not)."""
    from fleetmerge.fleet.direction import AgreementMemory

    spec, anchor, rounds = _shared_task_rounds(40)
    memory = AgreementMemory(0.9, holders=RING)
    judged = [screen_updates(spec, anchor, u, direction=True, memory=memory) for u in rounds]
    assert all([x.robot for x in s.rejected] == [1] for s in judged[3:])
    assert not any(x.robot != 1 for s in judged for x in s.rejected)
    assert "point away from those of the robots that hold its tasks" in judged[-1].rejected[0].reason
    assert "with the 2 of them kept" in judged[-1].rejected[0].reason
    spec, start, honest = _shared_task_rounds(40, flipped=())
    clean = AgreementMemory(0.9, holders=RING)
    assert not any(screen_updates(spec, start, u, direction=True, memory=clean).rejected for u in honest)
    spec, start, two = _shared_task_rounds(40, flipped=(1, 3))
    pair = AgreementMemory(0.9, holders=RING)
    screened = [screen_updates(spec, start, u, direction=True, memory=pair) for u in two]
    late = [sorted(x.robot for x in s.rejected) for s in screened[5:]]
    assert sum(refused == [1, 3] for refused in late) == 33
    assert all(refused in ([1, 3], [0, 2], [2, 4]) for refused in late)  # robot 2 first, then a neighbour


def test_the_holders_rule_leaves_a_robot_whose_tasks_no_other_holds_unjudged() -> None:
    """What the agreement rule refuses (an honest robot whose own task pulls against every other's,
    the test above) the holders rule does not judge: robot 0 holds a task no other robot holds. A
    fleet where every robot holds its own task (MT10, the five-task fleet, the wrench) has no robot
    to judge, so the screen there keeps every update, and says it judged none."""
    from fleetmerge.fleet.direction import AgreementMemory, agreement_refusals

    spec, anchor, rounds = _shared_task_rounds(20, flipped=(), loner=True)
    apart = {0: frozenset({"reach"})} | {
        i: frozenset({f"task_{i}", f"task_{i % 4 + 1}"}) for i in range(1, 5)
    }
    memory = AgreementMemory(0.9, holders=apart)
    assert not any(screen_updates(spec, anchor, u, direction=True, memory=memory).rejected for u in rounds)
    spec, anchor, rounds = _shared_task_rounds(20)  # robot 1 flips, but no robot shares a task
    alone = AgreementMemory(0.9, holders={i: frozenset({f"task_{i}"}) for i in range(5)})
    judged = [screen_updates(spec, anchor, u, direction=True, memory=alone) for u in rounds]
    assert not any(s.rejected for s in judged) and all(s.min_cosine is None for s in judged)
    agree = torch.full((3, 3), -0.5, dtype=torch.float64)
    assert agreement_refusals(agree, torch.zeros(3, 3, dtype=torch.bool)) == ([0, 1, 2], [], None)


def test_the_holders_rule_needs_a_fleet_that_says_which_robot_holds_which_task(tmp_path: Path) -> None:
    from fleetmerge.fleet.direction import AgreementMemory
    from fleetmerge.fleet.rounds import direction_memory
    from fleetmerge.fleet.store import RunStore

    config = resolve_config("digits", "smoke", {"direction_screen": True, "direction_rule": "holders"})
    with pytest.raises(ValueError, match="does not say which robot holds which task"):
        direction_memory(config, RunStore(tmp_path), lambda r: f"d_{r}", 0)
    memory = direction_memory(config, RunStore(tmp_path), lambda r: f"d_{r}", 0, lambda: RING)
    assert isinstance(memory, AgreementMemory) and memory.holders == RING


def test_the_pairwise_cosines_are_those_of_the_flattened_changes() -> None:
    from fleetmerge.fleet.direction import change_cosines

    spec, anchor, rounds = _shared_task_rounds(1)
    updates = rounds[0] + [Update(5, {k: v.clone() for k, v in anchor.items()}, 10)]  # no change at all
    keys = sorted(anchor)
    flat = torch.stack(
        [torch.cat([(u.params[k].double() - anchor[k].double()).flatten() for k in keys]) for u in updates]
    )
    unit = flat[:5] / flat[:5].norm(dim=1, keepdim=True)
    cos = change_cosines(anchor, updates)
    assert torch.allclose(cos[:5, :5], unit @ unit.T, atol=1e-12)
    assert torch.equal(cos[5], torch.zeros(6, dtype=torch.float64))  # a change of zero: cosine 0


def test_the_direction_rule_is_a_run_setting_that_needs_the_direction_screen() -> None:
    from fleetmerge.cli.main import build_parser
    from fleetmerge.cli.options import config_from_args

    with pytest.raises(ValueError, match="give --direction-screen too"):
        resolve_config("digits", "smoke", {"direction_rule": "agreement"})
    with pytest.raises(ValueError, match="give --direction-screen too"):
        resolve_config("digits", "smoke", {"direction_rule": "holders"})
    with pytest.raises(ValueError, match="unknown direction rule 'majority'"):
        resolve_config("digits", "smoke", {"direction_rule": "majority", "direction_screen": True})
    argv = ["run", "--benchmark", "digits", "--preset", "smoke", "--direction-screen", "--direction-rule",
            "agreement", "--direction-memory", "0.9"]  # fmt: skip
    config = config_from_args(build_parser().parse_args(argv))
    assert (config.direction_screen, config.direction_rule, config.direction_memory) == (
        True,
        "agreement",
        0.9,
    )


def test_the_direction_memory_is_a_run_setting_that_needs_the_direction_screen() -> None:
    from fleetmerge.cli.main import build_parser

    with pytest.raises(ValueError, match="give --direction-screen too"):
        resolve_config("digits", "smoke", {"direction_memory": 0.9})
    with pytest.raises(ValueError, match=r"in \[0, 1\)"):
        resolve_config("digits", "smoke", {"direction_memory": 1.0, "direction_screen": True})
    args = build_parser().parse_args(["run", "--direction-screen", "--direction-memory", "0.99"])
    assert args.direction_memory == 0.99


def test_the_direction_screen_is_a_run_setting_that_reaches_the_server() -> None:
    from fleetmerge.cli.main import build_parser

    config = resolve_config("digits", "smoke", {})
    assert config.direction_screen is False and config.merge_settings.direction is False
    on = resolve_config("digits", "smoke", {"direction_screen": True})
    assert on.merge_settings.direction is True
    args = build_parser().parse_args(["run", "--direction-screen"])
    assert args.direction_screen is True
