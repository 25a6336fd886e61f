"""fleetmerge.data.hdf5: robomimic layout, exact round trips, atomic writes, clear failures."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import h5py
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from fleetmerge.data import (
    FORMAT_VERSION,
    DatasetError,
    Episode,
    dataset_info,
    raw_nbytes,
    read_episodes,
    write_episodes,
)
from fleetmerge.data import hdf5 as hdf5_module

ENV = {"env_name": "reach-v3", "type": "metaworld", "env_kwargs": {"seed": 0}}


def make_episode(steps: int, seed: int = 0, *, rewards: bool = True, **attrs: Any) -> Episode:
    rng = np.random.default_rng(seed)
    return Episode(
        obs={
            "state": rng.normal(size=(steps, 3)).astype(np.float32),
            "image": rng.integers(0, 256, size=(steps, 4, 4, 3), dtype=np.uint8),
        },
        actions=rng.normal(size=(steps, 2)),
        rewards=rng.normal(size=steps).astype(np.float32) if rewards else None,
        attrs=attrs,
    )


json_leaf = st.one_of(
    st.none(),
    st.booleans(),
    st.integers(-(2**31), 2**31),
    st.floats(allow_nan=False, allow_infinity=False),
    st.text(max_size=8),
)
json_attrs = st.dictionaries(
    st.text(min_size=1, max_size=8),
    st.recursive(json_leaf, lambda inner: st.lists(inner, max_size=3), max_leaves=5),
    max_size=4,
)


@st.composite
def episode_lists(draw: st.DrawFn) -> list[Episode]:
    """1-4 episodes sharing keys, per-step shapes and action_dim; random T, dtypes, attrs."""
    shapes = {"a": (2,), "b": (), "c": (2, 3)}
    keys = draw(st.lists(st.sampled_from(sorted(shapes)), min_size=1, max_size=3, unique=True))
    dtypes = {k: draw(st.sampled_from([np.float32, np.float64, np.uint8, np.int64])) for k in keys}
    action_dim = draw(st.integers(1, 3))
    has_rewards = draw(st.booleans())
    seed = draw(st.integers(0, 2**16))
    rng = np.random.default_rng(seed)
    episodes = []
    for _ in range(draw(st.integers(1, 4))):
        steps = draw(st.integers(1, 6))
        obs = {k: (rng.normal(size=(steps, *shapes[k])) * 50).astype(dtypes[k]) for k in keys}
        episodes.append(
            Episode(
                obs=obs,
                actions=rng.normal(size=(steps, action_dim)).astype(np.float32),
                rewards=rng.normal(size=steps) if has_rewards else None,
                attrs=draw(json_attrs),
            )
        )
    return episodes


# ----------------------------------------------------------------------------- round trips


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(episodes=episode_lists())
def test_write_then_read_is_identical(
    tmp_path_factory: pytest.TempPathFactory, episodes: list[Episode]
) -> None:
    # Prepare
    path = tmp_path_factory.mktemp("roundtrip") / "robot.hdf5"
    # Execute
    write_episodes(path, episodes, env_meta=ENV)
    read = read_episodes(path)
    info = dataset_info(path)
    # Assert
    assert read == episodes
    assert info.num_episodes == len(episodes)
    assert info.num_samples == sum(ep.num_samples for ep in episodes)
    assert info.raw_nbytes == raw_nbytes(episodes) == raw_nbytes(read)
    assert info.env_meta == ENV


def test_an_attribute_name_hdf5_refuses_is_kept_in_the_json_only(tmp_path: Path) -> None:
    # Prepare: found by the property test above; HDF5 attribute names cannot hold a NUL
    episodes = [make_episode(3, 0, **{"\x00": False, "ok": 1})]
    path = tmp_path / "robot.hdf5"
    # Execute
    write_episodes(path, episodes, env_meta=ENV)
    # Assert
    assert read_episodes(path) == episodes
    with h5py.File(path, "r") as f:
        assert f["data/demo_0"].attrs["ok"] == 1 and "\x00" not in list(f["data/demo_0"].attrs)


def test_a_string_value_hdf5_refuses_is_kept_in_the_json_only(tmp_path: Path) -> None:
    # Prepare: found by the property test above; HDF5's variable-length strings cannot hold a NUL
    episodes = [make_episode(3, 0, **{"0": "\x00", "name": "reach"})]
    path = tmp_path / "robot.hdf5"
    # Execute
    write_episodes(path, episodes, env_meta=ENV)
    # Assert
    assert read_episodes(path) == episodes
    with h5py.File(path, "r") as f:
        assert f["data/demo_0"].attrs["name"] == "reach" and "0" not in f["data/demo_0"].attrs


def test_layout_is_robomimic(tmp_path: Path) -> None:
    # Prepare
    episodes = [make_episode(4, 0, task="reach", success=True), make_episode(2, 1, rewards=False)]
    path = tmp_path / "robot_0.hdf5"
    # Execute
    write_episodes(path, episodes, env_meta=ENV)
    # Assert
    with h5py.File(path, "r") as f:
        data = f["data"]
        assert data.attrs["total"] == 6
        assert json.loads(data.attrs["env_args"]) == ENV
        assert data.attrs["fleetmerge_format_version"] == FORMAT_VERSION
        assert sorted(data) == ["demo_0", "demo_1"]
        demo = data["demo_0"]
        assert demo.attrs["num_samples"] == 4
        assert json.loads(demo.attrs["attrs_json"]) == {"task": "reach", "success": True}
        assert demo.attrs["task"] == "reach"
        assert sorted(demo["obs"]) == ["image", "state"]
        assert demo["obs/image"].dtype == np.uint8
        assert demo["actions"].shape == (4, 2)
        assert demo["rewards"].shape == (4,)
        assert demo["dones"][()].tolist() == [0, 0, 0, 1]
        assert "rewards" not in data["demo_1"]


def test_episode_equality_is_exact_on_dtype() -> None:
    # Prepare
    episode = make_episode(3)
    as_float64 = Episode(
        obs={k: v.astype(np.float64) for k, v in episode.obs.items()},
        actions=episode.actions,
        rewards=episode.rewards,
    )
    # Execute / Assert
    assert episode == make_episode(3)
    assert episode != as_float64


def test_demos_read_in_numeric_order(tmp_path: Path) -> None:
    # Prepare: demo_10 sorts before demo_2 lexically
    episodes = [make_episode(1 + i % 3, seed=i, index=i) for i in range(12)]
    path = tmp_path / "robot.hdf5"
    # Execute
    write_episodes(path, episodes, env_meta=ENV)
    # Assert
    assert [ep.attrs["index"] for ep in read_episodes(path)] == list(range(12))


def test_read_selects_obs_keys(tmp_path: Path) -> None:
    # Prepare
    path = tmp_path / "robot.hdf5"
    write_episodes(path, [make_episode(3)], env_meta=ENV)
    # Execute
    (episode,) = read_episodes(path, obs_keys=["state"])
    # Assert
    assert list(episode.obs) == ["state"]
    assert np.array_equal(episode.obs["state"], make_episode(3).obs["state"])
    with pytest.raises(DatasetError, match=r"lacks keys \['depth'\]; available: \['image'"):
        read_episodes(path, obs_keys=["depth"])


def test_gzip_round_trip_is_identical_and_smaller_for_constant_data(tmp_path: Path) -> None:
    # Prepare
    episode = Episode(obs={"x": np.zeros((500, 8), np.float32)}, actions=np.ones((500, 2)))
    plain, packed = tmp_path / "plain.hdf5", tmp_path / "packed.hdf5"
    # Execute
    write_episodes(plain, [episode], env_meta=ENV)
    write_episodes(packed, [episode], env_meta=ENV, compression="gzip")
    # Assert
    assert read_episodes(packed) == [episode]
    assert dataset_info(packed).nbytes < dataset_info(plain).nbytes


def test_raw_nbytes_counts_obs_actions_rewards() -> None:
    # Prepare: state 4x3 float32 = 48, image 4x4x4x3 uint8 = 192, actions 4x2 float64 = 64,
    # rewards 4 float32 = 16
    episodes = [make_episode(4), make_episode(4, rewards=False)]
    # Execute / Assert
    assert raw_nbytes(episodes) == (48 + 192 + 64 + 16) + (48 + 192 + 64)


# ----------------------------------------------------------------------------- appending


def test_append_continues_demo_index(tmp_path: Path) -> None:
    # Prepare
    path = tmp_path / "robot.hdf5"
    first = [make_episode(3, seed=i) for i in range(2)]
    second = [make_episode(5, seed=10 + i) for i in range(3)]
    write_episodes(path, first, env_meta=ENV)
    # Execute
    write_episodes(path, second, env_meta=ENV, append=True)
    # Assert
    assert read_episodes(path) == first + second
    with h5py.File(path, "r") as f:
        assert sorted(f["data"], key=lambda n: int(n[5:])) == [f"demo_{i}" for i in range(5)]
        assert f["data"].attrs["total"] == 2 * 3 + 3 * 5


def test_append_to_missing_file_creates_it(tmp_path: Path) -> None:
    # Prepare
    path = tmp_path / "new" / "robot.hdf5"
    # Execute
    write_episodes(path, [make_episode(2)], env_meta=ENV, append=True)
    # Assert
    assert read_episodes(path) == [make_episode(2)]


def test_append_without_flag_overwrites(tmp_path: Path) -> None:
    # Prepare
    path = tmp_path / "robot.hdf5"
    write_episodes(path, [make_episode(2, seed=0), make_episode(2, seed=1)], env_meta=ENV)
    # Execute
    write_episodes(path, [make_episode(3, seed=2)], env_meta=ENV)
    # Assert
    assert read_episodes(path) == [make_episode(3, seed=2)]


@pytest.mark.parametrize(
    ("episode", "env_meta", "match"),
    [
        (make_episode(2), {"env_name": "push-v3"}, "env_meta"),
        (
            Episode(obs={"state": np.zeros((2, 4), np.float32)}, actions=np.zeros((2, 2))),
            ENV,
            "obs shapes",
        ),
        (
            Episode(obs=make_episode(2).obs, actions=np.zeros((2, 3))),
            ENV,
            "action_dim 3",
        ),
    ],
)
def test_incompatible_append_raises_and_keeps_file(
    tmp_path: Path, episode: Episode, env_meta: dict[str, Any], match: str
) -> None:
    # Prepare
    path = tmp_path / "robot.hdf5"
    write_episodes(path, [make_episode(3)], env_meta=ENV)
    before = path.read_bytes()
    # Execute
    with pytest.raises(DatasetError, match=match) as caught:
        write_episodes(path, [episode], env_meta=env_meta, append=True)
    # Assert
    assert str(path) in str(caught.value)
    assert "separate file" in str(caught.value)
    assert path.read_bytes() == before


def test_append_to_truncated_file_raises_and_keeps_it(tmp_path: Path) -> None:
    # Prepare
    path = tmp_path / "robot.hdf5"
    write_episodes(path, [make_episode(20)], env_meta=ENV)
    path.write_bytes(path.read_bytes()[:1000])
    before = path.read_bytes()
    # Execute
    with pytest.raises(DatasetError, match="truncated or corrupt"):
        write_episodes(path, [make_episode(2)], env_meta=ENV, append=True)
    # Assert
    assert path.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["robot.hdf5"]


# ----------------------------------------------------------------------------- atomicity


def _fail_on_second_demo(monkeypatch: pytest.MonkeyPatch) -> None:
    real = hdf5_module._write_demo
    calls = []

    def flaky(*args: Any, **kwargs: Any) -> None:
        calls.append(1)
        if len(calls) == 2:
            raise KeyboardInterrupt("writer interrupted")
        real(*args, **kwargs)

    monkeypatch.setattr(hdf5_module, "_write_demo", flaky)


@pytest.mark.parametrize("append", [False, True])
def test_interrupted_write_keeps_previous_file(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, append: bool
) -> None:
    # Prepare
    path = tmp_path / "robot.hdf5"
    write_episodes(path, [make_episode(3)], env_meta=ENV)
    before = path.read_bytes()
    _fail_on_second_demo(monkeypatch)
    # Execute
    with pytest.raises(KeyboardInterrupt):
        write_episodes(path, [make_episode(2), make_episode(4)], env_meta=ENV, append=append)
    # Assert
    assert path.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["robot.hdf5"]


def test_interrupted_first_write_leaves_no_file(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    # Prepare
    _fail_on_second_demo(monkeypatch)
    # Execute
    with pytest.raises(KeyboardInterrupt):
        write_episodes(tmp_path / "robot.hdf5", [make_episode(2)] * 2, env_meta=ENV)
    # Assert
    assert list(tmp_path.iterdir()) == []


# ----------------------------------------------------------------------------- validation


def _with(**changes: Any) -> Episode:
    base = make_episode(3, seed=1)
    fields = {"obs": base.obs, "actions": base.actions, "rewards": base.rewards, "attrs": {}}
    return Episode(**{**fields, **changes})


NAN_ACTIONS = make_episode(3).actions.copy()
NAN_ACTIONS[1, 0] = np.nan


@pytest.mark.parametrize(
    ("bad", "match"),
    [
        (_with(obs={**make_episode(3).obs, "state": np.zeros((2, 3))}), r"obs\['state'\].*T=3"),
        (_with(rewards=np.zeros(4)), r"rewards has shape \(4,\)"),
        (_with(actions=NAN_ACTIONS), "actions contains NaN"),
        (_with(obs={**make_episode(3).obs, "state": np.full((3, 3), np.inf)}), "state.*NaN or inf"),
        (_with(actions=np.zeros((0, 2))), "T >= 1"),
        (_with(actions=np.zeros(3)), r"\(T, action_dim\)"),
        (_with(actions=np.zeros((3, 2), np.int64)), "actions has dtype int64"),
        (_with(actions=[[0.0, 0.0]] * 3), "pass an np.ndarray"),
        (_with(obs={}), "obs is empty"),
        (_with(obs={"a/b": np.zeros((3, 1))}), "obs key 'a/b'"),
        (_with(attrs={"seed": np.int64(3)}), "attrs is not JSON-serialisable"),
        (_with(attrs={"score": float("nan")}), "attrs is not JSON-serialisable"),
        (_with(obs={"state": np.zeros((3, 3), np.float32)}), "obs keys"),
        (_with(obs={**make_episode(3).obs, "state": np.zeros((3, 5))}), "per-step shape"),
        (_with(actions=np.zeros((3, 4))), "action_dim 4"),
    ],
)
def test_invalid_episode_raises_naming_episode_and_key(tmp_path: Path, bad: Episode, match: str) -> None:
    # Prepare
    path = tmp_path / "robot.hdf5"
    # Execute
    with pytest.raises(ValueError, match=match) as caught:
        write_episodes(path, [make_episode(3), bad], env_meta=ENV)
    # Assert
    assert str(caught.value).startswith("episode 1:")
    assert not path.exists()


def test_empty_episode_list_and_bad_env_meta_raise(tmp_path: Path) -> None:
    # Prepare
    path = tmp_path / "robot.hdf5"
    # Execute / Assert
    with pytest.raises(ValueError, match="at least one Episode"):
        write_episodes(path, [], env_meta=ENV)
    with pytest.raises(ValueError, match="env_meta is not JSON"):
        write_episodes(path, [make_episode(2)], env_meta={"shape": np.zeros(2)})
    assert not path.exists()


# ----------------------------------------------------------------------------- bad files


def test_missing_file_raises_dataset_error(tmp_path: Path) -> None:
    # Prepare
    path = tmp_path / "robot_3.hdf5"
    # Execute / Assert
    for read in (read_episodes, dataset_info):
        with pytest.raises(DatasetError, match=r"robot_3\.hdf5 does not exist"):
            read(path)


def test_non_hdf5_file_raises_dataset_error(tmp_path: Path) -> None:
    # Prepare
    path = tmp_path / "robot_3.hdf5"
    path.write_text("episode,action\n0,0.5\n")
    # Execute
    with pytest.raises(DatasetError) as caught:
        read_episodes(path)
    # Assert
    assert str(path) in str(caught.value)
    assert "is not an HDF5 file" in str(caught.value)
    assert "regenerate it" in str(caught.value)


@pytest.mark.parametrize("keep", [0.1, 0.5, 0.99])
def test_truncated_file_raises_dataset_error(tmp_path: Path, keep: float) -> None:
    # Prepare: cut a real dataset file, as an interrupted copy would
    path = tmp_path / "robot_3.hdf5"
    write_episodes(path, [make_episode(50, seed=i) for i in range(3)], env_meta=ENV)
    content = path.read_bytes()
    path.write_bytes(content[: int(len(content) * keep)])
    # Execute / Assert
    for read in (read_episodes, dataset_info):
        with pytest.raises(DatasetError, match=r"robot_3\.hdf5 is truncated or corrupt") as caught:
            read(path)
        assert "regenerate it" in str(caught.value)


def _h5(path: Path, build: Any) -> Path:
    with h5py.File(path, "w") as f:
        build(f)
    return path


@pytest.mark.parametrize(
    ("build", "match"),
    [
        (lambda f: f.create_group("other"), "no 'data' group"),
        (lambda f: f.create_dataset("data", data=np.zeros(3)), "no 'data' group"),
        (lambda f: f.create_group("data").create_group("mask"), "no episodes"),
        (lambda f: f.create_group("data/demo_0/obs"), "data/demo_0 has no 'actions' dataset"),
        (
            lambda f: f.create_dataset("data/demo_0/actions", data=np.zeros((2, 1))),
            "data/demo_0 has no 'obs' group",
        ),
        (
            lambda f: (
                f.create_dataset("data/demo_0/actions", data=np.zeros((2, 1))),
                f.create_dataset("data/demo_0/obs/x", data=np.zeros((3, 1))),
            ),
            "obs/x has shape",
        ),
        (
            lambda f: f.create_group("data").attrs.create("fleetmerge_format_version", 99),
            "format version 99.*upgrade fleetmerge",
        ),
    ],
)
def test_file_lacking_layout_raises_dataset_error(tmp_path: Path, build: Any, match: str) -> None:
    # Prepare
    path = _h5(tmp_path / "robot_3.hdf5", build)
    # Execute
    with pytest.raises(DatasetError, match=match) as caught:
        read_episodes(path)
    # Assert
    assert str(caught.value).startswith(str(path))


def test_reads_file_written_by_robomimic(tmp_path: Path) -> None:
    # Prepare: robomimic's own layout (no version, no attrs_json, a mask group, next_obs)
    def build(f: h5py.File) -> None:
        data = f.create_group("data")
        data.attrs["total"] = 3
        data.attrs["env_args"] = json.dumps(ENV)
        demo = data.create_group("demo_0")
        demo.attrs["num_samples"] = 3
        demo.attrs["model_file"] = "<mujoco/>"
        demo.create_dataset("obs/eef_pos", data=np.arange(9.0).reshape(3, 3))
        demo.create_dataset("next_obs/eef_pos", data=np.zeros((3, 3)))
        demo.create_dataset("actions", data=np.ones((3, 7)))
        demo.create_dataset("rewards", data=np.array([0.0, 0.0, 1.0]))
        demo.create_dataset("dones", data=np.array([0, 0, 1]))
        f.create_group("mask").create_dataset("train", data=np.array([b"demo_0"]))

    path = _h5(tmp_path / "lift_ph.hdf5", build)
    # Execute
    (episode,) = read_episodes(path)
    info = dataset_info(path)
    # Assert
    assert episode.attrs == {"model_file": "<mujoco/>"}
    assert np.array_equal(episode.obs["eef_pos"], np.arange(9.0).reshape(3, 3))
    assert episode.rewards is not None and episode.rewards.tolist() == [0.0, 0.0, 1.0]
    assert (info.format_version, info.action_dim, info.obs_shapes) == (0, 7, {"eef_pos": (3,)})
