"""Baselines: LSTD-mu against closed-form tabular solutions, SCIRL's classifier, the hand-made feature maps."""

from __future__ import annotations

import numpy as np
import pytest
import torch as th
from gymnasium import spaces
from torch import nn

from sb3_batchirl.baselines import SCIRL, DataPolicy, LSTDMu, LSTDMuError, structured_hinge_descent
from sb3_batchirl.data import DemonstrationBuffer, Trajectory
from sb3_batchirl.features import (
    GaussianKernelStateFeatures,
    ProductStateActionFeatures,
    RandomFourierStateFeatures,
    handmade_feature_map,
)
from sb3_batchirl.irl.feature_expectations import expert_feature_expectations

GAMMA = 0.9
NEXT = np.array([[1, 2], [0, 2], [2, 0]])  # deterministic s' = NEXT[s, a] of a 3-state, 2-action MDP
PI = np.array([[0.3, 0.7], [1.0, 0.0], [0.5, 0.5]])  # a stochastic policy to evaluate


def _onehot_sa(n_states: int, n_actions: int = 2) -> ProductStateActionFeatures:
    """One-hot (s, a) features: entry a * n_states + s, from an identity state module."""
    return ProductStateActionFeatures(nn.Identity(), n_states, n_actions, state_norm_bound=1.0)


def _tabular_buffer(terminal: tuple = (), skip: tuple = (), repeat: int = 1) -> DemonstrationBuffer:
    """Every (s, a) once (times ``repeat``): the empirical model is exactly NEXT. (1, 1) -> 2 -> (2, 0) is one
    two-step trajectory, the other pairs one-step trajectories; ``terminal`` pairs end theirs terminally."""
    pieces = [[(1, 1), (2, 0)]] + [[p] for p in [(0, 0), (0, 1), (1, 0), (2, 1)] if p not in skip]
    trajs = [
        Trajectory(
            obs=np.array([s for s, _ in piece] + [NEXT[piece[-1]]]),
            acts=np.array([a for _, a in piece]),
            terminal=piece[-1] in terminal,
        )
        for _ in range(repeat)
        for piece in pieces
    ]
    return DemonstrationBuffer.from_trajectories(trajs, spaces.Discrete(3), spaces.Discrete(2))


def _closed_form(terminal: tuple = ()) -> np.ndarray:
    """``(I - gamma P^pi)^{-1} Phi`` with Phi = I, indexed like the one-hot features (a * 3 + s)."""
    p = np.zeros((6, 6))
    for s in range(3):
        for a in range(2):
            if (s, a) not in terminal:
                for a2 in range(2):
                    p[a * 3 + s, a2 * 3 + NEXT[s, a]] = PI[NEXT[s, a], a2]
    return np.linalg.inv(np.eye(6) - GAMMA * p)


def _pi(obs: np.ndarray) -> np.ndarray:
    return PI[np.asarray(obs, dtype=np.int64).reshape(-1)]


@pytest.mark.parametrize("terminal", [(), ((2, 0),)])
def test_lstd_mu_equals_closed_form_tabular(terminal: tuple) -> None:
    exact = _closed_form(terminal)
    for repeat in (1, 2):  # equal counts per (s, a) leave the empirical model, hence the solution, unchanged
        est = LSTDMu(_tabular_buffer(terminal, repeat=repeat), _onehot_sa(3), GAMMA, reg=0.0)
        res = est.evaluate(_pi)
        np.testing.assert_allclose(res.xi, exact, atol=1e-10)
        starts = est.buffer.flat()["observations"][est.buffer.traj_starts]
        expected = np.mean([PI[s] @ exact[[s, 3 + s]] for s in starts], axis=0)
        np.testing.assert_allclose(res.mu, expected, atol=1e-10)
    np.testing.assert_allclose(est.mu_sa(np.array([2, 0]), np.array([0, 1])), exact[[2, 3]], atol=1e-10)
    np.testing.assert_allclose(est.mu_all(np.array([1]))[0], exact[[1, 4]], atol=1e-10)


def test_terminal_cuts_but_time_limit_bootstraps() -> None:
    cut = LSTDMu(_tabular_buffer(terminal=((2, 0),)), _onehot_sa(3), GAMMA, reg=0.0).evaluate(_pi).xi
    boot = LSTDMu(_tabular_buffer(), _onehot_sa(3), GAMMA, reg=0.0).evaluate(_pi).xi
    np.testing.assert_allclose(cut[2], np.eye(6)[2], atol=1e-12)  # terminal s': mu(s, a) = phi(s, a)
    # Truncated: mu(2, 0) = phi(2, 0) + gamma E_pi mu(2, .) since NEXT[2, 0] = 2.
    np.testing.assert_allclose(boot[2], np.eye(6)[2] + GAMMA * (PI[2] @ boot[[2, 5]]), atol=1e-10)


def test_singular_system_names_reg() -> None:
    est = LSTDMu(_tabular_buffer(skip=((0, 1),)), _onehot_sa(3), GAMMA, reg=0.0)
    with pytest.raises(LSTDMuError, match="raise reg") as info:
        est.evaluate(_pi)
    assert isinstance(info.value, ValueError) and isinstance(info.value, np.linalg.LinAlgError)
    with pytest.raises(RuntimeError, match="evaluate"):
        est.mu_sa(np.array([0]), np.array([0]))
    assert LSTDMu(est.buffer, _onehot_sa(3), GAMMA, reg=1e-6).evaluate(_pi).condition_number > 1e5
    with pytest.raises(ValueError, match='"data"'):
        est.evaluate("expert")


def _chain_buffer(with_cut: bool = True) -> DemonstrationBuffer:
    """A 5-state chain, the expert always goes right (action 1); state 4 is terminal. Optionally a cut piece."""
    trajs = [
        Trajectory(obs=np.arange(5), acts=np.ones(4, dtype=np.int64), terminal=True),
        Trajectory(obs=np.arange(2, 5), acts=np.ones(2, dtype=np.int64), terminal=True),
    ]
    if with_cut:
        trajs.append(Trajectory(obs=np.array([2, 3]), acts=np.array([1]), terminal=False))  # time-limit cut at 3
    return DemonstrationBuffer.from_trajectories(trajs, spaces.Discrete(5), spaces.Discrete(2))


def test_lstd_mu_on_the_data_policy_matches_monte_carlo() -> None:
    fm = _onehot_sa(5)
    buffer = _chain_buffer(with_cut=False)
    est = LSTDMu(buffer, fm, GAMMA, reg=1e-9, max_condition=1e12)
    res = est.evaluate("data")
    assert res.off_support_mass == 0.0
    np.testing.assert_allclose(res.mu, expert_feature_expectations(buffer, fm, GAMMA), atol=1e-6)
    # After the cut at s' = 3 the expert's action (right) is read off the data, so the sum goes on past it.
    cut = LSTDMu(_chain_buffer(), fm, GAMMA, reg=1e-9, max_condition=1e12)
    cut.evaluate("data")
    np.testing.assert_allclose(
        cut.mu_sa(np.array([2]), np.array([1]))[0], est.mu_sa(np.array([2]), np.array([1]))[0], atol=1e-6
    )
    probs = DataPolicy(buffer).action_probabilities(np.array([0, 3]))
    np.testing.assert_array_equal(probs, [[0.0, 1.0], [0.0, 1.0]])


def test_structured_classifier_separates_separable_data() -> None:
    rng = np.random.default_rng(0)
    table = rng.normal(size=(60, 3, 4))
    theta_star = rng.normal(size=4)
    acts = (table @ theta_star).argmax(axis=1)
    table[np.arange(60), acts] += theta_star / (theta_star @ theta_star)  # margin >= 1 for theta_star
    theta, history = structured_hinge_descent(table, acts, learning_rate=0.5, n_iterations=3000)
    assert np.mean((table @ theta).argmax(axis=1) == acts) == 1.0
    assert min(history) < 0.05 * history[0]


@pytest.mark.parametrize("estimator", ["lstd", "mc"])
@pytest.mark.parametrize("other", ["heuristic", "estimate"])
def test_scirl_learns_the_chain_expert(estimator: str, other: str) -> None:
    buffer = _chain_buffer(with_cut=estimator == "lstd")  # MC sums of a cut piece are truncated: keep it out
    scirl = SCIRL(buffer, _onehot_sa(5), gamma=GAMMA, mu_estimator=estimator, other_actions=other, reg=1e-6)
    assert scirl.learn() is scirl
    assert scirl.training_accuracy == 1.0
    np.testing.assert_array_equal(scirl.classifier_predict(np.arange(4)), np.ones(4))
    rewards = scirl.reward(np.arange(5), np.zeros(5, dtype=np.int64))
    assert rewards.shape == (5,) and rewards.dtype == np.float32
    np.testing.assert_allclose(rewards, scirl.reward(np.arange(5), np.ones(5, dtype=np.int64)))  # state-only
    assert np.linalg.norm(scirl.reward.weights) == pytest.approx(1.0)


def test_scirl_estimators_agree_on_terminating_data() -> None:
    buffer = _chain_buffer(with_cut=False)
    mus = [
        SCIRL(buffer, _onehot_sa(5), gamma=GAMMA, mu_estimator=e, reg=1e-9).learn().mu_all(np.arange(4))
        for e in ("lstd", "mc")
    ]
    np.testing.assert_allclose(mus[0][:, 1], mus[1][:, 1], atol=1e-6)


def _box_buffer(obs_dim: int, seed: int = 0) -> DemonstrationBuffer:
    rng = np.random.default_rng(seed)
    trajs = [
        Trajectory(
            obs=rng.normal(size=(6, obs_dim)).astype(np.float32) * 2, acts=rng.integers(0, 2, 5), terminal=k == 0
        )
        for k in range(3)
    ]
    space = spaces.Box(-np.inf, np.inf, shape=(obs_dim,), dtype=np.float32)
    return DemonstrationBuffer.from_trajectories(trajs, space, spaces.Discrete(2))


def _check_map(fm: ProductStateActionFeatures, obs: th.Tensor) -> None:
    acts = th.randint(0, fm.n_actions, (len(obs),))
    feats, all_a = fm(obs, acts), fm.all_actions(obs)
    assert feats.shape == (len(obs), fm.dim) and all_a.shape == (len(obs), fm.n_actions, fm.dim)
    assert th.all(all_a.norm(dim=2) <= 1.0 + 1e-6)
    th.testing.assert_close(all_a[th.arange(len(obs)), acts], feats)
    probs = th.softmax(th.randn(len(obs), fm.n_actions), dim=1)
    th.testing.assert_close(fm.expected(obs, probs), (probs[:, :, None] * all_a).sum(dim=1), atol=1e-6, rtol=1e-5)


def test_random_fourier_product_map() -> None:
    buffer = _box_buffer(4)
    fm = handmade_feature_map("CartPole-v1", buffer, seed=0)
    assert isinstance(fm.state_features, RandomFourierStateFeatures) and fm.dim == 200
    obs = th.randn(32, 4) * 5
    _check_map(fm, obs)
    th.testing.assert_close(handmade_feature_map("CartPole-v1", buffer, seed=0).state(obs), fm.state(obs))
    assert not th.allclose(handmade_feature_map("CartPole-v1", buffer, seed=1).state(obs), fm.state(obs))
    assert handmade_feature_map(spaces.Box(-1, 1, (6,)), _box_buffer(6)).dim == 200  # Acrobot-like: RFF


def test_gaussian_kernel_product_map() -> None:
    fm = handmade_feature_map("MountainCar-v0", n_actions=3)
    state = fm.state_features
    assert isinstance(state, GaussianKernelStateFeatures) and state.n_features == 25 and fm.dim == 75
    low, high = th.tensor([-1.2, -0.07]), th.tensor([0.6, 0.07])
    box = low + (high - low) * th.rand(64, 2)
    _check_map(fm, th.cat([box, state.centres]))
    np.testing.assert_allclose(th.diagonal(state(state.centres)).numpy(), 1.0, rtol=1e-6)  # k(c_k, c_k) = 1
    assert fm.all_actions(state.centres).norm(dim=2).max() > 0.95  # the norm bound is nearly tight


def test_random_fourier_features_approximate_the_kernel() -> None:
    rff = RandomFourierStateFeatures(th.zeros(3), th.ones(3), gammas=(0.5,), n_per_gamma=4000, seed=0)
    x, y = th.randn(100, 3), th.randn(100, 3)
    approx = (rff(x) * rff(y)).sum(dim=1)
    exact = th.exp(-0.5 * ((x - y) ** 2).sum(dim=1))
    assert float((approx - exact).abs().max()) < 0.06


def test_scirl_solve_smoke() -> None:
    pytest.importorskip("sb3_batchirl.offline_dqn")
    buffer = _chain_buffer(with_cut=False)
    scirl = SCIRL(buffer, _onehot_sa(5), gamma=GAMMA, reg=1e-6).learn()
    model = scirl.solve(20, batch_size=4, policy_kwargs={"net_arch": [8]}, device="cpu")
    actions, _ = model.predict(np.arange(4), deterministic=True)
    assert actions.shape == (4,) and scirl.model is model
    res = LSTDMu(buffer, _onehot_sa(5), GAMMA, reg=1e-3).evaluate(model)  # an SB3 model is a policy for LSTD-mu
    assert res.mu.shape == (10,) and np.all(np.isfinite(res.mu))
