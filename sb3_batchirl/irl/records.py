"""What one iteration of batch max-margin IRL produced, as a small JSON-able record."""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np


@dataclass(frozen=True)
class IRLIteration:
    """One row of ``BatchIRL.history``.

    Iteration 0 is the TRIL warm start ``pi_0`` (no reward yet); iteration ``i >= 1`` is the policy
    solved for the reward weights ``w_{i-1}`` that the QP found from ``mu^{pi_0..pi_{i-1}}``.
    """

    iteration: int
    """0 for TRIL, then 1, 2, ..."""
    policy: str
    """``"TRIL"`` or ``"OfflineDDQN"``."""
    mu: list[float]
    """``mu^{pi_i}`` estimated off-policy (DSFN or LSTD-mu)."""
    distance: float
    """``||mu_E - mu^{pi_i}||_2``."""
    val_accuracy: float
    """Share of validation transitions where ``pi_i``'s greedy action is the expert's."""
    weights: list[float] | None = None
    """``w_{i-1}``, the reward weights ``pi_i`` was solved for (None for TRIL)."""
    margin: float | None = None
    """The QP's margin ``min_j w . (mu_E - mu_j)`` with unit-norm ``w``."""
    qp_status: str | None = None
    """``"optimal"``, ``"infeasible"`` or ``"degenerate"`` (see ``max_margin_weights``)."""
    estimator_steps: int = 0
    """Gradient steps the feature-expectation estimator took for this policy."""
    solver_steps: int = 0
    """Gradient steps of the MDP solver (0 for TRIL)."""
    seconds: float = 0.0
    """Wall-clock time of the iteration."""
    extra: dict[str, Any] = field(default_factory=dict)
    """Diagnostics of the estimator (validation TD error, off-support mass, ...)."""

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON-able dict."""
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> IRLIteration:
        """Inverse of :meth:`to_dict`."""
        return cls(**data)


def distance(mu_expert: np.ndarray, mu: np.ndarray) -> float:
    """``||mu_E - mu||_2`` as a float."""
    return float(np.linalg.norm(np.asarray(mu_expert, dtype=np.float64) - np.asarray(mu, dtype=np.float64)))
