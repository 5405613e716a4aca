"""What one :meth:`~sb3_batchirl.dsfn.DSFN.evaluate` call returns: ``mu^pi``, how it was fitted, and what the data
can say about it (a support score and confidence intervals, see :mod:`sb3_batchirl.dsfn.intervals`)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from sb3_batchirl.dsfn.intervals import mean_interval

__all__ = ["DSFNResult"]


@dataclass(frozen=True)
class DSFNResult:
    """Outcome of one :meth:`DSFN.evaluate` call.

    :param mu: (d,) ``mu^pi``: mean over the start states of ``E_{a ~ pi(s0)} mu(s0, a)``
    :param n_steps: gradient steps taken in this call
    :param val_td_error: final validation error against the mode's targets, ``sum ||delta||^2 / sum ||G||^2``
    :param train_seconds: wall-clock seconds of the call, precomputation included
    :param converged: True when stopped by the validation rule, False when the step budget ran out
    :param off_support_mass: mean probability ``pi`` puts on actions other than the data's next action, over
        the training transitions whose next action is known (0 for the expert's own policy)
    :param clipped_fraction: fraction of bootstrapped entries clamped to the feasible box at the last refresh
    :param history: ``(step, val_td_error)`` at every validation check
    :param support: in [0, 1], ``1 - E[gamma^tau]`` averaged over the start states, ``tau`` the first step at which
        ``pi`` leaves the data (takes an action the data did not take there, or runs past a time-limit cut): 1 when
        ``pi`` follows the data throughout, 0 when it leaves at once (see :mod:`sb3_batchirl.dsfn.intervals`)
    :param start_low: (n, d) per start state, a lower bound on ``E_{a ~ pi(s0)} mu(s0, a)`` whose mean over
        start states is at most ``mu^pi`` in expectation, for any network (what :meth:`interval` reads)
    :param start_high: (n, d) the same, upper
    :param feasible_low: (d,) lower corner of the feasible box of ``mu``
    :param feasible_high: (d,) upper corner
    :param interval_seconds: the part of ``train_seconds`` spent on the bounds and the support
    :param mu_network: (d,) the network's own estimate (equal to ``mu`` without a dynamics model)
    :param model_share: with a dynamics model, the discounted share of the walks' steps taken in the model (0 when
        ``pi`` follows the data throughout); None without one
    :param model_seconds: the part of ``train_seconds`` spent walking the model
    """

    mu: np.ndarray
    n_steps: int
    val_td_error: float
    train_seconds: float
    converged: bool
    off_support_mass: float
    clipped_fraction: float
    history: tuple[tuple[int, float], ...]
    support: float
    start_low: np.ndarray
    start_high: np.ndarray
    feasible_low: np.ndarray
    feasible_high: np.ndarray
    interval_seconds: float
    mu_network: np.ndarray | None = None
    model_share: float | None = None
    model_seconds: float = 0.0

    def interval(self, level: float = 0.9) -> tuple[np.ndarray, np.ndarray]:
        """``(low, high)``, each shaped like ``mu``: a confidence interval for ``mu^pi`` at nominal coverage ``level``
        per coordinate. Wide where ``pi`` leaves the data (nothing there is learned from data, whatever ``mu``
        says), as narrow as the start states' spread where it follows them.

        :param level: nominal coverage in (0, 1)
        """
        return mean_interval(self.start_low, self.start_high, level, (self.feasible_low, self.feasible_high))
