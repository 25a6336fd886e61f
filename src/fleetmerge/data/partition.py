"""Who holds what: split item indices (episodes, samples) among the robots of a fleet.

Every function returns disjoint, sorted int64 index arrays that together cover every item exactly
once, and draws all randomness from the ``np.random.Generator`` it is given.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

__all__ = ["partition_by_group", "partition_dirichlet", "partition_iid"]


def partition_iid(num_items: int, num_robots: int, rng: np.random.Generator) -> list[np.ndarray]:
    """Shuffle ``range(num_items)`` and deal it into ``num_robots`` shares.

    Share sizes differ by at most one; each share is a sorted ``(n_r,)`` int64 array.
    """
    _check_robots(num_items, num_robots, min_size=1)
    _check_rng(rng)
    shares = np.array_split(rng.permutation(num_items), num_robots)
    return [np.sort(share).astype(np.int64) for share in shares]


def partition_dirichlet(
    labels: np.ndarray,
    num_robots: int,
    alpha: float,
    rng: np.random.Generator,
    min_size: int = 1,
    *,
    max_tries: int = 100,
) -> list[np.ndarray]:
    """Label-skewed shares: each label's items are split by proportions ``~ Dirichlet(alpha)``.

    ``labels`` is ``(num_items,)`` (ints or strings). Small ``alpha`` (0.1) gives each robot few
    labels; large ``alpha`` (100) approaches iid. The draw is repeated, up to ``max_tries`` times,
    until every robot holds at least ``min_size`` items; then ``ValueError``.
    """
    labels = np.asarray(labels)
    if labels.ndim != 1:
        raise ValueError(f"labels must be 1-D (one label per item), got shape {labels.shape}")
    if not (math.isfinite(alpha) and alpha > 0):
        raise ValueError(f"alpha must be a finite number > 0 (0.1 skewed, 100 ~iid), got {alpha}")
    if max_tries < 1:
        raise ValueError(f"max_tries must be >= 1, got {max_tries}")
    _check_robots(len(labels), num_robots, min_size)
    _check_rng(rng)
    by_label = [np.flatnonzero(labels == value) for value in np.unique(labels)]
    for _ in range(max_tries):
        shares = _dirichlet_draw(by_label, num_robots, alpha, rng)
        if min(len(share) for share in shares) >= min_size:
            return shares
    raise ValueError(
        f"no Dirichlet(alpha={alpha}) split of {len(labels)} items gave all {num_robots} robots "
        f">= {min_size} items in {max_tries} tries: raise alpha, lower min_size or num_robots, "
        "or raise max_tries"
    )


def _dirichlet_draw(
    by_label: list[np.ndarray], num_robots: int, alpha: float, rng: np.random.Generator
) -> list[np.ndarray]:
    """One draw: every label's (shuffled) items cut at cumulative Dirichlet proportions."""
    parts: list[list[np.ndarray]] = [[] for _ in range(num_robots)]
    for items in by_label:
        proportions = rng.dirichlet(np.full(num_robots, alpha))
        cuts = (np.cumsum(proportions)[:-1] * len(items)).astype(np.int64)
        for robot, chunk in enumerate(np.split(rng.permutation(items), cuts)):
            parts[robot].append(chunk)
    return [np.sort(np.concatenate(p)).astype(np.int64) for p in parts]


def partition_by_group(
    groups: Sequence[str],
    *,
    robots_per_group: int = 1,
    rng: np.random.Generator | None = None,
) -> dict[str, np.ndarray]:
    """Shares by group: item ``i`` goes to the robot of ``groups[i]`` (e.g. one task per robot).

    Returns ``{group: indices}`` in sorted group order. With ``robots_per_group = k > 1`` each
    group is dealt iid (with ``rng``) among ``k`` robots named ``"{group}/0" ... "{group}/{k-1}"``.
    """
    names = np.asarray(groups, dtype=str)
    if names.ndim != 1 or len(names) == 0:
        raise ValueError(f"groups must be a non-empty sequence of str, got shape {names.shape}")
    if robots_per_group < 1:
        raise ValueError(f"robots_per_group must be >= 1, got {robots_per_group}")
    if robots_per_group > 1 and rng is None:
        raise ValueError("robots_per_group > 1 splits groups at random: pass rng")
    shares: dict[str, np.ndarray] = {}
    for group in np.unique(names):
        name, items = str(group), np.flatnonzero(names == group).astype(np.int64)
        if rng is None or robots_per_group == 1:
            shares[name] = items
            continue
        _check_robots(len(items), robots_per_group, min_size=1, what=f"items in group {name!r}")
        for k, part in enumerate(partition_iid(len(items), robots_per_group, rng)):
            shares[f"{name}/{k}"] = items[part]
    return shares


def _check_robots(num_items: int, num_robots: int, min_size: int, what: str = "items") -> None:
    if num_robots < 1:
        raise ValueError(f"num_robots must be >= 1, got {num_robots}")
    if min_size < 0:
        raise ValueError(f"min_size must be >= 0, got {min_size}")
    if num_items < num_robots * max(min_size, 1):
        raise ValueError(
            f"{num_items} {what} cannot give {num_robots} robots >= {max(min_size, 1)} items "
            "each: use fewer robots or more data"
        )


def _check_rng(rng: object) -> None:
    if not isinstance(rng, np.random.Generator):
        raise TypeError(
            f"rng must be a numpy Generator, got {type(rng).__name__}: pass np.random.default_rng(seed)"
        )
