"""Model continuation: ``mu^pi`` along the data while ``pi`` follows them, and in a dynamics model after it leaves.

Expert-only data say what happens after the data's own actions only. A policy that takes another action at some
step leaves the data there, and the successor-feature network's value at that pair is an extrapolation: on
CartPole it puts the uniform-random policy within 1% of the expert's ``mu`` (218% off Monte Carlo). A
dynamics ensemble fitted on the same data (:mod:`sb3_batchirl.dynamics`) has seen the same states, but it
predicts where any action leads, so walking the model from the point of departure replaces the guess with a
roll-out. Each walker starts at one of the data's start states and, at step ``t``, with ``a ~ pi(. | s_t)``:

- **on the data** (``a`` is the logged action at the logged state): ``phi(s_t, a)`` is collected and the walker
  moves to the logged next state; it stops where the data terminate, and goes on in the model where they were
  cut by a time limit before ``horizon``;
- **off the data** (any other action, or already in the model): ``phi(s_t, a)`` is collected and the walker moves
  to the model's next state (one random member per step, as MOPO rolls out). It stops where most of that state's
  5 nearest neighbours among the data's next states (standardised) are terminal: the tasks' terminations are
  functions of the next state, and the neighbours put the boundary between the data's last non-terminal and their
  terminal states, where a class-balanced score (what the contrast roll-outs use) ends early (on MountainCar, 97
  predicted ends for 30 true ones, and 5% off in ``mu``). One neighbour alone still ended Acrobot walks early
  (near-expert policies 0.1-0.2 low in ``w . mu``, about half the gap to Monte Carlo; 5 close most of it). Data
  without terminal transitions never terminate a walk. On ``Discrete`` observations (a state's next states may end
  or not) the model's own flag decides.

``mu^pi ~ mean over walkers of sum_{t < horizon} gamma^t phi(s_t, a_t)``. A policy that follows the data gets the
data's own discounted sums, exactly; one that leaves them gets the model's view of what follows, which is as
good as the model. Nothing here tells how good that is: the interval (:mod:`sb3_batchirl.dsfn.intervals`) does.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch as th
from gymnasium import spaces

from sb3_batchirl.common.policies import action_probabilities
from sb3_batchirl.common.preprocessing import obs_array_to_tensor
from sb3_batchirl.data.buffer import DemonstrationBuffer
from sb3_batchirl.dsfn.policies import FeatureMap
from sb3_batchirl.dynamics.ensemble import DynamicsModel

__all__ = [
    "WALK_DYNAMICS",
    "ContinuationEstimate",
    "DataWalk",
    "check_walk_settings",
    "default_horizon",
    "model_continuation",
]

#: :func:`~sb3_batchirl.dynamics.fit_dynamics` settings for walks: a walk stays in the model for hundreds of steps
#: off the data, where the contrast step's 256-feature members (one-step roll-outs near the data) are too coarse.
#: On Acrobot (100 demonstrations), the one-step error on a uniform-random policy's states falls from 0.14-0.35 to
#: 0.02-0.04 state-change stds, and on MountainCar the walks' ranking of the benchmark's policy set went from
#: Kendall tau 0.71 to 1.0 (``benchmarks/dsfn_intervals.py``).
WALK_DYNAMICS: dict[str, float | int] = {"n_features": 2048, "lengthscale": 2.0, "ridge": 1e-6}

_TAIL = 1e-3  # horizon None: walk until gamma^t falls below this (688 steps at gamma 0.99)
_LAST = 10  # per terminated trajectory, its last non-terminal next states join the neighbour set (the boundary)
_OTHERS = 2000  # and at most this many of the data's other next states
_VOTERS = 5  # a walk ends where most of this many nearest data next states are terminal


def default_horizon(gamma: float) -> int:
    """Steps until ``gamma^t < 1e-3``: what an infinite discounted sum misses after them is below 0.1%."""
    return 1 if gamma <= 0.0 else max(1, math.ceil(math.log(_TAIL) / math.log(gamma)))


@dataclass(frozen=True)
class DataWalk:
    """The data as walkers read them: raw states, logged actions, and where each row's trajectory goes next."""

    obs: np.ndarray  # (N, *obs_shape) s_t as the env gives it
    next_obs: np.ndarray  # (N, *obs_shape) s_{t+1}
    actions: np.ndarray  # (N,) logged a_t
    terminal: np.ndarray  # (N,) s_{t+1} ends the episode
    has_next: np.ndarray  # (N,) row t + 1 continues the same trajectory
    starts: np.ndarray  # (n,) first row of each trajectory
    neighbours: np.ndarray | None  # (M, obs_dim) standardised next states of the rule; None: the model decides
    neighbour_ends: np.ndarray  # (M,) which of them are terminal (none: a walk never ends)
    scale: tuple[np.ndarray, np.ndarray]  # (mean, std) of the next states, for the standardisation

    @classmethod
    def from_buffer(cls, buffer: DemonstrationBuffer, seed: int | None = 0) -> DataWalk:
        """The walk view of ``buffer``; ``seed`` picks the non-terminal next states of the termination rule."""
        flat = buffer.flat()
        n, ends = buffer.n_transitions, np.asarray(buffer.traj_ends)
        has_next = np.ones(n, dtype=bool)
        has_next[ends - 1] = False
        terminal = flat["terminations"].astype(bool)
        nxt = flat["next_observations"]
        flat_next = nxt.reshape(n, -1).astype(np.float64)
        mean, std = flat_next.mean(axis=0), flat_next.std(axis=0)
        std = np.where(std > 1e-8, std, 1.0)
        chosen = np.zeros(0, dtype=np.int64)
        by_model = isinstance(buffer.observation_space, spaces.Discrete)
        if terminal.any() and not by_model:  # every terminal row, the rows just before them, and a sample of the rest
            last = np.flatnonzero(terminal)[:, None] - np.arange(1, _LAST + 1)[None, :]
            last = last[(last >= 0) & ~terminal[np.maximum(last, 0)]]
            rest = np.setdiff1d(np.flatnonzero(~terminal), last)
            sample = np.random.default_rng(seed).choice(rest, size=min(_OTHERS, rest.size), replace=False)
            chosen = np.unique(np.concatenate([np.flatnonzero(terminal), last, sample]))
        return cls(
            obs=flat["observations"],
            next_obs=nxt,
            actions=flat["actions"],
            terminal=terminal,
            has_next=has_next,
            starts=np.asarray(buffer.traj_starts, dtype=np.int64),
            neighbours=None if by_model else (flat_next[chosen] - mean) / std,
            neighbour_ends=terminal[chosen],
            scale=(mean, std),
        )

    def ends(self, next_obs: np.ndarray, model_ends: np.ndarray | None) -> np.ndarray:
        """(B,) whether most of each next state's 5 nearest neighbours among the rule's data next states are
        terminal (the model's ``model_ends`` on ``Discrete`` observations)."""
        if self.neighbours is None:
            assert model_ends is not None  # the model decides, so it was asked
            return np.asarray(model_ends, dtype=bool)
        if not self.neighbour_ends.any():
            return np.zeros(len(next_obs), dtype=bool)
        z = (np.asarray(next_obs, dtype=np.float64).reshape(len(next_obs), -1) - self.scale[0]) / self.scale[1]
        dist = th.cdist(th.as_tensor(z), th.as_tensor(self.neighbours))
        nearest = dist.topk(min(_VOTERS, dist.shape[1]), dim=1, largest=False).indices.numpy()
        return self.neighbour_ends[nearest].mean(axis=1) > 0.5


@dataclass(frozen=True)
class ContinuationEstimate:
    """Per start state, the walkers' mean discounted feature sum, and how much of it came from the model."""

    per_start: np.ndarray  # (n, d) mean over each start's walkers of sum_t gamma^t phi(s_t, a_t)
    model_share: float  # discounted share of the walkers' steps taken in the model (0: all on the data)
    seconds: float

    @property
    def mean(self) -> np.ndarray:
        """(d,) the estimate of ``mu^pi``: the mean over the start states."""
        return self.per_start.mean(axis=0)

    def clamped_mean(self, low: th.Tensor, high: th.Tensor) -> np.ndarray:
        """:attr:`mean` clamped to the feasible box ``[low, high]`` of ``mu``, as DSFN clamps the network's
        estimates: a walk that stays in the model far from the data may collect features beyond anything the data
        show."""
        return np.clip(self.mean, low.double().cpu().numpy(), high.double().cpu().numpy())


def check_walk_settings(dynamics: Any, horizon: Any, n_walkers: Any) -> None:
    """Raise an error naming the setting when ``dynamics``, ``horizon`` or ``n_walkers`` is malformed."""
    if horizon is not None and (isinstance(horizon, bool) or not isinstance(horizon, int) or horizon < 1):
        raise ValueError(f"horizon must be None or an integer >= 1 (the episode's time limit), got {horizon!r}")
    if isinstance(n_walkers, bool) or not isinstance(n_walkers, int) or n_walkers < 1:
        raise ValueError(f"n_walkers must be an integer >= 1, got {n_walkers!r}")
    if dynamics is not None and not callable(getattr(dynamics, "step", None)):
        raise TypeError(f"dynamics must have step(obs, actions, generator) (see fit_dynamics); got {dynamics!r}")


def _sample(probs: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """One action per row of a (B, A) probability table (inverse CDF; exact for one-hot rows)."""
    cumulative = np.cumsum(probs, axis=1)
    draws = rng.random(len(probs))[:, None] * cumulative[:, -1:]
    return np.minimum((cumulative <= draws).sum(axis=1), probs.shape[1] - 1)


@th.no_grad()
def model_continuation(
    policy: Any,
    walk: DataWalk,
    dynamics: DynamicsModel,
    feature_map: FeatureMap,
    observation_space: Any,
    gamma: float,
    n_actions: int,
    horizon: int | None = None,
    n_walkers: int = 10,
    deterministic: bool = True,
    seed: int | None = None,
    start_observations: np.ndarray | None = None,
    device: th.device | None = None,
) -> ContinuationEstimate:
    """Walk ``pi`` along the data and then in ``dynamics`` (see the module docstring).

    :param policy: anything :func:`~sb3_batchirl.common.policies.action_probabilities` accepts
    :param walk: the data, from :meth:`DataWalk.from_buffer`
    :param dynamics: a model with ``step(obs, actions, generator) -> (next_obs, terminated, disagreement)``
    :param feature_map: ``phi``, on flattened observations
    :param observation_space: the data's observation space (to flatten states for ``phi``)
    :param gamma: discount factor
    :param n_actions: number of discrete actions
    :param horizon: steps per walker (an episode's time limit); None walks until ``gamma^t < 1e-3``
    :param n_walkers: walkers per start state (one is enough when both ``pi`` and the model are deterministic)
    :param deterministic: greedy actions for SB3 policies
    :param seed: seeds the action draws and the model's member choice
    :param start_observations: raw start states; they are not in the data, so their walkers start in the model.
        Default: the data's own start states
    :param device: where ``phi`` is evaluated (default the CPU)
    """
    began = time.perf_counter()
    device = th.device("cpu") if device is None else device
    check_walk_settings(dynamics, horizon, n_walkers)
    steps = default_horizon(gamma) if horizon is None else horizon
    rng = np.random.default_rng(seed)
    given = None if start_observations is None else np.asarray(start_observations)
    n_starts = len(walk.starts) if given is None else len(given)
    start_of = np.repeat(np.arange(n_starts), n_walkers)
    if given is None:
        row = walk.starts[start_of].copy()
        state = walk.obs[row].copy()
    else:  # -1: in the model
        row, state = np.full(len(start_of), -1, dtype=np.int64), given[start_of].copy()
    alive = np.ones(len(start_of), dtype=bool)
    sums = th.zeros(len(start_of), int(feature_map.dim), dtype=th.float64, device=device)
    model_weight = total_weight = 0.0
    for t in range(steps):
        idx = np.flatnonzero(alive)
        if idx.size == 0:
            break
        obs = state[idx]
        actions = _sample(action_probabilities(policy, obs, n_actions, deterministic), rng)
        flat_obs = obs_array_to_tensor(obs, observation_space, device)
        phi = feature_map(flat_obs, th.as_tensor(actions, device=device)).double()
        sums[th.as_tensor(idx, device=device)] += gamma**t * phi
        rows = row[idx]
        follows = (rows >= 0) & (actions == walk.actions[np.maximum(rows, 0)])
        total_weight += gamma**t * idx.size
        model_weight += gamma**t * float((~follows).sum())
        # On the data: the logged next state, the end where the data terminate
        on, on_rows = idx[follows], rows[follows]
        state[on] = walk.next_obs[on_rows]
        alive[on[walk.terminal[on_rows]]] = False
        row[on] = np.where(walk.has_next[on_rows], on_rows + 1, -1)  # a time-limit cut goes on in the model
        # Off the data: the model's next state and its termination
        off = idx[~follows]
        if off.size:
            if walk.neighbours is not None and callable(getattr(dynamics, "sample", None)):  # one member per row
                next_obs, done = dynamics.sample(state[off], actions[~follows], rng), None  # type: ignore[attr-defined]
            else:
                next_obs, done, _ = dynamics.step(state[off], actions[~follows], rng)
            state[off] = np.asarray(next_obs).reshape(state[off].shape)
            row[off] = -1
            alive[off[walk.ends(np.asarray(next_obs), done)]] = False
    per_walker = sums.cpu().numpy()
    per_start = per_walker.reshape(n_starts, n_walkers, -1).mean(axis=1)
    share = model_weight / total_weight if total_weight > 0 else 0.0
    return ContinuationEstimate(per_start, share, time.perf_counter() - began)
