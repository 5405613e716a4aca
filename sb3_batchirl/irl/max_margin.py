"""Max-margin and projection steps of apprenticeship learning (Abbeel & Ng, 2004).

Batch IRL in Lee et al. (IJCAI 2019) alternates between estimating the feature expectations ``mu_j`` of candidate
policies and picking reward weights ``w`` that separate the expert's ``mu_E`` from all of them. This module is the
weight-picking half, written against plain numpy arrays so it can be tested without torch.

The max-margin step solves ``min ||w||^2  s.t.  w . (mu_E - mu_j) >= 1`` for every earlier policy ``j`` (the paper
prints the constraint with the sign flipped; we follow Abbeel & Ng). After normalising ``w`` to unit length this is
the same as ``max t  s.t.  w . mu_E >= w . mu_j + t, ||w|| <= 1``. By duality the optimal direction is that of the
minimum-norm point ``x*`` of ``conv{mu_E - mu_j}`` and the optimal margin equals ``||x*||``; we use that fact both to
diagnose infeasibility and to cross-check the solver.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass

import numpy as np
import qpsolvers
from numpy.typing import ArrayLike

__all__ = [
    "MarginSolution",
    "MaxMarginError",
    "max_margin_weights",
    "min_norm_point",
    "mixture_weights",
    "projection_step",
    "weight_step",
]

# Relative tolerance (w.r.t. the largest difference vector) below which a vector counts as zero. OSQP with polishing
# reaches ~1e-15 on these small QPs, so 1e-8 separates true zeros from genuine (if small) margins with room to spare.
_REL_TOL = 1e-8
_STATUSES = ("optimal", "infeasible", "degenerate")


class MaxMarginError(ValueError):
    """Raised for inputs that cannot describe a max-margin problem (NaN/inf, mismatched dims, no policies)."""


@dataclass(frozen=True)
class MarginSolution:
    """Result of :func:`max_margin_weights`.

    :param w: unit-norm reward weights of shape ``(d,)`` (best available direction when infeasible, zeros when
        degenerate).
    :param margin: ``min_j w . (mu_E - mu_j)`` evaluated with the normalised ``w``.
    :param status: one of ``"optimal"``, ``"infeasible"``, ``"degenerate"``.
    :param message: human-readable explanation of the status.
    """

    w: np.ndarray
    margin: float
    status: str
    message: str

    def __post_init__(self) -> None:
        if self.status not in _STATUSES:
            raise ValueError(f"status must be one of {_STATUSES}, got {self.status!r}")


def _as_vector(x: ArrayLike, name: str) -> np.ndarray:
    """Convert ``x`` to a finite float vector of shape ``(d,)`` with ``d >= 1``.

    :param x: candidate vector.
    :param name: argument name used in error messages.
    :return: a float64 copy of ``x``.
    """
    try:
        arr = np.array(x, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise MaxMarginError(f"{name} must be a numeric vector; could not convert it to floats ({exc}).") from exc
    if arr.ndim != 1 or arr.size == 0:
        raise MaxMarginError(
            f"{name} must be a non-empty 1-D vector of shape (d,), got shape {arr.shape}; "
            "flatten it or pass a single feature-expectation vector."
        )
    if not np.all(np.isfinite(arr)):
        raise MaxMarginError(f"{name} contains NaN or inf; check the feature-expectation estimates that produced it.")
    return arr


def _as_matrix(x: ArrayLike, name: str, dim: int | None = None) -> np.ndarray:
    """Convert ``x`` (a ``(k, d)`` array or a list of ``(d,)`` vectors) to a finite float matrix with ``k >= 1``.

    :param x: candidate matrix or sequence of vectors.
    :param name: argument name used in error messages.
    :param dim: required number of columns ``d``, or ``None`` to accept any.
    :return: a float64 array of shape ``(k, d)``.
    """
    if isinstance(x, (list, tuple)) and len(x) == 0:
        raise MaxMarginError(f"{name} is empty; pass at least one feature-expectation vector.")
    try:
        arr = np.array(x, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise MaxMarginError(
            f"{name} must be a (k, d) array or a list of equal-length (d,) vectors; could not convert it ({exc})."
        ) from exc
    if arr.ndim == 1 and arr.size > 0 and dim is not None and arr.size == dim:
        # A single (d,) vector is an unambiguous one-policy input; accept it rather than making callers wrap it.
        arr = arr[None, :]
    if arr.ndim != 2 or arr.shape[0] == 0 or arr.shape[1] == 0:
        raise MaxMarginError(f"{name} must have shape (k, d) with k >= 1 and d >= 1, got shape {arr.shape}.")
    if dim is not None and arr.shape[1] != dim:
        raise MaxMarginError(
            f"{name} has feature dimension {arr.shape[1]} but mu_expert has {dim}; "
            "compute all feature expectations with the same feature map."
        )
    if not np.all(np.isfinite(arr)):
        raise MaxMarginError(f"{name} contains NaN or inf; check the feature-expectation estimates that produced it.")
    return arr


def _check_solver(solver: str) -> None:
    """Fail early with a useful message instead of letting qpsolvers raise deep inside a solve.

    :param solver: qpsolvers backend name.
    """
    if solver not in qpsolvers.available_solvers:
        raise MaxMarginError(
            f"QP solver {solver!r} is not installed; available: {qpsolvers.available_solvers}. "
            "Install it or pass one of those names."
        )


def _solve_qp(solver: str, **problem: np.ndarray) -> np.ndarray | None:
    """Call :func:`qpsolvers.solve_qp` with tight tolerances and return ``None`` on any failure.

    :param solver: qpsolvers backend name.
    :param problem: keyword arguments ``P, q, G, h, A, b, lb`` forwarded to qpsolvers.
    :return: the primal solution, or ``None`` if the solver failed or reported infeasibility.
    """
    options: dict[str, object] = {}
    if solver == "osqp":
        # Defaults (1e-3) are far too loose for margins; polishing then recovers the active set almost exactly.
        # 1e-10 stalls OSQP on degenerate hulls (a vertex at the origin), while 1e-9 plus polishing converges.
        options = {"eps_abs": 1e-9, "eps_rel": 1e-9, "polishing": True, "max_iter": 200_000, "raise_error": False}
    with warnings.catch_warnings():
        # Sparse-conversion notices and "solver exited with status ..." are expected; failure is reported via None.
        warnings.simplefilter("ignore")
        try:
            x = qpsolvers.solve_qp(solver=solver, **problem, **options)  # type: ignore[arg-type]
        except Exception:
            return None
    if x is None or not np.all(np.isfinite(x)):
        return None
    return np.asarray(x, dtype=np.float64)


def _project_simplex(v: np.ndarray) -> np.ndarray:
    """Euclidean projection of ``v`` onto the probability simplex (sort-based algorithm).

    :param v: vector of shape ``(k,)``.
    :return: the closest vector with non-negative entries summing to one.
    """
    u = np.sort(v)[::-1]
    cumulative = np.cumsum(u) - 1.0
    ranks = np.arange(1, v.size + 1)
    rho = np.nonzero(u - cumulative / ranks > 0)[0][-1]
    return np.maximum(v - cumulative[rho] / (rho + 1), 0.0)


def _min_norm_fallback(points: np.ndarray, iters: int = 20_000) -> np.ndarray:
    """Projected-gradient fallback for :func:`min_norm_point` when the QP backend fails.

    :param points: scaled points of shape ``(k, d)``.
    :param iters: number of gradient steps.
    :return: simplex weights of shape ``(k,)``.
    """
    gram = points @ points.T
    step = 1.0 / max(float(np.linalg.eigvalsh(gram)[-1]), 1e-12)
    lam = np.full(points.shape[0], 1.0 / points.shape[0])
    # Nesterov momentum (FISTA) because plain projected gradient is too slow when the origin is on the hull.
    look, t = lam.copy(), 1.0
    for _ in range(iters):
        new = _project_simplex(look - step * (gram @ look))
        t_next = 0.5 * (1.0 + np.sqrt(1.0 + 4.0 * t * t))
        look = new + ((t - 1.0) / t_next) * (new - lam)
        lam, t = new, t_next
    return lam


def min_norm_point(points: ArrayLike, solver: str = "osqp") -> tuple[np.ndarray, np.ndarray]:
    """Minimum-norm point of the convex hull of the rows of ``points``.

    Solves ``min_lambda ||lambda @ points||^2`` over the probability simplex.

    :param points: array of shape ``(k, d)`` or a list of ``k`` vectors of shape ``(d,)``.
    :param solver: qpsolvers backend name.
    :return: ``(x, lam)``: the point ``x`` of shape ``(d,)`` and convex weights ``lam`` of shape ``(k,)`` with
        ``x = lam @ points``. ``lam`` need not be unique when points are affinely dependent; ``x`` always is.
    """
    pts = _as_matrix(points, "points")
    _check_solver(solver)
    k = pts.shape[0]
    scale = float(np.max(np.linalg.norm(pts, axis=1)))
    if k == 1 or scale == 0.0:
        lam = np.zeros(k)
        lam[0] = 1.0
        return pts[0].copy(), lam
    # Scaling rows to unit max-norm keeps the QP well conditioned; lambda is invariant to the scale.
    scaled = pts / scale
    gram = 2.0 * scaled @ scaled.T
    solved = _solve_qp(solver, P=gram, q=np.zeros(k), A=np.ones((1, k)), b=np.ones(1), lb=np.zeros(k))
    lam = _min_norm_fallback(scaled) if solved is None else solved
    # Remove the solver's tiny bound violations so lam is an exact convex combination.
    lam = np.maximum(lam, 0.0)
    lam /= lam.sum()
    return lam @ pts, lam


def _margin(w: np.ndarray, diffs: np.ndarray) -> float:
    """Smallest projected gap ``min_j w . diffs_j``.

    :param w: weight vector of shape ``(d,)``.
    :param diffs: rows ``mu_E - mu_j`` of shape ``(k, d)``.
    :return: the margin.
    """
    return float(np.min(diffs @ w))


def _unit(v: np.ndarray) -> np.ndarray:
    """Return ``v / ||v||``, or zeros when ``v`` is the zero vector.

    :param v: vector to normalise.
    :return: a unit vector or zeros.
    """
    norm = float(np.linalg.norm(v))
    return v / norm if norm > 0.0 else np.zeros_like(v)


def max_margin_weights(
    mu_expert: ArrayLike, mu_policies: ArrayLike, solver: str = "osqp", contrast_gaps: ArrayLike | None = None
) -> MarginSolution:
    """Max-margin IRL step: unit reward weights that best separate the expert from earlier policies.

    :param mu_expert: expert feature expectations ``mu_E`` of shape ``(d,)``.
    :param mu_policies: feature expectations of earlier policies, shape ``(k, d)`` or a list of ``(d,)`` vectors.
    :param solver: qpsolvers backend name.
    :param contrast_gaps: further constraint rows ``mu_E - mu_c`` of contrast policies, shape ``(m, d)``
        (:func:`sb3_batchirl.irl.contrast.contrast_gaps`); they join the iterates' ``w . (mu_E - mu_j) >= 1``
        as ``w . (mu_E - mu_c) >= 1``, and the margin is the smallest over both.
    :return: a :class:`MarginSolution`; infeasible or degenerate problems are reported, never raised.
    """
    mu_e = _as_vector(mu_expert, "mu_expert")
    mus = _as_matrix(mu_policies, "mu_policies", dim=mu_e.size)
    _check_solver(solver)
    diffs = mu_e[None, :] - mus
    if contrast_gaps is not None:
        gaps = _as_matrix(contrast_gaps, "contrast_gaps", dim=mu_e.size)
        diffs = np.concatenate([diffs, gaps])
        mus = np.concatenate([mus, mu_e[None, :] - gaps])  # the contrast's mu, for the degeneracy test's scale
    scale = float(np.max(np.linalg.norm(diffs, axis=1)))
    # Relative test: feature expectations are averages of O(1) features, so differences at round-off level vanish.
    if scale <= _REL_TOL * max(float(np.max(np.abs(mu_e))), float(np.max(np.abs(mus)))):
        return MarginSolution(
            np.zeros(mu_e.size),
            0.0,
            "degenerate",
            "Every policy matches the expert's feature expectations; any w has margin 0. "
            "The expert is already matched, so apprenticeship learning can stop.",
        )

    x_star, _ = min_norm_point(diffs, solver=solver)
    if float(np.linalg.norm(x_star)) <= _REL_TOL * scale:
        w = _unit(x_star)
        # Any w has margin <= w . x* ~ 0 here; clamp so round-off cannot report a spurious positive margin.
        return MarginSolution(
            w,
            min(_margin(w, diffs), 0.0),
            "infeasible",
            "The expert's feature expectations lie in the convex hull of the policies' (up to "
            "tolerance), so no w separates them; a mixture of the policies already matches the "
            "expert (see mixture_weights).",
        )

    # The primal is solved on scaled diffs (unit max row norm) so ||w|| stays O(1/margin) rather than huge or tiny.
    scaled = diffs / scale
    k, d = scaled.shape
    w_primal = _solve_qp(solver, P=2.0 * np.eye(d), q=np.zeros(d), G=-scaled, h=-np.ones(k))
    if w_primal is None:
        # The dual min-norm point is already the exact answer, so a primal failure need not lose the solution.
        w = _unit(x_star)
        note = "primal QP failed (near-infeasible); direction taken from the dual min-norm point."
    else:
        # Both candidates should agree; keep whichever has the larger margin so solver noise can only help.
        w = max((_unit(w_primal), _unit(x_star)), key=lambda c: _margin(c, diffs))
        note = "primal QP solved."
    return MarginSolution(
        w,
        _margin(w, diffs),
        "optimal",
        f"Separating direction found; {note} Duality check ||x*|| = {np.linalg.norm(x_star):.6g}.",
    )


def mixture_weights(mu_expert: ArrayLike, mu_policies: ArrayLike, solver: str = "osqp") -> np.ndarray:
    """Abbeel-Ng mixture: simplex weights ``lam`` minimising ``||mu_E - sum_j lam_j mu_j||``.

    :param mu_expert: expert feature expectations of shape ``(d,)``.
    :param mu_policies: policy feature expectations, shape ``(k, d)`` or a list of ``(d,)`` vectors.
    :param solver: qpsolvers backend name.
    :return: weights of shape ``(k,)`` on the probability simplex (one minimiser if several exist).
    """
    mu_e = _as_vector(mu_expert, "mu_expert")
    mus = _as_matrix(mu_policies, "mu_policies", dim=mu_e.size)
    # Because sum(lam) = 1, mu_E - sum lam_j mu_j = sum lam_j (mu_E - mu_j): a min-norm point problem.
    _, lam = min_norm_point(mu_e[None, :] - mus, solver=solver)
    return lam


def projection_step(
    mu_expert: ArrayLike, mu_bar: ArrayLike | None, mu_latest: ArrayLike
) -> tuple[np.ndarray, np.ndarray]:
    """One step of Abbeel-Ng's projection method.

    ``mu_bar_new`` is the orthogonal projection of ``mu_E`` onto the line through ``mu_bar`` and ``mu_latest``
    (unclipped, as in the original algorithm); on the first iteration (``mu_bar is None``) it is ``mu_latest``.

    :param mu_expert: expert feature expectations of shape ``(d,)``.
    :param mu_bar: previous projected point of shape ``(d,)``, or ``None`` on the first iteration.
    :param mu_latest: feature expectations of the newest policy, shape ``(d,)``.
    :return: ``(w, mu_bar_new)`` with unnormalised weights ``w = mu_E - mu_bar_new``.
    """
    mu_e = _as_vector(mu_expert, "mu_expert")
    latest = _as_vector(mu_latest, "mu_latest")
    if latest.size != mu_e.size:
        raise MaxMarginError(
            f"mu_latest has dimension {latest.size} but mu_expert has {mu_e.size}; "
            "compute all feature expectations with the same feature map."
        )
    if mu_bar is None:
        new_bar = latest.copy()
    else:
        bar = _as_vector(mu_bar, "mu_bar")
        if bar.size != mu_e.size:
            raise MaxMarginError(
                f"mu_bar has dimension {bar.size} but mu_expert has {mu_e.size}; "
                "pass the mu_bar returned by the previous projection_step."
            )
        step = latest - bar
        denom = float(step @ step)
        # A new policy identical to mu_bar defines no line to project onto, so mu_bar stays where it is.
        coef = 0.0 if denom <= np.finfo(np.float64).tiny else float(step @ (mu_e - bar)) / denom
        new_bar = bar + coef * step
    return mu_e - new_bar, new_bar


def weight_step(
    method: str,
    mu_expert: np.ndarray,
    mus: np.ndarray,
    contrast_gaps: np.ndarray | None = None,
    discriminator_w: np.ndarray | None = None,
    own_basis: bool = False,
) -> MarginSolution:
    """BatchIRL's weight step: unit ``w`` from ``mu_E`` and the ``(k, d)`` feature expectations ``mus`` so far.

    :param method: ``"max_margin"`` (the QP, with ``contrast_gaps`` as extra rows), ``"discriminator"`` (the fixed
        ``discriminator_w``, expert against contrast) or ``"projection"`` (Abbeel & Ng's projection, replayed over
        ``mus``)
    :param own_basis: the discriminator's ``w`` lives in a basis of its own, where ``mus`` have no coordinates: no
        margin is reported (NaN)
    :raises FloatingPointError: the weights or the margin are NaN/inf
    """
    if method == "max_margin":
        solution = max_margin_weights(mu_expert, mus, contrast_gaps=contrast_gaps)
    elif method == "discriminator":
        assert discriminator_w is not None  # fitted before the first iteration
        margin = float("nan") if own_basis else float(np.min((mu_expert - mus) @ discriminator_w))
        message = "discriminator" + ("" if own_basis else "; margin over the iterates")
        solution = MarginSolution(w=discriminator_w, margin=margin, status="optimal", message=message)
    else:
        mu_bar = None
        for mu in mus:
            w, mu_bar = projection_step(mu_expert, mu_bar, mu)
        norm = float(np.linalg.norm(w))
        status = "optimal" if norm > 1e-12 else "degenerate"
        solution = MarginSolution(w=w / norm if norm > 1e-12 else w, margin=norm, status=status, message="projection")
    no_margin = method == "discriminator" and own_basis
    if not (np.all(np.isfinite(solution.w)) and (no_margin or np.isfinite(solution.margin))):
        raise FloatingPointError(f"the {method} weights or margin are NaN/inf ({solution.margin})")
    return solution
