"""Observation preprocessing shared by every network: SB3's ``preprocess_obs`` then a flatten."""

from __future__ import annotations

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.preprocessing import get_flattened_obs_dim, preprocess_obs
from torch import nn

_MIN_STD = 1e-6  # a constant input column keeps unit scale instead of exploding


def flat_obs_dim(observation_space: spaces.Space) -> int:
    """Width of a flattened, preprocessed observation (``n`` for ``Discrete(n)``)."""
    return int(get_flattened_obs_dim(observation_space))


def flatten_obs(observations: th.Tensor, observation_space: spaces.Space) -> th.Tensor:
    """Preprocess a batch as SB3 policies do (one-hot for ``Discrete``) and flatten it to (B, d)."""
    if isinstance(observation_space, spaces.Discrete):
        # SB3 one-hot encodes relative to 0; a space with start != 0 must be shifted first.
        observations = observations.long() - int(observation_space.start)
    processed = preprocess_obs(observations, observation_space, normalize_images=False)
    assert isinstance(processed, th.Tensor)
    return processed.reshape(processed.shape[0], -1).float()


def obs_array_to_tensor(observations: np.ndarray, observation_space: spaces.Space, device: th.device) -> th.Tensor:
    """Turn a numpy batch (B, *obs_shape) into a flattened float tensor on ``device``."""
    tensor = th.as_tensor(np.asarray(observations), device=device)
    if isinstance(observation_space, spaces.Discrete):
        tensor = tensor.reshape(-1)
    return flatten_obs(tensor, observation_space)


class Standardize(nn.Module):
    """``(x - mean) / std`` with statistics stored as buffers (saved in the state dict, never trained).

    Starts as the identity; :meth:`fit` sets the statistics from data once, and ``fitted`` records that it did.

    :param dim: width of the flattened inputs
    """

    mean: th.Tensor
    std: th.Tensor
    fitted: th.Tensor

    def __init__(self, dim: int) -> None:
        super().__init__()
        self.register_buffer("mean", th.zeros(dim))
        self.register_buffer("std", th.ones(dim))
        self.register_buffer("fitted", th.zeros((), dtype=th.bool))

    @th.no_grad()
    def fit(self, inputs: th.Tensor) -> None:
        """Set mean and std from (B, dim) inputs (population std; constant columns keep std 1)."""
        x = inputs.float().to(self.mean.device)
        std = x.std(dim=0, unbiased=False) if len(x) > 1 else th.ones_like(self.std)
        self.mean.copy_(x.mean(dim=0))
        self.std.copy_(th.where(std > _MIN_STD, std, th.ones_like(std)))
        self.fitted.fill_(True)

    def forward(self, inputs: th.Tensor) -> th.Tensor:
        return (inputs - self.mean) / self.std
