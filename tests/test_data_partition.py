"""fleetmerge.data.partition: exact covers, label skew, bounded re-draws, clear errors."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import event, given, settings
from hypothesis import strategies as st

from fleetmerge.data import partition_by_group, partition_dirichlet, partition_iid


def assert_exact_cover(shares: list[np.ndarray], num_items: int) -> None:
    """Disjoint sorted int64 shares whose union is range(num_items)."""
    for share in shares:
        assert share.dtype == np.int64
        assert np.all(np.diff(share) > 0)
    merged = np.concatenate(shares)
    assert len(merged) == num_items
    assert np.array_equal(np.sort(merged), np.arange(num_items))


def mean_top_label_fraction(shares: list[np.ndarray], labels: np.ndarray) -> float:
    """How dominated each robot's share is by its most common label (1.0 = a single label)."""
    fractions = [np.bincount(labels[s]).max() / len(s) for s in shares if len(s)]
    return float(np.mean(fractions))


# ----------------------------------------------------------------------------- iid


@settings(max_examples=100, deadline=None)
@given(num_robots=st.integers(1, 12), extra=st.integers(0, 200), seed=st.integers(0, 2**32 - 1))
def test_iid_is_an_exact_balanced_cover(num_robots: int, extra: int, seed: int) -> None:
    # Prepare
    num_items = num_robots + extra
    # Execute
    shares = partition_iid(num_items, num_robots, np.random.default_rng(seed))
    # Assert
    assert len(shares) == num_robots
    assert_exact_cover(shares, num_items)
    sizes = [len(s) for s in shares]
    assert max(sizes) - min(sizes) <= 1


def test_iid_is_deterministic_and_shuffled() -> None:
    # Execute
    first = partition_iid(100, 4, np.random.default_rng(3))
    again = partition_iid(100, 4, np.random.default_rng(3))
    # Assert
    assert all(np.array_equal(a, b) for a, b in zip(first, again, strict=True))
    assert not np.array_equal(first[0], np.arange(25))


# ----------------------------------------------------------------------------- dirichlet


@settings(max_examples=100, deadline=None)
@given(
    num_robots=st.integers(1, 8),
    num_labels=st.integers(1, 6),
    per_label=st.integers(8, 40),
    alpha=st.sampled_from([0.3, 1.0, 10.0, 1000.0]),
    min_size=st.integers(0, 3),
    seed=st.integers(0, 2**32 - 1),
)
def test_dirichlet_is_an_exact_cover_with_min_size_or_says_why_not(
    num_robots: int, num_labels: int, per_label: int, alpha: float, min_size: int, seed: int
) -> None:
    # Prepare
    rng = np.random.default_rng(seed)
    labels = rng.permutation(np.repeat(np.arange(num_labels), per_label))
    # Execute
    try:
        shares = partition_dirichlet(labels, num_robots, alpha, rng, min_size=min_size)
    except ValueError as err:  # infeasible (too few items) or unlucky (100 draws)
        assert "fewer robots" in str(err) or "raise alpha" in str(err)
        event("refused")
        return
    # Assert
    event("split")
    assert len(shares) == num_robots
    assert_exact_cover(shares, len(labels))
    assert min(len(s) for s in shares) >= min_size


def test_dirichlet_small_alpha_skews_labels_large_alpha_does_not() -> None:
    # Prepare: 10 labels x 100 items, 5 robots. Measured over seeds 0-19 at alpha=0.05: the
    # mean top-label fraction was 0.46-0.69; at alpha=1000: 0.103-0.106 (iid gives ~0.1).
    labels = np.repeat(np.arange(10), 100)
    # Execute
    skewed = [partition_dirichlet(labels, 5, 0.05, np.random.default_rng(s)) for s in range(5)]
    mixed = [partition_dirichlet(labels, 5, 1000.0, np.random.default_rng(s)) for s in range(5)]
    # Assert
    assert min(mean_top_label_fraction(p, labels) for p in skewed) > 0.4
    assert max(mean_top_label_fraction(p, labels) for p in mixed) < 0.15


def test_dirichlet_accepts_string_labels() -> None:
    # Prepare
    labels = np.array(["hammer", "knife", "spatula", "wrench"] * 10)
    # Execute
    shares = partition_dirichlet(labels, 3, 1.0, np.random.default_rng(0))
    # Assert
    assert_exact_cover(shares, 40)


def test_dirichlet_gives_up_after_bounded_tries() -> None:
    # Prepare: with alpha -> 0 each label lands on one robot, so 2 labels never feed 6 robots
    labels = np.repeat([0, 1], 30)
    # Execute / Assert
    with pytest.raises(ValueError, match="in 7 tries: raise alpha"):
        partition_dirichlet(labels, 6, 1e-4, np.random.default_rng(0), max_tries=7)


# ----------------------------------------------------------------------------- by group


@settings(max_examples=60, deadline=None)
@given(
    groups=st.lists(st.sampled_from(["pick", "push", "reach"]), min_size=1, max_size=60),
)
def test_by_group_gives_each_group_its_items(groups: list[str]) -> None:
    # Execute
    shares = partition_by_group(groups)
    # Assert
    assert list(shares) == sorted(set(groups))
    assert_exact_cover(list(shares.values()), len(groups))
    for group, items in shares.items():
        assert {groups[i] for i in items} == {group}


def test_by_group_splits_groups_among_robots() -> None:
    # Prepare
    groups = ["hammer"] * 7 + ["wrench"] * 4
    # Execute
    shares = partition_by_group(groups, robots_per_group=2, rng=np.random.default_rng(0))
    # Assert
    assert list(shares) == ["hammer/0", "hammer/1", "wrench/0", "wrench/1"]
    assert [len(s) for s in shares.values()] == [4, 3, 2, 2]
    assert_exact_cover(list(shares.values()), 11)
    assert set(np.concatenate([shares["wrench/0"], shares["wrench/1"]])) == {7, 8, 9, 10}


# ----------------------------------------------------------------------------- errors


@pytest.mark.parametrize(
    ("call", "error", "match"),
    [
        (lambda rng: partition_iid(10, 0, rng), ValueError, "num_robots must be >= 1"),
        (lambda rng: partition_iid(3, 4, rng), ValueError, "3 items cannot give 4 robots"),
        (lambda rng: partition_iid(0, 1, rng), ValueError, "fewer robots or more data"),
        (lambda rng: partition_iid(5, 2, 0), TypeError, "default_rng"),
        (lambda rng: partition_dirichlet(np.zeros(9), 3, 0.0, rng), ValueError, "alpha must"),
        (lambda rng: partition_dirichlet(np.zeros(9), 3, -1.0, rng), ValueError, "alpha must"),
        (lambda rng: partition_dirichlet(np.zeros(9), 3, np.nan, rng), ValueError, "alpha must"),
        (lambda rng: partition_dirichlet(np.zeros(9), 0, 1.0, rng), ValueError, "num_robots"),
        (lambda rng: partition_dirichlet(np.zeros(2), 3, 1.0, rng), ValueError, "fewer robots"),
        (
            lambda rng: partition_dirichlet(np.zeros(9), 3, 1.0, rng, min_size=4),
            ValueError,
            ">= 4 items",
        ),
        (lambda rng: partition_dirichlet(np.zeros((3, 3)), 3, 1.0, rng), ValueError, "1-D"),
        (lambda rng: partition_by_group([]), ValueError, "non-empty"),
        (lambda rng: partition_by_group(["a"], robots_per_group=2), ValueError, "pass rng"),
        (
            lambda rng: partition_by_group(["a", "b", "b"], robots_per_group=2, rng=rng),
            ValueError,
            "1 items in group 'a'",
        ),
    ],
)
def test_invalid_arguments_raise_actionable_errors(call: object, error: type[Exception], match: str) -> None:
    # Prepare
    rng = np.random.default_rng(0)
    # Execute / Assert
    with pytest.raises(error, match=match):
        call(rng)  # type: ignore[operator]
