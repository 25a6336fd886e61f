"""Issue 31: bad data and bad run files get one clear error that names the place, and one robot's
outliers cannot set the whole fleet's normalisation. Each test reproduces a defect first found by
probing the linear and digits fleets with broken files."""

from __future__ import annotations

import errno
import json
import sys
from dataclasses import replace
from pathlib import Path

import h5py
import numpy as np
import pytest
import torch

from fleetmerge.benchmarks.presets import resolve_config
from fleetmerge.benchmarks.registry import make_benchmark
from fleetmerge.cli.errors import describe_error, expected_error
from fleetmerge.cli.main import main
from fleetmerge.data import DatasetError, Episode, read_episodes, write_episodes
from fleetmerge.fleet.benchmark import Benchmark, FleetData, RobotDataset
from fleetmerge.fleet.config import FleetConfig
from fleetmerge.fleet.phases import Fleet, build_fleet
from fleetmerge.fleet.robot import check_fleet_data, local_moments
from fleetmerge.fleet.store import RunStore
from fleetmerge.policies import Normalizer, PolicyConfig
from fleetmerge.policies.normalizer import out_of_scale, outlying_parts, pool_normalizers, pool_screened
from fleetmerge.runs.rundir import run_dir_lock


def _episodes(n: int = 5, width: int = 3, steps: int = 4) -> list[Episode]:
    rng = np.random.default_rng(0)
    return [
        Episode(
            obs={"state": rng.normal(size=(steps, width)).astype(np.float32)},
            actions=rng.normal(size=(steps, 2)).astype(np.float32),
        )
        for _ in range(n)
    ]


def _robot_file(path: Path, robot: int = 1, **kw: int) -> Path:
    write_episodes(path, _episodes(**kw), env_meta={"benchmark": "test", "robot": robot})
    return path


def _replace(path: Path, key: str, value: np.ndarray) -> None:
    """Overwrite one dataset of a written file, as a damaged or hand-edited file would hold it."""
    with h5py.File(path, "r+") as f:
        del f[key]
        f[key] = value


@pytest.mark.parametrize(
    ("key", "value", "words"),
    [
        ("data/demo_3/obs/state", np.array([[0, 0, 0], [0, np.nan, 0], [0, 0, 0], [0, 0, 0]], np.float32),
         ["data/demo_3", "obs['state']", "NaN or inf"]),
        ("data/demo_2/actions", np.zeros((0, 2), np.float32), ["data/demo_2", "T >= 1"]),
        ("data/demo_4/obs/state", np.zeros((4, 5), np.float32), ["data/demo_4", "per-step shape (5,)", "data/demo_0"]),
        ("data/demo_1/actions", np.zeros((4, 2), np.int64), ["data/demo_1", "int64", "floating point"]),
    ],
)  # fmt: skip
def test_reading_a_damaged_file_names_the_file_the_demo_and_the_key(
    tmp_path: Path, key: str, value: np.ndarray, words: list[str]
) -> None:
    # Prepare: robot 1's file with one damaged demo (before: NaN read as "episode 0", the others
    # were accepted or ended in numpy tracebacks)
    path = _robot_file(tmp_path / "robot_1.hdf5")
    _replace(path, key, value)
    if key.endswith("demo_2/actions"):  # a demo of no steps: its observations have none either
        _replace(path, "data/demo_2/obs/state", np.zeros((0, 3), np.float32))
        _replace(path, "data/demo_2/dones", np.zeros(0, np.uint8))
    # Execute
    with pytest.raises(DatasetError) as caught:
        read_episodes(path)
    # Assert
    message = str(caught.value)
    assert message.startswith(f"{path}: ")
    for word in words:
        assert word in message, (word, message)


def test_a_file_copied_from_another_robots_place_is_refused(tmp_path: Path) -> None:
    # Prepare: robot 0's file, put where robot 1's belongs
    path = _robot_file(tmp_path / "robot_1.hdf5", robot=0)
    # Execute / Assert
    policy = PolicyConfig(3, 2)
    with pytest.raises(DatasetError, match="records robot 0, but it is read as robot 1's data"):
        check_fleet_data([RobotDataset(1, path, ())], policy, "mse")
    check_fleet_data([RobotDataset(0, path, ())], policy, "mse")  # the robot it records takes it


def test_a_robot_of_another_width_is_refused_naming_its_file(tmp_path: Path) -> None:
    good = RobotDataset(0, _robot_file(tmp_path / "robot_0.hdf5", robot=0), ())
    wide = RobotDataset(1, _robot_file(tmp_path / "robot_1.hdf5", robot=1, width=5), ())
    policy = PolicyConfig(3, 2)
    check_fleet_data([good], policy, "mse")
    with pytest.raises(DatasetError, match=r"robot_1.hdf5 \(robot 1\) holds observations 5 wide"):
        check_fleet_data([good, wide], policy, "mse")


def _fit(scale: float, seed: int, outlier: float | None = None, width: int = 3) -> Normalizer:
    x = np.random.default_rng(seed).normal(size=(200, width)) * scale
    if outlier is not None:
        x[7, 1] = outlier
    return Normalizer.fit(x)


def test_one_robots_outliers_are_left_out_of_the_pooled_moments() -> None:
    parts = [_fit(1.0, 0), _fit(1.0, 1, outlier=1e30), _fit(1.0, 2)]
    pooled, odd = pool_screened(parts)
    assert odd == [1]
    clean = pool_normalizers([parts[0], parts[2]])
    assert torch.equal(pooled.mean, clean.mean) and torch.equal(pooled.var, clean.var)
    pair, none = pool_screened(parts[:2])  # two robots: no majority to measure against
    assert none == [] and torch.equal(pair.mean, pool_normalizers(parts[:2]).mean)


def test_robots_that_differ_within_reason_are_pooled_as_they_are() -> None:
    # a robot whose data is 10x wider, and a feature only one robot uses (a one-hot task flag)
    flag = Normalizer(torch.tensor([0.0, 0.0, 1.0]), torch.tensor([1.0, 1.0, 0.0]), 200)
    parts = [_fit(1.0, 0), _fit(10.0, 1), _fit(1.0, 2), flag]
    assert outlying_parts(parts) == []
    assert pool_screened(parts)[1] == []


def _scaled_robot_file(path: Path, scale: float, first_only: bool) -> None:
    """Rewrite a robot's file with its first observation value (or every value) of episode 0 (or of
    every episode) multiplied by ``scale``."""
    episodes = read_episodes(path)
    for i, ep in enumerate(episodes[:1] if first_only else episodes):
        state = ep.obs["state"].copy()
        if first_only:
            state[2, 0] = scale
        else:
            state *= scale
        episodes[i] = Episode(obs={"state": state}, actions=ep.actions, attrs=ep.attrs)
    with h5py.File(path) as f:
        meta = json.loads(f["data"].attrs["env_args"])
    write_episodes(path, episodes, env_meta=meta)


def _linear_fleet(tmp_path: Path) -> tuple[FleetConfig, Benchmark, FleetData]:
    config = resolve_config("linear", "smoke", {"options": {"episodes": 8, "eval_episodes": 4}})
    benchmark = make_benchmark(config)
    return config, benchmark, benchmark.prepare(tmp_path / "cache", 0)


def _built(config: FleetConfig, benchmark: Benchmark, tmp_path: Path) -> Fleet:
    return build_fleet(
        config, benchmark, 0, cache_dir=tmp_path / "cache", store=RunStore(tmp_path / "run"), device=torch.device("cpu")
    )  # fmt: skip


def test_a_fleet_with_one_robots_observation_at_1e30_pools_the_others_and_records_it(tmp_path: Path) -> None:
    # Prepare: the linear smoke fleet's data, one observation of robot 1 set to 1e30 (before: the
    # run exited 0 with every robot's local score wrecked by the pooled normaliser, and then robot 1
    # trained on a normalised value of about 1e30 in every batch that held it)
    config, benchmark, data = _linear_fleet(tmp_path)
    path = data.robots[1].path
    _scaled_robot_file(path, 1e30, first_only=True)
    # Execute
    fleet = _built(config, benchmark, tmp_path)
    # Assert: the others' moments, a note naming the robot and its file, and a second naming the
    # episode left out of robot 1's training (its other seven train; the other robots lose none)
    clean = pool_normalizers([local_moments(data.robots[i])[0] for i in (0, 2)])
    assert torch.equal(fleet.obs_norm.mean, clean.mean) and torch.equal(fleet.obs_norm.var, clean.var)
    notes = fleet.notes
    assert len(notes) == 2 and notes[0].startswith(f"robot 1 ({path}): its observations are out")
    assert notes[1].startswith(f"robot 1 ({path}): 1 of 8 episodes left out of its training")
    assert "data/demo_0 (obs['state'][2, 0] = 1e+30)" in notes[1]
    assert [r.num_episodes for r in fleet.robots] == [8, 7, 8]
    # --no-screen trains on every episode as it is (what the screen defends against)
    unscreened = _built(replace(config, screen=False), benchmark, tmp_path / "off")
    assert unscreened.notes == [] and [r.num_episodes for r in unscreened.robots] == [8, 8, 8]


def test_a_robot_whose_every_episode_is_out_of_scale_is_refused_naming_its_file(tmp_path: Path) -> None:
    config, benchmark, data = _linear_fleet(tmp_path)
    path = data.robots[1].path
    _scaled_robot_file(path, 1e6, first_only=False)  # another unit, a million times the others'
    with pytest.raises(DatasetError, match=r"robot_1.*\(robot 1\): every episode holds values out of scale"):
        _built(config, benchmark, tmp_path)


def test_out_of_scale_finds_the_first_value_over_the_bound_and_nothing_in_honest_data() -> None:
    pooled = _fit(1.0, 0)
    x = np.random.default_rng(1).normal(size=(500, 3)) * 5.0  # five times the fleet's spread: honest
    assert out_of_scale(x, pooled) is None
    x[9, 2], x[40, 0] = 500.0, -5e3  # under the bound (1 000x the feature's rms, about 1), then over
    assert out_of_scale(x, pooled) == (40, 0)
    assert out_of_scale(x, pooled, ratio=1e4) is None
    flag = Normalizer(torch.tensor([0.0, 0.0, 0.0]), torch.tensor([1.0, 1.0, 0.0]), 200)
    assert out_of_scale(np.array([[0.0, 0.0, 1.0]]), flag) is None  # a feature the pool never used


def _fails(argv: list[str], capsys: pytest.CaptureFixture[str]) -> str:
    """The error line of a refused command (it must exit non-zero without a traceback)."""
    try:
        code = main(argv)
    except SystemExit as stop:
        code = stop.code if isinstance(stop.code, int) else 1
        if isinstance(stop.code, str):
            print(stop.code, file=sys.stderr)
    assert code not in (0, None)
    return capsys.readouterr().err


def test_an_out_that_is_a_file_or_cannot_be_written_gets_one_line(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    run = ["run", "--benchmark", "linear", "--preset", "smoke", "--cache", str(tmp_path / "cache")]
    (tmp_path / "file").write_text("x")
    assert "is a file, not a run directory" in _fails([*run, "--out", str(tmp_path / "file")], capsys)
    err = _fails([*run, "--out", "/sys/fleetmerge-test/run"], capsys)  # not writable, even by root
    assert "cannot write /sys/fleetmerge-test (Operation not permitted)" in err


def test_two_runs_cannot_share_one_out(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "run"
    run = ["run", "--benchmark", "linear", "--preset", "smoke", "--cache", str(tmp_path / "cache")]
    with run_dir_lock(out, create=True):  # another process would hold it so while it runs
        err = _fails([*run, "--out", str(out)], capsys)
    assert f"{out} is in use by fleetmerge process" in err and "choose another --out" in err
    assert not (out / "config.json").exists()  # refused before anything was written


@pytest.mark.parametrize("text", ["{not json", '{"methods": 3}', "\udcff"])
def test_report_on_a_damaged_summary_says_so_in_one_line(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], text: str
) -> None:
    run = tmp_path / "run"
    run.mkdir()
    (run / "config.json").write_text("{}")  # a run directory; only its summary is damaged
    (run / "summary.json").write_bytes(text.encode(errors="surrogateescape"))
    err = _fails(["report", str(run)], capsys)
    assert f"{run / 'summary.json'}" in err and "restore it from a copy" in err


def test_a_damaged_cached_file_ends_the_run_with_its_name_and_the_resume_command(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    # Prepare: the run's cached data, one file truncated (before: a DatasetError traceback)
    config = resolve_config("linear", "smoke", {})
    data = make_benchmark(config).prepare(tmp_path / "cache", 0)
    path = data.robots[0].path
    path.write_bytes(path.read_bytes()[:100])
    out = tmp_path / "run"
    # Execute
    err = _fails(["run", "--benchmark", "linear", "--preset", "smoke", "--cache", str(tmp_path / "cache"),
                  "--out", str(out)], capsys)  # fmt: skip
    # Assert
    assert str(path) in err and "truncated or corrupt" in err
    assert err.strip().splitlines()[-1].strip().endswith("--resume")


def test_expected_errors_are_one_line_and_the_rest_keep_their_traceback() -> None:
    full = OSError(errno.ENOSPC, "No space left on device", "/data/run/state/x.safetensors")
    assert "no space left on the device while writing /data/run/state/x.safetensors" in describe_error(full)
    assert "--resume continues it" in describe_error(full)
    assert expected_error(full) and expected_error(DatasetError("x"))
    assert not expected_error(KeyError("a bug")) and not expected_error(ZeroDivisionError())


def test_debug_shows_the_traceback_of_what_was_refused(tmp_path: Path) -> None:
    argv = ["run", "--benchmark", "linear", "--preset", "smoke", "--cache", str(tmp_path / "cache"),
            "--out", "/sys/fleetmerge-test/run"]  # fmt: skip
    with pytest.raises(PermissionError):
        main([*argv, "--debug"])


def test_a_flower_node_leaves_out_the_episode_the_in_process_fleet_leaves_out(tmp_path: Path) -> None:
    pytest.importorskip("flwr")
    from flwr.app import ConfigRecord

    from fleetmerge.flower.client_app import NodeData, load_robot
    from fleetmerge.flower.codec import normalizer_to_record
    from fleetmerge.flower.settings import FlowerSettings

    config, benchmark, data = _linear_fleet(tmp_path)
    path = data.robots[1].path
    _scaled_robot_file(path, 1e30, first_only=True)
    fleet = _built(config, benchmark, tmp_path)
    sent = {**normalizer_to_record("obs", fleet.obs_norm)}
    if fleet.act_norm is not None:
        sent |= normalizer_to_record("act", fleet.act_norm)
    for screen, episodes in ((True, 7), (False, 8)):
        settings = FlowerSettings(replace(config, screen=screen), 0, "fedavg", str(tmp_path / "run"), "cache")
        node = NodeData(1, data.robots[1], benchmark, settings)
        robot = load_robot(node, ConfigRecord(sent), torch.device("cpu"))
        assert robot.num_episodes == episodes, screen
        if screen:  # what the in-process fleet's robot 1 trains on
            assert (robot.num_samples, robot.raw_bytes) == (
                fleet.robots[1].num_samples,
                fleet.robots[1].raw_bytes,
            )


def test_a_start_killed_while_writing_its_configuration_leaves_a_directory_a_new_start_takes(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """Found by the robustness grid: a seed process killed between creating its directory and
    renaming ``config.json`` into place left the lock and the half-written file, and every later
    start refused the directory as "not a fleetmerge run directory"."""
    out = tmp_path / "run"
    out.mkdir()
    (out / ".lock").write_text("fleetmerge process 1\n")
    (out / ".config.json.k1ll3d.tmp").write_text('{"config": {')  # killed mid-write
    run = ["run", "--benchmark", "linear", "--preset", "smoke", "--cache", str(tmp_path / "cache")]
    assert "--resume: " + str(out) + " holds no run" in _fails([*run, "--out", str(out), "--resume"], capsys)
    assert main([*run, "--out", str(out)]) == 0
    assert (out / "summary.json").exists() and not list(out.glob(".config.json.*.tmp"))
    other = tmp_path / "other"  # anything else in the directory still refuses it
    other.mkdir()
    (other / "notes.txt").write_text("mine")
    (other / ".config.json.k1ll3d.tmp").write_text("{")
    assert "is not a fleetmerge run directory" in _fails([*run, "--out", str(other)], capsys)
    assert (other / "notes.txt").exists() and (
        other / ".config.json.k1ll3d.tmp"
    ).exists()  # refused untouched
