"""Feature expectations ``mu = E[sum_t gamma^t phi(s_t, a_t)]``: the expert's from data, any policy's by simulation.

:func:`expert_feature_expectations` is the paper's ``mu_E`` (Algorithm 1, step 1), computed from the batch alone.
:func:`monte_carlo_feature_expectations` rolls a policy out in the simulator and is used only to *check*
estimators such as DSFN against ground truth; the batch IRL algorithm never calls it.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any, NamedTuple

import gymnasium as gym
import numpy as np
import torch as th
from torch import nn

from sb3_batchirl.common.chunks import even_slices
from sb3_batchirl.common.policies import action_probabilities
from sb3_batchirl.common.preprocessing import obs_array_to_tensor
from sb3_batchirl.data.buffer import DemonstrationBuffer

__all__ = [
    "RolloutSums",
    "expert_feature_expectations",
    "monte_carlo_feature_expectations",
    "rollout_feature_sums",
    "set_env_state",
]


_CHUNK_ROWS = 1 << 18  # transitions per feature pass of mu_E: bounds its (rows, d) float64 table


def _device(feature_map: nn.Module) -> th.device | None:
    tensors = [*feature_map.parameters(), *feature_map.buffers()]
    return tensors[0].device if tensors else None  # None: a parameter-free map, computed where its inputs are


def _phi(feature_map: nn.Module, obs: th.Tensor, actions: th.Tensor) -> np.ndarray:
    """``phi(s, a)`` as float64 numpy, computed on the feature map's own device."""
    device = _device(feature_map) or obs.device
    with th.no_grad():
        return feature_map(obs.to(device), actions.to(device)).double().cpu().numpy()


def expert_feature_expectations(buffer: DemonstrationBuffer, feature_map: nn.Module, gamma: float) -> np.ndarray:
    """``mu_E = (1 / n_traj) sum_k sum_t gamma^t phi(s_t^k, a_t^k)``, t counted from each trajectory's start.

    A trajectory cut by a time limit simply stops contributing at its cut (no bootstrap: only data is used).

    :param buffer: the expert demonstrations
    :param feature_map: ``phi(obs, actions) -> (B, d)`` on flattened observations (a ``StateActionFeatures``)
    :param gamma: discount factor in [0, 1]
    :return: (d,) float64 expert feature expectations
    """
    if not 0.0 <= gamma <= 1.0:
        raise ValueError(f"gamma must be in [0, 1], got {gamma}")
    flat = buffer.flat()
    device = _device(feature_map) or buffer.device
    sums = []
    # Whole trajectories at a time, about _CHUNK_ROWS transitions each: every sum is the one a single pass makes.
    targets = [r.start for r in even_slices(buffer.n_transitions, _CHUNK_ROWS)]
    bounds = np.unique(np.searchsorted(buffer.traj_starts, targets))
    bounds = bounds[bounds < buffer.n_trajectories]
    for first, last in zip(bounds, [*bounds[1:], buffer.n_trajectories], strict=True):
        rows = slice(int(buffer.traj_starts[first]), int(buffer.traj_ends[last - 1]))
        obs = obs_array_to_tensor(flat["observations"][rows], buffer.observation_space, device)
        phi = _phi(feature_map, obs, th.as_tensor(flat["actions"][rows], device=device))
        starts = buffer.traj_starts[first:last] - rows.start
        # Time index of every transition within its own trajectory: its index minus its trajectory's start.
        t = np.arange(len(phi)) - np.repeat(starts, buffer.trajectory_lengths()[first:last])
        sums.append(np.add.reduceat(phi * np.power(float(gamma), t)[:, None], starts, axis=0))
    # mu_E: sum within each trajectory (reduceat over the starts), then mean over trajectories.
    return np.concatenate(sums).mean(axis=0)


def set_env_state(env: gym.Env, observation: np.ndarray) -> np.ndarray:
    """Put a freshly reset classic-control env into the state behind ``observation``; return that observation.

    CartPole and MountainCar store the observation itself as ``state``. Acrobot stores the angles
    ``(theta1, theta2, dtheta1, dtheta2)`` while observing ``(cos t1, sin t1, cos t2, sin t2, dt1, dt2)``,
    so the angles are recovered with ``arctan2``.

    :raises ValueError: for an env whose internal state cannot be set from an observation
    """
    base = env.unwrapped
    obs = np.asarray(observation, dtype=np.float64)
    name = type(base).__name__
    if name in ("CartPoleEnv", "MountainCarEnv"):
        base.state = obs.copy()  # type: ignore[attr-defined]
    elif name == "AcrobotEnv":
        cos1, sin1, cos2, sin2, dt1, dt2 = obs
        base.state = np.array([np.arctan2(sin1, cos1), np.arctan2(sin2, cos2), dt1, dt2])  # type: ignore[attr-defined]
    else:
        raise ValueError(f"cannot set the state of {name} from an observation; pass seeds instead of start_states")
    return np.asarray(observation, dtype=env.observation_space.dtype)


class RolloutSums(NamedTuple):
    """Per-episode results of :func:`rollout_feature_sums`."""

    sums: np.ndarray  #: (n_episodes, d) sum_t gamma^t phi(s_t, a_t) of each episode
    terminated: np.ndarray  #: (n_episodes,) True where the episode reached a terminal state
    lengths: np.ndarray  #: (n_episodes,) number of steps


def _rollout_batch(
    policy: Any,
    envs: list[gym.Env],
    first_obs: list[np.ndarray],
    feature_map: nn.Module,
    gamma: float,
    deterministic: bool,
    rng: np.random.Generator,
) -> RolloutSums:
    """Run every env to its episode's end in lockstep, with one batched policy call per step."""
    space = envs[0].observation_space
    n_actions = int(envs[0].action_space.n)  # type: ignore[attr-defined]
    obs = np.stack(first_obs)
    alive = np.ones(len(envs), dtype=bool)
    terminated, lengths = np.zeros(len(envs), dtype=bool), np.zeros(len(envs), dtype=np.int64)
    totals: np.ndarray | None = None
    discount = 1.0
    while alive.any():
        live = np.flatnonzero(alive)
        probs = action_probabilities(policy, obs[live], n_actions, deterministic)
        # Inverse-CDF sampling from each row; one-hot rows give the greedy action exactly.
        acts = np.minimum((probs.cumsum(axis=1) < rng.random((len(live), 1))).sum(axis=1), n_actions - 1)
        device = _device(feature_map) or th.device("cpu")  # a parameter-free map computes on the host
        phi = _phi(feature_map, obs_array_to_tensor(obs[live], space, device), th.as_tensor(acts, device=device))
        totals = np.zeros((len(envs), phi.shape[1])) if totals is None else totals
        totals[live] += discount * phi  # sum_t gamma^t phi(s_t, a_t), time-limit ends included
        lengths[live] += 1
        for k, act in zip(live, acts):
            obs[k], _, terminated[k], truncated, _ = envs[k].step(int(act))
            alive[k] = not (terminated[k] or truncated)
        discount *= gamma
    assert totals is not None
    return RolloutSums(totals, terminated, lengths)


def rollout_feature_sums(
    policy: Any,
    env_id: str,
    feature_map: nn.Module,
    gamma: float,
    start_states: np.ndarray | None = None,
    seeds: Sequence[int] | None = None,
    n_episodes: int = 1,
    deterministic: bool = True,
    seed: int = 0,
) -> RolloutSums:
    """Roll ``policy`` out in the simulator and return each episode's discounted feature sum.

    Each episode sums ``gamma^t phi(s_t, a_t)`` until it ends, time-limit ends included.

    :param policy: anything :func:`~sb3_batchirl.common.policies.action_probabilities` accepts
    :param env_id: gymnasium id of the simulator
    :param feature_map: ``phi(obs, actions) -> (B, d)`` on flattened observations
    :param gamma: discount factor
    :param start_states: (n, *obs_shape) observations to start from (e.g. the data's ``s_0``), set with
        :func:`set_env_state` after a reset
    :param seeds: reset seeds, one per start, used instead of ``start_states``
    :param n_episodes: episodes per start (more than 1 for stochastic policies)
    :param deterministic: greedy actions for SB3 policies
    :param seed: seeds action sampling and the env's own randomness
    """
    if (start_states is None) == (seeds is None):
        raise ValueError("pass exactly one of start_states and seeds")
    n_starts = len(start_states) if start_states is not None else len(seeds)  # type: ignore[arg-type]
    if n_starts < 1 or n_episodes < 1:
        raise ValueError("need at least one start and one episode per start")
    envs, first = [], []
    for k in range(n_starts * n_episodes):
        env = gym.make(env_id)
        start = k // n_episodes
        if start_states is not None:
            env.reset(seed=seed + k)
            first.append(set_env_state(env, start_states[start]))
        else:
            first.append(env.reset(seed=int(seeds[start]))[0])  # type: ignore[index]
        env.action_space.seed(seed + k)
        envs.append(env)
    return _rollout_batch(policy, envs, first, feature_map, gamma, deterministic, np.random.default_rng(seed))


def monte_carlo_feature_expectations(
    policy: Any,
    env_id: str,
    feature_map: nn.Module,
    gamma: float,
    start_states: np.ndarray | None = None,
    seeds: Sequence[int] | None = None,
    n_episodes: int = 1,
    deterministic: bool = True,
    seed: int = 0,
) -> tuple[np.ndarray, np.ndarray]:
    """Ground-truth ``mu^pi`` by simulation, for checking estimators only (never used by the algorithm).

    Takes the arguments of :func:`rollout_feature_sums`.

    :return: ``(mu, stderr)``: (d,) mean over all episodes and the (d,) standard error of that mean
    """
    sums = rollout_feature_sums(
        policy, env_id, feature_map, gamma, start_states, seeds, n_episodes, deterministic, seed
    ).sums
    stderr = sums.std(axis=0, ddof=1) / np.sqrt(len(sums)) if len(sums) > 1 else np.zeros(sums.shape[1])
    return sums.mean(axis=0), stderr
