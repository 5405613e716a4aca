"""Named tuples shared across the package (batches and tensors resident on the training device)."""

from __future__ import annotations

from typing import NamedTuple

import torch as th


class DemoTensors(NamedTuple):
    """All transitions of a :class:`~sb3_batchirl.DemonstrationBuffer` as tensors on one device.

    Observations are flattened and preprocessed (one-hot for ``Discrete`` observation spaces), so
    networks take them as they are. ``N`` is the number of transitions.
    """

    observations: th.Tensor  #: (N, obs_dim) float32
    actions: th.Tensor  #: (N,) int64
    next_observations: th.Tensor  #: (N, obs_dim) float32
    rewards: th.Tensor  #: (N,) float32, zeros when the buffer holds no rewards
    terminals: th.Tensor  #: (N,) float32, 1 where s' is terminal (not at a time-limit end)
    next_actions: th.Tensor  #: (N,) int64, the expert's action at s'; -1 where s' ends its trajectory
    start_observations: th.Tensor  #: (n_trajectories, obs_dim) float32, each trajectory's s_0
