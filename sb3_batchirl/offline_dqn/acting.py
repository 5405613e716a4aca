"""How an :class:`~sb3_batchirl.offline_dqn.OfflineDDQN` acts and reads its Q-network: greedy among the actions
the BCQ mask allows (exploration is always 0), from raw observations."""

from __future__ import annotations

from typing import Any

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.dqn.policies import QNetwork
from torch.nn import functional

from sb3_batchirl.offline_dqn.policies import OfflineQPolicy, raw_obs_to_flat

__all__ = ["GreedyActing"]


class GreedyActing:
    """``predict``, ``q_values``, ``allowed_actions`` and ``action_probabilities`` of
    :class:`~sb3_batchirl.offline_dqn.OfflineDDQN` (a mixin placed before SB3's ``DQN``, whose ``predict``, with
    its exploration, it replaces)."""

    policy: OfflineQPolicy
    observation_space: spaces.Space
    device: th.device
    q_net: QNetwork

    def _flat_obs(self, observation: Any) -> tuple[th.Tensor, bool]:
        return raw_obs_to_flat(observation, self.observation_space, self.device, "OfflineDDQN")

    def predict(
        self,
        observation: np.ndarray | dict[str, np.ndarray],
        state: tuple[np.ndarray, ...] | None = None,
        episode_start: np.ndarray | None = None,
        deterministic: bool = True,
    ) -> tuple[np.ndarray, tuple[np.ndarray, ...] | None]:
        """Greedy action(s) among the BCQ-allowed ones (``deterministic`` is ignored: exploration is 0)."""
        flat, batched = self._flat_obs(observation)
        self.policy.set_training_mode(False)
        with th.no_grad():
            actions = self.policy.greedy_actions(flat).cpu().numpy()
        return (actions if batched else actions[0]), state

    def q_values(self, observation: np.ndarray) -> np.ndarray:
        """(B, A) Q-values of raw observations (a single observation gives B = 1)."""
        flat, _ = self._flat_obs(observation)
        with th.no_grad():
            return self.q_net(flat).cpu().numpy()

    def allowed_actions(self, observation: np.ndarray) -> np.ndarray:
        """(B, A) bool: actions in the BCQ support (all True unless ``behaviour="bcq"``)."""
        flat, _ = self._flat_obs(observation)
        with th.no_grad():
            mask = self.policy.allowed_actions(flat)
        return np.ones((len(flat), self.policy.n_actions), dtype=bool) if mask is None else mask.cpu().numpy()

    def action_probabilities(self, observation: np.ndarray) -> np.ndarray:
        """(B, A) one-hot greedy policy (BCQ mask respected), e.g. for DSFN's ``E_{a'~pi(s')}``."""
        flat, _ = self._flat_obs(observation)
        with th.no_grad():
            greedy = self.policy.greedy_actions(flat)
        return functional.one_hot(greedy, self.policy.n_actions).float().cpu().numpy()
