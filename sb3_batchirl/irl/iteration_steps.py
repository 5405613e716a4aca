"""The steps of a :class:`~sb3_batchirl.irl.batch_irl.BatchIRL` iteration around the solver: the weight step and
its contrast inputs, scoring a policy (its ``mu^pi`` off-policy and its validation accuracy), recording the row,
and the paper's stopping rules."""

from __future__ import annotations

import time
from typing import Any

import numpy as np
import torch as th
from stable_baselines3.common.logger import Logger

from sb3_batchirl.common import progress
from sb3_batchirl.common.policies import action_probabilities
from sb3_batchirl.data.buffer import DemonstrationBuffer
from sb3_batchirl.dsfn.result import DSFNResult
from sb3_batchirl.features import StateActionFeatures
from sb3_batchirl.irl import checkpoint as ckpt
from sb3_batchirl.irl import contrast as ctr
from sb3_batchirl.irl.discriminator import weight_step_inputs
from sb3_batchirl.irl.max_margin import MarginSolution, weight_step
from sb3_batchirl.irl.records import IRLIteration, distance
from sb3_batchirl.irl.run_state import RunStateProperties

__all__ = ["IterationSteps"]

_ESTIMATOR_NAMES = {"dsfn": "DSFN", "lstd_mu": "LSTD-mu"}  # component names in NaN/inf errors


class IterationSteps(RunStateProperties):
    """The weight step, scoring, recording and stopping of :class:`~sb3_batchirl.irl.batch_irl.BatchIRL` (a mixin:
    it reads the model's run state, contrast and weight settings, estimator name, stopping thresholds, logger and
    checkpoint writer)."""

    contrast: Any
    contrast_kwargs: dict[str, Any]
    contrast_rollouts: list[ctr.ContrastRollouts]
    weight_method: str
    gamma: float
    seed: int | None
    device: th.device
    _contrast_gaps: np.ndarray | None
    _discriminator_w: np.ndarray | None
    estimator: str
    epsilon: float
    delta: float
    accuracy_change_tol: float
    verbose: int
    logger: Logger
    _writer: ckpt.CheckpointWriter

    def _contrast_step(
        self, train: DemonstrationBuffer, val: DemonstrationBuffer, fm: StateActionFeatures
    ) -> tuple[np.ndarray | None, np.ndarray | None]:
        """Roll the contrast policies out in a fitted ensemble: the QP's rows or the discriminator's ``w``.

        Private generators only (the global RNGs are untouched), so a resumed run rebuilds exactly this."""
        if self.contrast is None:
            self.contrast_rollouts = []
            return None, None
        assert self.tril is not None
        with ckpt.guard(0, "contrast", self._writer):
            gaps, w, self.contrast_rollouts, basis = weight_step_inputs(
                self.contrast,
                self.contrast_kwargs,
                self.weight_method,
                train,
                val,
                self.tril.policy,
                fm,
                self.gamma,
                self.seed,
                read_cues=self.run_state.reads_cues,
            )
        self.run_state.reward_features = None if basis is None or basis is fm else basis.to(self.device)
        return gaps, w

    def _weights(self) -> MarginSolution:
        assert self.mu_expert is not None
        return weight_step(
            self.weight_method,
            self.mu_expert,
            np.array([row.mu for row in self.history]),
            self._contrast_gaps,
            self._discriminator_w,
            own_basis=self.run_state.reward_features is not None,
        )

    def _evaluate_policy(self, i: int, policy: Any, began: float) -> IRLIteration:
        estimator, val = self.run_state.estimator, self.run_state.val
        assert estimator is not None and val is not None and self.mu_expert is not None  # set by _run
        with ckpt.guard(i, _ESTIMATOR_NAMES.get(self.estimator, self.estimator), self._writer):
            name, budget = f"iteration {i}: mu^pi ({self.estimator})", getattr(estimator, "max_steps", None)
            with progress.stage(name, budget, optimizer=getattr(estimator, "optimizer", None)):
                result = estimator.evaluate(policy, warm_start=True)
            mu = np.asarray(result.mu, dtype=np.float64)
            td_error = result.val_td_error  # NaN once the DSFN loss has diverged; None for LSTD-mu
            if not (np.all(np.isfinite(mu)) and np.isfinite(0.0 if td_error is None else td_error)):
                raise FloatingPointError(f"the {self.estimator} estimate of mu is NaN/inf (TD error {td_error})")
        flat = val.flat()
        probs = action_probabilities(policy, flat["observations"], val.n_actions)
        accuracy = float(np.mean(probs.argmax(axis=1) == flat["actions"]))
        extra: dict[str, Any] = {} if td_error is None else {"val_td_error": float(td_error)}
        extra["off_support_mass"] = float(result.off_support_mass)
        if isinstance(result, DSFNResult):  # its support and nominal-90% interval (see sb3_batchirl.dsfn.intervals)
            extra["support"] = result.support
            extra["mu_low_90"], extra["mu_high_90"] = (bound.tolist() for bound in result.interval(0.9))
        return IRLIteration(
            iteration=i,
            policy="TRIL" if i == 0 else "OfflineDDQN",
            mu=mu.tolist(),
            distance=distance(self.mu_expert, mu),
            val_accuracy=accuracy,
            estimator_steps=int(result.n_steps),
            seconds=time.perf_counter() - began,
            extra=extra,
        )

    def _record(self, row: IRLIteration) -> None:
        self.history.append(row)
        for key in ("distance", "val_accuracy", "margin"):
            value = getattr(row, key)
            if value is not None:
                self.logger.record(f"irl/{key}", value)
        self.logger.record("irl/iteration", row.iteration)
        self.logger.record("time/iteration_seconds", row.seconds)
        if self.verbose >= 1:
            margin = "" if row.margin is None else f" margin {row.margin:.4f} ({row.qp_status})"
            support = row.extra.get("support")
            on_data = "" if support is None else f", DSFN support {support:.2f}"
            print(
                f"IRL iteration {row.iteration} [{row.policy}]: ||mu_E - mu|| {row.distance:.4f}, "
                f"val accuracy {row.val_accuracy:.3f}{margin}{on_data}, {row.seconds:.1f}s"
            )

    def _should_stop(self) -> bool:
        last = self.history[-1]
        if last.distance < self.epsilon or 1.0 - last.val_accuracy < self.delta:
            return True
        if last.qp_status in ("infeasible", "degenerate"):
            return True  # mu_E lies in the hull of the policies found: max-margin has converged
        if self.accuracy_change_tol > 0 and len(self.history) >= 3:  # two IRL policies to compare
            before = max(self.history[-2].val_accuracy, 1e-12)
            return abs(last.val_accuracy - before) / before < self.accuracy_change_tol
        return False
