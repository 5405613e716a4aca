"""Input checks for demonstration data: each failure is a ``ValueError`` naming the problem and the fix."""

from __future__ import annotations

from typing import Any

import numpy as np
from gymnasium import spaces

#: Largest magnitude accepted in float observations: the solver standardises them in float32, so their squares
#: (summed over the data) must stay below float32's 3.4e38, which 1e15 leaves ample room for; 1e30 overflows.
MAX_ABS_OBSERVATION = 1e15


def check_spaces(observation_space: Any, action_space: Any) -> None:
    """Demonstrations need a ``Discrete`` action space and a ``Box`` or ``Discrete`` observation space."""
    if not isinstance(action_space, spaces.Discrete):
        raise ValueError(
            f"action space must be gymnasium.spaces.Discrete, got {action_space!r}: batch IRL here needs "
            "discrete actions (discretise continuous actions into bins first)"
        )
    if not isinstance(observation_space, (spaces.Box, spaces.Discrete)):
        raise ValueError(f"observation space must be a gymnasium Box or Discrete space, got {observation_space!r}")


def check_actions(actions: Any, action_space: spaces.Discrete, name: str = "actions") -> np.ndarray:
    """Return ``actions`` as a 1-D int64 array, refusing floats, wrong shapes and out-of-space values."""
    arr = np.asarray(actions)
    if arr.ndim == 2 and arr.shape[1] == 1:
        arr = arr[:, 0]
    if arr.ndim != 1:
        raise ValueError(f"{name} must have shape (N,) or (N, 1), got {arr.shape}")
    if not np.issubdtype(arr.dtype, np.integer):
        raise ValueError(
            f"{name} must be integers, got dtype {arr.dtype}; if they are whole numbers convert them "
            "explicitly with .astype(np.int64)"
        )
    low, high = int(action_space.start), int(action_space.start + action_space.n)
    bad = np.flatnonzero((arr < low) | (arr >= high))
    if bad.size:
        raise ValueError(
            f"{name}[{bad[0]}] = {arr[bad[0]]} is outside the action space {action_space} "
            f"({bad.size} value(s) outside [{low}, {high}))"
        )
    return arr.astype(np.int64, copy=False)


def check_observations(obs: Any, observation_space: spaces.Space, name: str = "observations") -> np.ndarray:
    """Return ``obs`` in the space's dtype, refusing wrong shapes, NaN/inf and values outside the space.

    Float observations are stored in the space's float dtype (as SB3 buffers do); integers for a
    ``Discrete`` space must be whole numbers already.
    """
    arr = np.asarray(obs)
    if isinstance(observation_space, spaces.Discrete):
        if arr.ndim == 2 and arr.shape[1] == 1:
            arr = arr[:, 0]
        if arr.ndim != 1 or not np.issubdtype(arr.dtype, np.integer):
            raise ValueError(
                f"{name} for {observation_space} must be integers of shape (N,), got {arr.dtype} {arr.shape}"
            )
        low, high = int(observation_space.start), int(observation_space.start + observation_space.n)
        bad = np.flatnonzero((arr < low) | (arr >= high))
        if bad.size:
            raise ValueError(f"{name}[{bad[0]}] = {arr[bad[0]]} is outside the observation space {observation_space}")
        return arr.astype(np.int64, copy=False)
    assert isinstance(observation_space, spaces.Box)
    shape = observation_space.shape
    if arr.ndim != len(shape) + 1 or arr.shape[1:] != shape:
        raise ValueError(f"{name} must have shape (N, {', '.join(map(str, shape))}), got {arr.shape}")
    if not (np.issubdtype(arr.dtype, np.number) or arr.dtype == np.bool_):
        raise ValueError(f"{name} must be numeric, got dtype {arr.dtype}")
    if not np.issubdtype(observation_space.dtype, np.floating) and np.issubdtype(arr.dtype, np.floating):
        raise ValueError(f"{name} are floats but the observation space has dtype {observation_space.dtype}")
    if np.issubdtype(arr.dtype, np.floating) and not np.all(np.isfinite(arr)):
        row = int(np.flatnonzero(~np.isfinite(arr.reshape(len(arr), -1)).all(axis=1))[0])
        raise ValueError(f"{name}[{row}] contains NaN or inf; drop or impute those rows before building the buffer")
    cast = arr.astype(observation_space.dtype, copy=False)
    if np.issubdtype(cast.dtype, np.floating) and not np.all(np.isfinite(cast)):
        raise ValueError(f"{name} overflow the observation space dtype {observation_space.dtype}")
    outside = (cast < observation_space.low) | (cast > observation_space.high)
    if np.any(outside):
        row = int(np.flatnonzero(outside.reshape(len(cast), -1).any(axis=1))[0])
        raise ValueError(
            f"{name}[{row}] = {cast[row].tolist()} is outside the observation space bounds "
            f"[{observation_space.low.tolist()}, {observation_space.high.tolist()}]; widen the space or fix the data"
        )
    if np.issubdtype(cast.dtype, np.floating) and cast.size and max(cast.max(), -cast.min()) > MAX_ABS_OBSERVATION:
        row = int(np.flatnonzero((np.abs(cast) > MAX_ABS_OBSERVATION).reshape(len(cast), -1).any(axis=1))[0])
        raise ValueError(
            f"{name}[{row}] = {cast[row].tolist()} has values beyond {MAX_ABS_OBSERVATION:g} in magnitude: the "
            "solver's Q-network standardises observations in float32, where the squares of such values overflow; "
            "rescale those columns (standardise them, or change their units)"
        )
    return cast


def check_finite(values: Any, name: str, length: int) -> np.ndarray:
    """Return a float32 (N,) array of finite values, or raise naming the first bad entry."""
    arr = np.asarray(values)
    if arr.shape != (length,):
        raise ValueError(f"{name} must have shape ({length},), got {arr.shape}")
    if not (np.issubdtype(arr.dtype, np.number) or arr.dtype == np.bool_):
        raise ValueError(f"{name} must be numeric, got dtype {arr.dtype}")
    arr = arr.astype(np.float64, copy=False)
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name}[{int(np.flatnonzero(~np.isfinite(arr))[0])}] is NaN or inf")
    if np.any(np.abs(arr) > np.finfo(np.float32).max):
        raise ValueError(f"{name} has values too large for float32")
    return arr.astype(np.float32)


def check_flags(values: Any, name: str, length: int) -> np.ndarray:
    """Return a bool (N,) array from 0/1 or bool input; anything else is an error."""
    arr = np.asarray(values)
    if arr.shape != (length,):
        raise ValueError(f"{name} must have shape ({length},), got {arr.shape}")
    if arr.dtype == np.bool_:
        return arr
    if not np.issubdtype(arr.dtype, np.number) or not np.all((arr == 0) | (arr == 1)):
        raise ValueError(f"{name} must be booleans or 0/1 values")
    return arr.astype(bool)


def check_splittable(n_trajectories: int, n_transitions: int, who: str = "BatchIRL") -> None:
    """Refuse data too small to split into training and validation parts, before anything is trained.

    Several trajectories split by trajectory, a single one by time, which needs at least two steps.

    :raises ValueError: naming the data's size and the fix
    """
    if n_trajectories < 1 or (n_trajectories == 1 and n_transitions < 2):
        raise ValueError(
            f"{who} holds out validation data, so it needs 2 trajectories or a trajectory of at least 2 steps; "
            f"got {n_trajectories} trajectory of {n_transitions} step(s): pass more demonstrations"
        )
