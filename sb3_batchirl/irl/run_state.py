"""``BatchIRLRunState``: everything a :class:`~sb3_batchirl.irl.batch_irl.BatchIRL` run has made, as one object.

``BatchIRL`` keeps one in ``model.run_state``. Checkpoints (:mod:`sb3_batchirl.irl.checkpoint`) serialise it and
restore it; model files keep its lasting part; benchmarks and tools read it instead of the model's internals.
The global RNG states are not in it: they belong to the process, and the checkpoint captures them at write time.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np
import torch as th

from sb3_batchirl.common.type_aliases import Estimator
from sb3_batchirl.data.buffer import DemonstrationBuffer
from sb3_batchirl.features import StateActionFeatures
from sb3_batchirl.irl.data_cues import AUTO_RULES
from sb3_batchirl.irl.records import IRLIteration

if TYPE_CHECKING:
    from sb3_batchirl.offline_dqn.offline_dqn import OfflineDDQN
    from sb3_batchirl.tril.tril import TRIL

__all__ = ["BatchIRLRunState", "RunStateProperties"]


@dataclass
class BatchIRLRunState:
    """The state of a BatchIRL run: its results so far, and the components of the ``learn`` call making them.

    The first seven fields are what ``learn`` leaves and model files keep. The others belong to the latest
    ``learn`` call (set as it goes, None on a model loaded from a file); checkpoints store what the rest of the
    run reads from them (the estimator's and solver's training state), never the data, which the resuming model
    brings and the fingerprint checks.
    """

    tril: TRIL | None = None
    """The TRIL warm start: ``pi_0`` and the learned ``phi(s)``."""
    feature_map: StateActionFeatures | None = None
    """``phi(s, a)`` of DSFN, the QP and the iterates (it records its own kind: ``feature_map.config()``)."""
    reward_features: StateActionFeatures | None = None
    """The basis the reward is linear in when the discriminator has its own (None: ``feature_map``)."""
    mu_expert: np.ndarray | None = None
    """(d,) ``mu_E``: the expert's feature expectations on the training split."""
    history: list[IRLIteration] = field(default_factory=list)
    """One row per iteration; row 0 is TRIL's ``pi_0``."""
    iterate_states: list[dict[str, th.Tensor]] = field(default_factory=list)
    """The solver policy's ``state_dict`` of iteration ``i`` at index ``i - 1``."""
    best_iteration: int | None = None
    """The iterate chosen after the loop (by validation accuracy); None until then."""

    train: DemonstrationBuffer | None = None
    """The training split of the demonstrations (the seed's draw)."""
    val: DemonstrationBuffer | None = None
    """The validation split."""
    fingerprint: str | None = None
    """sha256 of the train/validation split (:func:`~sb3_batchirl.irl.checkpoint.data_fingerprint`)."""
    config: dict[str, Any] | None = None
    """The configuration a resuming model must match (:func:`~sb3_batchirl.irl.checkpoint.run_config`)."""
    budget: int | None = None
    """The ``learn`` call's iteration budget (its ``total_timesteps``, or ``n_iterations``)."""
    total_timesteps: int | None = None
    """The iteration count at which the loop ends (``num_timesteps`` counts finished IRL iterations)."""
    estimator: Estimator | None = None
    """The off-policy estimator of ``mu^pi`` (DSFN or LSTD-mu), warm-started across iterations."""
    solver: OfflineDDQN | None = None
    """The MDP solver (offline Double DQN), warm-started across iterations."""

    @property
    def reads_cues(self) -> bool:
        """Whether ``"auto"`` settings read the data's cues (:mod:`sb3_batchirl.irl.data_cues`): the rules the run
        began with, recorded in :attr:`config` (a run resumed from an older checkpoint keeps the older rules)."""
        return int((self.config or {}).get("auto_rules", AUTO_RULES)) >= 2

    def forget_run(self) -> None:
        """Drop what a previous run chose or built from the data, before a run (re)starts from a checkpoint."""
        self.best_iteration = None
        self.feature_map = None
        self.reward_features = None
        self.mu_expert = None


class RunStateProperties:
    """The lasting fields of ``self.run_state`` as properties of the model (``model.history``, ...).

    ``feature_map`` is read-only: ``learn`` builds it, a model file restores it.
    """

    run_state: BatchIRLRunState

    @property
    def history(self) -> list[IRLIteration]:
        """One :class:`~sb3_batchirl.irl.records.IRLIteration` per iteration; row 0 is TRIL's ``pi_0``."""
        return self.run_state.history

    @history.setter
    def history(self, rows: list[IRLIteration]) -> None:
        self.run_state.history = rows

    @property
    def iterate_states(self) -> list[dict[str, th.Tensor]]:
        """The solver policy's ``state_dict`` of iteration ``i`` at index ``i - 1``."""
        return self.run_state.iterate_states

    @iterate_states.setter
    def iterate_states(self, states: list[dict[str, th.Tensor]]) -> None:
        self.run_state.iterate_states = states

    @property
    def best_iteration(self) -> int | None:
        """The chosen iterate (by validation accuracy); None before ``learn``."""
        return self.run_state.best_iteration

    @best_iteration.setter
    def best_iteration(self, iteration: int | None) -> None:
        self.run_state.best_iteration = iteration

    @property
    def tril(self) -> TRIL | None:
        """The TRIL warm start (``pi_0`` and ``phi(s)``); None before ``learn``."""
        return self.run_state.tril

    @tril.setter
    def tril(self, tril: TRIL | None) -> None:
        self.run_state.tril = tril

    @property
    def mu_expert(self) -> np.ndarray | None:
        """(d,) ``mu_E`` on the training split; None before ``learn``."""
        return self.run_state.mu_expert

    @mu_expert.setter
    def mu_expert(self, mu: np.ndarray | None) -> None:
        self.run_state.mu_expert = mu

    @property
    def feature_map(self) -> StateActionFeatures | None:
        """``phi(s, a)`` of DSFN, the QP and the iterates; None before ``learn``."""
        return self.run_state.feature_map

    @property
    def reward_features(self) -> StateActionFeatures | None:
        """The basis the learned reward is linear in: the discriminator's own basis when it has one (see
        ``contrast_kwargs["discriminator_features"]``), else :attr:`feature_map`; None before ``learn``."""
        return self.run_state.reward_features or self.run_state.feature_map
