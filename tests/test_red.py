"""RED: the reward is exp(-sigma * distillation error), high on the expert's pairs, low off them; seeded."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
import torch as th

from sb3_batchirl.baselines import RED
from sb3_batchirl.data.bundled import load_demonstrations
from sb3_batchirl.data.collect import collect_demonstrations, random_policy

th.set_num_threads(1)


@pytest.fixture(scope="module")
def fitted() -> RED:
    return RED(load_demonstrations("CartPole-v1").subsample(3, seed=0), n_steps=400, seed=0).learn()


def test_reward_is_the_exponential_of_the_distillation_error(fitted: RED) -> None:
    flat = fitted.buffer.flat()
    obs, acts = flat["observations"][:40], flat["actions"][:40]
    reward = fitted.reward(obs, acts)
    assert reward.shape == (40,) and reward.dtype == np.float32
    np.testing.assert_allclose(reward, np.exp(-fitted.sigma * fitted.squared_error(obs, acts)), rtol=1e-6)
    table = fitted.reward.all_actions(obs)
    np.testing.assert_allclose(table[np.arange(40), acts], reward, rtol=1e-6)
    # sigma=None: the expert's mean error maps to exp(-1)
    errors = fitted.squared_error(flat["observations"], flat["actions"])
    assert fitted.sigma == pytest.approx(1.0 / errors.mean())


def test_expert_pairs_score_above_other_actions_and_a_random_policy(fitted: RED) -> None:
    flat = fitted.buffer.flat()
    env = gym.make("CartPole-v1")
    rnd = collect_demonstrations(random_policy(env), env, 5, seed=0).flat()
    expert = fitted.reward(flat["observations"], flat["actions"]).mean()
    other = fitted.reward(flat["observations"], 1 - flat["actions"]).mean()
    random = fitted.reward(rnd["observations"], rnd["actions"]).mean()
    assert expert > 2 * other and expert > 2 * random
    assert fitted.history[-1] < 0.1 * fitted.history[0]  # f_hat did learn f on the expert's pairs


def test_same_seed_same_reward_and_global_rng_untouched() -> None:
    demos = load_demonstrations("CartPole-v1").subsample(2, seed=1)
    flat = demos.flat()
    state = th.random.get_rng_state()
    a, b = (RED(demos, n_steps=50, seed=3).learn().reward for _ in range(2))
    assert th.equal(state, th.random.get_rng_state())
    np.testing.assert_array_equal(a(flat["observations"], flat["actions"]), b(flat["observations"], flat["actions"]))
    c = RED(demos, n_steps=50, seed=4).learn().reward
    assert not np.allclose(a(flat["observations"], flat["actions"]), c(flat["observations"], flat["actions"]))


def test_bad_settings_raise() -> None:
    demos = load_demonstrations("CartPole-v1").subsample(1, seed=0)
    with pytest.raises(ValueError, match="sigma"):
        RED(demos, sigma=0.0)
    with pytest.raises(ValueError, match="n_steps"):
        RED(demos, n_steps=0)
    with pytest.raises(RuntimeError, match="learn"):
        _ = RED(demos).reward
    red = RED(demos, n_steps=5).learn()
    with pytest.raises(ValueError, match="actions must be in"):
        red.reward(demos.flat()["observations"][:2], np.array([0, 2]))
    with pytest.raises(ValueError, match="observations but"):
        red.reward(demos.flat()["observations"][:2], np.array([0]))


def test_takes_imitations_four_argument_call(fitted: RED) -> None:
    flat = fitted.buffer.flat()
    obs, acts, nxt = flat["observations"][:5], flat["actions"][:5], flat["next_observations"][:5]
    np.testing.assert_array_equal(fitted.reward(obs, acts, nxt, np.zeros(5, dtype=bool)), fitted.reward(obs, acts))
    with pytest.raises(ValueError, match="next_observations"):
        fitted.reward(obs, acts, nxt[:3])
