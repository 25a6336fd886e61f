"""fleetmerge.data.windows: BC-RNN windows reproduce the episodes, pad and mask as documented."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from fleetmerge.data import Episode, SequenceWindows, WindowBatch, concat_obs


def counting_episode(steps: int, start: float = 0.0) -> Episode:
    """obs['t'] and actions hold the step number (+ start), so windows are easy to read."""
    t = start + np.arange(steps, dtype=np.float64)
    return Episode(
        obs={"t": t[:, None].astype(np.float32), "img": np.ones((steps, 2, 2), np.uint8)},
        actions=np.stack([t, -t], axis=1),
    )


def reference_windows(
    episodes: list[Episode], window: int, pad: str, key: str
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Plain loops: (W, L, ...) obs[key], (W, L, A) actions, (W, L) mask."""
    obs: list[np.ndarray] = []
    actions: list[np.ndarray] = []
    mask: list[list[bool]] = []
    for ep in episodes:
        for start in range(ep.num_samples):
            for arrays, source in ((obs, ep.obs[key]), (actions, ep.actions)):
                rows = []
                for step in range(start, start + window):
                    row = source[min(step, ep.num_samples - 1)].astype(np.float32)
                    rows.append(row if step < ep.num_samples or pad == "edge" else 0 * row)
                arrays.append(np.stack(rows))
            mask.append([start + i < ep.num_samples for i in range(window)])
    return np.stack(obs), np.stack(actions), np.array(mask)


def concat_batches(batches: list[WindowBatch]) -> WindowBatch:
    return WindowBatch(
        obs={k: torch.cat([b.obs[k] for b in batches]) for k in batches[0].obs},
        actions=torch.cat([b.actions for b in batches]),
        mask=torch.cat([b.mask for b in batches]),
    )


@st.composite
def episode_lists(draw: st.DrawFn) -> list[Episode]:
    rng = np.random.default_rng(draw(st.integers(0, 2**16)))
    lengths = draw(st.lists(st.integers(1, 7), min_size=1, max_size=4))
    return [
        Episode(
            obs={"x": rng.normal(size=(n, 2, 3)), "y": rng.integers(0, 9, size=n)},
            actions=rng.normal(size=(n, 2)).astype(np.float32),
        )
        for n in lengths
    ]


# ----------------------------------------------------------------------------- contents


@settings(max_examples=60, deadline=None)
@given(
    episodes=episode_lists(),
    window=st.integers(1, 9),
    pad=st.sampled_from(["edge", "zero"]),
    batch_size=st.integers(1, 10),
)
def test_iterate_reproduces_episode_data_and_masks(
    episodes: list[Episode], window: int, pad: str, batch_size: int
) -> None:
    # Prepare
    windows = SequenceWindows(episodes, window=window, pad=pad)
    # Execute
    got = concat_batches(list(windows.iterate(batch_size)))
    # Assert
    for key in ("x", "y"):
        want_obs, want_actions, want_mask = reference_windows(episodes, window, pad, key)
        assert np.array_equal(got.obs[key].numpy(), want_obs)
    assert np.array_equal(got.actions.numpy(), want_actions)
    assert np.array_equal(got.mask.numpy(), want_mask)
    assert len(windows) == windows.num_samples == sum(ep.num_samples for ep in episodes)


@pytest.mark.parametrize(
    ("pad", "actions", "mask"),
    [
        ("edge", [[1.0, 2.0, 2.0, 2.0], [10.0, 11.0, 11.0, 11.0]], [[1, 1, 0, 0], [1, 1, 0, 0]]),
        ("zero", [[1.0, 2.0, 0.0, 0.0], [10.0, 11.0, 0.0, 0.0]], [[1, 1, 0, 0], [1, 1, 0, 0]]),
    ],
)
def test_window_past_episode_end_is_padded_and_masked(
    pad: str, actions: list[list[float]], mask: list[list[int]]
) -> None:
    # Prepare: episode 0 is steps 0,1,2; episode 1 (shorter than the window) is steps 10,11
    windows = SequenceWindows(
        [counting_episode(3), counting_episode(2, start=10.0)],
        window=4,
        pad=pad,
    )
    # Execute: window 1 starts at step 1 of episode 0, window 3 at step 0 of episode 1
    batch = windows.gather(torch.tensor([1, 3]))
    # Assert
    assert batch.actions[..., 0].tolist() == actions
    assert batch.actions[..., 1].tolist() == [[-a for a in row] for row in actions]
    assert batch.mask.tolist() == [[bool(m) for m in row] for row in mask]
    assert batch.obs["t"][..., 0].tolist() == actions


def test_batch_shapes_and_dtypes() -> None:
    # Prepare
    windows = SequenceWindows([counting_episode(5)], window=3)
    # Execute
    batch = windows.sample(8, torch.Generator().manual_seed(0))
    # Assert
    assert batch.obs["t"].shape == (8, 3, 1)
    assert batch.obs["img"].shape == (8, 3, 2, 2)
    assert batch.obs["img"].dtype == torch.float32
    assert batch.actions.shape == (8, 3, 2)
    assert batch.actions.dtype == torch.float32
    assert batch.mask.shape == (8, 3)
    assert batch.mask.dtype == torch.bool
    assert bool(batch.mask[:, 0].all())


def test_obs_keys_selects_and_orders() -> None:
    # Prepare
    windows = SequenceWindows([counting_episode(4)], window=2, obs_keys=["t"])
    # Execute
    batch = next(windows.iterate(4))
    # Assert
    assert windows.obs_keys == ("t",)
    assert list(batch.obs) == ["t"]


def test_iterate_visits_every_window_once_in_order() -> None:
    # Prepare
    windows = SequenceWindows([counting_episode(4), counting_episode(3, start=100.0)], window=2)
    # Execute
    batches = list(windows.iterate(3))
    # Assert
    assert [len(b.actions) for b in batches] == [3, 3, 1]
    starts = torch.cat([b.actions[:, 0, 0] for b in batches]).tolist()
    assert starts == [0.0, 1.0, 2.0, 3.0, 100.0, 101.0, 102.0]


# ----------------------------------------------------------------------------- sampling


def test_sample_is_deterministic_for_a_seed() -> None:
    # Prepare
    windows = SequenceWindows([counting_episode(50, start=100.0 * i) for i in range(20)], window=5)
    # Execute
    first = windows.sample(64, torch.Generator().manual_seed(7))
    again = windows.sample(64, torch.Generator().manual_seed(7))
    other = windows.sample(64, torch.Generator().manual_seed(8))
    # Assert
    assert torch.equal(first.actions, again.actions)
    assert torch.equal(first.mask, again.mask)
    assert not torch.equal(first.actions, other.actions)


def test_sampled_windows_are_real_windows() -> None:
    # Prepare: step values are unique, so each window's first action names its start
    episodes = [counting_episode(n, start=100.0 * i) for i, n in enumerate([1, 6, 3, 9])]
    windows = SequenceWindows(episodes, window=4, pad="zero")
    every = concat_batches(list(windows.iterate(100)))
    by_first_step = {float(a): i for i, a in enumerate(every.actions[:, 0, 0])}
    # Execute
    batch = windows.sample(200, torch.Generator().manual_seed(0))
    # Assert
    index = torch.tensor([by_first_step[float(a)] for a in batch.actions[:, 0, 0]])
    assert torch.equal(batch.actions, every.actions[index])
    assert torch.equal(batch.mask, every.mask[index])
    assert torch.equal(batch.obs["t"], every.obs["t"][index])
    assert len(set(index.tolist())) == len(windows)  # 200 draws of 19 windows hit all of them


def test_batch_to_device_keeps_values() -> None:
    # Prepare
    batch = SequenceWindows([counting_episode(3)], window=2).gather(torch.tensor([0, 2]))
    # Execute
    moved = batch.to("cpu")
    # Assert
    assert torch.equal(moved.actions, batch.actions)
    assert torch.equal(moved.obs["t"], batch.obs["t"])


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"window": 0}, "window must be >= 1"),
        ({"window": 2, "pad": "reflect"}, "pad must be"),
        ({"window": 2, "obs_keys": ["depth"]}, "subset of"),
        ({"window": 2, "obs_keys": []}, "non-empty"),
    ],
)
def test_invalid_arguments_raise(kwargs: dict[str, object], match: str) -> None:
    # Execute / Assert
    with pytest.raises(ValueError, match=match):
        SequenceWindows([counting_episode(3)], **kwargs)


def test_invalid_batch_size_raises() -> None:
    # Prepare
    windows = SequenceWindows([counting_episode(3)], window=2)
    # Execute / Assert
    with pytest.raises(ValueError, match="batch_size"):
        windows.sample(0, torch.Generator())
    with pytest.raises(ValueError, match="batch_size"):
        next(windows.iterate(0))


# ----------------------------------------------------------------------------- concat_obs


def test_concat_obs_flattens_trailing_dims_in_key_order() -> None:
    # Prepare
    obs = {
        "a": torch.arange(2 * 3 * 2.0).reshape(2, 3, 2),
        "b": torch.full((2, 3, 2, 2), -1.0),
        "c": torch.full((2, 3), 7.0),
    }
    # Execute
    flat = concat_obs(obs, ["b", "a", "c"])
    # Assert
    assert flat.shape == (2, 3, 4 + 2 + 1)
    assert torch.equal(flat[..., :4], torch.full((2, 3, 4), -1.0))
    assert torch.equal(flat[..., 4:6], obs["a"])
    assert torch.equal(flat[..., 6], obs["c"])


def test_concat_obs_one_step() -> None:
    # Prepare
    obs = {"a": torch.zeros(5, 3), "b": torch.ones(5, 2, 2)}
    # Execute
    flat = concat_obs(obs, ["a", "b"], batch_dims=1)
    # Assert
    assert flat.shape == (5, 7)
    assert flat[:, 3:].sum().item() == 20.0


def test_concat_obs_rejects_bad_input() -> None:
    # Prepare
    obs = {"a": torch.zeros(2, 3, 1), "b": torch.zeros(2, 4, 1)}
    # Execute / Assert
    with pytest.raises(KeyError, match="available"):
        concat_obs(obs, ["a", "z"])
    with pytest.raises(ValueError, match="leading dims"):
        concat_obs(obs, ["a", "b"])
    with pytest.raises(ValueError, match="empty"):
        concat_obs(obs, [])
