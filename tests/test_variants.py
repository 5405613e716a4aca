"""Changed-dynamics variants: registered, same spaces as the originals, physics actually changed."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

from sb3_batchirl.envs import VARIANTS


@pytest.mark.parametrize("env_id", sorted(VARIANTS))
def test_variant_registered_with_original_interface(env_id: str) -> None:
    original_id, changes = VARIANTS[env_id]
    env, original = gym.make(env_id), gym.make(original_id)
    assert env.observation_space == original.observation_space
    assert env.action_space == original.action_space
    assert env.spec.max_episode_steps == original.spec.max_episode_steps
    for name, value in changes.items():
        assert getattr(env.unwrapped, name) == value != getattr(original.unwrapped, name)


@pytest.mark.parametrize("env_id", sorted(VARIANTS))
def test_variant_dynamics_differ(env_id: str) -> None:
    original_id, _ = VARIANTS[env_id]
    env, original = gym.make(env_id), gym.make(original_id)
    obs_a, _ = env.reset(seed=3)
    obs_b, _ = original.reset(seed=3)
    np.testing.assert_array_equal(obs_a, obs_b)  # same start distribution
    for _ in range(5):
        obs_a, *_ = env.step(0)
        obs_b, *_ = original.step(0)
    assert not np.allclose(obs_a, obs_b)


def test_cartpole_cached_masses_follow_the_change() -> None:
    env = gym.make("sb3_batchirl/CartPoleLongPole-v1").unwrapped
    assert env.polemass_length == pytest.approx(0.2 * 1.0)
    assert env.total_mass == pytest.approx(0.2 + 1.0)
