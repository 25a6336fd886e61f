"""A real deployment on loopback: SuperLink + SuperNodes over TLS with node authentication.

Every process is started here, by its id, in its own session, and stopped in a ``finally``.
"""

from __future__ import annotations

import json
import os
import signal
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import replace
from pathlib import Path

import pytest

pytest.importorskip("flwr")

from fleetmerge.benchmarks.presets import resolve_config
from fleetmerge.benchmarks.registry import make_benchmark
from fleetmerge.cli.main import main
from fleetmerge.fleet.robot import TrainConfig
from fleetmerge.fleet.store import RunStore
from fleetmerge.flower import deploy
from fleetmerge.flower.loopback import Loopback, loopback, stop
from fleetmerge.flower.server_app import PID_FILE
from fleetmerge.flower.settings import FlowerSettings
from fleetmerge.merge import AlignConfig
from fleetmerge.runs.run import run_fleet
from robomimic_files import robomimic_file

pytestmark = [pytest.mark.flower, pytest.mark.slow]


@contextmanager
def deployed(tmp_path: Path, node_config: Callable[[int], str] | None = None) -> Iterator[Loopback]:
    """A SuperLink and two registered SuperNodes, stopped when the block ends."""
    with loopback(tmp_path, 2, node_config) as link:
        yield link


@pytest.fixture
def deployment(tmp_path: Path) -> Iterator[Loopback]:
    with deployed(tmp_path) as dep:
        yield dep


def _settings(tmp_path: Path, **kw: object) -> FlowerSettings:
    fleet = {"robots": 2, "rounds": 2, "local_steps": 5, "seeds": (0,), "align": AlignConfig(steps=5),
             "train": TrainConfig(batch_size=16), "methods": ("fleet_merge",), "device": "cpu"}  # fmt: skip
    fleet |= kw.pop("fleet", {})  # type: ignore[arg-type]
    config = resolve_config("digits", "smoke", fleet)
    return FlowerSettings(config, 0, "fleet_merge", str(tmp_path / "run"), str(tmp_path / "cache"), **kw)  # type: ignore[arg-type]


def _wait_record(store: RunStore, name: str, timeout: float, dep: Loopback) -> dict[str, object]:
    deadline = time.monotonic() + timeout
    while (record := store.record(name)) is None:
        if time.monotonic() > deadline:
            logs = (dep.root / "superlink.log").read_text()[-3000:]
            raise TimeoutError(f"{name} not written within {timeout:.0f} s; SuperLink log tail:\n{logs}")
        time.sleep(0.5)
    return record


def test_two_rounds_of_fleet_merge_over_tls_match_the_in_process_fleet(
    deployment: Loopback, tmp_path: Path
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


def test_a_killed_supernode_and_a_restarted_serverapp(deployment: Loopback, tmp_path: Path) -> None:
    settings = _settings(tmp_path, fleet={"rounds": 4, "local_steps": 40}, round_timeout=60.0)
    app = deploy.write_app(tmp_path / "app", settings)
    ca = deployment.certs / "ca.crt"
    deploy.submit_run(app.parent, deployment.address, ca)
    store = RunStore(Path(settings.out))
    key = lambda r: settings.key("fleet_merge", f"round_{r:04d}")  # noqa: E731
    assert _wait_record(store, key(0), 300, deployment)["accepted"] == [0, 1]
    stop(deployment.nodes[1])  # robot 1 dies while round 1 trains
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
