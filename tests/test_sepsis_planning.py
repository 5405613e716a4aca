"""Exact planning on ICU-Sepsis: Bellman optimality, survival against the package's chain solve and the
published optimum, the joint/vaso controls, and the reward's exact worth."""

from __future__ import annotations

import importlib.util

import numpy as np
import pytest

from sb3_batchirl.envs import sepsis
from sb3_batchirl.envs.sepsis import N_PATIENT_STATES, SURVIVAL
from sb3_batchirl.envs.sepsis_planning import (
    CONTROLS,
    evaluate_reward,
    expected_next_state_reward,
    joint_action_demonstrations,
    optimal_policy,
    policy_from_actions,
    reward_observations,
    survival,
    uniform_policy,
)

pytestmark = pytest.mark.skipif(importlib.util.find_spec("icu_sepsis") is None, reason="icu-sepsis not installed")


@pytest.fixture(scope="module")
def model() -> sepsis.SepsisModel:
    return sepsis.load_sepsis_model()


def clinicians(model: sepsis.SepsisModel) -> np.ndarray:
    return model.expert_policy[:N_PATIENT_STATES]


@pytest.mark.slow
def test_survival_matches_the_chain_solve_and_the_published_figures(model) -> None:
    clin = survival(model, clinicians(model))
    assert clin["survival"] == pytest.approx(sepsis.survival_rate(model, model.clinician_vaso()), abs=1e-10)
    assert clin["survival"] == pytest.approx(0.78, abs=0.01) and 1 < clin["expected_steps"] < 100
    assert survival(model, uniform_policy(model, "joint"))["survival"] == pytest.approx(0.78, abs=0.01)
    uniform_vaso = np.full((716, 5, 5), 0.2)
    assert survival(model, uniform_policy(model, "vaso"))["survival"] == pytest.approx(
        sepsis.survival_rate(model, uniform_vaso), abs=1e-10
    )


@pytest.mark.slow
def test_planning_on_the_survival_reward_finds_the_published_optimum(model) -> None:
    # R(s, a) = P(survive next | s, a): the discounted return tends to the survival probability as gamma -> 1.
    reward = model.tx_mat[:N_PATIENT_STATES, :, SURVIVAL]
    joint, _ = optimal_policy(model, reward, gamma=0.9999, control="joint")
    vaso, _ = optimal_policy(model, reward, gamma=0.9999, control="vaso")
    best, best_vaso = survival(model, joint)["survival"], survival(model, vaso)["survival"]
    assert best == pytest.approx(0.88, abs=0.01)  # ICU-Sepsis paper: optimal 0.88
    assert survival(model, clinicians(model))["survival"] < best_vaso <= best + 1e-9  # fewer choices, less gain
    np.testing.assert_allclose(  # vaso control keeps the clinicians' fluids
        vaso.reshape(-1, 5, 5).sum(axis=2), model.clinician_fluid()[:N_PATIENT_STATES], atol=1e-12
    )


@pytest.mark.parametrize("control", ["joint", "vaso"])
def test_the_plan_satisfies_bellman_optimality(model, control: str) -> None:
    rng = np.random.default_rng(0)
    reward, gamma = rng.normal(size=(N_PATIENT_STATES, 25)), 0.9
    policy, values = optimal_policy(model, reward, gamma, control)
    q = reward + gamma * np.einsum("sat,t->sa", model.tx_mat[:N_PATIENT_STATES, :, :N_PATIENT_STATES], values)
    if control == "joint":
        np.testing.assert_allclose(values, q.max(axis=1), atol=1e-9)
    else:
        fluid = model.clinician_fluid()[:N_PATIENT_STATES]
        np.testing.assert_allclose(values, (fluid * q.reshape(-1, 5, 5).max(axis=2)).sum(axis=1), atol=1e-9)
    best = evaluate_reward(model, policy, reward, gamma)["return"]
    for other in (clinicians(model), uniform_policy(model, control)):
        assert evaluate_reward(model, other, reward, gamma)["return"] < best


@pytest.mark.slow
def test_evaluate_reward_closed_forms(model) -> None:
    clin = clinicians(model)
    assert evaluate_reward(model, clin, np.full((N_PATIENT_STATES, 25), -2.0), 0.9)["per_step"] == pytest.approx(-2.0)
    reward = np.random.default_rng(1).normal(size=(N_PATIENT_STATES, 25))
    at_start = model.d_0[:N_PATIENT_STATES] @ (clin * reward).sum(axis=1)
    assert evaluate_reward(model, clin, reward, 0.0)["return"] == pytest.approx(at_start)  # gamma 0: first step only
    # A constant cost makes the planner end episodes sooner than the clinicians do.
    fast, _ = optimal_policy(model, np.full((N_PATIENT_STATES, 25), -1.0), 0.99)
    assert survival(model, fast)["expected_steps"] < survival(model, clin)["expected_steps"]


def test_observations_and_joint_demonstrations(model) -> None:
    demos = sepsis.generate_sepsis_demonstrations(50, seed=0, drop_leaky=True, model=model)
    joint = joint_action_demonstrations(demos)
    flat, jflat = demos.flat(), joint.flat()
    assert joint.n_actions == 25 and jflat["observations"].shape[1] == flat["observations"].shape[1] - 1
    np.testing.assert_array_equal(jflat["actions"], 5 * np.rint(flat["observations"][:, -1]) + flat["actions"])
    ro = sepsis.sepsis_states(demos, model)
    obs = reward_observations(model, "joint", drop_leaky=True)
    np.testing.assert_array_equal(obs[ro.state_ids], jflat["observations"])
    obs5 = reward_observations(model, "vaso", drop_leaky=True)
    np.testing.assert_array_equal(obs5[5 * ro.state_ids + ro.fluid_bins], flat["observations"])
    with pytest.raises(ValueError, match="5-action buffer"):
        joint_action_demonstrations(joint)


def test_bad_inputs_raise(model) -> None:
    with pytest.raises(ValueError, match="control"):
        uniform_policy(model, "fluids")
    with pytest.raises(ValueError, match="finite"):
        optimal_policy(model, np.zeros((N_PATIENT_STATES, 5)), 0.9)
    with pytest.raises(ValueError, match="gamma"):
        optimal_policy(model, np.zeros((N_PATIENT_STATES, 25)), 1.0)
    with pytest.raises(ValueError, match="vaso bins"):
        policy_from_actions(model, np.zeros(N_PATIENT_STATES), "vaso")
    with pytest.raises(ValueError, match="probabilities"):
        survival(model, np.zeros((N_PATIENT_STATES, 25)))


@pytest.mark.parametrize("control", CONTROLS)
def test_a_next_state_reward_is_paid_in_expectation_over_the_known_next_states(model, control: str) -> None:
    rng = np.random.default_rng(0)
    constant = expected_next_state_reward(model, np.full((N_PATIENT_STATES, 25), -0.5), control)
    np.testing.assert_allclose(constant, -0.5, atol=1e-12)  # every step lands somewhere, each paying -0.5
    scored = rng.normal(size=(N_PATIENT_STATES, 25))
    table = expected_next_state_reward(model, scored, control)
    for s, a in ((0, 0), (17, 12), (400, 24)):  # one (s, a) at a time, from the definition
        v = a % 5
        paid = 0.0
        for t in range(N_PATIENT_STATES):
            p = model.tx_mat[s, a, t]
            if control == "joint":
                paid += p * scored[t, a]
            else:  # the next observation carries the clinicians' fluid at t; the vasopressor bin stays v
                paid += p * sum(model.clinician_fluid()[t, g] * scored[t, 5 * g + v] for g in range(5))
        paid += (1.0 - model.tx_mat[s, a, :N_PATIENT_STATES].sum()) * scored[s, a]  # the episode ends: s is paid
        assert table[s, a] == pytest.approx(paid, abs=1e-10), (s, a)
    with pytest.raises(ValueError, match="scored must be a finite"):
        expected_next_state_reward(model, scored[:10], control)
