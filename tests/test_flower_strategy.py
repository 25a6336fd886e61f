"""FleetMergeStrategy on hand-built Messages: Prepare / Execute / Assert, expectations by hand."""

from __future__ import annotations

import logging
import time
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import pytest
import torch

pytest.importorskip("flwr")

from flwr.app import ArrayRecord, ConfigRecord, Error, Message, MessageType, MetricRecord, RecordDict
from flwr.serverapp.strategy import (
    DifferentialPrivacyClientSideFixedClipping,
    DifferentialPrivacyServerSideFixedClipping,
)

from fleetmerge.fleet.config import MergeSettings
from fleetmerge.fleet.robot import RoundConfig, Update, derive_seed
from fleetmerge.fleet.server import ServerOptConfig, ServerOptimiser
from fleetmerge.fleet.store import RunStore
from fleetmerge.flower.codec import (
    ARRAYS,
    CONFIG,
    params_to_record,
    record_to_params,
    record_to_round_config,
    update_to_content,
)
from fleetmerge.flower.strategy import FleetMergeStrategy
from fleetmerge.merge import AlignConfig
from fleetmerge.policies import PolicyConfig, RecurrentCore
from flower_fakes import FakeGrid, task_identity  # noqa: F401  (task_identity: autouse)
from small_cores import gram_updates

pytestmark = pytest.mark.flower


@pytest.fixture
def core() -> RecurrentCore:
    torch.manual_seed(0)
    return RecurrentCore(PolicyConfig(3, 2, encoder=(4,), hidden=5, activation="relu"))


def _strategy(core: RecurrentCore, method: str = "fedavg", **kw: object) -> FleetMergeStrategy:
    nodes = {101: 0, 102: 1, 103: 2}
    return FleetMergeStrategy(
        core.permutation_spec(), RoundConfig(method, 3, align=AlignConfig(steps=2)), seed=7, num_robots=3,
        robot_of_node=nodes, **kw,  # type: ignore[arg-type]
    )  # fmt: skip


def _anchor(core: RecurrentCore) -> dict[str, torch.Tensor]:
    return {k: v.detach().clone() for k, v in core.state_dict().items()}


def _reply(instruction: Message, params: dict[str, torch.Tensor], robot: int, n: int) -> Message:
    return Message(
        update_to_content(Update(robot, params, n, {"train/loss": float(robot)})), reply_to=instruction
    )


def _round(strategy: FleetMergeStrategy, anchor: dict[str, torch.Tensor]) -> dict[int, Message]:
    messages = strategy.configure_train(
        1, params_to_record(anchor), ConfigRecord(), FakeGrid([101, 102, 103])
    )
    return {m.metadata.dst_node_id: m for m in messages}


def test_configure_train_sends_the_anchor_and_each_robot_its_own_seed(core: RecurrentCore) -> None:
    strategy, anchor = _strategy(core), _anchor(core)
    sent = _round(strategy, anchor)
    assert sorted(sent) == [101, 102, 103]
    for node, robot in {101: 0, 102: 1, 103: 2}.items():
        config = sent[node].content.config_records[CONFIG]
        assert config["robot"] == robot and config["robot-seed"] == derive_seed(7, "round", 0, robot)
        assert record_to_round_config(config) == strategy.round_config
        got = record_to_params(sent[node].content.array_records[ARRAYS])
        assert all(torch.equal(got[k], anchor[k]) for k in anchor)


def test_aggregate_train_is_the_sample_weighted_mean(core: RecurrentCore) -> None:
    strategy, anchor = _strategy(core), _anchor(core)
    sent = _round(strategy, anchor)
    ones = {k: torch.ones_like(v) for k, v in anchor.items()}
    threes = {k: 3 * torch.ones_like(v) for k, v in anchor.items()}
    replies = [_reply(sent[101], ones, 0, 30), _reply(sent[102], threes, 1, 10)]  # robot 2 never answers
    arrays, metrics = strategy.aggregate_train(1, replies)
    assert arrays is not None and metrics is not None
    merged = record_to_params(arrays)
    expected = (30 * 1.0 + 10 * 3.0) / 40  # = 1.5
    assert all(torch.allclose(v, torch.full_like(v, expected)) for v in merged.values())
    assert metrics["accepted"] == 2 and strategy.current is not None
    assert strategy.current.record["accepted"] == [0, 1] and strategy.current.record["train/loss"] == 0.5


def test_aggregate_train_applies_the_server_optimiser_and_checkpoints_its_state(
    core: RecurrentCore, tmp_path: Path
) -> None:
    config = ServerOptConfig("momentum", lr=2.0, momentum=0.5)
    store = RunStore(tmp_path)
    server = ServerOptimiser(config, store, lambda r: f"server_{r:04d}", rounds=2)
    strategy, anchor = _strategy(core, server=server), _anchor(core)
    sent = _round(strategy, anchor)
    ones = {k: v + 1 for k, v in anchor.items()}
    arrays, _ = strategy.aggregate_train(1, [_reply(sent[101], ones, 0, 1), _reply(sent[102], ones, 1, 1)])
    assert arrays is not None
    moved = record_to_params(arrays)  # the merge moved every weight by 1; the server doubles it
    assert all(torch.allclose(moved[k], anchor[k] + 2.0) for k in anchor)
    state = store.params("server_0000")
    assert int(state["step"]) == 1 and all(
        torch.allclose(state[f"m/{k}"], torch.ones_like(v)) for k, v in anchor.items()
    )


@pytest.mark.parametrize(
    "spoil, reason",
    [
        (lambda p: {k: v for k, v in list(p.items())[1:]}, "missing"),
        (lambda p: {k: v.double() for k, v in p.items()}, "dtype"),
        (lambda p: {k: v[..., :1] for k, v in p.items()}, "shape"),
        (lambda p: {k: v * float("nan") for k, v in p.items()}, "finite"),
    ],
)
def test_malformed_updates_are_dropped_with_a_reason(core: RecurrentCore, spoil, reason: str, caplog) -> None:  # type: ignore[no-untyped-def]
    strategy, anchor = _strategy(core), _anchor(core)
    sent = _round(strategy, anchor)
    good = {k: torch.ones_like(v) for k, v in anchor.items()}
    bad = spoil({k: 5 * torch.ones_like(v) for k, v in anchor.items()})
    error = Message(Error(code=1, reason="robot crashed"), reply_to=sent[103])
    with caplog.at_level(logging.WARNING):
        arrays, _ = strategy.aggregate_train(
            1, [_reply(sent[101], good, 0, 4), _reply(sent[102], bad, 1, 4), error]
        )
    assert arrays is not None
    assert all(torch.allclose(v, torch.ones_like(v)) for v in record_to_params(arrays).values())
    record = strategy.current.record  # type: ignore[union-attr]
    assert record["accepted"] == [0]
    reasons = {x["robot"]: x["reason"] for x in record["rejected"]}
    assert set(reasons) == {1, 2} and "robot crashed" in reasons[2]
    assert any(word in reasons[1].lower() for word in (reason, "nan", "inf", "key"))
    assert "robot crashed" in caplog.text


def test_too_few_valid_updates_keep_the_anchor(core: RecurrentCore) -> None:
    strategy, anchor = _strategy(core, min_robots=2), _anchor(core)
    sent = _round(strategy, anchor)
    arrays, _ = strategy.aggregate_train(1, [_reply(sent[101], {k: v + 1 for k, v in anchor.items()}, 0, 4)])
    assert arrays is not None
    assert all(torch.equal(record_to_params(arrays)[k], anchor[k]) for k in anchor)
    assert strategy.current.record["accepted"] == []  # type: ignore[union-attr]


def test_a_round_with_too_few_updates_keeps_the_server_optimisers_state(
    core: RecurrentCore, tmp_path: Path
) -> None:
    """A skipped round still checkpoints the server's moments: a run resumed after it continues
    with them (before the round loop was shared, Flower saved none for such a round)."""
    config = ServerOptConfig("momentum", lr=1.0, momentum=0.5)
    store = RunStore(tmp_path)
    server = ServerOptimiser(config, store, lambda r: f"server_{r:04d}", rounds=3)
    strategy, anchor = _strategy(core, server=server, min_robots=2), _anchor(core)
    ones = {k: v + 1 for k, v in anchor.items()}
    sent = _round(strategy, anchor)
    strategy.aggregate_train(1, [_reply(sent[101], ones, 0, 1), _reply(sent[102], ones, 1, 1)])
    messages = strategy.configure_train(
        2, params_to_record(anchor), ConfigRecord(), FakeGrid([101, 102, 103])
    )
    arrays, _ = strategy.aggregate_train(2, [_reply(next(iter(messages)), ones, 0, 1)])
    assert arrays is not None and all(torch.equal(record_to_params(arrays)[k], anchor[k]) for k in anchor)
    assert strategy.current is not None and strategy.current.record["accepted"] == []
    kept = store.params("server_0001")
    assert all(torch.equal(kept[f"m/{k}"], store.params("server_0000")[f"m/{k}"]) for k in anchor)


def test_a_reply_claiming_another_robot_is_dropped(core: RecurrentCore) -> None:
    strategy, anchor = _strategy(core), _anchor(core)
    sent = _round(strategy, anchor)
    arrays, _ = strategy.aggregate_train(
        1, [_reply(sent[101], anchor, 0, 4), _reply(sent[102], {k: v + 1 for k, v in anchor.items()}, 2, 4)]
    )
    assert strategy.current.record["accepted"] == [0]  # type: ignore[union-attr]
    assert "replied as robot 2" in strategy.current.record["rejected"][0]["reason"]  # type: ignore[union-attr]


def test_sampling_skips_a_disconnected_robot_and_resume_offsets_rounds(core: RecurrentCore) -> None:
    strategy, anchor = _strategy(core, round_offset=4), _anchor(core)
    messages = list(
        strategy.configure_train(1, params_to_record(anchor), ConfigRecord(), FakeGrid([101, 103]))
    )
    assert sorted(m.metadata.dst_node_id for m in messages) == [101, 103]
    assert all(m.content.config_records[CONFIG]["server-round"] == 5 for m in messages)
    assert strategy.current is not None and strategy.current.round == 4


def test_server_side_dp_wrapper_composes_with_the_strategy(core: RecurrentCore) -> None:
    # noise 0 and a huge clip: the wrapper is transparent; a tiny clip bounds the update's norm.
    anchor = _anchor(core)
    for clip, noise in ((1e6, 0.0), (0.5, 0.0), (1e6, 1.0)):
        strategy = _strategy(core)
        wrapped = DifferentialPrivacyServerSideFixedClipping(strategy, noise, clip, num_sampled_clients=2)
        sent = {
            m.metadata.dst_node_id: m
            for m in wrapped.configure_train(
                1, params_to_record(anchor), ConfigRecord(), FakeGrid([101, 102])
            )
        }
        assert sorted(sent) == [101, 102]
        shifted = [{k: v + d for k, v in anchor.items()} for d in (1.0, 3.0)]
        replies = [_reply(sent[101], shifted[0], 0, 1), _reply(sent[102], shifted[1], 1, 1)]
        arrays, _ = wrapped.aggregate_train(1, replies)
        assert arrays is not None
        merged = record_to_params(arrays)
        delta = torch.cat([(merged[k] - anchor[k]).flatten() for k in anchor])
        assert strategy.current.record["accepted"] == [0, 1]  # type: ignore[union-attr]
        if clip == 1e6 and noise == 0.0:
            assert torch.allclose(delta, torch.full_like(delta, 2.0), atol=1e-5)
        elif noise == 0.0:
            assert float(delta.norm()) <= clip + 1e-4
        else:
            assert torch.isfinite(delta).all() and not torch.allclose(delta, torch.full_like(delta, 2.0))


def test_client_side_dp_wrapper_sends_the_clipping_norm(core: RecurrentCore) -> None:
    strategy, anchor = _strategy(core), _anchor(core)
    wrapped = DifferentialPrivacyClientSideFixedClipping(strategy, 0.0, 2.0, num_sampled_clients=3)
    messages = list(
        wrapped.configure_train(1, params_to_record(anchor), ConfigRecord(), FakeGrid([101, 102, 103]))
    )
    assert len(messages) == 3
    for m in messages:
        assert len(m.content.array_records) == 1 and len(m.content.config_records) == 1
        assert 2.0 in m.content.config_records[CONFIG].values()


def test_the_reply_codec_round_trips_an_update(core: RecurrentCore) -> None:
    anchor = _anchor(core)
    instruction = Message(RecordDict({ARRAYS: ArrayRecord(), CONFIG: ConfigRecord()}), 5, MessageType.TRAIN)
    reply = _reply(instruction, anchor, 2, 17)
    assert isinstance(reply.content.metric_records["metrics"], MetricRecord)
    strategy = FleetMergeStrategy(core.permutation_spec(), RoundConfig("fedavg", 1), seed=0, num_robots=3)
    updates, rejected = strategy.decode_replies([reply])
    assert not rejected and updates[0].robot == 2 and updates[0].num_samples == 17
    assert all(torch.equal(updates[0].params[k], anchor[k]) for k in anchor)


def test_the_server_refuses_what_bad_nodes_send_and_merges_the_honest_rest(core: RecurrentCore) -> None:
    """Issue 31: a self-reported 10^15 examples, an update of 1e30, a reply delivered twice and a node
    outside the robot mapping were each merged; the defaults refuse all four, with the reason."""
    # Prepare: six nodes answered the query with 10 samples each; node 106 is then unknown
    nodes = {100 + i: i - 1 for i in range(1, 7)}
    strategy = FleetMergeStrategy(
        core.permutation_spec(), RoundConfig("fedavg", 3), seed=7, num_robots=6, robot_of_node=nodes,
        known_samples=dict.fromkeys(range(6), 10),
    )  # fmt: skip
    anchor = _anchor(core)
    messages = strategy.configure_train(1, params_to_record(anchor), ConfigRecord(), FakeGrid(nodes))
    sent = {m.metadata.dst_node_id: m for m in messages}
    del strategy.robot_of_node[106]
    moved = {i: {k: v + i for k, v in anchor.items()} for i in (1, 2, 3)}
    replies = [
        _reply(sent[101], moved[1], 0, 10),
        _reply(sent[102], moved[3], 1, 10),
        _reply(sent[103], moved[2], 2, 10),
        _reply(sent[104], {k: torch.full_like(v, 1e30) for k, v in anchor.items()}, 3, 10),
        _reply(sent[105], moved[3], 4, 10**15),
        _reply(sent[101], moved[1], 0, 10),  # delivered twice
        _reply(sent[106], moved[3], 0, 10),  # claims to be robot 0
    ]
    # Execute
    arrays, metrics = strategy.aggregate_train(1, replies)
    # Assert: the mean of the three honest robots (anchor + 2), four refusals with their reasons
    assert arrays is not None and metrics is not None and metrics["rejected"] == 4
    merged = record_to_params(arrays)
    assert all(torch.allclose(merged[k], anchor[k] + 2) for k in anchor)
    assert strategy.current is not None
    reasons = " | ".join(x["reason"] for x in strategy.current.record["rejected"])
    for words in ("node 106 holds none of the fleet's robots", "robot 3: moved",
                  "robot 4: claims 1000000000000000 samples but holds 10", "robot 0: a second update"):  # fmt: skip
        assert words in reasons, words


def _three_robots_moved(
    core: RecurrentCore, moves: tuple[float, float, float], **options: Any
) -> tuple[dict[str, torch.Tensor], dict[str, Any], dict[str, torch.Tensor]]:
    """One round of three robots whose updates moved every weight by ``moves`` from the anchor: the
    merged weights, the round's record, and the anchor."""
    strategy = FleetMergeStrategy(
        core.permutation_spec(), RoundConfig("fedavg", 3), seed=7, num_robots=3,
        robot_of_node={101: 0, 102: 1, 103: 2}, **options,
    )  # fmt: skip
    anchor = _anchor(core)
    sent = _round(strategy, anchor)
    replies = [_reply(sent[node], {k: v + move for k, v in anchor.items()}, robot, 10)
               for robot, (node, move) in enumerate(zip((101, 102, 103), moves, strict=True))]  # fmt: skip
    arrays, _ = strategy.aggregate_train(1, replies)
    assert arrays is not None and strategy.current is not None
    return record_to_params(arrays), strategy.current.record, anchor


def test_a_robust_rule_runs_on_flower_and_its_round_record_says_what_it_did(core: RecurrentCore) -> None:
    # norms 1, 2 and 30 (x the model's size): the bound scales 30 to 4, then clip takes it to 2
    merged, record, anchor = _three_robots_moved(core, (1, 2, 30), merge=MergeSettings(aggregate="clip"))
    assert record["aggregate/clipped"] == 1 and record["accepted"] == [0, 1, 2]
    assert all(torch.allclose(merged[k], anchor[k] + 5 / 3, atol=1e-5) for k in anchor)


def test_the_update_bound_runs_on_flower_and_its_round_record_names_the_robot(core: RecurrentCore) -> None:
    # distances 1, 2 and 50 (x the model's size): 50 is scaled to 4, 2x the median
    merged, record, anchor = _three_robots_moved(core, (1, 2, 50))
    assert [x["robot"] for x in record["bounded"]] == [2] and record["accepted"] == [0, 1, 2]
    assert all(torch.allclose(merged[k], anchor[k] + 7 / 3, atol=1e-4) for k in anchor)


def test_a_fleet_short_of_nodes_is_told_what_to_change(caplog: pytest.LogCaptureFixture) -> None:
    from fleetmerge.flower.server_app import wait_for_nodes

    with caplog.at_level(logging.WARNING), pytest.raises(TimeoutError) as err:
        wait_for_nodes(FakeGrid([101, 102]), 3, timeout=1.2, advise_after=0.4)  # type: ignore[arg-type]
    assert "2 of 3 robots connected within 1 s" in str(err.value)
    assert "--federation-config num-supernodes=3" in str(err.value) and "fleet.robots=2" in str(err.value)
    assert sum("still waiting for robots" in r.message for r in caplog.records) == 1
    assert wait_for_nodes(FakeGrid([101, 102, 103]), 3, timeout=1.0) == [101, 102, 103]  # type: ignore[arg-type]


def test_a_regmean_round_on_flower_solves_on_the_gram_matrices_the_nodes_sent(core: RecurrentCore) -> None:
    """Issue 28 on Flower: each node is told the seed of its windows, aligns its update there and
    sends its Gram matrices beside its weights; the server solves on them (the in-process round's
    own merge), and refuses a node whose Gram matrices are missing or not finite."""
    from fleetmerge.fleet.probes import round_probe_seed
    from fleetmerge.merge.activations import least_squares_merge
    from fleetmerge.merge.result import normalise_weights

    # Prepare: three robots' updates and their Grams (random symmetric matrices); robot 2 spoils its own
    strategy, anchor = _strategy(core, "regmean"), _anchor(core)
    sent = _round(strategy, anchor)
    for node, robot in {101: 0, 102: 1, 103: 2}.items():
        assert sent[node].content.config_records[CONFIG]["probe-seed"] == round_probe_seed(7, robot)
    updates = gram_updates(anchor, torch.Generator().manual_seed(3), 0.1, [10, 20, 30])
    spoiled = [updates[0], updates[1], Update(2, updates[2].params, 30, {}, {})]
    replies = [Message(update_to_content(u), reply_to=sent[101 + u.robot]) for u in spoiled]
    # Execute
    arrays, metrics = strategy.aggregate_train(1, replies)
    # Assert: the solve over robots 0 and 1, robot 2 refused with the reason, the Grams' bytes counted
    assert arrays is not None and metrics is not None and metrics["rejected"] == 1
    merged = record_to_params(arrays)
    expected, solved = least_squares_merge(
        core.permutation_spec(), [u.params for u in updates[:2]], [u.grams for u in updates[:2]],
        normalise_weights([10.0, 20.0], 2),
    )  # fmt: skip
    assert solved and all(torch.equal(merged[k], expected[k]) for k in expected)
    assert strategy.current is not None
    record = strategy.current.record
    assert "robot 2: sent no Gram matrices" in record["rejected"][0]["reason"]
    gram_bytes = sum(g.numel() * 8 for g in updates[0].grams.values())
    assert record["comm/per_robot"]["0"]["up"] > gram_bytes
    nan = {k: torch.full_like(g, float("nan")) for k, g in updates[2].grams.items()}
    reply = Message(update_to_content(Update(2, updates[2].params, 30, {}, nan)), reply_to=sent[103])
    updates_back, rejected = strategy.decode_replies([reply])
    assert not rejected and updates_back[0].grams.keys() == nan.keys()  # decoded; refused at the merge
    strategy.configure_train(2, arrays, ConfigRecord(), FakeGrid([101, 102, 103]))
    strategy.aggregate_train(2, [reply, *replies[:2]])
    assert "robot 2: the Gram matrix of" in strategy.current.record["rejected"][0]["reason"]


def _flipped_replies(strategy: FleetMergeStrategy, core: RecurrentCore) -> list[Message]:
    """Round 1's replies: robots 0 and 1 moved along a shared direction, robot 2 against it."""
    anchor = _anchor(core)
    generator = torch.Generator().manual_seed(2)
    shared = {k: torch.randn(v.shape, generator=generator) for k, v in anchor.items()}
    moved = [
        {k: v + 0.01 * (shared[k] + torch.randn(v.shape, generator=generator)) for k, v in anchor.items()}
        for _ in range(2)
    ]
    flipped = {k: anchor[k] - 0.01 * shared[k] for k in anchor}
    sent = _round(strategy, anchor)
    return [
        _reply(sent[101], moved[0], 0, 10),
        _reply(sent[102], moved[1], 1, 10),
        _reply(sent[103], flipped, 2, 10),
    ]


def test_the_direction_screen_refuses_a_flipped_reply_on_flower(core: RecurrentCore) -> None:
    """``--direction-screen`` reaches the strategy through the run's merge settings."""
    for direction, refused in ((False, 0), (True, 1)):
        strategy = _strategy(core, merge=MergeSettings(direction=direction))
        _, metrics = strategy.aggregate_train(1, _flipped_replies(strategy, core))
        assert metrics is not None and metrics["rejected"] == refused
    assert strategy.current is not None
    assert "robot 2: its change points away" in strategy.current.record["rejected"][0]["reason"]
    assert strategy.current.record["screen/min_cosine"] < 0


def test_the_direction_memory_reaches_the_strategy_and_judges_the_running_means(core: RecurrentCore) -> None:
    """``--direction-memory``: the strategy's server half remembers every robot's change, as in process."""
    from fleetmerge.fleet.direction import DirectionMemory

    memory = DirectionMemory(0.9)
    strategy = _strategy(core, merge=MergeSettings(direction=True), memory=memory)
    _, metrics = strategy.aggregate_train(1, _flipped_replies(strategy, core))
    assert metrics is not None and metrics["rejected"] == 1 and memory.counts == {0: 1, 1: 1, 2: 1}
    assert strategy.current is not None
    assert (
        "robot 2: its running mean of changes points away" in strategy.current.record["rejected"][0]["reason"]
    )


def test_the_agreement_rule_reaches_the_strategy_and_judges_the_robots_by_each_other(
    core: RecurrentCore,
) -> None:
    """``--direction-rule agreement``: the strategy's server half keeps every pair's running cosine."""
    from fleetmerge.fleet.direction import AgreementMemory

    memory = AgreementMemory(0.9)
    strategy = _strategy(core, merge=MergeSettings(direction=True), memory=memory)
    _, metrics = strategy.aggregate_train(1, _flipped_replies(strategy, core))
    assert metrics is not None and metrics["rejected"] == 1 and int(memory.counts[0, 2]) == 1
    assert strategy.current is not None
    record = strategy.current.record
    assert "robot 2: its changes point away from the other robots'" in record["rejected"][0]["reason"]
    assert record["screen/min_cosine"] < 0


def test_the_holders_rule_on_flower_takes_each_robots_tasks_from_the_fleets_data(tmp_path: Path) -> None:
    """The server's ``holders`` judges: the tasks of each robot's data where the data is here, and
    what each node reported where the robots hold their own files (one reported task each here)."""
    from fleetmerge.benchmarks.hdf5 import HDF5Fleet
    from fleetmerge.benchmarks.presets import resolve_config
    from fleetmerge.benchmarks.registry import make_benchmark
    from fleetmerge.flower.server_app import RobotInfo, robot_tasks
    from fleetmerge.flower.settings import FlowerSettings

    config = resolve_config("digits", "smoke", {"device": "cpu"})
    settings = FlowerSettings(config, 0, "fedavg", str(tmp_path / "run"), str(tmp_path / "cache"))
    benchmark = make_benchmark(config)
    data = benchmark.prepare(tmp_path / "cache", 0)
    assert robot_tasks(benchmark, {}, settings) == {d.robot: frozenset(d.tasks) for d in data.robots}
    infos = {0: RobotInfo(3, 2, ("lift",), 10), 1: RobotInfo(3, 2, ("can",), 10)}
    assert robot_tasks(HDF5Fleet(robots=2), infos, settings) == {0: {"lift"}, 1: {"can"}}


def test_the_round_record_holds_the_robots_own_seconds_apart_from_the_round(core: RecurrentCore) -> None:
    strategy, anchor = _strategy(core), _anchor(core)
    sent = _round(strategy, anchor)
    replies = [
        Message(update_to_content(Update(robot, anchor, 10, {"robot/seconds": s})), reply_to=sent[node])
        for node, robot, s in ((101, 0, 0.25), (102, 1, 0.5), (103, 2, 1.0))
    ]
    strategy.aggregate_train(1, replies)
    assert strategy.current is not None
    record = strategy.current.record
    assert record["time/robots_s"] == pytest.approx(1.75) and record["time/robot_max_s"] == pytest.approx(1.0)


class LateGrid(FakeGrid):
    """A grid whose replies reach the SuperLink ``delays`` seconds after the push, one per message."""

    def __init__(self, delays: list[float]) -> None:
        super().__init__([101])
        self.delays, self.pushed, self.pulls = delays, 0.0, 0

    def push_messages(self, messages: Iterable[Message]) -> list[str]:
        self.pushed = time.monotonic()
        return [f"m{i}" for i, _ in enumerate(messages)]

    def pull_messages(self, message_ids: Iterable[str]) -> list[Message]:
        self.pulls += 1
        ready = time.monotonic() - self.pushed
        out = []
        for m in message_ids:
            if ready >= self.delays[int(m[1:])]:
                reply = Message(RecordDict(), dst_node_id=101, message_type=MessageType.TRAIN)
                reply.metadata.__dict__["_reply_to_message_id"] = m
                out.append(reply)
        return out


def test_the_server_takes_a_rounds_replies_soon_after_the_last_arrives(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    from flwr.superlink.grid import InMemoryGrid

    from fleetmerge.flower.server_app import DEPLOYED_REPLY_POLL_S, SIMULATED_REPLY_POLL_S, prompt_grid

    class NoState:  # the in-memory grid asks its factory for a state when it is built, nothing more
        def state(self) -> None:
            return None

    assert prompt_grid(InMemoryGrid(NoState())).interval == SIMULATED_REPLY_POLL_S  # type: ignore[arg-type]
    assert prompt_grid(LateGrid([0.0])).interval == DEPLOYED_REPLY_POLL_S == 0.1  # type: ignore[arg-type]
    sleeps: list[float] = []
    real_sleep = time.sleep
    monkeypatch.setattr(time, "sleep", lambda s: (sleeps.append(s), real_sleep(s))[1])
    late = LateGrid([0.05, 0.3])  # Flower's deployed grid would look again only after 3 s
    grid = prompt_grid(late, 0.02)  # type: ignore[arg-type]
    replies = grid.send_and_receive([Message(RecordDict(), 101, MessageType.TRAIN)] * 2, timeout=10)
    assert sorted(r.metadata.reply_to_message_id for r in replies) == ["m0", "m1"]
    assert set(sleeps) == {0.02} and late.pulls == len(sleeps) + 1  # looked every 20 ms, not every 3 s
    assert grid.get_node_ids() == [101]  # everything else is the grid's own
    never = prompt_grid(LateGrid([99.0]), 0.02)  # type: ignore[arg-type]
    assert list(never.send_and_receive([Message(RecordDict(), 101, MessageType.TRAIN)], timeout=0.1)) == []
