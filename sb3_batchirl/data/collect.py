"""Roll out an expert (any SB3 model or a callable policy) and record its demonstrations."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import gymnasium as gym
import numpy as np

from sb3_batchirl.data.buffer import DemonstrationBuffer
from sb3_batchirl.data.trajectory import Trajectory

PolicyLike = Any  # an object with SB3's ``predict`` or a callable ``obs -> action``


def _act(policy: PolicyLike, obs: Any, deterministic: bool) -> int:
    if hasattr(policy, "predict"):
        action, _ = policy.predict(obs, deterministic=deterministic)
    elif callable(policy):
        action = policy(obs)
    else:
        raise TypeError(f"policy must have SB3's predict() or be callable obs -> action, got {type(policy).__name__}")
    arr = np.asarray(action)
    if arr.size != 1:
        raise ValueError(f"the policy returned {arr.size} actions for one observation; expected one")
    return int(arr.reshape(-1)[0])


def rollout_trajectory(
    policy: PolicyLike, env: gym.Env, deterministic: bool = True, seed: int | None = None, traj_id: int | None = None
) -> Trajectory:
    """Run one episode of ``policy`` in ``env`` and return it as a :class:`Trajectory`."""
    obs, _ = env.reset(seed=seed)
    states, actions, rewards = [obs], [], []
    while True:
        action = _act(policy, obs, deterministic)
        obs, reward, terminated, truncated, _ = env.step(action)
        states.append(obs)
        actions.append(action)
        rewards.append(float(reward))
        if terminated or truncated:
            return Trajectory(
                obs=np.asarray(states),
                acts=np.asarray(actions, dtype=np.int64),
                terminal=bool(terminated),
                rewards=np.asarray(rewards, dtype=np.float32),
                traj_id=traj_id,
            )


def collect_demonstrations(
    model_or_policy: PolicyLike,
    env: gym.Env | str,
    n_trajectories: int,
    deterministic: bool = True,
    seed: int | None = None,
) -> DemonstrationBuffer:
    """Roll out ``model_or_policy`` for ``n_trajectories`` episodes and return the demonstrations.

    Episodes cut by the env's time limit are recorded as truncated (bootstrapped by TD learners),
    episodes that reach a terminal state as terminated. The expert's mean return is recorded.

    :param model_or_policy: an SB3 model or policy (anything with ``predict``) or ``obs -> action``
    :param env: a gymnasium env or env id
    :param n_trajectories: number of episodes, at least 1
    :param deterministic: greedy actions (passed to ``predict``)
    :param seed: seeds the first reset; later episodes continue the env's random stream
    """
    if n_trajectories < 1:
        raise ValueError(f"n_trajectories must be >= 1, got {n_trajectories}")
    env_obj = gym.make(env) if isinstance(env, str) else env
    env_id = env_obj.spec.id if env_obj.spec is not None else None
    trajs = [
        rollout_trajectory(model_or_policy, env_obj, deterministic, seed=seed if k == 0 else None, traj_id=k)
        for k in range(n_trajectories)
    ]
    returns = [float(np.sum(t.rewards)) for t in trajs if t.rewards is not None]
    return DemonstrationBuffer.from_trajectories(
        trajs,
        env_obj.observation_space,
        env_obj.action_space,
        env_id=env_id,
        expert_return=float(np.mean(returns)),
    )


def random_policy(env: gym.Env) -> Callable[[Any], int]:
    """A uniform random policy over ``env``'s discrete actions, seeded through its action space."""
    return lambda _obs: int(env.action_space.sample())


def random_return(env_id: str, n_episodes: int = 100, seed: int = 0) -> float:
    """Mean return of a uniformly random policy over ``n_episodes`` (seeded)."""
    env = gym.make(env_id)
    env.action_space.seed(seed)
    policy = random_policy(env)
    returns = [
        float(np.sum(rollout_trajectory(policy, env, seed=seed if k == 0 else None).rewards))  # type: ignore[arg-type]
        for k in range(n_episodes)
    ]
    return float(np.mean(returns))
