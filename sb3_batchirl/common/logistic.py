"""Weighted, L2-penalised logistic regression solved exactly by Newton's method (IRLS).

The contrast discriminator and the data's cues (:mod:`sb3_batchirl.irl.data_cues`) both fit one: a strictly convex
problem with a unique answer, deterministic and fast on a CPU for the few hundred or thousand columns they use.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

__all__ = ["LogisticFit", "fit_logistic"]


class LogisticFit(NamedTuple):
    """A fitted logistic regression, in the columns' own units."""

    weights: np.ndarray
    """(d,) weights of the columns (0 for a constant column)."""
    bias: float
    """The intercept, for the columns as given (not centred)."""
    accuracy: float
    """The weighted training accuracy (with weights summing to 1 per class at 1/2 each: the balanced accuracy)."""


def fit_logistic(
    x: np.ndarray, y: np.ndarray, sample_weight: np.ndarray, l2: float, newton_steps: int = 50
) -> LogisticFit:
    """Logistic regression of the labels ``y`` (1 or 0) on the columns of ``x`` under ``sample_weight``.

    The columns are standardised (weighted, both classes together) before the L2 penalty ``l2`` applies, so it weighs
    every column alike whatever its scale; constant columns get no weight. The bias is not penalised.

    :param x: (N, d) features
    :param y: (N,) labels, 1 or 0
    :param sample_weight: (N,) non-negative weights
    :param l2: the penalty on the standardised weights
    :param newton_steps: most Newton steps (it stops once a step moves no weight by 1e-10)
    :raises FloatingPointError: if the weights are not finite
    """
    centre = sample_weight @ x
    spread = np.sqrt(sample_weight @ (x - centre) ** 2)
    varies = spread > 1e-12 * max(float(spread.max()), 1e-300)
    x = np.where(varies, (x - centre) / np.where(varies, spread, 1.0), 0.0)
    x = np.concatenate([x, np.ones((len(x), 1))], axis=1)  # bias column
    penalty = np.full(x.shape[1], float(l2))
    penalty[-1] = 1e-10  # a tiny ridge keeps the Hessian invertible
    theta = np.zeros(x.shape[1])
    for _ in range(newton_steps):
        p = 1.0 / (1.0 + np.exp(-(x @ theta)))
        grad = x.T @ (sample_weight * (p - y)) + penalty * theta
        hess = (x * (sample_weight * p * (1.0 - p))[:, None]).T @ x + np.diag(penalty)
        step = np.linalg.solve(hess, grad)
        theta -= step
        if float(np.max(np.abs(step))) < 1e-10:
            break
    if not np.all(np.isfinite(theta)):
        raise FloatingPointError("the logistic regression's weights are NaN/inf")
    accuracy = float(sample_weight @ ((x @ theta > 0) == (y > 0.5)))
    w = np.where(varies, theta[:-1] / np.where(varies, spread, 1.0), 0.0)  # back to the columns' own units
    return LogisticFit(w, float(theta[-1] - w @ np.where(varies, centre, 0.0)), accuracy)
