"""The reward-ranking benchmark's measurement: pooled per-step means and the paired bootstrap of their gaps."""

from __future__ import annotations

import numpy as np
import pytest

from benchmarks.reward_ranking import POLICIES, per_step_gaps, simulator_episodes, simulator_steps


class FirstEntry:
    """A reward of the state alone: its first entry."""

    def __call__(self, observations: np.ndarray, actions: np.ndarray) -> np.ndarray:
        return np.asarray(observations, dtype=np.float64)[:, 0]


def _episode(values: list[float]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    obs = np.array(values, dtype=np.float64)[:, None]
    return obs, np.zeros(len(values), dtype=np.int64), obs


def test_means_pool_every_step_and_identical_episodes_have_no_spread() -> None:
    episodes = {
        "expert": [_episode([1.0, 1.0, 1.0]), _episode([1.0, 1.0, 1.0])],
        "expert_eps0.3": [_episode([0.0, 1.0]), _episode([0.0, 1.0])],
        "random": [_episode([0.0]), _episode([0.0])],
    }
    stats = per_step_gaps(FirstEntry(), episodes)
    assert stats["reward_expert"] == 1.0 and stats["reward_expert_eps0.3"] == 0.5 and stats["reward_random"] == 0.0
    assert stats["gap_expert_eps"] == 0.5 and stats["gap_eps_random"] == 0.5
    assert stats["gap_expert_eps_se"] == 0.0 and stats["gap_eps_random_se"] == 0.0


def test_a_long_episode_weighs_by_its_steps_and_spread_shows_in_the_error() -> None:
    # Pooled over steps: (1 * 1 + 3 * 0) / 4 = 0.25, not the mean of the two episodes' means (0.5)
    episodes = {p: [_episode([1.0]), _episode([0.0, 0.0, 0.0])] for p in POLICIES}
    episodes["random"] = [_episode([0.0]), _episode([0.0, 0.0, 0.0])]
    stats = per_step_gaps(FirstEntry(), episodes)
    assert stats["reward_expert"] == pytest.approx(0.25)
    assert stats["gap_expert_eps"] == 0.0 and stats["gap_expert_eps_se"] == 0.0  # the same episodes: paired
    assert stats["gap_eps_random"] == pytest.approx(0.25) and stats["gap_eps_random_se"] > 0.0
    assert per_step_gaps(FirstEntry(), episodes) == stats  # the bootstrap is seeded


def test_steps_are_the_episodes_concatenated_and_episodes_share_their_first_states() -> None:
    parts = simulator_episodes("CartPole-v1", "random", 2, seed=5)
    flat = simulator_steps("CartPole-v1", "random", 2, seed=5)
    for i in range(3):
        np.testing.assert_array_equal(flat[i], np.concatenate([p[i] for p in parts]))
    expert = simulator_episodes("CartPole-v1", "expert", 2, seed=5)
    for mine, theirs in zip(parts, expert, strict=True):
        np.testing.assert_array_equal(mine[0][0], theirs[0][0])
