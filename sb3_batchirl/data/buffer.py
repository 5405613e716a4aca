"""``DemonstrationBuffer``: expert transitions in trajectory order, as an SB3 ``ReplayBuffer``.

Transitions are stored in SB3's layout (``(N, 1, ...)`` arrays, ``full=True``), so ``sample()``
and every SB3 consumer work unchanged. A trajectory that ends by termination sets ``dones``; one
cut by a time limit sets ``dones`` *and* ``timeouts``, so ``sample()`` returns ``done = 0`` there
and TD learners bootstrap through the cut, as they must.
"""

from __future__ import annotations

import itertools
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.buffers import ReplayBuffer

from sb3_batchirl.common.preprocessing import obs_array_to_tensor
from sb3_batchirl.common.type_aliases import DemoTensors
from sb3_batchirl.data.trajectory import Trajectory
from sb3_batchirl.data.validation import check_actions, check_finite, check_flags, check_observations, check_spaces


class DemonstrationBuffer(ReplayBuffer):
    """Expert demonstrations with trajectory bookkeeping, usable wherever SB3 takes a ``ReplayBuffer``.

    :param observation_space: a ``Box`` or ``Discrete`` space
    :param action_space: a ``Discrete`` space
    :param observations: (N, *obs_shape) states ``s`` of every transition, trajectory after trajectory
    :param actions: (N,) integer actions
    :param next_observations: (N, *obs_shape) states ``s'``; inside a trajectory ``next_observations[i]``
        must equal ``observations[i + 1]``
    :param terminations: (N,) True where ``s'`` is terminal; ends the trajectory
    :param truncations: (N,) True where a time limit (or the data) cut the episode after this transition;
        ends the trajectory without making ``s'`` terminal. Where both flags are set the end is terminal,
        as in gymnasium.
    :param rewards: (N,) true rewards, kept for evaluation only, or None
    :param trajectory_ids: (n_trajectories,) unique integer ids, default ``0..n-1``
    :param env_id: the gymnasium id the data came from, if any
    :param expert_return: the expert's measured mean return, if known
    :param random_return: a random policy's measured mean return, if known
    :param metadata: further JSON-able facts to keep with the data (saved with it)
    :param device: where ``sample()`` and :meth:`to_tensors` put tensors
    """

    def __init__(
        self,
        observation_space: spaces.Space,
        action_space: spaces.Space,
        observations: np.ndarray,
        actions: np.ndarray,
        next_observations: np.ndarray,
        terminations: np.ndarray,
        truncations: np.ndarray,
        rewards: np.ndarray | None = None,
        trajectory_ids: Sequence[int] | np.ndarray | None = None,
        env_id: str | None = None,
        expert_return: float | None = None,
        random_return: float | None = None,
        metadata: dict[str, Any] | None = None,
        device: th.device | str = "auto",
    ) -> None:
        check_spaces(observation_space, action_space)
        assert isinstance(action_space, spaces.Discrete)  # check_spaces raised otherwise
        acts = check_actions(actions, action_space)
        n = len(acts)
        if n == 0:
            raise ValueError("no transitions given: a DemonstrationBuffer needs at least one trajectory")
        obs = check_observations(observations, observation_space)
        next_obs = check_observations(next_observations, observation_space, "next_observations")
        if len(obs) != n or len(next_obs) != n:
            raise ValueError(
                f"mismatched lengths: {len(obs)} observations, {n} actions, {len(next_obs)} next_observations"
            )
        term = check_flags(terminations, "terminations", n)
        trunc = check_flags(truncations, "truncations", n) & ~term
        ends = term | trunc
        if not ends[-1]:
            raise ValueError(
                "the last trajectory has no end marker: set terminations[-1] (terminal state) or "
                "truncations[-1] (cut by a time limit)"
            )
        # Ends are exclusive indices; starts follow each end.
        self.traj_ends = np.flatnonzero(ends) + 1
        self.traj_starts = np.concatenate([[0], self.traj_ends[:-1]])
        self.traj_terminated = term[self.traj_ends - 1].copy()
        inner = np.setdiff1d(np.arange(n - 1), self.traj_ends - 1)
        broken = inner[~_rows_equal(next_obs[inner], obs[inner + 1])]
        if broken.size:
            raise ValueError(
                f"next_observations[{broken[0]}] differs from observations[{broken[0] + 1}] inside one trajectory: "
                "mark the end of the trajectory there (terminations or truncations) or fix the order"
            )
        self.trajectory_ids = _check_ids(trajectory_ids, len(self.traj_ends))
        self.has_rewards = rewards is not None
        rew = check_finite(rewards, "rewards", n) if rewards is not None else np.zeros(n, dtype=np.float32)

        super().__init__(n, observation_space, action_space, device=device, n_envs=1, handle_timeout_termination=True)
        self.observations = obs.reshape(n, 1, *self.obs_shape)
        self.next_observations = next_obs.reshape(n, 1, *self.obs_shape)
        self.actions = acts.reshape(n, 1, 1).astype(self.actions.dtype)
        self.rewards = rew.reshape(n, 1)
        self.dones = ends.astype(np.float32).reshape(n, 1)
        self.timeouts = trunc.astype(np.float32).reshape(n, 1)
        self.full = True
        self.pos = 0
        self.env_id = env_id
        self.expert_return = None if expert_return is None else float(expert_return)
        self.random_return = None if random_return is None else float(random_return)
        self.metadata: dict[str, Any] = dict(metadata or {})

    # ----- counts and flat views -------------------------------------------------------------
    @property
    def n_transitions(self) -> int:
        """Number of transitions ``N``."""
        return int(self.buffer_size)

    @property
    def n_trajectories(self) -> int:
        """Number of trajectories."""
        return len(self.traj_ends)

    @property
    def n_actions(self) -> int:
        """Number of discrete actions."""
        assert isinstance(self.action_space, spaces.Discrete)
        return int(self.action_space.n)

    def flat(self) -> dict[str, np.ndarray]:
        """The transitions as flat arrays: observations, actions, next_observations, terminations, ..."""
        ends = self.dones[:, 0] > 0
        trunc = self.timeouts[:, 0] > 0
        obs_shape = () if isinstance(self.observation_space, spaces.Discrete) else self.obs_shape
        return {
            "observations": self.observations.reshape(self.n_transitions, *obs_shape),
            "actions": self.actions[:, 0, 0].astype(np.int64),
            "next_observations": self.next_observations.reshape(self.n_transitions, *obs_shape),
            "terminations": ends & ~trunc,
            "truncations": trunc,
            "rewards": self.rewards[:, 0],
        }

    def trajectory_lengths(self) -> np.ndarray:
        """(n_trajectories,) number of transitions of each trajectory."""
        return self.traj_ends - self.traj_starts

    def trajectory_returns(self) -> np.ndarray:
        """(n_trajectories,) undiscounted true return of each trajectory (needs rewards)."""
        if not self.has_rewards:
            raise ValueError("this buffer holds no rewards; returns are unknown")
        return np.add.reduceat(self.rewards[:, 0].astype(np.float64), self.traj_starts)

    def trajectories(self) -> Iterator[Trajectory]:
        """Iterate the trajectories in order."""
        flat = self.flat()
        for k, (start, end) in enumerate(zip(self.traj_starts, self.traj_ends)):
            obs = np.concatenate([flat["observations"][start:end], flat["next_observations"][end - 1 : end]])
            yield Trajectory(
                obs=obs,
                acts=flat["actions"][start:end],
                terminal=bool(self.traj_terminated[k]),
                rewards=flat["rewards"][start:end] if self.has_rewards else None,
                traj_id=int(self.trajectory_ids[k]),
            )

    def __repr__(self) -> str:
        return (
            f"DemonstrationBuffer(env_id={self.env_id!r}, n_trajectories={self.n_trajectories}, "
            f"n_transitions={self.n_transitions}, observation_space={self.observation_space}, "
            f"action_space={self.action_space})"
        )

    # ----- constructors ---------------------------------------------------------------------
    @classmethod
    def from_trajectories(
        cls,
        trajectories: Sequence[Trajectory],
        observation_space: spaces.Space,
        action_space: spaces.Space,
        **kwargs: Any,
    ) -> DemonstrationBuffer:
        """Build from a list of :class:`Trajectory` (ids taken from ``traj_id`` where all are set)."""
        trajs = list(trajectories)
        if not trajs:
            raise ValueError("no trajectories given: a DemonstrationBuffer needs at least one")
        for i, t in enumerate(trajs):
            if not isinstance(t, Trajectory):
                raise TypeError(f"trajectories[{i}] is a {type(t).__name__}, expected a Trajectory")
        with_rewards = [t.rewards is not None for t in trajs]
        if any(with_rewards) and not all(with_rewards):
            raise ValueError("some trajectories carry rewards and others do not; give rewards for all or none")
        ends = np.cumsum([len(t) for t in trajs]) - 1
        term = np.zeros(ends[-1] + 1, dtype=bool)
        trunc = np.zeros_like(term)
        term[ends] = [t.terminal for t in trajs]
        trunc[ends] = [not t.terminal for t in trajs]
        ids = [t.traj_id for t in trajs]
        kwargs.setdefault("trajectory_ids", ids if all(i is not None for i in ids) else None)
        return cls(
            observation_space,
            action_space,
            observations=np.concatenate([np.asarray(t.obs)[:-1] for t in trajs]),
            actions=np.concatenate([np.asarray(t.acts) for t in trajs]),
            next_observations=np.concatenate([np.asarray(t.obs)[1:] for t in trajs]),
            terminations=term,
            truncations=trunc,
            rewards=np.concatenate([np.asarray(t.rewards) for t in trajs]) if all(with_rewards) else None,
            **kwargs,
        )

    @classmethod
    def from_replay_buffer(cls, buffer: ReplayBuffer, env_index: int = 0, **kwargs: Any) -> DemonstrationBuffer:
        """Build from an SB3 ``ReplayBuffer``, recovering episodes from its ``dones``/``timeouts``.

        Transitions are read in insertion order (oldest first when the buffer wrapped around). The
        rewards are kept. A buffer whose last transition does not end an episode is refused, since
        its final trajectory would have no end marker.
        """
        if not isinstance(buffer, ReplayBuffer) or buffer.optimize_memory_usage:
            raise ValueError("expected an SB3 ReplayBuffer with optimize_memory_usage=False")
        size = buffer.size()
        order = np.arange(size) if not buffer.full else (np.arange(size) + buffer.pos) % buffer.buffer_size
        dones = buffer.dones[order, env_index] > 0
        timeouts = buffer.timeouts[order, env_index] > 0 if buffer.handle_timeout_termination else np.zeros_like(dones)
        return cls(
            buffer.observation_space,
            buffer.action_space,
            observations=buffer.observations[order, env_index],
            actions=buffer.actions[order, env_index],
            next_observations=buffer.next_observations[order, env_index],
            terminations=dones & ~timeouts,
            truncations=dones & timeouts,
            rewards=buffer.rewards[order, env_index],
            **kwargs,
        )

    # ----- subsets --------------------------------------------------------------------------
    def select(self, indices: Sequence[int] | np.ndarray) -> DemonstrationBuffer:
        """A new buffer holding the trajectories at ``indices`` (positions, not ids), in that order."""
        idx = np.asarray(indices, dtype=np.int64)
        if idx.size == 0:
            raise ValueError("select() needs at least one trajectory index")
        if idx.min() < 0 or idx.max() >= self.n_trajectories or len(np.unique(idx)) != len(idx):
            raise ValueError(f"trajectory indices must be unique and in [0, {self.n_trajectories})")
        rows = np.concatenate([np.arange(self.traj_starts[k], self.traj_ends[k]) for k in idx])
        return self._subset(rows, self.trajectory_ids[idx])

    def _subset(self, rows: np.ndarray, ids: np.ndarray, cut_at: np.ndarray | None = None) -> DemonstrationBuffer:
        flat = self.flat()
        trunc = flat["truncations"][rows].copy()
        if cut_at is not None:
            trunc[cut_at] = True  # a cut made by splitting is a time-limit-like end: bootstrap through it
        return DemonstrationBuffer(
            self.observation_space,
            self.action_space,
            observations=flat["observations"][rows],
            actions=flat["actions"][rows],
            next_observations=flat["next_observations"][rows],
            terminations=flat["terminations"][rows],
            truncations=trunc,
            rewards=flat["rewards"][rows] if self.has_rewards else None,
            trajectory_ids=ids,
            env_id=self.env_id,
            expert_return=self.expert_return,
            random_return=self.random_return,
            metadata=self.metadata,
            device=self.device,
        )

    def subsample(self, n_trajectories: int, seed: int | None = 0) -> DemonstrationBuffer:
        """``n_trajectories`` trajectories drawn without replacement (seeded), in their original order."""
        if not 1 <= n_trajectories <= self.n_trajectories:
            raise ValueError(f"n_trajectories must be in [1, {self.n_trajectories}], got {n_trajectories}")
        chosen = np.random.default_rng(seed).choice(self.n_trajectories, size=n_trajectories, replace=False)
        return self.select(np.sort(chosen))

    def split(self, fractions: Sequence[float] = (0.7, 0.3), seed: int | None = 0) -> tuple[DemonstrationBuffer, ...]:
        """Split by trajectory into parts of the given fractions (70/30 by default, as in the paper).

        Every part gets at least one trajectory. A buffer of a single trajectory is split by time
        instead: consecutive pieces, each earlier piece ending in a time-limit-like cut.
        """
        fr = np.asarray(fractions, dtype=np.float64)
        if fr.ndim != 1 or len(fr) < 2 or np.any(fr <= 0) or not np.isclose(fr.sum(), 1.0):
            raise ValueError(f"fractions must be >= 2 positive numbers summing to 1, got {list(fractions)}")
        if self.n_trajectories == 1:
            return self._split_by_time(fr)
        if self.n_trajectories < len(fr):
            raise ValueError(f"cannot split {self.n_trajectories} trajectories into {len(fr)} non-empty parts")
        counts = _part_sizes(self.n_trajectories, fr)
        perm = np.random.default_rng(seed).permutation(self.n_trajectories)
        bounds = np.concatenate([[0], np.cumsum(counts)])
        return tuple(self.select(np.sort(perm[a:b])) for a, b in itertools.pairwise(bounds))

    def _split_by_time(self, fr: np.ndarray) -> tuple[DemonstrationBuffer, ...]:
        if self.n_transitions < len(fr):
            raise ValueError(f"a trajectory of {self.n_transitions} steps cannot be split into {len(fr)} parts")
        bounds = np.concatenate([[0], np.cumsum(_part_sizes(self.n_transitions, fr))])
        parts = []
        for k, (a, b) in enumerate(itertools.pairwise(bounds)):
            rows = np.arange(a, b)
            cut = np.array([len(rows) - 1]) if k < len(fr) - 1 else None
            parts.append(self._subset(rows, self.trajectory_ids[:1], cut_at=cut))
        return tuple(parts)

    # ----- tensors and files ------------------------------------------------------------------
    def to_tensors(self, device: th.device | str | None = None) -> DemoTensors:
        """Every transition as tensors on ``device`` (default: the buffer's), for full-batch learners."""
        dev = th.device(device) if device is not None else self.device
        flat = self.flat()
        next_actions = np.full(self.n_transitions, -1, dtype=np.int64)
        inner = np.setdiff1d(np.arange(self.n_transitions), self.traj_ends - 1)
        next_actions[inner] = flat["actions"][inner + 1]
        return DemoTensors(
            observations=obs_array_to_tensor(flat["observations"], self.observation_space, dev),
            actions=th.as_tensor(flat["actions"], device=dev),
            next_observations=obs_array_to_tensor(flat["next_observations"], self.observation_space, dev),
            rewards=th.as_tensor(flat["rewards"], device=dev),
            terminals=th.as_tensor(flat["terminations"].astype(np.float32), device=dev),
            next_actions=th.as_tensor(next_actions, device=dev),
            start_observations=obs_array_to_tensor(flat["observations"][self.traj_starts], self.observation_space, dev),
        )

    def save(self, path: str | Path) -> None:
        """Write the buffer as ``.npz`` with a JSON header (no pickle); see :mod:`sb3_batchirl.data.io`."""
        from sb3_batchirl.data.io import save_buffer

        save_buffer(self, path)

    @classmethod
    def load(cls, path: str | Path, device: th.device | str = "auto") -> DemonstrationBuffer:
        """Read a buffer written by :meth:`save`; corrupt or foreign files raise a clear error."""
        from sb3_batchirl.data.io import load_buffer

        return load_buffer(path, device=device)


def _rows_equal(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    # reshape(0, -1) is ambiguous for empty arrays, so give the row width explicitly.
    width = int(np.prod(a.shape[1:]))
    return np.all(a.reshape(len(a), width) == b.reshape(len(b), width), axis=1)


def _check_ids(ids: Sequence[int] | np.ndarray | None, n: int) -> np.ndarray:
    if ids is None:
        return np.arange(n, dtype=np.int64)
    arr = np.asarray(ids)
    if arr.shape != (n,) or not np.issubdtype(arr.dtype, np.integer):
        raise ValueError(f"trajectory_ids must be {n} integers (one per trajectory), got {arr.dtype} {arr.shape}")
    if len(np.unique(arr)) != n:
        raise ValueError("trajectory_ids must be unique; two trajectories share an id")
    return arr.astype(np.int64)


def _part_sizes(total: int, fractions: np.ndarray) -> np.ndarray:
    """Integer sizes summing to ``total``, each >= 1, as close to ``total * fractions`` as possible."""
    sizes = np.maximum(1, np.floor(total * fractions).astype(np.int64))
    while sizes.sum() < total:
        sizes[np.argmax(total * fractions - sizes)] += 1
    while sizes.sum() > total:
        sizes[np.argmax(np.where(sizes > 1, sizes - total * fractions, -np.inf))] -= 1
    return sizes
