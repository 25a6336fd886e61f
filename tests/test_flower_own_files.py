"""Your own files on the robots (issue 29, item 2): an hdf5 fleet whose SuperNodes each hold their
robot's robomimic file, and a server that holds none.

The node's handlers run here on a hand-made Flower ``Context``; the server's half on the replies they
give. The whole path over TLS is ``tests/test_flower_deploy.py``'s."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

pytest.importorskip("flwr")

from flwr.app import ConfigRecord, Context, Message, MessageType, RecordDict

from fleetmerge.benchmarks.hdf5 import HDF5Fleet
from fleetmerge.benchmarks.presets import resolve_config
from fleetmerge.cli.main import main
from fleetmerge.data import DatasetError, dataset_info, read_episodes
from fleetmerge.fleet.store import RunStore
from fleetmerge.flower.client_app import evaluate, query
from fleetmerge.flower.codec import ARRAYS, CONFIG, SCORE, normalizer_to_record, params_to_record
from fleetmerge.flower.server_app import FLEET_RECORD, RobotInfo, discover_robots, fleet_on_nodes
from fleetmerge.flower.settings import FlowerSettings
from fleetmerge.policies import RecurrentCore, RecurrentPolicy
from robomimic_files import robomimic_file

pytestmark = pytest.mark.flower

OPTIONS = {"obs_keys": "robot0_eef_pos,object", "filter_key": "train", "valid_filter": "valid"}


@pytest.fixture(autouse=True)
def task_identity(monkeypatch: pytest.MonkeyPatch) -> None:
    """Flower stamps messages with the running task's ids; outside a run, set them by hand."""
    from flwr.supercore.task_identity import TaskIdentity

    for name, value in (("_run_id", 1), ("_node_id", 0), ("_task_id", 1)):
        monkeypatch.setattr(TaskIdentity, name, value)


@pytest.fixture(scope="module")
def files(tmp_path_factory: pytest.TempPathFactory) -> list[Path]:
    root = tmp_path_factory.mktemp("robomimic")
    paths = [root / f"lift_{robot}.hdf5" for robot in range(2)]
    for robot, path in enumerate(paths):
        robomimic_file(path, robot)
    return paths


def _settings(tmp_path: Path, **options: object) -> FlowerSettings:
    """A fleet of two robots whose files are on their nodes: no ``data`` on the server."""
    config = resolve_config(
        "hdf5", "smoke", {"robots": 2, "options": {**OPTIONS, **options}, "device": "cpu"}
    )
    return FlowerSettings(config, 0, "fedavg", str(tmp_path / "run"), str(tmp_path / "server-cache"))


def _node(settings: FlowerSettings, path: Path, robot: int, cache: Path) -> Context:
    node = {"dataset": str(path), "robot": robot, "cache": str(cache)}
    return Context(1, 100 + robot, node, RecordDict(), settings.to_user_config())  # type: ignore[arg-type]


def _ask(kind: str, content: RecordDict) -> Message:
    return Message(content, 100, kind)


def test_without_data_an_hdf5_fleet_is_on_its_robots_and_runs_only_on_flower(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    fleet = HDF5Fleet(robots=2)
    assert fleet.on_robots
    for use in (fleet.policy_config, lambda: fleet.prepare(tmp_path, 0), lambda: fleet.tasks):
        with pytest.raises(ValueError, match="its robots hold their files, which only a Flower run reads"):
            use()
    with pytest.raises(ValueError, match=r"needs its data.*--robots N and no --data"):
        HDF5Fleet()
    with pytest.raises(SystemExit, match="its robots hold their files"):
        main(
            ["run", "--benchmark", "hdf5", "--robots", "2", "--preset", "smoke", "--out", str(tmp_path / "r")]
        )
    assert not (tmp_path / "r").exists()  # refused before anything was written
    app = ["flower", "app", "--app-dir", str(tmp_path / "app"), "--benchmark", "hdf5", "--robots", "2",
           "--seed", "0", "--method", "fedavg", "--out", str(tmp_path / "o"), "--cache", str(tmp_path / "c")]  # fmt: skip
    assert main(app) == 0  # the app needs no data: its nodes say where theirs is
    assert "robot=i'" in capsys.readouterr().err
    with pytest.raises(SystemExit, match="its robots hold their files"):
        main(["flower", "simulate", "--benchmark", "hdf5", "--robots", "2", "--preset", "smoke",
              "--out", str(tmp_path / "s")])  # fmt: skip


def test_a_node_reads_its_own_robomimic_file_with_the_run_s_keys_and_filters(
    files: list[Path], tmp_path: Path
) -> None:
    fleet = HDF5Fleet(robots=2, **OPTIONS)  # type: ignore[arg-type]
    own = fleet.for_node(files[1], 3)  # robot 3 of a larger fleet
    data = own.prepare(tmp_path, 0)
    (dataset,) = data.robots
    assert dataset.robot == 3 and dataset.tasks == ("lift_1",) and dataset.path.name == "robot_3.hdf5"
    assert dataset_info(dataset.path).env_meta["robot"] == 3  # the file says whose it is
    assert len(read_episodes(dataset.path)) == 6  # mask/train, not every demo
    assert len(read_episodes(dataset.path.with_name("robot_3_held_out.hdf5"))) == 2  # mask/valid
    assert (own.policy_config().obs_dim, own.policy_config().action_dim) == (5, 2)  # from the file
    assert data.task_owner == {"lift_1": 3}


def test_nodes_report_their_widths_and_tasks_and_score_on_their_held_out_demos(
    files: list[Path], tmp_path: Path
) -> None:
    settings = _settings(tmp_path)
    contexts = [_node(settings, path, robot, tmp_path / f"node{robot}") for robot, path in enumerate(files)]
    replies = [query(_ask(MessageType.QUERY, RecordDict()), c, None) for c in contexts]
    infos = [r.content.config_records["robot"] for r in replies]
    assert [(i["obs-dim"], i["action-dim"], i["tasks"]) for i in infos] == [
        (5, 2, ["lift_0"]),
        (5, 2, ["lift_1"]),
    ]
    # the same files in process: what the nodes score is what the in-process fleet scores
    here = HDF5Fleet(data=",".join(map(str, files)), **OPTIONS)  # type: ignore[arg-type]
    prepared = here.prepare(tmp_path / "here", 0)
    assert [i["pooling-bytes"] for i in infos] == [dataset_info(d.path).raw_nbytes for d in prepared.robots]
    torch.manual_seed(0)
    core = RecurrentCore(here.policy_config())
    from fleetmerge.fleet.robot import local_moments
    from fleetmerge.policies.normalizer import pool_fleet_moments

    moments = [local_moments(d) for d in prepared.robots]
    obs, _ = pool_fleet_moments("observation", [m[0] for m in moments], ["0", "1"])
    act, _ = pool_fleet_moments("action", [m[1] for m in moments], ["0", "1"])
    expected = here.evaluate(RecurrentPolicy(core, obs, act), here.tasks, prepared)
    config = ConfigRecord(
        {SCORE: True, **normalizer_to_record("obs", obs), **normalizer_to_record("act", act)}
    )
    content = RecordDict({ARRAYS: params_to_record(core.state_dict()), CONFIG: config})
    scored = {}
    for context in contexts:
        record = evaluate(_ask(MessageType.EVALUATE, content), context, None).content.config_records[SCORE]
        scored |= dict(zip(record["tasks"], record["scores"], strict=True))  # type: ignore[arg-type]
    assert scored == pytest.approx(expected, abs=1e-6)


class Nodes:
    """A grid whose nodes answer the query as the nodes of ``contexts`` do."""

    def __init__(self, contexts: list[Context]) -> None:
        self.contexts = {100 + i: c for i, c in enumerate(contexts)}

    def get_node_ids(self) -> list[int]:
        return list(self.contexts)

    def send_and_receive(self, messages: list[Message], *, timeout: float | None = None) -> list[Message]:
        return [query(m, self.contexts[m.metadata.dst_node_id], None) for m in messages]


def test_the_server_takes_the_fleet_s_widths_and_tasks_from_its_nodes_and_refuses_a_mismatch(
    files: list[Path], tmp_path: Path
) -> None:
    settings = _settings(tmp_path)
    contexts = [_node(settings, path, robot, tmp_path / f"node{robot}") for robot, path in enumerate(files)]
    robot_of_node, norms, _, infos = discover_robots(Nodes(contexts), settings, "mse")  # type: ignore[arg-type]
    assert robot_of_node == {100: 0, 101: 1} and norms is not None
    store = RunStore(tmp_path / "run")
    server = HDF5Fleet(robots=2, **OPTIONS)  # type: ignore[arg-type]
    joined = fleet_on_nodes(server, infos, store, settings)
    assert isinstance(joined, HDF5Fleet) and joined.tasks == ["lift_0", "lift_1"]
    assert (joined.policy_config().obs_dim, joined.policy_config().action_dim) == (5, 2)
    saved = store.record(settings.key("fedavg", FLEET_RECORD))
    assert saved is not None and saved["pooling_bytes"] == sum(i.pooling_bytes for i in infos.values())
    again = fleet_on_nodes(server, {}, store, settings)  # a resumed run: what was stored
    assert isinstance(again, HDF5Fleet) and again.tasks == joined.tasks
    # a node whose file gives other widths, or the same name twice
    wide = {0: infos[0], 1: RobotInfo(7, 2, ("lift_1",), 10)}
    with pytest.raises(ValueError, match=r"widths \{0: \(5, 2\), 1: \(7, 2\)\}.*--obs-keys"):
        fleet_on_nodes(server, wide, RunStore(tmp_path / "other"), settings)
    with pytest.raises(RuntimeError, match=r"robots \[1\] did not answer the query"):
        fleet_on_nodes(server, {0: infos[0]}, RunStore(tmp_path / "none"), settings)
    twice = {0: infos[0], 1: RobotInfo(5, 2, ("lift_0",), 10)}
    with pytest.raises(DatasetError, match=r"tasks \['lift_0', 'lift_0'\].*rename"):
        fleet_on_nodes(server, twice, RunStore(tmp_path / "third"), settings)
    # with the files here too, a node's own file of other widths is refused by name
    here = HDF5Fleet(data=",".join(map(str, files)), **OPTIONS)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="robot 1's node holds observations 7 wide"):
        fleet_on_nodes(here, wide, store, settings)
