"""Your own demonstrations (issue 29, item 2): robomimic files written the way robomimic writes them
(no fleetmerge attributes, ``mask/<filter>`` keys, an image key), run as a fleet with
``--benchmark hdf5``, then merged with ``fleetmerge merge``: the two commands of the README."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from fleetmerge.cli.main import main
from fleetmerge.data import read_episodes
from fleetmerge.policies import load_policy
from robomimic_files import robomimic_file


@pytest.fixture(scope="module")
def files(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("robomimic")
    for robot in range(3):
        robomimic_file(root / f"lift_{robot}.hdf5", robot)
    return root


RUN = ["run", "--benchmark", "hdf5", "--preset", "smoke", "--obs-keys", "robot0_eef_pos,object", "--jobs", "1",
       "--methods", "local,oneshot_fleet_merge,fedavg,joint"]  # fmt: skip


def test_a_fleet_trains_on_your_files_and_its_policies_merge(files: Path, tmp_path: Path) -> None:
    out = tmp_path / "run"
    argv = [*RUN, "--data", str(files), "--filter-key", "train", "--option", "valid_filter=valid",
            "--cache", str(tmp_path / "cache"), "--out", str(out)]  # fmt: skip
    assert main(argv) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert set(summary["methods"]["local"]["per_task"]) == {"lift_0", "lift_1", "lift_2"}
    for result in summary["methods"].values():
        assert 0.0 <= result["score_mean"] <= 1.0
    assert summary["methods"]["joint"]["score_mean"] > 0.2  # the actions are a function of the state
    cached = sorted((tmp_path / "cache" / "hdf5").rglob("robot_0*.hdf5"))
    train, held = (read_episodes(p) for p in sorted(cached, key=lambda p: "held" in p.name))
    assert len(train) == 6 and len(held) == 2  # the filter keys, not every demo
    assert train[0].obs["state"].shape == (24, 5)  # the two keys asked for, not the image
    robots = sorted((out / "policies" / "seed_0" / "local").iterdir())
    assert (
        main(["merge", *map(str, robots), "--method", "git_rebasin", "--out", str(tmp_path / "merged")]) == 0
    )
    assert load_policy(tmp_path / "merged").config.obs_dim == 5


def _refused(argv: list[str], words: str, capsys: pytest.CaptureFixture[str]) -> None:
    """``fleetmerge`` refuses ``argv`` in one line that says ``words`` (an exit, or status 1)."""
    try:
        status = main(argv)
    except SystemExit as stop:
        message = str(stop.code)
    else:
        assert status == 1
        message = capsys.readouterr().err
    assert words in message, message


def test_what_the_files_cannot_give_is_refused_by_name(
    files: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    base = [*RUN, "--cache", str(tmp_path / "cache")]
    every_key = ["run", "--benchmark", "hdf5", "--preset", "smoke", "--cache", str(tmp_path / "cache")]
    _refused([*every_key, "--data", str(files), "--out", str(tmp_path / "a")], "agentview_image", capsys)
    _refused([*base, "--data", str(files), "--filter-key", "nope", "--out", str(tmp_path / "b")],
             "no filter key mask/nope", capsys)  # fmt: skip
    _refused(
        [*base, "--data", str(files), "--robots", "2", "--out", str(tmp_path / "c")],
        "holds 3 sources",
        capsys,
    )
    _refused([*base, "--data", str(tmp_path), "--out", str(tmp_path / "d")], "holds no", capsys)
    _refused(["run", "--data", str(files), "--out", str(tmp_path / "e")], "add --benchmark hdf5", capsys)
    assert not any((tmp_path / x).exists() for x in "abcde")  # refused before anything was written


def _published_lerobot(root: Path, robot: int, episodes: int = 6, steps: int = 20) -> dict[int, np.ndarray]:
    """A LeRobot v3.0 dataset written with pyarrow to the published layout (info.json features, one
    data parquet of list columns, the episodes' meta parquet, a video feature that is not read),
    without fleetmerge's writer. Returns each episode's state, to compare against."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    rng = np.random.default_rng(100 + robot)
    weight = rng.normal(size=(4, 2))
    rows: dict[str, list] = {k: [] for k in ("observation.state", "action", "timestamp", "frame_index",  # type: ignore[type-arg]
                                             "episode_index", "index", "task_index")}  # fmt: skip
    states = {}
    for e in range(episodes):
        state = rng.normal(size=(steps, 4)).astype(np.float32)
        states[e] = state
        order = rng.permutation(steps)  # frames stored out of order: the reader sorts by frame_index
        for t in order:
            rows["observation.state"].append(state[t].tolist())
            rows["action"].append(np.tanh(state[t] @ weight).astype(np.float32).tolist())
            rows["timestamp"].append(t / 10)
            rows["frame_index"].append(int(t))
            rows["episode_index"].append(e)
            rows["index"].append(e * steps + int(t))
            rows["task_index"].append(0)
    (root / "data" / "chunk-000").mkdir(parents=True)
    (root / "meta" / "episodes" / "chunk-000").mkdir(parents=True)
    pq.write_table(pa.table(rows), root / "data" / "chunk-000" / "file-000.parquet")
    pq.write_table(pa.table({"episode_index": list(range(episodes)), "length": [steps] * episodes}),
                   root / "meta" / "episodes" / "chunk-000" / "file-000.parquet")  # fmt: skip
    features = {
        "observation.images.top": {"dtype": "video", "shape": [3, 32, 32], "names": ["c", "h", "w"]},
        "observation.state": {"dtype": "float32", "shape": [4], "names": ["dim"]},
        "action": {"dtype": "float32", "shape": [2], "names": ["dim"]},
        **{
            k: {"dtype": "int64", "shape": [1], "names": None}
            for k in ("frame_index", "episode_index", "index")
        },
    }
    info = {"codebase_version": "v3.0", "fps": 10, "total_episodes": episodes, "features": features,
            "data_path": "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"}  # fmt: skip
    (root / "meta" / "info.json").write_text(json.dumps(info))
    return states


def test_a_lerobot_dataset_is_read_converted_both_ways_and_run_as_a_fleet(tmp_path: Path) -> None:
    """Issue 29, item 3: LeRobot datasets (built here to the published v3.0 layout, since lerobot needs
    Python >= 3.12) read without lerobot, converted to robomimic HDF5 and back, and run as robots."""
    from fleetmerge.data.lerobot import hdf5_to_lerobot, read_lerobot

    fleet = tmp_path / "lerobot"
    states = {r: _published_lerobot(fleet / f"arm_{r}", r) for r in range(3)}
    episodes = read_lerobot(fleet / "arm_0")
    assert len(episodes) == 6 and list(episodes[0].obs) == ["observation.state"]  # the video is not read
    assert all(np.array_equal(ep.obs["observation.state"], states[0][e]) for e, ep in enumerate(episodes))
    # LeRobot -> HDF5 -> LeRobot -> episodes: the same values
    assert main(["convert", str(fleet / "arm_0"), "--out", str(tmp_path / "arm_0.hdf5")]) == 0
    assert read_episodes(tmp_path / "arm_0.hdf5") == episodes
    hdf5_to_lerobot(tmp_path / "arm_0.hdf5", tmp_path / "back")
    again = read_lerobot(tmp_path / "back")
    assert len(again) == len(episodes) and all(
        np.array_equal(a.obs["observation.state"], b.obs["observation.state"])
        and np.array_equal(a.actions, b.actions)
        for a, b in zip(again, episodes, strict=True)
    )
    with pytest.raises(Exception, match="video"):
        read_lerobot(fleet / "arm_0", obs_keys=["observation.images.top"])
    # the LeRobot datasets as a fleet, then its robots' policies merged: the two commands
    out = tmp_path / "run"
    assert main(["run", "--benchmark", "hdf5", "--preset", "smoke", "--data", str(fleet), "--jobs", "1",
                 "--methods", "local,oneshot_fedavg,joint", "--cache", str(tmp_path / "c"),
                 "--out", str(out)]) == 0  # fmt: skip
    summary = json.loads((out / "summary.json").read_text())
    assert set(summary["methods"]["local"]["per_task"]) == {"arm_0", "arm_1", "arm_2"}
    robots = sorted((out / "policies" / "seed_0" / "local").iterdir())
    assert main(["merge", *map(str, robots), "--out", str(tmp_path / "merged")]) == 0
