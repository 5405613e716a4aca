"""One expert trajectory as a frozen, validated dataclass (the unit the buffer is built from)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Trajectory:
    """A single demonstration ``s_0, a_0, s_1, ..., a_{T-1}, s_T``.

    Like imitation's ``Trajectory``, ``obs`` holds one more entry than ``acts``. Shapes and
    finiteness are checked here; membership in the spaces is checked by the buffer that takes it.
    """

    obs: np.ndarray
    """(T + 1, *obs_shape): every state visited, the final one included."""
    acts: np.ndarray
    """(T,) integer actions; ``acts[t]`` was taken in ``obs[t]``."""
    terminal: bool
    """True when ``obs[-1]`` is a terminal state; False when a time limit (or the data) cut the episode."""
    rewards: np.ndarray | None = None
    """(T,) true rewards, kept for evaluation only (IRL never reads them), or None."""
    traj_id: int | None = None
    """An identifier (patient id, episode number); unique within a buffer."""

    def __post_init__(self) -> None:
        obs, acts = np.asarray(self.obs), np.asarray(self.acts)
        if acts.ndim != 1:
            raise ValueError(f"Trajectory.acts must be 1-D, got shape {acts.shape}")
        if len(acts) == 0:
            raise ValueError("Trajectory has no transitions (acts is empty); drop it or give at least one step")
        if obs.ndim < 1 or len(obs) != len(acts) + 1:
            raise ValueError(
                f"Trajectory.obs must hold len(acts) + 1 = {len(acts) + 1} states (the final state included), "
                f"got {len(obs) if obs.ndim else 0}"
            )
        if self.rewards is not None and np.asarray(self.rewards).shape != acts.shape:
            raise ValueError(f"Trajectory.rewards must have shape {acts.shape}, got {np.asarray(self.rewards).shape}")
        if not isinstance(self.terminal, (bool, np.bool_)):
            raise ValueError(f"Trajectory.terminal must be a bool, got {type(self.terminal).__name__}")

    def __len__(self) -> int:
        """Number of transitions ``T``."""
        return len(self.acts)
