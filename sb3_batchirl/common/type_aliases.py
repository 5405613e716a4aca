"""Types shared across the package: batches resident on the training device, and the protocols of its seams.

The protocols are structural (``typing.Protocol``): :class:`~sb3_batchirl.dsfn.DSFN` and
:class:`~sb3_batchirl.baselines.LSTDMu` satisfy :class:`Estimator` without importing it, and any callable with
the right signature is a :class:`RewardFn`.
"""

from __future__ import annotations

from typing import Any, NamedTuple, Protocol, runtime_checkable

import numpy as np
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


class RewardFn(Protocol):
    """A batched reward ``R(s, a)``: (B, *obs_shape) observations and (B,) actions -> (B,) rewards.

    :class:`~sb3_batchirl.rewards.LearnedReward` is one, and also takes imitation's four-argument call
    ``(obs, acts, next_obs, dones)``. A reward whose ``next_state`` attribute is True scores where the action
    leads: the wrappers and offline learners call it with the next observations
    (:func:`~sb3_batchirl.rewards.transition_rewards`).
    """

    def __call__(self, observations: np.ndarray, actions: np.ndarray, /) -> np.ndarray: ...


@runtime_checkable
class FeatureExpectationEstimate(Protocol):
    """What one :meth:`Estimator.evaluate` call returns (``DSFNResult`` and ``LSTDMuResult`` are ones)."""

    @property
    def mu(self) -> np.ndarray:
        """(d,) ``mu^pi``: mean over the start states of ``E_{a ~ pi(s0)} mu(s0, a)``."""

    @property
    def n_steps(self) -> int:
        """Gradient steps taken in the call (0 for a closed-form estimator)."""

    @property
    def off_support_mass(self) -> float:
        """Mean probability ``pi`` puts on actions other than the data's next action (0 for the expert)."""

    @property
    def val_td_error(self) -> float | None:
        """Final validation TD error of a learned estimator (NaN once its loss diverged); None when it has none."""

    @property
    def train_seconds(self) -> float:
        """Wall-clock seconds of the call."""


@runtime_checkable
class Estimator(Protocol):
    """An off-policy estimator of feature expectations ``mu^pi`` from demonstrations: DSFN, or LSTD-mu."""

    def evaluate(
        self,
        policy: Any,
        warm_start: bool = True,
        deterministic: bool = True,
        start_observations: np.ndarray | None = None,
    ) -> FeatureExpectationEstimate:
        """Estimate ``mu^pi`` of a fixed policy at the data's start states (or ``start_observations``).

        :param policy: anything :func:`~sb3_batchirl.common.policies.action_probabilities` accepts
        :param warm_start: continue from the previous call's fit where the estimator learns one
        :param deterministic: greedy actions for SB3 policies
        :param start_observations: raw (n, *obs_shape) start states; default the data's ``s_0``
        """
        ...

    def mu_sa(self, observations: np.ndarray, actions: np.ndarray) -> np.ndarray:
        """(B, d) ``mu(s, a)`` of the last evaluated policy at raw observations and integer actions."""
        ...

    def mu_all(self, observations: np.ndarray) -> np.ndarray:
        """(B, n_actions, d) ``mu(s, a)`` of the last evaluated policy for every action."""
        ...

    def training_state(self) -> dict[str, Any]:
        """What a warm-started :meth:`evaluate` continues from, as tensor state for a checkpoint ({} when none)."""
        ...

    def load_training_state(self, state: dict[str, Any]) -> None:
        """Continue from :meth:`training_state` output of an estimator built on the same data and options."""
        ...
