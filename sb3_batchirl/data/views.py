"""How a :class:`~sb3_batchirl.data.DemonstrationBuffer` stores each state once: ``s'`` as a view of ``s``.

Inside a trajectory ``s'_t = s_{t+1}``, so only each trajectory's final ``s'`` needs storing beside the
observations; :class:`NextObservations` serves ``s'`` from the two, indexed as SB3's ``ReplayBuffer`` indexes
its ``next_observations`` array.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from gymnasium import spaces

from sb3_batchirl.common.chunks import even_slices
from sb3_batchirl.data.validation import check_observations

__all__ = ["FlatArrays", "NextObservations", "final_states"]


def final_states(
    obs: np.ndarray,
    next_observations: Any,
    final_observations: Any,
    ends: np.ndarray,
    space: spaces.Space,
) -> np.ndarray:
    """Each trajectory's last ``s'``, from ``next_observations`` (checked against ``observations`` inside the
    trajectories, a chunk at a time) or given as ``final_observations``."""
    n_traj = int(ends.sum())
    if (next_observations is None) == (final_observations is None):
        raise ValueError("give exactly one of next_observations (N rows) and final_observations (one per trajectory)")
    if final_observations is not None:
        final = check_observations(final_observations, space, "final_observations")
        if len(final) != n_traj:
            raise ValueError(f"final_observations must have one row per trajectory ({n_traj}), got {len(final)}")
        return final
    next_obs = check_observations(next_observations, space, "next_observations")
    if len(next_obs) != len(obs):
        raise ValueError(f"mismatched lengths: {len(obs)} observations, {len(next_obs)} next_observations")
    width = int(np.prod(obs.shape[1:]))  # reshape(0, -1) is ambiguous for empty arrays
    for rows in even_slices(len(obs) - 1, _CHECK_ROWS):  # next_obs[i] == obs[i + 1] unless row i ends a trajectory
        same = np.all(next_obs[rows].reshape(-1, width) == obs[rows.start + 1 : rows.stop + 1].reshape(-1, width), 1)
        broken = np.flatnonzero(~same & ~ends[rows])
        if broken.size:
            i = rows.start + int(broken[0])
            raise ValueError(
                f"next_observations[{i}] differs from observations[{i + 1}] inside one trajectory: "
                "mark the end of the trajectory there (terminations or truncations) or fix the order"
            )
    return next_obs[np.flatnonzero(ends)]


_CHECK_ROWS = 1 << 16  # rows per chunk of the next-state check: bounds its temporaries on big data


class NextObservations:
    """``s'`` of every transition as a read-only view of the stored states: ``observations[i + 1]`` inside a
    trajectory, the trajectory's final state at its end. Indexed like the (N, 1, *obs_shape) array it stands for,
    as SB3's ``ReplayBuffer`` indexes it (rows, then env and feature indices); ``np.asarray`` builds that array.

    :param observations: (N, 1, *obs_shape) the buffer's ``s``
    :param final_observations: (n_trajectories, 1, *obs_shape) each trajectory's last ``s'``
    :param traj_ends: (n_trajectories,) exclusive end row of each trajectory, increasing
    """

    def __init__(self, observations: np.ndarray, final_observations: np.ndarray, traj_ends: np.ndarray) -> None:
        self._obs, self._final, self._ends = observations, final_observations, np.asarray(traj_ends)

    @property
    def shape(self) -> tuple[int, ...]:
        """Shape of the array this stands for."""
        return tuple(self._obs.shape)

    @property
    def dtype(self) -> np.dtype:
        """dtype of the states."""
        return self._obs.dtype

    @property
    def ndim(self) -> int:
        """Number of dimensions."""
        return self._obs.ndim

    @property
    def nbytes(self) -> int:
        """Bytes of the array this stands for (none of them stored twice)."""
        return int(self._obs.nbytes)

    def __len__(self) -> int:
        return len(self._obs)

    def rows(self, rows: np.ndarray) -> np.ndarray:
        """``s'`` of the given (B,) integer rows (negative counted from the end): (B, 1, *obs_shape)."""
        n = len(self._obs)
        rows = np.asarray(rows, dtype=np.int64).reshape(-1)
        rows = np.where(rows < 0, rows + n, rows)
        if rows.size and (rows.min() < 0 or rows.max() >= n):
            raise IndexError(f"row index out of range for {n} transitions")
        trajectory = np.searchsorted(self._ends, rows, side="right")
        out = self._obs[np.minimum(rows + 1, n - 1)]
        last = np.flatnonzero(rows == self._ends[np.minimum(trajectory, len(self._ends) - 1)] - 1)
        out[last] = self._final[trajectory[last]]
        return out

    def __getitem__(self, key: Any) -> np.ndarray:
        first, rest = (key[0], key[1:]) if isinstance(key, tuple) else (key, ())
        if isinstance(first, int | np.integer):
            row = self.rows(np.array([first]))[0]
            return row[rest] if rest else row
        if isinstance(first, slice):
            index = np.arange(*first.indices(len(self)))
        else:
            index = np.asarray(first)
            index = np.flatnonzero(index) if index.dtype == np.bool_ else index
        out = self.rows(index).reshape(*index.shape, *self.shape[1:])
        if not rest:
            return out
        if index.ndim == 1 and any(not isinstance(r, slice | int | np.integer) for r in rest):
            return out[(np.arange(len(index)), *rest)]  # paired with the row indices, as numpy pairs them
        return out[(slice(None), *rest)]

    def __setitem__(self, key: Any, value: Any) -> None:
        raise TypeError("next_observations is a read-only view of observations; build a new DemonstrationBuffer")

    def __array__(self, dtype: Any = None, copy: Any = None) -> np.ndarray:
        out = np.empty(self.shape, dtype=self._obs.dtype)
        out[:-1] = self._obs[1:]
        out[self._ends - 1] = self._final
        return out if dtype is None else out.astype(dtype, copy=False)


class FlatArrays(dict):  # type: ignore[type-arg]
    """``flat()``'s arrays; ``next_observations`` is built the first time it is looked up."""

    def __init__(self, next_observations: Any, **arrays: np.ndarray) -> None:
        super().__init__(**arrays)
        self._next_observations = next_observations

    def __missing__(self, key: str) -> np.ndarray:
        if key != "next_observations":
            raise KeyError(key)
        self[key] = value = self._next_observations()
        return value
