"""Turn any policy into a batch of action probabilities ``pi(. | s)``, the form off-policy evaluators need.

DSFN and the Monte-Carlo checks evaluate fixed policies of many kinds: SB3 models and policies, our own
learners (which expose ``action_probabilities``), and plain callables. This adaptor asks each kind once
for the whole batch and returns validated ``(B, n_actions)`` probabilities.
"""

from __future__ import annotations

from typing import Any, cast

import numpy as np
import torch as th
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.policies import BasePolicy

from sb3_batchirl.common.chunks import even_slices

__all__ = ["action_probabilities", "check_probabilities", "one_hot"]

_ATOL = 1e-5  # rows of a probability table must sum to 1 within this
#: Observations per policy call of :func:`action_probabilities`.
CHUNK_ROWS = 65_536


def one_hot(actions: Any, n_actions: int, batch: int) -> np.ndarray:
    """(batch, n_actions) float64 one-hot rows from ``batch`` integer actions.

    :param actions: integer actions (any array-like of ``batch`` entries; integral floats are accepted)
    :param n_actions: number of discrete actions
    :param batch: expected number of actions
    :raises ValueError: wrong count, non-integral values or actions outside ``[0, n_actions)``
    """
    arr = np.asarray(actions).reshape(-1)
    if arr.shape != (batch,):
        raise ValueError(f"expected {batch} actions, got {arr.size}")
    integral = np.issubdtype(arr.dtype, np.integer) or np.issubdtype(arr.dtype, np.bool_)
    if not integral and not (
        np.issubdtype(arr.dtype, np.floating) and np.all(np.isfinite(arr)) and np.all(arr == np.round(arr))
    ):
        raise ValueError(f"actions must be integers, got dtype {arr.dtype} with non-integral values")
    idx = arr.astype(np.int64)
    if idx.size and (idx.min() < 0 or idx.max() >= n_actions):
        raise ValueError(f"actions must lie in [0, {n_actions}), got range [{idx.min()}, {idx.max()}]")
    out = np.zeros((batch, n_actions), dtype=np.float64)
    out[np.arange(batch), idx] = 1.0
    return out


def check_probabilities(probs: Any, n_actions: int, batch: int) -> np.ndarray:
    """Validate a (batch, n_actions) table: finite, non-negative, each row summing to 1 within 1e-5.

    :param probs: the table
    :param n_actions: number of discrete actions
    :param batch: expected number of rows
    :return: the table as float64
    :raises ValueError: wrong shape, NaN/inf, negative entries or rows not summing to 1
    """
    arr = np.asarray(probs, dtype=np.float64)
    if arr.shape != (batch, n_actions):
        raise ValueError(f"action probabilities must have shape {(batch, n_actions)}, got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError("action probabilities contain NaN or inf")
    if np.any(arr < 0):
        raise ValueError(f"action probabilities must be >= 0, got a minimum of {arr.min():.3g}")
    worst = float(np.max(np.abs(arr.sum(axis=1) - 1.0))) if batch else 0.0
    if worst > _ATOL:
        raise ValueError(
            f"each row of action probabilities must sum to 1 (within {_ATOL}); the worst row is off by {worst:.3g}"
        )
    return arr


def _sb3_probabilities(policy: BasePolicy, observations: np.ndarray, n_actions: int, deterministic: bool) -> np.ndarray:
    batch = len(observations)
    if not deterministic and hasattr(policy, "get_distribution"):
        obs_tensor, _ = policy.obs_to_tensor(observations)
        with th.no_grad():
            dist = cast(Any, policy).get_distribution(obs_tensor)  # only actor-critic policies have one
        probs = getattr(dist.distribution, "probs", None)
        if probs is None:
            raise ValueError(f"{type(policy).__name__}'s distribution has no discrete probabilities")
        return check_probabilities(probs.cpu().numpy(), n_actions, batch)
    # A policy without a distribution (a DQN Q-network) acts greedily whatever ``deterministic`` says.
    actions, _ = policy.predict(observations, deterministic=True)
    return one_hot(actions, n_actions, batch)


def action_probabilities(
    policy: Any, observations: np.ndarray, n_actions: int, deterministic: bool = True
) -> np.ndarray:
    """``pi(a | s)`` for a batch of raw observations, from one call to the policy per ``CHUNK_ROWS`` of them
    (a policy acts on each state alone; on big data the chunks bound the memory of its forward passes).

    Supported kinds, tried in this order:

    * an object with its own ``action_probabilities(observations)`` method: its table is used (validated);
    * an SB3 model (``BaseAlgorithm``) or policy (``BasePolicy``): greedy ``predict`` gives one-hot rows when
      ``deterministic``; otherwise the policy's ``get_distribution`` probabilities where it has one. A model's
      own exploration (DQN's epsilon) is never applied, since it is a training device, not the policy;
    * a callable ``obs -> actions`` returning (B,) integer actions (one-hot rows) or a (B, n_actions) table.

    :param policy: the policy to query
    :param observations: (B, *obs_shape) observations as the environment returns them
    :param n_actions: number of discrete actions
    :param deterministic: ask SB3 policies for their greedy action
    :return: (B, n_actions) float64 probabilities, rows summing to 1
    :raises ValueError: malformed output (wrong shape, NaN, negative, rows not summing to 1, bad actions)
    :raises TypeError: ``policy`` is none of the supported kinds
    """
    obs = np.asarray(observations)
    if len(obs) > CHUNK_ROWS:
        rows = even_slices(len(obs), CHUNK_ROWS)
        return np.concatenate([_probabilities(policy, obs[r], n_actions, deterministic) for r in rows])
    return _probabilities(policy, obs, n_actions, deterministic)


def _probabilities(policy: Any, obs: np.ndarray, n_actions: int, deterministic: bool) -> np.ndarray:
    batch = len(obs)
    if hasattr(policy, "action_probabilities") and callable(policy.action_probabilities):
        return check_probabilities(policy.action_probabilities(obs), n_actions, batch)
    if isinstance(policy, BaseAlgorithm):
        return _sb3_probabilities(policy.policy, obs, n_actions, deterministic)
    if isinstance(policy, BasePolicy):
        return _sb3_probabilities(policy, obs, n_actions, deterministic)
    if not callable(policy):
        raise TypeError(
            f"cannot get action probabilities from a {type(policy).__name__}: pass an SB3 model or policy, an object "
            "with action_probabilities(obs), or a callable returning actions or probabilities"
        )
    out = policy(obs)
    if isinstance(out, th.Tensor):
        out = out.detach().cpu().numpy()
    arr = np.asarray(out)
    # A (B, 1) integer array with one action is a column of actions, not a table.
    column_of_actions = n_actions == 1 and np.issubdtype(arr.dtype, np.integer)
    if arr.ndim == 2 and arr.shape == (batch, n_actions) and not column_of_actions:
        return check_probabilities(arr, n_actions, batch)
    if arr.ndim == 1 or (arr.ndim == 2 and arr.shape[1] == 1):
        return one_hot(arr, n_actions, batch)
    raise ValueError(
        f"a policy callable must return (B,) actions or (B, n_actions) probabilities; got shape {arr.shape} "
        f"for B={batch}, n_actions={n_actions}"
    )
