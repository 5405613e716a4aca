"""Tests for the numpy-only max-margin / projection IRL steps in :mod:`sb3_batchirl.irl.max_margin`."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from sb3_batchirl.irl import max_margin as mm
from sb3_batchirl.irl.max_margin import (
    MarginSolution,
    MaxMarginError,
    max_margin_weights,
    min_norm_point,
    mixture_weights,
    projection_step,
)

SQRT2 = np.sqrt(2.0)
SQRT5 = np.sqrt(5.0)


def brute_force_margin_2d(mu_e: np.ndarray, mus: np.ndarray) -> tuple[float, np.ndarray]:
    """Best margin over unit vectors in 2-D by a coarse angle grid refined around its best point.

    :param mu_e: expert vector of shape ``(2,)``.
    :param mus: policy vectors of shape ``(k, 2)``.
    :return: ``(best margin, best unit direction)``.
    """
    diffs = mu_e[None, :] - mus

    def best_on(thetas: np.ndarray) -> tuple[float, float]:
        dirs = np.stack([np.cos(thetas), np.sin(thetas)], axis=1)
        margins = (dirs @ diffs.T).min(axis=1)
        i = int(np.argmax(margins))
        return float(margins[i]), float(thetas[i])

    step = 2 * np.pi / 7200
    _, theta = best_on(np.arange(7200) * step)
    best, theta = best_on(np.linspace(theta - 2 * step, theta + 2 * step, 40001))
    return best, np.array([np.cos(theta), np.sin(theta)])


# ----------------------------------------------------------------------------- max_margin_weights: exact answers


@pytest.mark.parametrize(
    ("mu_e", "mus", "w_expected", "margin_expected"),
    [
        ([1.0, 0.0], [[0.0, 0.0]], [1.0, 0.0], 1.0),
        ([1.0, 1.0], [[0.0, 1.0], [1.0, 0.0]], [1 / SQRT2, 1 / SQRT2], 1 / SQRT2),
        # Diffs (2,0) and (0,1): min-norm point of the segment is (0.4, 0.8), both constraints active.
        ([2.0, 1.0], [[0.0, 1.0], [2.0, 0.0]], [1 / SQRT5, 2 / SQRT5], 2 / SQRT5),
        # Diffs (1,0) and (3,3): only the first constraint is active.
        ([0.0, 0.0], [[-1.0, 0.0], [-3.0, -3.0]], [1.0, 0.0], 1.0),
        # Single policy: w is the normalised difference, margin its length.
        ([3.0, 4.0, 0.0], [[0.0, 0.0, 0.0]], [0.6, 0.8, 0.0], 5.0),
    ],
)
def test_known_answers(mu_e: list, mus: list, w_expected: list, margin_expected: float) -> None:
    sol = max_margin_weights(np.array(mu_e), np.array(mus))
    assert sol.status == "optimal"
    np.testing.assert_allclose(sol.w, w_expected, atol=1e-7)
    assert sol.margin == pytest.approx(margin_expected, abs=1e-7)
    assert np.linalg.norm(sol.w) == pytest.approx(1.0, abs=1e-12)


def test_list_of_vectors_and_single_vector_inputs() -> None:
    as_array = max_margin_weights([1.0, 1.0], np.array([[0.0, 1.0], [1.0, 0.0]]))
    as_list = max_margin_weights(np.array([1.0, 1.0]), [np.array([0.0, 1.0]), np.array([1.0, 0.0])])
    np.testing.assert_allclose(as_array.w, as_list.w, atol=1e-12)
    single = max_margin_weights([1.0, 0.0], np.array([0.0, 0.0]))
    np.testing.assert_allclose(single.w, [1.0, 0.0], atol=1e-9)


@pytest.mark.parametrize("scale", [1e-6, 1.0, 1e6])
def test_scale_invariance(scale: float) -> None:
    sol = max_margin_weights(scale * np.array([2.0, 1.0]), scale * np.array([[0.0, 1.0], [2.0, 0.0]]))
    assert sol.status == "optimal"
    np.testing.assert_allclose(sol.w, [1 / SQRT5, 2 / SQRT5], atol=1e-7)
    assert sol.margin == pytest.approx(scale * 2 / SQRT5, rel=1e-7)


# ----------------------------------------------------------------------------- infeasible / degenerate


@pytest.mark.parametrize(
    ("mu_e", "mus"),
    [
        ([0.0, 0.0], [[1.0, 0.0], [-1.0, 0.0]]),  # expert on the segment between two policies
        ([0.0, 0.0], [[1.0, 0.0], [-1.0, 1.0], [-1.0, -1.0]]),  # expert strictly inside a triangle
        ([1.0, 0.0], [[1.0, 0.0], [0.0, 0.0]]),  # one policy equals the expert, another does not
    ],
)
def test_infeasible_is_reported_not_raised(mu_e: list, mus: list) -> None:
    sol = max_margin_weights(np.array(mu_e), np.array(mus))
    assert sol.status == "infeasible"
    assert sol.margin <= 0.0
    assert sol.w.shape == (2,)
    assert np.all(np.isfinite(sol.w))
    assert "convex hull" in sol.message


def test_degenerate_all_policies_equal_expert() -> None:
    sol = max_margin_weights([2.0, 3.0], [[2.0, 3.0], [2.0, 3.0]])
    assert sol.status == "degenerate"
    assert sol.margin == 0.0
    np.testing.assert_array_equal(sol.w, [0.0, 0.0])
    zeros = max_margin_weights([0.0, 0.0], [[0.0, 0.0]])
    assert zeros.status == "degenerate"


def test_primal_failure_falls_back_to_dual(monkeypatch: pytest.MonkeyPatch) -> None:
    real = mm._solve_qp

    def fail_primal(solver: str, **problem: np.ndarray) -> np.ndarray | None:
        return None if "G" in problem else real(solver, **problem)

    monkeypatch.setattr(mm, "_solve_qp", fail_primal)
    sol = max_margin_weights([2.0, 1.0], [[0.0, 1.0], [2.0, 0.0]])
    assert sol.status == "optimal"
    np.testing.assert_allclose(sol.w, [1 / SQRT5, 2 / SQRT5], atol=1e-7)


# ----------------------------------------------------------------------------- random problems


@pytest.mark.parametrize("seed", range(12))
def test_random_2d_matches_brute_force(seed: int) -> None:
    rng = np.random.default_rng(seed)
    k = int(rng.integers(1, 6))
    # Some seeds shift the expert away from the policies (feasible), others leave it among them (often infeasible).
    mu_e = rng.normal(size=2) + (3.0 if seed % 2 == 0 else 0.0)
    mus = rng.normal(size=(k, 2))
    sol = max_margin_weights(mu_e, mus)
    best, best_dir = brute_force_margin_2d(mu_e, mus)
    if best > 1e-6:
        assert sol.status == "optimal"
        assert sol.margin == pytest.approx(best, abs=1e-6)
        np.testing.assert_allclose(sol.w, best_dir, atol=1e-4)
    else:
        assert sol.status == "infeasible"
        assert sol.margin <= 0.0


@pytest.mark.parametrize("seed", range(10))
def test_random_high_dim_optimality(seed: int) -> None:
    rng = np.random.default_rng(100 + seed)
    d, k = int(rng.integers(3, 12)), int(rng.integers(2, 30))
    mu_e = rng.normal(size=d) + 2.0
    mus = rng.normal(size=(k, d))
    sol = max_margin_weights(mu_e, mus)
    assert sol.status == "optimal"
    diffs = mu_e[None, :] - mus
    assert np.all(diffs @ sol.w >= sol.margin - 1e-6)
    # Duality: the optimal margin equals the norm of the min-norm point of conv{mu_E - mu_j}.
    x_star, _ = min_norm_point(diffs)
    assert sol.margin == pytest.approx(np.linalg.norm(x_star), abs=1e-7)
    # No other unit direction, random or a small perturbation of w, does better.
    dirs = rng.normal(size=(5000, d))
    dirs = np.vstack([dirs, sol.w + 1e-3 * rng.normal(size=(500, d))])
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    assert (dirs @ diffs.T).min(axis=1).max() <= sol.margin + 1e-9


# ----------------------------------------------------------------------------- min_norm_point / mixture_weights


def test_min_norm_point_known_cases() -> None:
    x, lam = min_norm_point([[1.0, 0.0], [-1.0, 1.0], [-1.0, -1.0]])
    np.testing.assert_allclose(x, [0.0, 0.0], atol=1e-9)
    np.testing.assert_allclose(lam, [0.5, 0.25, 0.25], atol=1e-7)
    x, lam = min_norm_point(np.array([[2.0, 0.0], [0.0, 1.0]]))
    np.testing.assert_allclose(x, [0.4, 0.8], atol=1e-9)
    np.testing.assert_allclose(lam, [0.2, 0.8], atol=1e-8)
    x, lam = min_norm_point([[3.0, 4.0]])
    np.testing.assert_array_equal(x, [3.0, 4.0])
    np.testing.assert_array_equal(lam, [1.0])


def test_min_norm_point_fallback_when_solver_fails(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(mm, "_solve_qp", lambda solver, **problem: None)
    x, lam = min_norm_point(np.array([[2.0, 0.0], [0.0, 1.0], [3.0, 3.0]]))
    np.testing.assert_allclose(x, [0.4, 0.8], atol=1e-8)
    assert lam.min() >= 0.0 and lam.sum() == pytest.approx(1.0)


@pytest.mark.parametrize(
    ("mu_e", "mus", "lam_expected"),
    [
        ([0.5, 0.5], [[1.0, 0.0], [0.0, 1.0]], [0.5, 0.5]),
        ([0.25, 0.0], [[0.0, 0.0], [1.0, 0.0], [0.0, 5.0]], [0.75, 0.25, 0.0]),
        ([2.0, 0.0], [[0.0, 0.0], [1.0, 0.0]], [0.0, 1.0]),  # expert outside the hull: nearest vertex
    ],
)
def test_mixture_weights_known_cases(mu_e: list, mus: list, lam_expected: list) -> None:
    lam = mixture_weights(np.array(mu_e), np.array(mus))
    np.testing.assert_allclose(lam, lam_expected, atol=1e-7)
    assert lam.min() >= 0.0 and lam.sum() == pytest.approx(1.0, abs=1e-12)


# ----------------------------------------------------------------------------- projection_step


def test_projection_step_sequence() -> None:
    mu_e = np.array([1.0, 1.0])
    w, bar = projection_step(mu_e, None, np.array([0.0, 0.0]))
    np.testing.assert_allclose(bar, [0.0, 0.0])
    np.testing.assert_allclose(w, [1.0, 1.0])
    # Projecting (1,1) onto the x-axis through (0,0) and (2,0) lands at (1,0).
    w, bar = projection_step(mu_e, bar, np.array([2.0, 0.0]))
    np.testing.assert_allclose(bar, [1.0, 0.0])
    np.testing.assert_allclose(w, [0.0, 1.0])
    # Projecting onto the line through (1,0) and (1,3) reaches the expert exactly.
    w, bar = projection_step(mu_e, bar, np.array([1.0, 3.0]))
    np.testing.assert_allclose(bar, [1.0, 1.0])
    np.testing.assert_allclose(w, [0.0, 0.0], atol=1e-15)


def test_projection_step_zero_step_keeps_mu_bar() -> None:
    w, bar = projection_step([1.0, 1.0], [0.5, 0.0], [0.5, 0.0])
    np.testing.assert_array_equal(bar, [0.5, 0.0])
    np.testing.assert_array_equal(w, [0.5, 1.0])
    assert np.all(np.isfinite(w))


# ----------------------------------------------------------------------------- input validation


@pytest.mark.parametrize(
    ("mu_e", "mus", "match"),
    [
        ([np.nan, 0.0], [[0.0, 0.0]], "NaN or inf"),
        ([1.0, 0.0], [[np.inf, 0.0]], "NaN or inf"),
        ([1.0, 0.0], [[0.0, 0.0, 0.0]], "dimension 3 but mu_expert has 2"),
        ([1.0, 0.0], [], "empty"),
        ([1.0, 0.0], np.zeros((0, 2)), "k >= 1"),
        ([1.0, 0.0], [[0.0, 0.0], [0.0]], "could not convert"),
        ([[1.0, 0.0]], [[0.0, 0.0]], "1-D vector"),
        ([], [[0.0]], "1-D vector"),
    ],
)
def test_bad_input_raises(mu_e: object, mus: object, match: str) -> None:
    with pytest.raises(MaxMarginError, match=match):
        max_margin_weights(mu_e, mus)
    with pytest.raises(MaxMarginError):
        mixture_weights(mu_e, mus)


def test_bad_input_other_functions() -> None:
    assert issubclass(MaxMarginError, ValueError)
    with pytest.raises(MaxMarginError, match="empty"):
        min_norm_point([])
    with pytest.raises(MaxMarginError, match="NaN or inf"):
        min_norm_point([[np.nan, 1.0]])
    with pytest.raises(MaxMarginError, match="mu_latest has dimension 3"):
        projection_step([1.0, 0.0], None, [0.0, 0.0, 0.0])
    with pytest.raises(MaxMarginError, match="mu_bar has dimension 1"):
        projection_step([1.0, 0.0], [0.0], [0.0, 0.0])
    with pytest.raises(MaxMarginError, match="NaN or inf"):
        projection_step([1.0, 0.0], [np.inf, 0.0], [0.0, 0.0])
    with pytest.raises(MaxMarginError, match="not installed"):
        max_margin_weights([1.0, 0.0], [[0.0, 0.0]], solver="no-such-solver")


def test_margin_solution_is_frozen_and_validated() -> None:
    sol = max_margin_weights([1.0, 0.0], [[0.0, 0.0]])
    assert isinstance(sol, MarginSolution)
    with pytest.raises(dataclasses.FrozenInstanceError):
        sol.margin = 2.0  # type: ignore[misc]
    with pytest.raises(ValueError, match="status"):
        MarginSolution(np.zeros(2), 0.0, "bogus", "")


def test_weight_step_dispatches_each_method_with_known_answers() -> None:
    mu_e, mus = np.array([1.0, 0.0]), np.array([[0.0, 0.0], [0.0, 1.0]])
    qp = mm.weight_step("max_margin", mu_e, mus)
    np.testing.assert_allclose(qp.w, max_margin_weights(mu_e, mus).w)
    w_disc = np.array([0.6, 0.8])
    disc = mm.weight_step("discriminator", mu_e, mus, discriminator_w=w_disc)
    assert disc.margin == pytest.approx(min(0.6, 0.6 - 0.8))  # the smallest w . (mu_E - mu_j)
    assert np.isnan(mm.weight_step("discriminator", mu_e, mus, discriminator_w=w_disc, own_basis=True).margin)
    # Projection from mu_0 = (0, 0): w = mu_E - mu_0, unit length (Abbeel & Ng's first step)
    first = mm.weight_step("projection", mu_e, mus[:1])
    np.testing.assert_allclose(first.w, [1.0, 0.0])
    assert first.margin == pytest.approx(1.0)


def test_weight_step_refuses_nan_weights() -> None:
    with pytest.raises(FloatingPointError, match="discriminator weights"):
        mm.weight_step("discriminator", np.ones(2), np.zeros((1, 2)), discriminator_w=np.array([np.nan, 1.0]))
