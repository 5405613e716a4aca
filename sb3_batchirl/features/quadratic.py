"""A quadratic state basis: the standardised state ``z`` and every product ``z_i z_j`` (``i <= j``).

It is the contrast discriminator's basis (``BatchIRL(contrast_kwargs={"discriminator_features": ...})``). A
logistic regression on it fits the log-ratio of two Gaussians, the simplest family with a peak: where the
contrast spreads wider than the demonstrations (a random action tips the pole, a random walk loses momentum) the
fitted reward falls off in every direction, and where the two agree (a state the contrast never moved) it stays
flat. A linear function of TRIL's learned ``phi`` has no such shape and rose without bound along directions the
data never vary (measured on CartPole: the cart's position). Off the data the quadratic grows without bound too;
the reward transform clips it to the range it takes on the demonstrations
(:mod:`sb3_batchirl.irl.reward_transform`).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import torch as th

from sb3_batchirl.features.base import SavedStateFeatures, StateActionFeatures, register_state_features

__all__ = ["MAX_QUADRATIC_OBS_DIM", "QuadraticStateFeatures", "quadratic_feature_map"]

#: Observations of at most this many entries get the quadratic basis by default (``discriminator_features="auto"``);
#: its width grows as ``d (d + 3) / 2`` (64 entries: 2144 features), and the discriminator solves a Newton system
#: of that size.
MAX_QUADRATIC_OBS_DIM = 64


@register_state_features
class QuadraticStateFeatures(SavedStateFeatures):
    """``[z, z_i z_j for i <= j]`` with ``z = (s - mean) / std``: ``d (d + 3) / 2`` features of a ``d``-entry state.

    :param mean: (obs_dim,) mean of the flattened training observations
    :param std: (obs_dim,) their standard deviation; entries below 1e-8 count as 1 (constant inputs)
    :param norm_bound: the largest ``||phi(s)||`` on the data it was fitted to (the quadratic itself is unbounded)
    """

    kind = "quadratic"
    norm_bound: float
    mean: th.Tensor
    std: th.Tensor
    rows: th.Tensor
    cols: th.Tensor

    def __init__(self, mean: th.Tensor, std: th.Tensor, norm_bound: float = 1.0) -> None:
        super().__init__()
        mean = th.as_tensor(mean, dtype=th.float32).reshape(-1)
        std = th.as_tensor(std, dtype=th.float32).reshape(-1)
        if mean.shape != std.shape or mean.numel() < 1 or not (math.isfinite(norm_bound) and norm_bound > 0):
            raise ValueError("need mean and std of one non-empty shape and a finite norm_bound > 0")
        self.register_buffer("mean", mean)
        self.register_buffer("std", th.where(std < 1e-8, th.ones_like(std), std))
        rows, cols = th.triu_indices(mean.numel(), mean.numel())
        self.register_buffer("rows", rows, persistent=False)
        self.register_buffer("cols", cols, persistent=False)
        self.n_features = mean.numel() + rows.numel()
        self.norm_bound = float(norm_bound)

    def config(self) -> dict[str, Any]:
        """``obs_dim`` and ``norm_bound`` (the statistics are tensors)."""
        return {"obs_dim": self.mean.numel(), "norm_bound": self.norm_bound}

    @classmethod
    def state_shapes(cls, config: dict[str, Any]) -> dict[str, tuple[int, ...]]:
        """``mean`` and ``std``: (obs_dim,)."""
        obs_dim = int(config["obs_dim"])
        return {"mean": (obs_dim,), "std": (obs_dim,)}

    @classmethod
    def from_config(cls, config: dict[str, Any]) -> QuadraticStateFeatures:
        """The skeleton of :meth:`config`'s module (zero mean, unit std until the saved tensors load)."""
        obs_dim = int(config["obs_dim"])
        return cls(th.zeros(obs_dim), th.ones(obs_dim), float(config["norm_bound"]))

    @classmethod
    def from_observations(cls, observations: np.ndarray) -> QuadraticStateFeatures:
        """Fit the standardisation and the norm bound to (N, obs_dim) flattened observations."""
        obs = np.asarray(observations, dtype=np.float64).reshape(len(observations), -1)
        std = obs.std(axis=0)
        basis = cls(th.as_tensor(obs.mean(axis=0)), th.as_tensor(std), 1.0)
        largest = max(
            float(basis(th.as_tensor(chunk)).norm(dim=1).max()) for chunk in np.array_split(obs, 1 + len(obs) // 65_536)
        )
        basis.norm_bound = max(largest, 1e-6)
        return basis

    def feature_names(self) -> list[str]:
        """``s<i>`` for the standardised entries, then ``s<i>*s<j>`` for the products (flattened entry indices)."""
        pairs = zip(self.rows.tolist(), self.cols.tolist(), strict=True)
        return [f"s{i}" for i in range(self.mean.numel())] + [f"s{i}*s{j}" for i, j in pairs]

    def forward(self, observations: th.Tensor) -> th.Tensor:
        """(B, obs_dim) flattened observations -> (B, n_features), in the input's floating dtype."""
        dtype = observations.dtype if observations.is_floating_point() else th.float32
        z = (observations.to(dtype) - self.mean.to(dtype)) / self.std.to(dtype)
        return th.cat([z, z[:, self.rows] * z[:, self.cols]], dim=1)


def quadratic_feature_map(observations: np.ndarray, n_actions: int) -> StateActionFeatures:
    """``phi(s, a) = [quadratic(s), onehot(a)]`` (the concat layout), fitted to (N, obs_dim) observations."""
    basis = QuadraticStateFeatures.from_observations(observations)
    return StateActionFeatures(basis, basis.n_features, n_actions, basis.norm_bound)
