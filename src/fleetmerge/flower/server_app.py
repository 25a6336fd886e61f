"""The fleet's server as a Flower ``ServerApp``: discover robots, pool moments, run rounds, checkpoint.

Every round's global weights and record go to the run directory's :class:`RunStore` under the
in-process fleet's names (``seed_0/fleet_merge/round_0003``); a restarted ServerApp with the same
run config resumes after the last checkpointed round. Round ``r``'s robots, seeds and merge are
those of :func:`fleetmerge.fleet.rounds.run_rounds`, so both give the same weights. Flower's
``Strategy.start`` calls the rounds, so that Flower's strategy wrappers (server-side DP) compose
with them; what a round does is the fleet's one code: the sampling (``choose_robots``), the robot
step (``fleet.robot.robot_step`` on the ClientApp), the server half (``fleet.rounds.server_merge``),
the record (``fleet.server.round_record``), when to score (``eval_due``) and how a round is stored
(``store_round``).
"""

from __future__ import annotations

import logging
import os
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from flwr.app import ArrayRecord, ConfigRecord, Context, Message, MessageType, MetricRecord, RecordDict
from flwr.serverapp import Grid, ServerApp
from flwr.serverapp.strategy import DifferentialPrivacyServerSideFixedClipping, Strategy

from fleetmerge.comm.channel import Channel
from fleetmerge.fleet.benchmark import Benchmark, FleetData
from fleetmerge.fleet.phases import method_record
from fleetmerge.fleet.robot import RoundConfig, derive_seed
from fleetmerge.fleet.rounds import direction_memory, eval_due, store_round, stored_rounds, totals
from fleetmerge.fleet.server import ServerOptimiser
from fleetmerge.fleet.store import RunStore
from fleetmerge.flower.codec import (
    ARRAYS,
    CONFIG,
    SCORE,
    as_int,
    normalizer_to_record,
    params_to_record,
    record_to_normalizer,
    record_to_params,
)
from fleetmerge.flower.settings import FlowerSettings
from fleetmerge.flower.strategy import FleetMergeStrategy
from fleetmerge.flower.summary import ensure_run_config, write_summary
from fleetmerge.policies import (
    Normalizer,
    RecurrentCore,
    RecurrentPolicy,
    write_text_atomic,
)
from fleetmerge.policies.normalizer import pool_fleet_moments
from fleetmerge.symmetry.spec import Params
from fleetmerge.threads import with_cpu_threads

log = logging.getLogger(__name__)

PID_FILE = "flower-serverapp.pid"


def initial_global(benchmark: Benchmark, seed: int) -> Params:
    """Round 0's global weights: exactly ``Fleet.new_core("global")`` of the in-process fleet."""
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(derive_seed(seed, "init", "global"))
        core = RecurrentCore(benchmark.policy_config())
    return {k: v.detach().clone() for k, v in core.state_dict().items()}


NODES_ADVICE = (
    "the fleet has {count} robots and {have} nodes are connected: under `flwr run` give the federation as "
    "many SuperNodes (`--federation-config num-supernodes={count}`), or the fleet as many robots "
    "(`--run-config fleet.robots={have}`); in a deployment, start the missing SuperNodes"
)


def wait_for_nodes(grid: Grid, count: int, timeout: float, advise_after: float = 10.0) -> list[int]:
    """Node ids once ``count`` nodes are connected; ``TimeoutError`` after ``timeout`` seconds. After
    ``advise_after`` seconds short of nodes, a warning says what to change (once)."""
    start = time.monotonic()
    advised = False
    while len(nodes := sorted(grid.get_node_ids())) < count:
        waited = time.monotonic() - start
        if waited > timeout:
            advice = NODES_ADVICE.format(count=count, have=len(nodes))
            raise TimeoutError(f"{len(nodes)} of {count} robots connected within {timeout:.0f} s; {advice}")
        if waited > advise_after and not advised:
            log.warning("still waiting for robots: %s", NODES_ADVICE.format(count=count, have=len(nodes)))
            advised = True
        time.sleep(0.5)
    return nodes


QUERY_ATTEMPTS = 2
"""Times the server asks a node that has not answered the first query (a slow or restarted node)."""


def ask_nodes(
    grid: Grid,
    nodes: list[int],
    timeout: float,
    attempts: int = QUERY_ATTEMPTS,
    content: Callable[[], RecordDict] = lambda: RecordDict({"config": ConfigRecord()}),
    kind: str = MessageType.QUERY,
) -> list[Message]:
    """Each node's reply to the query (or to a message of ``kind`` with ``content()``), asking
    again those that did not answer within ``timeout``.

    A node that drops the message (restarted, or its worker lost it) or that is still starting
    (a simulation's actors on a saturated machine) gets another query and another ``timeout``
    instead of failing the run. Replies with an error are returned as they are, for the caller.
    """
    replies: dict[int, Message] = {}
    for attempt in range(attempts):
        waiting = [n for n in nodes if n not in replies]
        if not waiting:
            break
        if attempt:
            log.warning(
                "nodes %s did not answer the %s within %.0f s: asking them again", waiting, kind, timeout
            )
        asks = [Message(content(), n, kind) for n in waiting]
        for reply in grid.send_and_receive(asks, timeout=timeout):
            replies.setdefault(reply.metadata.src_node_id, reply)
    return [replies[n] for n in nodes if n in replies]


@dataclass(frozen=True)
class RobotInfo:
    """What a node said of its robot's data in its reply to the query."""

    obs_dim: int
    action_dim: int
    tasks: tuple[str, ...]
    """Its tasks, for a node that holds its own file of an hdf5 fleet (else none)."""
    pooling_bytes: int
    """The bytes its training data would take to pool."""


def discover_robots(
    grid: Grid, settings: FlowerSettings, loss_kind: str, *, wait_for: int | None = None
) -> tuple[dict[int, int], tuple[Normalizer, Normalizer | None] | None, dict[int, int], dict[int, RobotInfo]]:
    """Ask every node which robot it holds and its moments; pool them in robot order.

    Returns the node -> robot map, the pooled moments, each robot's sample count as it reported
    it (the server refuses an update that later claims more: ``fleet.server.screen_updates``) and
    what each said of its data (:class:`RobotInfo`).

    With ``wait_for`` (a resumed run) only that many nodes must be connected, and the pooled
    moments are ``None`` unless every robot answered.
    """
    robots = settings.config.robots
    nodes = wait_for_nodes(grid, wait_for or robots, settings.connect_timeout)
    replies = ask_nodes(grid, nodes, settings.connect_timeout)
    robot_of_node: dict[int, int] = {}
    moments: dict[int, tuple[Normalizer, Normalizer]] = {}
    infos: dict[int, RobotInfo] = {}
    for reply in replies:
        if reply.has_error():
            raise RuntimeError(f"node {reply.metadata.src_node_id} failed the query: {reply.error.reason}")
        info = reply.content.config_records["robot"]
        robot = as_int(info["robot"])
        if robot in moments or not 0 <= robot < robots:
            raise ValueError(
                f"node {reply.metadata.src_node_id} claims robot {robot}: duplicate or out of range"
            )
        obs, act = record_to_normalizer("obs", info), record_to_normalizer("act", info)
        assert obs is not None and act is not None
        robot_of_node[reply.metadata.src_node_id] = robot
        moments[robot] = (obs, act)
        infos[robot] = RobotInfo(
            as_int(info["obs-dim"]), as_int(info["action-dim"]),
            tuple(str(t) for t in info.get("tasks", [])), as_int(info["pooling-bytes"]),  # type: ignore[union-attr]
        )  # fmt: skip
    missing = sorted(set(range(robots)) - set(moments))
    if missing and wait_for is None:
        raise RuntimeError(
            f"robots {missing} did not answer the query ({QUERY_ATTEMPTS} tries of "
            f"{settings.connect_timeout:.0f} s); every robot must join round 1: check that their "
            "SuperNodes run, or give slow nodes longer with --connect-timeout"
        )
    samples = {robot: obs.count for robot, (obs, _) in moments.items()}
    if missing:
        return robot_of_node, None, samples, infos
    ordered = [moments[i] for i in range(robots)]
    labels, screen = [f"robot {i}" for i in range(robots)], settings.config.screen
    obs_norm, _ = pool_fleet_moments("observation", [m[0] for m in ordered], labels, screen=screen)
    act_norm = None
    if loss_kind != "ce_last":
        act_norm, _ = pool_fleet_moments("action", [m[1] for m in ordered], labels, screen=screen)
    return robot_of_node, (obs_norm, act_norm), samples, infos


def completed_rounds(store: RunStore, settings: FlowerSettings) -> list[dict[str, Any]]:
    """Records of the rounds already checkpointed, in order (stops at the first gap), under the
    in-process fleet's names."""
    return stored_rounds(
        store, lambda r: settings.key(settings.method, f"round_{r:04d}"), settings.config.rounds
    )


def fleet_normalizers(
    grid: Grid, settings: FlowerSettings, store: RunStore, loss_kind: str, *, resumed: bool
) -> tuple[dict[int, int], tuple[Normalizer, Normalizer | None], dict[int, int], dict[int, RobotInfo]]:
    """Node -> robot map, the pooled normalisers (stored at the first start, reloaded on resume),
    each connected robot's sample count and what it said of its data."""
    name = settings.key(settings.method, "flower_normalizers")
    saved = store.record(name)
    wait_for = settings.min_robots if resumed and saved is not None else None
    robot_of_node, norms, samples, infos = discover_robots(grid, settings, loss_kind, wait_for=wait_for)
    if saved is not None:
        obs = record_to_normalizer("obs", saved)
        assert obs is not None
        return robot_of_node, (obs, record_to_normalizer("act", saved)), samples, infos
    assert norms is not None
    store.save(name, None, normalizer_to_record("obs", norms[0]) | normalizer_to_record("act", norms[1]))
    return robot_of_node, norms, samples, infos


FLEET_RECORD = "flower_fleet"
"""A fleet on the robots: the widths, tasks and pooling bytes its nodes reported (per seed and
method, stored at the first start, reread on resume and for the summary)."""


def fleet_on_nodes(
    benchmark: Benchmark, infos: dict[int, RobotInfo], store: RunStore, settings: FlowerSettings
) -> Benchmark:
    """The benchmark the server runs. An hdf5 fleet whose robots hold their files (no ``--data``)
    takes its widths and tasks from its nodes' replies; an hdf5 fleet with data here is checked
    against them (a node's own file of other widths is refused by name); others are as they are."""
    from fleetmerge.benchmarks.hdf5 import HDF5Fleet

    if not isinstance(benchmark, HDF5Fleet):
        return benchmark
    name = settings.key(settings.method, FLEET_RECORD)
    if not benchmark.on_robots:
        policy = benchmark.policy_config()
        for robot, info in sorted(infos.items()):
            if (info.obs_dim, info.action_dim) != (policy.obs_dim, policy.action_dim):
                raise ValueError(
                    f"robot {robot}'s node holds observations {info.obs_dim} wide and actions "
                    f"{info.action_dim} wide, but the fleet's files here give {policy.obs_dim} and "
                    f"{policy.action_dim}: the node's file has other keys (--obs-keys) than the server's"
                )
        return benchmark
    saved = store.record(name)
    if saved is None:
        robots = range(benchmark.robots)
        missing = [i for i in robots if i not in infos]
        if missing:
            raise RuntimeError(
                f"robots {missing} did not answer the query, and a fleet on the robots takes its policy's "
                "widths from every robot's file: start their SuperNodes and submit the run again"
            )
        widths = {(infos[i].obs_dim, infos[i].action_dim) for i in robots}
        if len(widths) > 1:
            each = {i: (infos[i].obs_dim, infos[i].action_dim) for i in robots}
            raise ValueError(
                f"the robots' files give (observation, action) widths {each}: one policy reads them "
                "all; choose keys every file has (--obs-keys)"
            )
        tasks = [infos[i].tasks[0] if infos[i].tasks else "" for i in robots]
        saved = {"widths": list(widths.pop()), "tasks": tasks,
                 "pooling_bytes": sum(infos[i].pooling_bytes for i in robots)}  # fmt: skip
        joined = benchmark.joined(tuple(saved["widths"]), tasks)
        store.save(name, None, saved)
        return joined
    return benchmark.joined(tuple(saved["widths"]), saved["tasks"])


def robot_tasks(
    benchmark: Benchmark, infos: dict[int, RobotInfo], settings: FlowerSettings
) -> dict[int, frozenset[str]]:
    """Robot -> its tasks, for the direction screen's ``holders`` rule: as its node reported them
    for a fleet whose robots hold their files, else as the fleet's data here says."""
    from fleetmerge.benchmarks.hdf5 import HDF5Fleet

    if isinstance(benchmark, HDF5Fleet) and benchmark.on_robots:
        return {robot: frozenset(info.tasks) for robot, info in infos.items()}
    data = benchmark.prepare(Path(settings.cache), settings.seed)
    return {d.robot: frozenset(d.tasks) for d in data.robots}


def fleet_reported(store: RunStore, settings: FlowerSettings) -> dict[str, Any] | None:
    """What the nodes of a fleet on the robots reported: ``widths``, ``tasks`` and
    ``pooling_bytes`` (``None``: the fleet's data is here)."""
    return store.record(settings.key(settings.method, FLEET_RECORD))


Scores = Callable[[Params], dict[str, float]]
"""A global model -> its score on each task it was scored on."""


class NodeScores:
    """A global model scored by the nodes, each on its own held-out demos (a fleet whose robots
    hold their files): every connected node is asked, again if it does not answer."""

    def __init__(
        self,
        grid: Grid,
        robot_of_node: dict[int, int],
        norms: tuple[Normalizer, Normalizer | None],
        timeout: float,
        tasks: Sequence[str],
    ) -> None:
        self.grid, self.robot_of_node, self.norms, self.timeout = grid, robot_of_node, norms, timeout
        self.tasks = list(tasks)

    def __call__(self, params: Params) -> dict[str, float]:
        moments = normalizer_to_record("obs", self.norms[0]) | normalizer_to_record("act", self.norms[1])

        def content() -> RecordDict:
            config = ConfigRecord({SCORE: True, **moments})
            return RecordDict({ARRAYS: params_to_record(params), CONFIG: config})

        nodes = sorted(self.robot_of_node)
        scores: dict[str, float] = {}
        for reply in ask_nodes(self.grid, nodes, self.timeout, content=content, kind=MessageType.EVALUATE):
            node = reply.metadata.src_node_id
            if reply.has_error():
                log.warning("node %d did not score the policy: %s", node, reply.error.reason)
                continue
            record = reply.content.config_records[SCORE]
            if as_int(record["robot"]) != self.robot_of_node[node]:
                log.warning("node %d scored as robot %s, not its own: dropped", node, record["robot"])
                continue
            scores |= dict(zip(map(str, record["tasks"]), map(float, record["scores"]), strict=True))  # type: ignore[arg-type]
        return scores

    def require_all(self, scores: dict[str, float]) -> None:
        """Refuse a final score that misses a task: its node did not answer."""
        missing = sorted(set(self.tasks) - set(scores))
        if missing:
            raise RuntimeError(
                f"the final policy has no score on tasks {missing}: their robots' nodes did not answer; "
                "start them and submit the run again (it resumes after its last round and asks again)"
            )


class Evaluator:
    """Central evaluation of a global model on the benchmark's held-out split."""

    def __init__(self, benchmark: Benchmark, data: FleetData, norms: tuple[Normalizer, Normalizer | None]):
        self.benchmark, self.data, self.norms = benchmark, data, norms

    def __call__(self, params: Params) -> dict[str, float]:
        core = RecurrentCore(self.benchmark.policy_config())
        core.load_state_dict(params)
        core.eval()
        policy = RecurrentPolicy(core, *self.norms)
        return self.benchmark.evaluate(policy, sorted(self.data.task_owner), self.data)


class Checkpointer:
    """Flower's per-round ``evaluate_fn``: evaluate when due, then checkpoint the round."""

    def __init__(
        self,
        settings: FlowerSettings,
        store: RunStore,
        strategy: FleetMergeStrategy,
        evaluator: Scores | None,
    ) -> None:
        self.settings, self.store, self.strategy, self.evaluator = settings, store, strategy, evaluator

    def __call__(self, server_round: int, arrays: ArrayRecord) -> MetricRecord | None:
        if server_round == 0:
            return None
        r = self.strategy.fleet_round(server_round)
        state = self.strategy.current
        record = dict(state.record) if state is not None and state.round == r else {}
        if not record:  # a wrapper (e.g. DP with an error reply) skipped aggregation
            record = {"round": r, "robots": [], "accepted": [], "rejected": [], "skipped": True}
            record |= {"comm/bytes_down": 0, "comm/bytes_up": 0, "train/loss": float("nan")}
        params = record_to_params(arrays)
        if self.evaluator is not None and eval_due(self.settings.config, r):
            record["eval/score_mean"] = float(np.mean(list(self.evaluator(params).values())))
        record["wall_s"] = time.perf_counter() - state.started if state is not None else 0.0
        method = self.settings.method
        channel = self.strategy.channel
        if channel is not None:  # the server's side of the compression, stored before the round
            self.store.save(self.settings.key(method, f"channel_{r:04d}"), *channel.state())
        store_round(self.store, lambda i: self.settings.key(method, f"round_{i:04d}"), r, params, record)
        if channel is not None and r:
            self.store.remove(self.settings.key(method, f"channel_{r - 1:04d}"))
        log.info("round %d checkpointed: accepted %s", r, record["accepted"])
        return MetricRecord({k: v for k, v in record.items() if k.startswith("eval/")})


def resume_channel(store: RunStore, settings: FlowerSettings, channel: Channel, r: int) -> None:
    """The server's compression state after round ``r``. The nodes of a restarted run hold nothing
    (their ``Context.state`` belongs to the run they were in): each gets the whole broadcast in the
    first round, and their residuals start again from zero (docs/compression.md)."""
    name = settings.key(settings.method, f"channel_{r:04d}")
    record = store.record(name)
    if record is None:
        raise RuntimeError(f"the run's compression state after round {r} is missing ({name})")
    channel.load(store.params(name), record)
    channel.synced.clear()


def build_strategy(
    settings: FlowerSettings,
    base: FleetMergeStrategy,
) -> Strategy:
    """The strategy Flower runs: ``base``, wrapped in server-side DP when ``dp_noise >= 0``."""
    if settings.dp_noise < 0:
        return base
    return DifferentialPrivacyServerSideFixedClipping(
        base, settings.dp_noise, settings.dp_clip, num_sampled_clients=max(1, len(base.robot_of_node))
    )


def run_server(grid: Grid, settings: FlowerSettings) -> tuple[dict[str, Any], Benchmark]:
    """The whole run of one seed and method; returns (and stores) its result record, with the
    benchmark it ran (a fleet on the robots: joined from what their nodes reported)."""
    from fleetmerge.benchmarks.registry import make_benchmark

    out = Path(settings.out)
    out.mkdir(parents=True, exist_ok=True)
    write_text_atomic(str(os.getpid()), out / PID_FILE)
    cfg, store = settings.config, RunStore(out)
    benchmark = make_benchmark(cfg)
    done = completed_rounds(store, settings)
    robot_of_node, norms, samples, infos = fleet_normalizers(
        grid, settings, store, benchmark.loss_kind, resumed=bool(done)
    )
    benchmark = fleet_on_nodes(benchmark, infos, store, settings)
    if done:
        params = store.params(settings.key(settings.method, f"round_{len(done) - 1:04d}"))
        log.info("resuming %s after round %d", settings.method, len(done) - 1)
    else:
        params = initial_global(benchmark, settings.seed)
    round_cfg = RoundConfig(
        settings.method, cfg.local_steps, cfg.round_train, cfg.round_align, cfg.align_on_robot
    )
    server = ServerOptimiser(
        cfg.server, store, lambda r: settings.key(settings.method, f"server_{r:04d}"), cfg.rounds
    )
    server.resume(len(done))
    memory = direction_memory(
        cfg, store, lambda r: settings.key(settings.method, f"direction_{r:04d}"), len(done),
        lambda: robot_tasks(benchmark, infos, settings),
    )  # fmt: skip
    base = FleetMergeStrategy(
        RecurrentCore(benchmark.policy_config()).permutation_spec(), round_cfg, seed=settings.seed,
        num_robots=cfg.robots, fraction=cfg.fraction, robot_of_node=robot_of_node, normalizers=norms,
        round_offset=len(done), min_robots=settings.min_robots, fraction_evaluate=settings.fraction_evaluate,
        server=server, known_samples=samples, merge=cfg.merge_settings, compression=cfg.compress,
        memory=memory,
    )  # fmt: skip
    if done and base.channel is not None:
        resume_channel(store, settings, base.channel, len(done) - 1)
    evaluator: Scores
    reported = fleet_reported(store, settings)
    if reported is not None:  # the robots hold the data: they score
        evaluator = NodeScores(grid, robot_of_node, norms, settings.round_timeout, reported["tasks"])
    else:
        evaluator = Evaluator(benchmark, benchmark.prepare(Path(settings.cache), settings.seed), norms)
    checkpoint = Checkpointer(settings, store, base, evaluator if settings.central_eval else None)
    if len(done) < cfg.rounds:
        result = build_strategy(settings, base).start(
            grid, params_to_record(params), num_rounds=cfg.rounds - len(done),
            timeout=settings.round_timeout, evaluate_fn=checkpoint,
        )  # fmt: skip
        del result  # the checkpoints are the record of what happened
    rounds = completed_rounds(store, settings)
    if rounds:
        params = store.params(settings.key(settings.method, f"round_{len(rounds) - 1:04d}"))
    return finish(settings, store, evaluator, params), benchmark


def finish(settings: FlowerSettings, store: RunStore, evaluator: Scores, params: Params) -> dict[str, Any]:
    """The method's result record (the in-process ``run_iterative`` record), stored; refused while
    a task has no score (a node that did not answer: the run's resubmission asks again)."""
    rounds = completed_rounds(store, settings)
    comm, wall = totals(rounds)
    scores = evaluator(params)
    if isinstance(evaluator, NodeScores):
        evaluator.require_all(scores)
    record = method_record(settings.method, scores, comm, wall, rounds=len(rounds), engine="flower")
    store.save(settings.key(settings.method, "flower_result"), params, record)
    return record


SIMULATED_REPLY_POLL_S = 0.005
"""How often a server on Flower's simulation engine looks for a round's replies by default. They
arrive in the same process, so a look is a lookup in memory (Flower's in-memory grid waits 0.1 s)."""
DEPLOYED_REPLY_POLL_S = 0.1
"""How often a deployed server looks for a round's replies by default: one request to the SuperLink
(Flower's own grid waits 3 s between requests)."""


class PromptGrid(Grid):
    """``grid``, looking for a round's replies every ``interval`` seconds.

    Flower's grids wait a fixed 0.1 s (simulation) or 3 s (deployed) between looks, so a round waited
    half of that, on average, after its last reply reached the SuperLink (``perf/flower_overhead.py``,
    ``docs/results/flower_overhead.md``). Everything else is ``grid``'s own."""

    def __init__(self, grid: Grid, interval: float) -> None:
        self.grid, self.interval = grid, interval

    def set_run(self, run: Any) -> None:
        self.grid.set_run(run)

    @property
    def run(self) -> Any:
        return self.grid.run

    def create_message(self, *args: Any, **kwargs: Any) -> Message:
        return self.grid.create_message(*args, **kwargs)

    def get_node_ids(self) -> Iterable[int]:
        return self.grid.get_node_ids()

    def get_nodes(self) -> Any:
        return self.grid.get_nodes()

    def push_messages(self, messages: Iterable[Message]) -> Iterable[str]:
        return self.grid.push_messages(messages)

    def pull_messages(self, message_ids: Iterable[str]) -> Iterable[Message]:
        return self.grid.pull_messages(message_ids)

    def send_and_receive(
        self, messages: Iterable[Message], *, timeout: float | None = None
    ) -> Iterable[Message]:
        """Flower's ``send_and_receive`` (push, then pull until every reply is in or ``timeout``
        passes), looking every ``interval`` seconds."""
        waiting = set(self.push_messages(messages))
        end = time.monotonic() + (timeout or 0.0)
        replies: list[Message] = []
        while waiting and (timeout is None or time.monotonic() < end):
            got = list(self.pull_messages(waiting))
            replies += got
            waiting -= {m.metadata.reply_to_message_id for m in got}
            if waiting:
                time.sleep(self.interval)
        return replies

    def __getattr__(self, name: str) -> Any:  # whatever else a grid has (Flower's own helpers)
        if name == "grid":  # not set yet (a copy being built): no recursion
            raise AttributeError(name)
        return getattr(self.grid, name)


def prompt_grid(grid: Grid, interval: float = 0.0) -> PromptGrid:
    """``grid`` looking for replies every ``interval`` seconds (0: the default for its kind)."""
    from flwr.superlink.grid import InMemoryGrid

    if interval <= 0:
        interval = SIMULATED_REPLY_POLL_S if isinstance(grid, InMemoryGrid) else DEPLOYED_REPLY_POLL_S
    return PromptGrid(grid, interval)


def make_server_app(settings: FlowerSettings | None = None) -> ServerApp:
    """A ``ServerApp``; ``settings=None`` reads them from the run config (deployment)."""
    app = ServerApp()

    @app.main()
    @with_cpu_threads  # fleetmerge's torch threads, as in fleetmerge run (fleetmerge.threads)
    def _main(grid: Grid, context: Context) -> None:
        if settings is not None:  # simulate_fleet writes the run's files itself
            run_server(prompt_grid(grid, settings.reply_poll), settings)
            return
        deployed = FlowerSettings.from_user_config(context.run_config)
        ensure_run_config(Path(deployed.out), deployed.config)
        benchmark = run_server(prompt_grid(grid, deployed.reply_poll), deployed)[1]
        store = RunStore(Path(deployed.out))
        reported = fleet_reported(store, deployed)
        pooled = None if reported is None else int(reported["pooling_bytes"])
        summary = write_summary(
            Path(deployed.out), deployed.config, benchmark, Path(deployed.cache), pooling_bytes=pooled
        )
        if summary is None:
            log.info(
                "%s: seeds or methods are still to run; fleetmerge report shows what is done", deployed.out
            )

    return app


app = make_server_app()
"""The deployment ``ServerApp`` (``fleetmerge.flower.server_app:app``)."""
