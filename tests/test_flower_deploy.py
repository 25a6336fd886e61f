"""A real deployment on loopback: SuperLink + SuperNodes over TLS with node authentication.

Every process is started here, by its id, in its own session, and stopped in a ``finally``.
"""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field, replace
from pathlib import Path

import pytest

pytest.importorskip("flwr")

from fleetmerge.benchmarks.presets import resolve_config
from fleetmerge.benchmarks.registry import make_benchmark
from fleetmerge.cli.main import main
from fleetmerge.fleet.robot import TrainConfig
from fleetmerge.fleet.store import RunStore
from fleetmerge.flower import deploy
from fleetmerge.flower.server_app import PID_FILE
from fleetmerge.flower.settings import FlowerSettings
from fleetmerge.merge import AlignConfig
from fleetmerge.runs.run import run_fleet
from robomimic_files import robomimic_file

pytestmark = [pytest.mark.flower, pytest.mark.slow]
HOST = "127.0.0.1"


def _free_port() -> int:
    with socket.socket() as s:
        s.bind((HOST, 0))
        return int(s.getsockname()[1])


def _wait_port(port: int, timeout: float = 60.0) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        with socket.socket() as s:
            if s.connect_ex((HOST, port)) == 0:
                return
        time.sleep(0.3)
    raise TimeoutError(f"nothing listens on {HOST}:{port}")


def _stop(proc: subprocess.Popen[bytes]) -> None:
    """Stop ``proc`` and its children (its own session) by its process id."""
    if proc.poll() is not None:
        return
    try:
        os.killpg(proc.pid, signal.SIGTERM)
        proc.wait(timeout=10)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait(timeout=10)
    except ProcessLookupError:
        pass


@dataclass
class Deployment:
    """A SuperLink and one SuperNode per robot, all on loopback, TLS and node auth on."""

    root: Path
    port: int
    env: dict[str, str]
    link: subprocess.Popen[bytes] | None = None
    nodes: dict[int, subprocess.Popen[bytes]] = field(default_factory=dict)

    @property
    def address(self) -> str:
        return f"{HOST}:{self.port}"

    @property
    def certs(self) -> Path:
        return self.root / "secrets"

    def _spawn(self, args: list[str], log: str) -> subprocess.Popen[bytes]:
        out = open(self.root / log, "ab")  # noqa: SIM115 - closed with the process
        return subprocess.Popen(
            args, stdout=out, stderr=subprocess.STDOUT, env=self.env, start_new_session=True
        )

    def start_link(self) -> None:
        c = self.certs
        self.link = self._spawn(
            ["flower-superlink", "--ssl-ca-certfile", str(c / "ca.crt"), "--ssl-certfile", str(c / "server.crt"),
             "--ssl-keyfile", str(c / "server.key"), "--enable-supernode-auth",
             "--disable-runtime-dependency-installation", "--host", HOST, "--port", str(self.port)],
            "superlink.log",
        )  # fmt: skip
        _wait_port(self.port)

    node_config: Callable[[int], str] = lambda robot: f"partition-id={robot}"
    """A robot's ``--node-config``: by default, its partition of the run's benchmark."""

    def start_node(self, robot: int) -> None:
        c = self.certs
        self.nodes[robot] = self._spawn(
            ["flower-supernode", "--superlink", self.address, "--root-certificates", str(c / "ca.crt"),
             "--auth-supernode-private-key", str(c / "nodes" / f"robot_{robot}"),
             "--node-config", self.node_config(robot), "--host", HOST, "--port", str(_free_port())],
            f"supernode_{robot}.log",
        )  # fmt: skip

    def stop_all(self) -> None:
        for proc in self.nodes.values():
            _stop(proc)
        if self.link is not None:
            _stop(self.link)


@contextmanager
def deployed(tmp_path: Path, node_config: Callable[[int], str] | None = None) -> Iterator[Deployment]:
    """A SuperLink and two registered SuperNodes, stopped when the block ends."""
    bin_dir = str(Path(sys.executable).parent)
    env = {**os.environ, "FLWR_HOME": str(tmp_path / "flwr_home"), "PATH": f"{bin_dir}:{os.environ['PATH']}"}
    os.environ["FLWR_HOME"] = env["FLWR_HOME"]  # the control client in this process too
    dep = Deployment(tmp_path, _free_port(), env)
    if node_config is not None:
        dep.node_config = node_config
    deploy.write_tls_certificates(dep.certs, hosts=(HOST, "localhost"))
    keys = deploy.write_node_keys(dep.certs / "nodes", 2)
    try:
        dep.start_link()
        for robot, (_, public) in enumerate(keys):
            deploy.register_node(dep.address, dep.certs / "ca.crt", public, name=f"robot-{robot}")
            dep.start_node(robot)
        yield dep
    finally:
        dep.stop_all()
        os.environ.pop("FLWR_HOME", None)


@pytest.fixture
def deployment(tmp_path: Path) -> Iterator[Deployment]:
    with deployed(tmp_path) as dep:
        yield dep


def _settings(tmp_path: Path, **kw: object) -> FlowerSettings:
    fleet = {"robots": 2, "rounds": 2, "local_steps": 5, "seeds": (0,), "align": AlignConfig(steps=5),
             "train": TrainConfig(batch_size=16), "methods": ("fleet_merge",), "device": "cpu"}  # fmt: skip
    fleet |= kw.pop("fleet", {})  # type: ignore[arg-type]
    config = resolve_config("digits", "smoke", fleet)
    return FlowerSettings(config, 0, "fleet_merge", str(tmp_path / "run"), str(tmp_path / "cache"), **kw)  # type: ignore[arg-type]


def _wait_record(store: RunStore, name: str, timeout: float, dep: Deployment) -> dict[str, object]:
    deadline = time.monotonic() + timeout
    while (record := store.record(name)) is None:
        if time.monotonic() > deadline:
            logs = (dep.root / "superlink.log").read_text()[-3000:]
            raise TimeoutError(f"{name} not written within {timeout:.0f} s; SuperLink log tail:\n{logs}")
        time.sleep(0.5)
    return record


def test_two_rounds_of_fleet_merge_over_tls_match_the_in_process_fleet(
    deployment: Deployment, tmp_path: Path
) -> None:
    settings = _settings(tmp_path)
    app = deploy.write_app(tmp_path / "app", settings)
    deploy.submit_run(app.parent, deployment.address, deployment.certs / "ca.crt")
    store = RunStore(Path(settings.out))
    result = _wait_record(store, settings.key("fleet_merge", "flower_result"), 300, deployment)
    assert result["rounds"] == 2
    for r in range(2):
        assert store.record(settings.key("fleet_merge", f"round_{r:04d}"))["accepted"] == [0, 1]  # type: ignore[index]
    config = settings.config
    run_fleet(config, make_benchmark(config), tmp_path / "inproc", cache_dir=Path(settings.cache))
    flower = store.params(settings.key("fleet_merge", "round_0001"))
    local = RunStore(tmp_path / "inproc").params("seed_0/fleet_merge/round_0001")
    assert max(float((flower[k] - local[k]).abs().max()) for k in local) < 1e-5
    # the ServerApp wrote the run's files, as fleetmerge run does: fleetmerge report reads them
    out = Path(settings.out)
    deadline = time.monotonic() + 120
    while not (out / "summary.json").exists() and time.monotonic() < deadline:
        time.sleep(0.5)
    summary = json.loads((out / "summary.json").read_text())
    assert summary["engine"] == "flower" and summary["methods"]["fleet_merge"]["per_seed"] == [
        result["score_mean"]
    ]
    assert (
        (out / "config.json").exists() and (out / "report.md").exists() and (out / "metrics.jsonl").exists()
    )
    assert main(["report", str(out)]) == 0


def test_a_killed_supernode_and_a_restarted_serverapp(deployment: Deployment, tmp_path: Path) -> None:
    settings = _settings(tmp_path, fleet={"rounds": 4, "local_steps": 40}, round_timeout=60.0)
    app = deploy.write_app(tmp_path / "app", settings)
    ca = deployment.certs / "ca.crt"
    deploy.submit_run(app.parent, deployment.address, ca)
    store = RunStore(Path(settings.out))
    key = lambda r: settings.key("fleet_merge", f"round_{r:04d}")  # noqa: E731
    assert _wait_record(store, key(0), 300, deployment)["accepted"] == [0, 1]
    _stop(deployment.nodes[1])  # robot 1 dies while round 1 trains
    assert _wait_record(store, key(1), 120, deployment)["accepted"] == [0]
    os.kill(int((Path(settings.out) / PID_FILE).read_text()), signal.SIGKILL)  # the ServerApp dies
    time.sleep(1.0)
    done = [r for r in range(4) if store.record(key(r)) is not None]
    assert done[-1] < 3 and store.record(settings.key("fleet_merge", "flower_result")) is None
    # round 0's weights gave way to round 1's; its record would change (wall_s) were it redone
    first = (Path(settings.out) / "state" / f"{key(0)}.json").read_bytes()
    deployment.start_node(1)  # robot 1 comes back
    deploy.submit_run(app.parent, deployment.address, ca)  # the same run config: resume
    result = _wait_record(store, settings.key("fleet_merge", "flower_result"), 300, deployment)
    assert result["rounds"] == 4
    assert (Path(settings.out) / "state" / f"{key(0)}.json").read_bytes() == first
    assert store.record(key(3))["accepted"]  # type: ignore[index]


def test_robots_holding_their_own_robomimic_files_train_and_score_as_the_in_process_fleet(
    tmp_path: Path,
) -> None:
    """The server holds no data: every SuperNode names its robot's robomimic file; the widths come
    from the nodes, and the nodes score the final policy on their held-out demos."""
    files = [tmp_path / "robots" / f"lift_{robot}.hdf5" for robot in range(2)]
    files[0].parent.mkdir()
    for robot, path in enumerate(files):
        robomimic_file(path, robot)
    options = {"obs_keys": "robot0_eef_pos,object", "filter_key": "train", "valid_filter": "valid"}
    fleet = {"robots": 2, "rounds": 2, "local_steps": 5, "seeds": (0,), "train": TrainConfig(batch_size=16),
             "methods": ("fedavg",), "device": "cpu", "options": options}  # fmt: skip
    config = resolve_config("hdf5", "smoke", fleet)
    settings = FlowerSettings(config, 0, "fedavg", str(tmp_path / "run"), str(tmp_path / "server-cache"))
    own = lambda robot: f'dataset="{files[robot]}" robot={robot} cache="{tmp_path / f"node{robot}"}"'  # noqa: E731
    with deployed(tmp_path, own) as dep:
        app = deploy.write_app(tmp_path / "app", settings)
        deploy.submit_run(app.parent, dep.address, dep.certs / "ca.crt")
        store = RunStore(Path(settings.out))
        result = _wait_record(store, settings.key("fedavg", "flower_result"), 300, dep)
        out = Path(settings.out)
        deadline = time.monotonic() + 120
        while not (out / "summary.json").exists() and time.monotonic() < deadline:
            time.sleep(0.5)
    assert not (tmp_path / "server-cache").exists()  # the server read no robot's file
    here = replace(config, options={**options, "data": ",".join(map(str, files))})
    run_fleet(here, make_benchmark(here), tmp_path / "inproc", cache_dir=tmp_path / "cache")
    flower = store.params(settings.key("fedavg", "round_0001"))
    local = RunStore(tmp_path / "inproc").params("seed_0/fedavg/round_0001")
    assert max(float((flower[k] - local[k]).abs().max()) for k in local) < 1e-5
    inproc = json.loads((tmp_path / "inproc" / "summary.json").read_text())["methods"]["fedavg"]
    assert result["per_task"] == pytest.approx(inproc["per_task"], abs=1e-5)  # scored on the nodes
    summary = json.loads((out / "summary.json").read_text())
    assert (
        summary["pooling_bytes"]
        == json.loads((tmp_path / "inproc" / "summary.json").read_text())["pooling_bytes"]
    )
    assert main(["report", str(out)]) == 0
