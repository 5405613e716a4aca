"""State-action features ``phi(s, a) = concat(phi(s), onehot(a))``, scaled so ``||phi(s, a)||_2 <= 1``.

The paper's max-margin analysis needs ``||phi|| <= 1`` (and ``||w|| <= 1``). We scale by a
constant rather than normalising each sample, so the reward ``w . phi(s, a)`` stays linear in the
underlying state features: with ``||phi(s)|| <= B`` the constant ``1 / sqrt(B^2 + 1)`` suffices.
"""

from __future__ import annotations

import math

import torch as th
from torch import nn


class StateActionFeatures(nn.Module):
    """``phi(s, a)`` from a state feature module, for ``n_actions`` discrete actions.

    :param state_features: maps a batch of flattened, preprocessed observations (B, obs_dim) to
        (B, state_dim) state features ``phi(s)``; frozen here (IRL treats phi as fixed)
    :param state_dim: width of ``phi(s)``
    :param n_actions: number of discrete actions
    :param state_norm_bound: an upper bound on ``||phi(s)||_2`` (``sqrt(state_dim)`` for tanh units)
    """

    def __init__(self, state_features: nn.Module, state_dim: int, n_actions: int, state_norm_bound: float) -> None:
        super().__init__()
        if state_dim < 1 or n_actions < 1 or not state_norm_bound > 0:
            raise ValueError("state_dim and n_actions must be >= 1 and state_norm_bound > 0")
        self.state_features = state_features
        for param in self.state_features.parameters():
            param.requires_grad_(False)
        self.state_dim = state_dim
        self.n_actions = n_actions
        self.scale = 1.0 / math.sqrt(state_norm_bound**2 + 1.0)

    @property
    def dim(self) -> int:
        """Width ``d`` of ``phi(s, a)``."""
        return self.state_dim + self.n_actions

    @th.no_grad()
    def state(self, observations: th.Tensor) -> th.Tensor:
        """Scaled state part: (B, state_dim)."""
        return self.state_features(observations) * self.scale

    @th.no_grad()
    def forward(self, observations: th.Tensor, actions: th.Tensor) -> th.Tensor:
        """``phi(s, a)`` for paired observations (B, obs_dim) and actions (B,): (B, d)."""
        onehot = nn.functional.one_hot(actions.long(), self.n_actions).to(observations.dtype)
        return th.cat([self.state(observations), onehot * self.scale], dim=1)

    @th.no_grad()
    def all_actions(self, observations: th.Tensor) -> th.Tensor:
        """``phi(s, a)`` for every action: (B, n_actions, d)."""
        state = self.state(observations)
        batch = state.shape[0]
        eye = th.eye(self.n_actions, dtype=state.dtype, device=state.device) * self.scale
        return th.cat([state.unsqueeze(1).expand(batch, self.n_actions, -1), eye.expand(batch, -1, -1)], dim=2)

    @th.no_grad()
    def expected(self, observations: th.Tensor, action_probs: th.Tensor) -> th.Tensor:
        """``E_{a ~ pi(s)} phi(s, a)`` given (B, n_actions) probabilities: (B, d)."""
        return th.cat([self.state(observations), action_probs.to(observations.dtype) * self.scale], dim=1)
