"""Fixed-horizon envs: no early end, the original's dynamics until it would end, then physics or absorption."""

from __future__ import annotations

import warnings
from collections.abc import Callable

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.envs.classic_control.cartpole import CartPoleEnv

from sb3_batchirl.envs import FIXED_HORIZON, FIXED_HORIZON_OF, TASK_OF, FixedHorizonWrapper, make_fixed_horizon


def ending_policy(source: str) -> Callable[[np.ndarray], int]:
    """A policy that makes the original end early: CartPole falls, MountainCar and Acrobot reach the goal."""
    if "CartPole" in source:
        return lambda obs: 1  # always push right
    if "MountainCar" in source:
        return lambda obs: 2 if obs[1] > 0 else 0  # push along the velocity: pumps energy
    return lambda obs: 2 if obs[5] > 0 else 0  # torque along the second joint's velocity


def run(env: gym.Env, policy: Callable[[np.ndarray], int], seed: int, steps: int) -> list[tuple]:
    obs, _ = env.reset(seed=seed)
    out = []
    for _ in range(steps):
        nxt, reward, terminated, truncated, info = env.step(policy(obs))
        out.append((obs, nxt, reward, terminated, truncated, info))
        if terminated or truncated:
            break
        obs = nxt
    return out


@pytest.mark.parametrize("env_id", sorted(FIXED_HORIZON))
def test_registered_with_the_source_interface_and_time_limit(env_id: str) -> None:
    source = TASK_OF[env_id]
    env, original = gym.make(env_id), gym.make(source)
    assert FIXED_HORIZON_OF[source] == env_id
    assert env.spec is not None and original.spec is not None
    assert env.spec.max_episode_steps == original.spec.max_episode_steps
    assert env.action_space == original.action_space
    if "CartPole" not in env_id:
        assert env.observation_space == original.observation_space
    for name in ("length", "masspole", "force", "LINK_MASS_1"):  # a variant keeps its changed physics
        if hasattr(original.unwrapped, name):
            assert getattr(env.unwrapped, name) == getattr(original.unwrapped, name)


@pytest.mark.parametrize("env_id", sorted(FIXED_HORIZON))
def test_same_as_the_original_until_it_ends_then_never_terminates(env_id: str) -> None:
    source, after_end = FIXED_HORIZON[env_id]
    policy, limit = ending_policy(source), gym.spec(source).max_episode_steps
    assert limit is not None
    original = run(gym.make(source), policy, seed=4, steps=limit)
    fixed = run(gym.make(env_id), policy, seed=4, steps=10 * limit)
    assert original[-1][3] and len(original) < limit  # the original did end early
    for (o_obs, o_next, o_rew, *_), (f_obs, f_next, _, f_term, _, info) in zip(original, fixed):
        np.testing.assert_array_equal(f_obs, o_obs)
        np.testing.assert_array_equal(f_next, o_next)
        assert info["task_reward"] == o_rew and not f_term
    ended = [step[5]["task_ended"] for step in fixed]
    assert ended == [False] * (len(original) - 1) + [True] * (len(fixed) - len(original) + 1)
    assert len(fixed) == limit and fixed[-1][4] and not any(step[3] for step in fixed)  # cut by the limit only
    # The original task's return is the sum of task_reward over the fixed-horizon episode.
    assert sum(step[5]["task_reward"] for step in fixed) == sum(step[2] for step in original)
    if after_end == "absorb":
        goal = original[-1][1]
        for _, nxt, reward, _, _, info in fixed[len(original) :]:
            np.testing.assert_array_equal(nxt, goal)
            # Only our keys: rl_zoo3, once imported in the process, patches TimeLimit to add "TimeLimit.truncated".
            ours = {key: info[key] for key in ("task_reward", "task_ended")}
            assert reward == 0.0 and ours == {"task_reward": 0.0, "task_ended": True}


@pytest.mark.parametrize(
    "env_id", ["sb3_batchirl/FixedHorizonCartPole-v1", "sb3_batchirl/FixedHorizonCartPoleLongPole-v1"]
)
def test_cartpole_keeps_simulating_after_the_fall(env_id: str) -> None:
    # A bare CartPole stepped past its termination is the reference physics; the wrapper only wraps the angle.
    env = gym.make(env_id)
    bare: CartPoleEnv = make_fixed_horizon(TASK_OF[env_id]).env.unwrapped  # type: ignore[assignment]
    obs, _ = env.reset(seed=7)
    bare.reset(seed=7)
    rng, rewards, fallen = np.random.default_rng(0), [], False
    for _ in range(300):
        action = int(rng.integers(2)) if fallen else 1
        with warnings.catch_warnings():
            warnings.simplefilter("error")  # stepping on after the fall is intended: no warning
            obs, reward, *_ = env.step(action)
        bare.steps_beyond_terminated = None  # silence the bare env's warning the same way
        state, *_ = bare.step(action)
        fallen = fallen or abs(obs[2]) > bare.theta_threshold_radians or abs(obs[0]) > bare.x_threshold
        np.testing.assert_allclose(obs[[0, 1, 3]], state[[0, 1, 3]], rtol=1e-6, atol=1e-6)
        assert np.cos(obs[2]) == pytest.approx(np.cos(state[2]), abs=1e-5)
        assert -np.pi <= obs[2] < np.pi  # the angle is wrapped, as in seals
        ok = abs(obs[0]) < bare.x_threshold and abs(obs[2]) < bare.theta_threshold_radians
        assert reward == (1.0 if ok else 0.0)
        rewards.append(reward)
    assert fallen and rewards.count(0.0) > 100  # it fell, and the fixed-horizon reward stopped paying


def test_bad_settings_raise() -> None:
    with pytest.raises(ValueError, match="no fixed-horizon version"):
        make_fixed_horizon("Pendulum-v1")
    with pytest.raises(ValueError, match="after_end"):
        FixedHorizonWrapper(CartPoleEnv(), "stop")
    with pytest.raises(ValueError, match="CartPole only"):
        FixedHorizonWrapper(gym.make("MountainCar-v0").unwrapped, "continue")
