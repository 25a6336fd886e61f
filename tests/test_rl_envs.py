"""The masked CartPole variants: Gymnasium API, check_env, seed determinism, snapshots, physics."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from fleetmerge.fleet.rl.envs import (
    ENV_ID,
    CartPoleVariant,
    MaskedCartPoleEnv,
    draw_variants,
    make_vector_env,
    register_envs,
)


def _play(env: MaskedCartPoleEnv, actions: list[int], seed: int | None = None) -> list[np.ndarray]:
    if seed is not None:
        env.reset(seed=seed)
    out = []
    for a in actions:
        obs, _, terminated, truncated, _ = env.step(a)
        out.append(obs)
        if terminated or truncated:
            out.append(env.reset()[0])
    return out


def test_registered_env_passes_check_env_and_hides_velocities() -> None:
    register_envs()
    register_envs()  # idempotent
    env = gym.make(ENV_ID, pole_half_length=0.8, pole_mass=0.3)
    check_env(env.unwrapped, skip_render_check=True)
    obs, info = env.reset(seed=3)
    assert obs.shape == (2,) and obs.dtype == np.float32 and info == {}
    assert env.observation_space.contains(obs)
    state = env.unwrapped.state  # type: ignore[attr-defined]
    np.testing.assert_allclose(obs, np.asarray(state, dtype=np.float32)[[0, 2]])


def test_same_seed_same_episode_and_variants_change_the_physics() -> None:
    actions = [int(a) for a in np.random.default_rng(0).integers(0, 2, size=60)]
    a = _play(MaskedCartPoleEnv(), actions, seed=7)
    b = _play(MaskedCartPoleEnv(), actions, seed=7)
    c = _play(MaskedCartPoleEnv(pole_half_length=1.0, pole_mass=0.4), actions, seed=7)
    np.testing.assert_array_equal(np.stack(a), np.stack(b))
    assert not np.allclose(np.stack(a)[:20], np.stack(c)[:20])


def test_truncation_at_the_episode_limit() -> None:
    env = MaskedCartPoleEnv(max_episode_steps=5)
    env.reset(seed=0)
    flags = [env.step(i % 2)[3] for i in range(5)]
    assert flags == [False, False, False, False, True]


def test_snapshot_restore_continues_the_same_episodes() -> None:
    actions = [int(a) for a in np.random.default_rng(1).integers(0, 2, size=80)]
    env = MaskedCartPoleEnv()
    _play(env, actions[:30], seed=5)
    snapshot = env.snapshot()
    first = _play(env, actions[30:])
    other = MaskedCartPoleEnv()
    other.reset(seed=999)
    other.restore(snapshot)
    np.testing.assert_array_equal(np.stack(first), np.stack(_play(other, actions[30:])))


def test_vector_env_same_step_autoreset_and_variant_draws() -> None:
    variants = draw_variants(3, seed=0)
    assert variants == draw_variants(3, seed=0) and variants != draw_variants(3, seed=1)
    assert all(0.3 <= v.pole_half_length <= 1.2 and 0.05 <= v.pole_mass <= 0.5 for v in variants)
    envs = make_vector_env([CartPoleVariant()] * 2, max_episode_steps=3)
    envs.reset(seed=0)
    for _ in range(3):
        obs, _, _, truncated, info = envs.step(np.array([0, 1]))
    assert truncated.all() and "final_obs" in info
    assert np.all(np.abs(obs) <= 0.05 + 1e-6)  # already the next episode's first observation


def test_invalid_variant_raises() -> None:
    with pytest.raises(ValueError, match="positive"):
        CartPoleVariant(pole_half_length=0.0)
