"""What a :class:`~sb3_batchirl.irl.batch_irl.BatchIRL` model hands out as its reward: the chosen iteration's ``w``,
``R_w = w . phi`` raw and under the transform the data call for (:mod:`sb3_batchirl.irl.reward_transform`)."""

from __future__ import annotations

import warnings
from typing import Any

import numpy as np
import torch as th
from gymnasium import spaces

from sb3_batchirl.features import StateActionFeatures
from sb3_batchirl.irl.reward_transform import transformed_reward
from sb3_batchirl.irl.run_state import RunStateProperties
from sb3_batchirl.rewards import LearnedReward

__all__ = ["LearnedRewardProperties"]


class LearnedRewardProperties(RunStateProperties):
    """The reward properties of :class:`~sb3_batchirl.irl.batch_irl.BatchIRL` (a mixin: it reads the model's run
    state, reward transform, spaces and device)."""

    reward_transform: dict[str, Any] | None
    observation_space: spaces.Space
    device: th.device
    _file_version: int

    @property
    def reward_iteration(self) -> int:
        """The IRL iteration whose ``w`` is the reward: the best by validation accuracy among ``i >= 1`` (the
        shipped policy, ``best_iteration``, may be TRIL's ``pi_0``, which has no reward of its own)."""
        candidates = [row for row in self.history if row.iteration >= 1 and row.weights is not None]
        if self.best_iteration is None or not candidates:
            raise RuntimeError("BatchIRL has not learned a reward yet: call learn() first")
        return max(candidates, key=lambda row: (row.val_accuracy, -row.iteration)).iteration

    @property
    def weights(self) -> np.ndarray:
        """Reward weights ``w`` (unit norm) of :attr:`reward_iteration`."""
        row = self.history[self.reward_iteration]
        assert row.weights is not None
        return np.asarray(row.weights)

    @property
    def learned_reward(self) -> LearnedReward:
        """The reward to train on, a batched numpy callable ``(obs, actions[, next_obs])``: ``w . phi`` with ``phi``
        the reward's basis (:attr:`reward_features`), under the transform the data call for
        (:attr:`reward_transform`, see :mod:`sb3_batchirl.irl.reward_transform`).

        By default ``(clip(w . phi, low, high) - shift) / scale``: ``low`` is the least value of ``w . phi`` on
        the training demonstrations and the goal states they end in, ``high`` the largest for a cost and the
        ``reward_cap_quantile`` quantile for a gain (off the data the reward never pays more than the data show,
        nor less), ``scale = high - low``, and the sign rule sets ``shift``: a cost in [-1, 0] when most
        demonstrations end by termination in states that tell the ending apart (goals), mean 0 on the data
        (``"centred"``) when they end where the state does not tell, otherwise a gain in [0, 1] (``reward_sign``
        overrides the rule). A
        transform with ``tail="soft"`` keeps a slope below ``low`` instead (see
        :class:`~sb3_batchirl.rewards.LearnedReward`). None of this changes which of two states the reward prefers
        on the data's range. :attr:`learned_reward_raw` is the untransformed ``w . phi``. A file from before the
        clip (file version 2) is not clipped; one from before the transform (sb3_batchirl < 0.2) gives the raw
        reward, with a warning.
        """
        if self.reward_transform is None:
            warnings.warn("this BatchIRL model has no reward transform (an older file): the raw w . phi", stacklevel=2)
            return self.learned_reward_raw
        return transformed_reward(self.learned_reward_raw, self.reward_transform)

    @property
    def learned_reward_raw(self) -> LearnedReward:
        """``R_w(s, a) = w . phi(s, a)`` exactly as the weight step found it (no clipping, standardisation or sign
        rule), with ``phi`` the reward's basis (:attr:`reward_features`)."""
        return LearnedReward(
            self._checked_feature_map(),
            self.weights,
            self.observation_space,
            device=self.device,
            next_state=self.reward_scores_next_state,
        )

    @property
    def reward_scores_next_state(self) -> bool:
        """Whether :attr:`learned_reward` pays a transition ``(s, a, s')`` for the state it leads to, ``w . phi(s')``:
        so with the discriminator's own state basis, which is fitted to the states actions lead to. The env
        wrappers and the offline learners pass ``s'`` (:func:`~sb3_batchirl.rewards.transition_rewards`); called
        with ``(obs, actions)`` alone, the reward scores ``obs`` itself. Files before version 4 score ``s``."""
        return self.run_state.reward_features is not None and self._file_version >= 4

    def _checked_feature_map(self) -> StateActionFeatures:
        """The reward's basis (:attr:`reward_features`), once there is one."""
        basis = self.reward_features
        if basis is None:
            raise RuntimeError("BatchIRL has no feature map yet: call learn() first")
        return basis
