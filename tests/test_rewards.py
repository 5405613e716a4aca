"""Learned reward and its env wrappers: the wrapped reward equals ``learned_reward`` exactly."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from stable_baselines3.common.env_util import make_vec_env

from sb3_batchirl.features import StateActionFeatures
from sb3_batchirl.rewards import (
    TAIL_SHARE,
    LearnedReward,
    LearnedRewardVecEnvWrapper,
    LearnedRewardWrapper,
    transition_rewards,
)


def _reward(seed: int = 0, next_state: bool = False) -> LearnedReward:
    th.manual_seed(seed)
    layer = th.nn.Sequential(th.nn.Linear(4, 8), th.nn.Tanh())
    fm = StateActionFeatures(layer, state_dim=8, n_actions=2, state_norm_bound=np.sqrt(8))
    w = np.random.default_rng(seed).normal(size=fm.dim)
    space = gym.make("CartPole-v1").observation_space
    return LearnedReward(fm, w / np.linalg.norm(w), space, next_state=next_state)


def test_feature_norm_bounded() -> None:
    fm = _reward().feature_map
    obs = th.randn(64, 4) * 10
    feats = fm(obs, th.randint(0, 2, (64,)))
    assert feats.shape == (64, 10)
    assert th.all(feats.norm(dim=1) <= 1.0 + 1e-6)
    all_a = fm.all_actions(obs)
    th.testing.assert_close(all_a[:, 1], fm(obs, th.ones(64, dtype=th.long)))
    probs = th.tensor([[0.25, 0.75]]).expand(64, 2)
    th.testing.assert_close(fm.expected(obs, probs), 0.25 * all_a[:, 0] + 0.75 * all_a[:, 1])


def test_learned_reward_is_linear_in_features() -> None:
    reward = _reward()
    obs = np.random.default_rng(1).normal(size=(5, 4)).astype(np.float32)
    acts = np.array([0, 1, 1, 0, 1])
    expected = reward.feature_map(th.as_tensor(obs), th.as_tensor(acts)).numpy() @ reward.weights
    np.testing.assert_allclose(reward(obs, acts), expected, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(reward.all_actions(obs)[np.arange(5), acts], reward(obs, acts), rtol=1e-6)
    with pytest.raises(ValueError, match="actions must be in"):
        reward(obs, np.array([0, 1, 2, 0, 1]))
    with pytest.raises(ValueError, match="5 observations but 4 actions"):
        reward(obs, acts[:4])
    with pytest.raises(ValueError, match="finite"):
        LearnedReward(reward.feature_map, np.full(10, np.nan), reward.observation_space)


def test_learned_reward_takes_imitations_four_argument_call() -> None:
    """imitation calls a reward as ``(obs, acts, next_obs, dones)``, positionally; ``R(s, a)`` ignores the last two."""
    reward = _reward()
    rng = np.random.default_rng(2)
    obs, next_obs = rng.normal(size=(2, 6, 4)).astype(np.float32)
    acts, dones = np.array([0, 1, 1, 0, 1, 0]), np.zeros(6, dtype=bool)
    np.testing.assert_array_equal(reward(obs, acts, next_obs, dones), reward(obs, acts))
    with pytest.raises(ValueError, match="6 observations but 5 dones"):
        reward(obs, acts, next_obs, dones[:5])


def test_gym_wrapper_reward_equals_learned_reward() -> None:
    reward = _reward()
    env = LearnedRewardWrapper(gym.make("CartPole-v1"), reward)
    obs, _ = env.reset(seed=0)
    for t in range(20):
        action = t % 2
        next_obs, r, terminated, truncated, info = env.step(action)
        assert r == pytest.approx(float(reward(obs[None], np.array([action]))[0]), abs=1e-7)
        assert info["original_reward"] == 1.0
        obs = next_obs
        if terminated or truncated:
            obs, _ = env.reset()


def test_vec_wrapper_reward_equals_learned_reward() -> None:
    reward = _reward()
    venv = LearnedRewardVecEnvWrapper(make_vec_env("CartPole-v1", n_envs=3, seed=0), reward)
    obs = venv.reset()
    for _ in range(30):
        actions = np.array([0, 1, 0])
        next_obs, rewards, _, infos = venv.step(actions)
        np.testing.assert_allclose(rewards, reward(obs, actions), rtol=1e-6)
        assert all(info["original_reward"] == 1.0 for info in infos)
        obs = next_obs


def test_sb3_trains_on_wrapped_env() -> None:
    from stable_baselines3 import PPO

    env = LearnedRewardWrapper(gym.make("CartPole-v1"), _reward())
    PPO("MlpPolicy", env, n_steps=64, batch_size=32, n_epochs=1, seed=0).learn(64)


def test_next_state_reward_scores_where_the_action_leads() -> None:
    reward, plain = _reward(next_state=True), _reward()
    rng = np.random.default_rng(3)
    obs, next_obs = rng.normal(size=(2, 6, 4)).astype(np.float32)
    acts = np.array([0, 1, 1, 0, 1, 0])
    np.testing.assert_array_equal(reward(obs, acts, next_obs), plain(next_obs, acts))
    np.testing.assert_array_equal(reward(obs, acts), plain(obs, acts))  # no s' given: the state itself
    np.testing.assert_array_equal(transition_rewards(reward, obs, acts, next_obs), plain(next_obs, acts))
    np.testing.assert_array_equal(transition_rewards(plain, obs, acts, next_obs), plain(obs, acts))
    assert reward(obs[0], acts[0], next_obs[0]) == plain(next_obs[0], acts[0])
    with pytest.raises(ValueError, match="next_observations must have the observations' shape"):
        reward(obs, acts, next_obs[:, :3])


def test_wrappers_hand_a_next_state_reward_where_the_action_led() -> None:
    """Gym and VecEnv wrappers pay ``R(s')``; after an auto-reset, ``s'`` is the terminal observation."""
    reward, plain = _reward(next_state=True), _reward()
    env = LearnedRewardWrapper(gym.make("CartPole-v1"), reward)
    env.reset(seed=0)
    for _ in range(15):
        next_obs, r, terminated, truncated, _ = env.step(0)
        assert r == pytest.approx(float(plain(next_obs[None], np.array([0]))[0]), abs=1e-7)
        if terminated or truncated:
            env.reset()
    venv = LearnedRewardVecEnvWrapper(make_vec_env("CartPole-v1", n_envs=2, seed=0), reward)
    venv.reset()
    ended = 0
    for _ in range(40):  # always pushing left: the pole falls within ~10 steps, so resets happen
        actions = np.zeros(2, dtype=np.int64)
        obs, rewards, dones, infos = venv.step(actions)
        landed = np.array([info["terminal_observation"] if d else o for o, d, info in zip(obs, dones, infos)])
        np.testing.assert_allclose(rewards, plain(landed, actions), rtol=1e-6)
        ended += int(dones.sum())
    assert ended > 0


def test_offline_relabelling_hands_next_states_to_a_next_state_reward() -> None:
    from sb3_batchirl.base_class import relabel_rewards
    from sb3_batchirl.data.bundled import load_demonstrations

    demos = load_demonstrations("CartPole-v1", n_trajectories=2, seed=0)
    flat = demos.flat()
    got = relabel_rewards(demos, _reward(next_state=True), th.device("cpu")).numpy()
    np.testing.assert_allclose(got, _reward()(flat["next_observations"], flat["actions"]), rtol=1e-6)


@pytest.mark.parametrize("shift", [0.0, 1.0])
def test_the_soft_tail_is_bounded_by_the_datas_best_and_never_flat(shift: float) -> None:
    """Linear from ``TAIL_SHARE`` at ``low`` to 1 at ``high``, capped there, ``TAIL_SHARE / (1 + sqrt(-u))`` below."""
    plain = _reward()
    obs = np.random.default_rng(4).normal(size=(200, 4)).astype(np.float32) * 3
    acts = np.zeros(200, dtype=np.int64)
    raw = plain(obs, acts).astype(np.float64)
    low, high = np.quantile(raw, [0.4, 0.6])
    scale = high - low
    space = plain.observation_space
    soft = LearnedReward(
        plain.feature_map, plain.weights, space, shift=shift, scale=scale, clip=(low, high), tail="soft"
    )
    got = soft(obs, acts).astype(np.float64)
    u = (np.minimum(raw, high) - low) / scale
    expected = np.where(u >= 0, TAIL_SHARE + (1 - TAIL_SHARE) * u, TAIL_SHARE / (1 + np.sqrt(np.abs(u)))) - shift
    np.testing.assert_allclose(got, expected, rtol=1e-5, atol=1e-6)
    assert got.max() == pytest.approx(1.0 - shift, abs=1e-6) and got.min() > -shift  # within one unit, above its floor
    below = raw < low  # the hard clip is flat there; the soft tail keeps every state's order
    assert below.sum() > 50 and len(set(np.round(got[below], 7))) == int(below.sum())
    ends = soft._transform(np.array([low, high, high + 5.0, low - 4 * scale]))
    np.testing.assert_allclose(ends, np.array([TAIL_SHARE, 1.0, 1.0, TAIL_SHARE / 3]) - shift, atol=1e-6)
    with pytest.raises(ValueError, match="tail must be one of"):
        LearnedReward(plain.feature_map, plain.weights, space, tail="soft")
    with pytest.raises(ValueError, match="tail must be one of"):
        LearnedReward(plain.feature_map, plain.weights, space, clip=(0, 1), tail="hard")
