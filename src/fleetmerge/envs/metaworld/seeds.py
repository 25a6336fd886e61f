"""The seed scheme: demonstration and evaluation episodes draw from disjoint ranges.

Every Meta-World episode here starts from ``env.reset(seed=s)``, which reseeds the environment's
generator; the object and goal placement of that episode is drawn from it, so ``s`` alone fixes
the episode's initial layout. The ranges::

    demonstrations  s = seed * 1_000_000 + attempt                  in [0, 1e9)
    evaluation      s = 1_000_000_000 + seed * 1_000_000 + episode  in [1e9, 2e9)

with ``0 <= seed < 1000`` and ``0 <= attempt, episode < 1_000_000``. No evaluation episode ever
starts from the layout of a demonstration, whatever seeds the two use; two runs with different
``seed`` never share an episode either. The same ``s`` is used for every task (each task draws
its own layout from it).
"""

from __future__ import annotations

__all__ = ["EVAL_SEED_OFFSET", "MAX_BASE_SEED", "SEEDS_PER_RUN", "demo_seed", "eval_seed"]

SEEDS_PER_RUN = 1_000_000
"""Episodes available to one base seed (attempts for demonstrations, episodes for evaluation)."""
MAX_BASE_SEED = 1000
"""Base seeds are in ``[0, MAX_BASE_SEED)``."""
EVAL_SEED_OFFSET = SEEDS_PER_RUN * MAX_BASE_SEED
"""Evaluation seeds start here; demonstration seeds lie below it."""


def demo_seed(seed: int, attempt: int) -> int:
    """Reset seed of the ``attempt``-th expert episode of a collection run with base ``seed``."""
    _check(seed, attempt, "attempt")
    return seed * SEEDS_PER_RUN + attempt


def eval_seed(seed: int, episode: int) -> int:
    """Reset seed of the ``episode``-th evaluation episode (of each task) with base ``seed``."""
    _check(seed, episode, "episode")
    return EVAL_SEED_OFFSET + seed * SEEDS_PER_RUN + episode


def _check(seed: int, index: int, what: str) -> None:
    if not 0 <= seed < MAX_BASE_SEED:
        raise ValueError(f"seed must be in [0, {MAX_BASE_SEED}), got {seed}")
    if not 0 <= index < SEEDS_PER_RUN:
        raise ValueError(f"{what} index must be in [0, {SEEDS_PER_RUN}), got {index}")
