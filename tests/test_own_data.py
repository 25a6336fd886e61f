"""Your own demonstrations (issue 29, item 2): robomimic files written the way robomimic writes them
(no fleetmerge attributes, ``mask/<filter>`` keys, an image key), run as a fleet with
``--benchmark hdf5``, then merged with ``fleetmerge merge``: the two commands of the README."""

from __future__ import annotations

import json
from pathlib import Path

import h5py
import numpy as np
import pytest

from fleetmerge.cli.main import main
from fleetmerge.data import read_episodes
from fleetmerge.policies import load_policy


def _robomimic_file(path: Path, robot: int, demos: int = 8, steps: int = 24) -> None:
    """A robomimic-layout file: data/demo_i/{obs/<key>, actions}, mask/train and mask/valid."""
    rng = np.random.default_rng(robot)
    weight = rng.normal(size=(5, 2))
    with h5py.File(path, "w") as f:
        data = f.create_group("data")
        data.attrs["env_args"] = json.dumps({"env_name": f"Lift{robot}"})
        for d in range(demos):
            eef = rng.normal(size=(steps, 3)).astype(np.float32)
            obj = rng.normal(size=(steps, 2)).astype(np.float32)
            group = data.create_group(f"demo_{d}")
            group.attrs["num_samples"] = steps
            group.create_dataset("obs/robot0_eef_pos", data=eef)
            group.create_dataset("obs/object", data=obj)
            group.create_dataset("obs/agentview_image", data=np.zeros((steps, 8, 8, 3), dtype=np.uint8))
            group.create_dataset("actions", data=np.tanh(np.concatenate([eef, obj], 1) @ weight))
        f.create_dataset("mask/train", data=np.array([f"demo_{d}".encode() for d in range(6)]))
        f.create_dataset("mask/valid", data=np.array([b"demo_6", b"demo_7"]))


@pytest.fixture(scope="module")
def files(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("robomimic")
    for robot in range(3):
        _robomimic_file(root / f"lift_{robot}.hdf5", robot)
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
        [*base, "--data", str(files), "--robots", "2", "--out", str(tmp_path / "c")], "holds 3 files", capsys
    )
    _refused([*base, "--data", str(tmp_path), "--out", str(tmp_path / "d")], "holds no", capsys)
    _refused(["run", "--data", str(files), "--out", str(tmp_path / "e")], "add --benchmark hdf5", capsys)
    assert not any((tmp_path / x).exists() for x in "abcde")  # refused before anything was written
