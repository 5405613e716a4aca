"""DSFN against closed-form successor features, its data semantics, the policy adaptor and mu_E."""

from __future__ import annotations

import dataclasses

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from gymnasium import spaces
from stable_baselines3 import DQN, PPO
from torch import nn

from sb3_batchirl.common.policies import action_probabilities
from sb3_batchirl.data import DemonstrationBuffer
from sb3_batchirl.data.collect import collect_demonstrations
from sb3_batchirl.dsfn import DSFN, DSFNResult
from sb3_batchirl.dsfn.policies import reverse_linear_scan, support_loss
from sb3_batchirl.features import StateActionFeatures
from sb3_batchirl.irl.feature_expectations import (
    expert_feature_expectations,
    monte_carlo_feature_expectations,
    set_env_state,
)

N_STATES, N_ACTIONS, GAMMA = 5, 2, 0.9
# Deterministic dynamics of the tabular MDP; (4, 1) is the only terminal transition.
NEXT_STATE = np.array([[1, 2], [2, 0], [3, 4], [4, 1], [0, 4]])
TERMINAL = np.zeros((N_STATES, N_ACTIONS), dtype=bool)
TERMINAL[4, 1] = True
TARGET_PROBS = np.array([[0.8, 0.2], [0.3, 0.7], [0.5, 0.5], [0.9, 0.1], [0.6, 0.4]])
FAST = {"tau": 0.05, "learning_rate": 1e-3, "batch_size": 64, "eval_interval": 250, "device": "cpu"}


def onehot_features(n_states: int = N_STATES, n_actions: int = N_ACTIONS) -> StateActionFeatures:
    """``phi(s, a) = concat(onehot(s), onehot(a)) / sqrt(2)`` on one-hot (Discrete) observations."""
    return StateActionFeatures(nn.Identity(), n_states, n_actions, state_norm_bound=1.0)


def tabular_buffer(n_episodes: int = 120, length: int = 8, seed: int = 0) -> DemonstrationBuffer:
    """Uniform-random behaviour (it covers every (s, a)); episodes end terminal or cut by a time limit."""
    rng = np.random.default_rng(seed)
    obs, acts, nxt, term, trunc = [], [], [], [], []
    for _ in range(n_episodes):
        s = int(rng.integers(N_STATES))
        for t in range(length):
            a = int(rng.integers(N_ACTIONS))
            for column, value in zip((obs, acts, nxt, term), (s, a, NEXT_STATE[s, a], TERMINAL[s, a])):
                column.append(value)
            trunc.append(t == length - 1 and not TERMINAL[s, a])
            if TERMINAL[s, a]:
                break
            s = NEXT_STATE[s, a]
    return DemonstrationBuffer(
        spaces.Discrete(N_STATES),
        spaces.Discrete(N_ACTIONS),
        np.array(obs),
        np.array(acts),
        np.array(nxt),
        np.array(term),
        np.array(trunc),
        device="cpu",
    )


def closed_form(next_state: np.ndarray, terminal: np.ndarray, probs: np.ndarray, phi: np.ndarray) -> np.ndarray:
    """``mu^pi = (I - gamma P^pi)^{-1} Phi`` over (s, a) pairs, ``P^pi[(s,a),(s',a')] = P(s'|s,a) pi(a'|s')``."""
    n_s, n_a = next_state.shape
    p = np.zeros((n_s * n_a, n_s * n_a))
    for s in range(n_s):
        for a in range(n_a):
            if not terminal[s, a]:
                p[s * n_a + a, next_state[s, a] * n_a : (next_state[s, a] + 1) * n_a] = probs[next_state[s, a]]
    return np.linalg.solve(np.eye(n_s * n_a) - GAMMA * p, phi.reshape(n_s * n_a, -1)).reshape(n_s, n_a, -1)


def table_policy(probs: np.ndarray):
    """A callable policy over Discrete observations returning a probability table."""
    return lambda obs: probs[np.asarray(obs, dtype=np.int64)]


def all_phi(features: StateActionFeatures, n_states: int) -> np.ndarray:
    return features.all_actions(th.eye(n_states)).numpy().astype(np.float64)


def max_relative_error(estimate: np.ndarray, truth: np.ndarray) -> float:
    return float(np.max(np.linalg.norm(estimate - truth, axis=-1) / np.linalg.norm(truth, axis=-1)))


# ----- DSFN against the closed form -------------------------------------------------------------------------
@pytest.mark.parametrize("mode", ["plain", "robust"])
def test_matches_closed_form_successor_features(mode: str) -> None:
    features = onehot_features()
    truth = closed_form(NEXT_STATE, TERMINAL, TARGET_PROBS, all_phi(features, N_STATES))
    dsfn = DSFN(tabular_buffer(), features, gamma=GAMMA, mode=mode, max_steps=1200, patience=100, seed=0, **FAST)
    result = dsfn.evaluate(table_policy(TARGET_PROBS))
    states = np.repeat(np.arange(N_STATES), N_ACTIONS)
    estimate = dsfn.mu_sa(states, np.tile(np.arange(N_ACTIONS), N_STATES)).reshape(truth.shape)
    assert max_relative_error(estimate, truth) <= 0.05
    # Two float32 paths through the same network: they agree to float32 rounding of the largest entry, and
    # entries near zero differ by that rounding, not by a relative amount.
    scale = float(np.abs(estimate).max())
    np.testing.assert_allclose(dsfn.mu_all(np.arange(N_STATES)), estimate, rtol=1e-6, atol=1e-6 * scale)
    # mu^pi is the start-state average of E_{a ~ pi(s0)} mu(s0, a).
    starts = dsfn.raw_start_obs
    want = np.mean([TARGET_PROBS[s] @ truth[s] for s in starts], axis=0)
    assert np.linalg.norm(result.mu - want) <= 0.05 * np.linalg.norm(want)


def _two_state_buffer(terminal: bool) -> DemonstrationBuffer:
    """Single-transition trajectories 0 -> 1 and 1 -> 0 under both actions, all terminal or all truncated."""
    obs, acts = np.array([0, 0, 1, 1] * 20), np.array([0, 1, 0, 1] * 20)
    flags = np.ones(len(obs), dtype=bool)
    return DemonstrationBuffer(
        spaces.Discrete(2),
        spaces.Discrete(2),
        obs,
        acts,
        1 - obs,
        flags & terminal,
        flags & (not terminal),
        device="cpu",
    )


@pytest.mark.parametrize("mode", ["plain", "robust"])
@pytest.mark.parametrize("terminal", [True, False])
def test_time_limit_ends_bootstrap_and_terminals_do_not(terminal: bool, mode: str) -> None:
    features = onehot_features(2, 2)
    probs = np.array([[0.25, 0.75], [0.6, 0.4]])
    phi = all_phi(features, 2)
    flip = np.array([[1, 1], [0, 0]])
    truth = phi if terminal else closed_form(flip, np.zeros((2, 2), dtype=bool), probs, phi)
    dsfn = DSFN(
        _two_state_buffer(terminal), features, gamma=GAMMA, mode=mode, max_steps=1000, patience=100, seed=0, **FAST
    )
    dsfn.evaluate(table_policy(probs))
    estimate = dsfn.mu_all(np.arange(2))
    assert max_relative_error(estimate, truth) <= 0.05


EXPERT = np.array([0, 1, 0, 1, 0])


def expert_only_buffer(n_episodes: int = 30) -> DemonstrationBuffer:
    """One action per state (the expert's), random starts, 6-step episodes cut by a time limit."""
    rng = np.random.default_rng(0)
    obs, acts, nxt = [], [], []
    for _ in range(n_episodes):
        s = int(rng.integers(N_STATES))
        for _ in range(6):
            obs.append(s)
            acts.append(EXPERT[s])
            s = NEXT_STATE[s, EXPERT[s]]
            nxt.append(s)
    ends = np.arange(len(obs)) % 6 == 5
    return DemonstrationBuffer(
        spaces.Discrete(N_STATES),
        spaces.Discrete(N_ACTIONS),
        np.array(obs),
        np.array(acts),
        np.array(nxt),
        np.zeros(len(obs), dtype=bool),
        ends,
        device="cpu",
    )


def test_robust_estimates_stay_in_the_feasible_box_off_support() -> None:
    # Expert-only data (one action per state); the evaluated policy always takes the other action.
    expert, buffer = EXPERT, expert_only_buffer()
    features = onehot_features()
    dsfn = DSFN(buffer, features, gamma=GAMMA, max_steps=1000, patience=100, seed=0, **FAST)
    result = dsfn.evaluate(lambda o: 1 - expert[np.asarray(o)])
    assert result.off_support_mass == pytest.approx(1.0)
    continuation = (dsfn.mu_all(np.arange(N_STATES)) - all_phi(features, N_STATES)) / GAMMA
    assert np.all(continuation >= dsfn.low.numpy() - 1e-5) and np.all(continuation <= dsfn.high.numpy() + 1e-5)
    assert np.all(np.isfinite(result.mu)) and 0.0 <= result.clipped_fraction <= 1.0


def test_support_loss_is_zero_exactly_at_the_one_deviation_prior() -> None:
    out = th.tensor([[[1.0, 2.0], [1.0, 2.0]], [[0.5, 0.5], [3.0, 1.0]]])
    actions = th.tensor([0, 1])
    assert float(support_loss(out[:1], actions[:1])) == 0.0  # the non-data action already equals the prior
    assert float(support_loss(out, actions)) == pytest.approx(((0.5 - 3.0) ** 2 + (0.5 - 1.0) ** 2) / 4)
    phi_all = th.tensor([[[1.0, 0.0], [0.0, 1.0]]])
    shifted = th.tensor([[[2.0, 1.0], [1.0, 2.0]]])  # mu(s, a') = phi(s, a') - phi(s, a) + mu(s, a)
    assert float(support_loss(shifted, th.tensor([0]), phi_all)) == pytest.approx(0.0)


def test_seed_makes_it_deterministic_and_result_is_frozen() -> None:
    buffer, features = tabular_buffer(40), onehot_features()
    runs = [DSFN(buffer, features, gamma=GAMMA, max_steps=300, seed=3, **FAST) for _ in range(2)]
    threads = th.get_num_threads()
    first, second = (d.evaluate(table_policy(TARGET_PROBS)) for d in runs)
    assert th.get_num_threads() == threads  # training runs single-threaded, then torch's setting is restored
    np.testing.assert_array_equal(first.mu, second.mu)
    assert first.n_steps == second.n_steps == 300 and isinstance(first, DSFNResult)
    with pytest.raises(dataclasses.FrozenInstanceError):
        first.mu = np.zeros(1)  # type: ignore[misc]
    other = DSFN(buffer, features, gamma=GAMMA, max_steps=300, seed=4, **FAST).evaluate(table_policy(TARGET_PROBS))
    assert not np.array_equal(first.mu, other.mu)


def test_warm_start_needs_fewer_steps() -> None:
    buffer, features = tabular_buffer(), onehot_features()
    near = TARGET_PROBS + np.array([0.01, -0.01])  # a slightly different policy, as between IRL iterations
    kwargs = {**FAST, "max_steps": 4000, "patience": 2, "tol": 0.05, "eval_interval": 100}
    warm = DSFN(buffer, features, gamma=GAMMA, seed=0, **kwargs)
    first = warm.evaluate(table_policy(TARGET_PROBS))
    again = warm.evaluate(table_policy(near), warm_start=True)
    cold = DSFN(buffer, features, gamma=GAMMA, seed=0, **kwargs).evaluate(table_policy(near))
    assert first.converged and again.converged and cold.converged
    assert again.n_steps < cold.n_steps
    np.testing.assert_allclose(again.mu, cold.mu, rtol=0.05)
    fresh = warm.evaluate(table_policy(near), warm_start=False)  # re-initialised weights: no head start
    assert fresh.n_steps > again.n_steps


def test_bad_options_are_refused() -> None:
    buffer, features = tabular_buffer(5), onehot_features()
    for kwargs in ({"mode": "fancy"}, {"gamma": 1.0}, {"tau": 0.0}, {"trace": 1.5}, {"batch_size": 0}):
        with pytest.raises(ValueError):
            DSFN(buffer, features, device="cpu", **kwargs)


def test_reverse_linear_scan_solves_the_recursion() -> None:
    gen = th.Generator().manual_seed(0)
    b, c = th.randn(37, 3, generator=gen), th.rand(37, 1, generator=gen)
    c[[5, 20, 36]] = 0.0
    want, nxt = th.zeros(37, 3), th.zeros(3)
    for t in reversed(range(37)):
        nxt = want[t] = b[t] + c[t] * nxt
    th.testing.assert_close(reverse_linear_scan(b, c), want, rtol=1e-5, atol=1e-5)


# ----- expert feature expectations and Monte Carlo ----------------------------------------------------------
def test_expert_feature_expectations_is_exact() -> None:
    features = onehot_features(3, 2)
    obs, acts = np.array([0, 1, 2, 2, 0]), np.array([1, 0, 1, 0, 0])
    buffer = DemonstrationBuffer(
        spaces.Discrete(3),
        spaces.Discrete(2),
        obs,
        acts,
        np.array([1, 2, 0, 0, 1]),
        np.array([0, 0, 1, 0, 0], dtype=bool),
        np.array([0, 0, 0, 0, 1], dtype=bool),
        device="cpu",
    )
    phi = all_phi(features, 3)[obs, acts]
    gamma = 0.5
    want = ((phi[0] + gamma * phi[1] + gamma**2 * phi[2]) + (phi[3] + gamma * phi[4])) / 2
    np.testing.assert_allclose(expert_feature_expectations(buffer, features, gamma), want, rtol=1e-6)
    with pytest.raises(ValueError):
        expert_feature_expectations(buffer, features, 1.5)


def test_monte_carlo_from_the_data_start_states_reproduces_mu_e() -> None:
    policy = lambda obs: (np.asarray(obs)[..., 2] > 0).astype(np.int64)  # noqa: E731  (lean with the pole)
    buffer = collect_demonstrations(policy, "CartPole-v1", 3, seed=0)
    gen = th.Generator().manual_seed(0)
    layer = nn.Linear(4, 8)
    with th.no_grad():
        layer.weight.copy_(th.randn(8, 4, generator=gen))
    features = StateActionFeatures(nn.Sequential(layer, nn.Tanh()), 8, 2, state_norm_bound=np.sqrt(8))
    starts = buffer.flat()["observations"][buffer.traj_starts]
    mc, _ = monte_carlo_feature_expectations(policy, "CartPole-v1", features, 0.99, start_states=starts)
    np.testing.assert_allclose(mc, expert_feature_expectations(buffer, features, 0.99), rtol=1e-4, atol=1e-5)
    with pytest.raises(ValueError):
        monte_carlo_feature_expectations(policy, "CartPole-v1", features, 0.99)


def test_set_env_state_recovers_acrobot_angles() -> None:
    env = gym.make("Acrobot-v1")
    env.reset(seed=0)
    state = np.array([2.5, -1.0, 0.3, -0.7])
    obs = np.array([np.cos(2.5), np.sin(2.5), np.cos(-1.0), np.sin(-1.0), 0.3, -0.7], dtype=np.float32)
    set_env_state(env, obs)
    np.testing.assert_allclose(env.unwrapped.state, state, atol=1e-6)
    with pytest.raises(ValueError):
        set_env_state(gym.make("FrozenLake-v1"), np.array(0))


# ----- the policy adaptor -----------------------------------------------------------------------------------
class _Counting:
    """A callable policy that records how often it is called."""

    def __init__(self, out) -> None:
        self.out = out
        self.calls = 0

    def __call__(self, obs):
        self.calls += 1
        return self.out(obs)


def test_action_probabilities_from_callables() -> None:
    obs = np.zeros((4, 3))
    ints = _Counting(lambda o: np.array([0, 2, 1, 2]))
    np.testing.assert_array_equal(action_probabilities(ints, obs, 3), np.eye(3)[[0, 2, 1, 2]])
    assert ints.calls == 1  # one batched call
    table = np.array([[0.2, 0.8], [1.0, 0.0], [0.5, 0.5], [0.3, 0.7]])
    np.testing.assert_array_equal(action_probabilities(lambda o: table, obs, 2), table)
    np.testing.assert_array_equal(action_probabilities(lambda o: th.as_tensor(table), obs, 2), table)
    bad_outputs = [
        table * 2,
        -table,
        np.full((4, 2), np.nan),
        table[:3],
        np.array([0, 1, 2, 1]),
        np.array([0.5, 1, 0, 1]),
        np.zeros((4, 2, 1)),
    ]
    for bad in bad_outputs:
        with pytest.raises(ValueError):
            action_probabilities(lambda o, bad=bad: bad, obs, 2)
    with pytest.raises(TypeError):
        action_probabilities(object(), obs, 2)


def test_action_probabilities_prefers_the_policys_own_method() -> None:
    class Learner:
        def action_probabilities(self, obs):
            return np.tile([0.1, 0.9], (len(obs), 1))

        def __call__(self, obs):  # never used: the method wins
            raise AssertionError

    np.testing.assert_allclose(action_probabilities(Learner(), np.zeros((3, 2)), 2), np.tile([0.1, 0.9], (3, 1)))
    broken = type("Broken", (), {"action_probabilities": lambda self, obs: np.ones((len(obs), 2))})()
    with pytest.raises(ValueError):
        action_probabilities(broken, np.zeros((3, 2)), 2)


def test_action_probabilities_from_sb3_models_and_policies() -> None:
    env = gym.make("CartPole-v1")
    obs = np.stack([env.observation_space.sample() * 0.1 for _ in range(6)])
    dqn = DQN("MlpPolicy", env, policy_kwargs={"net_arch": [8]}, buffer_size=1, device="cpu", seed=0)
    greedy, _ = dqn.predict(obs, deterministic=True)
    for policy, deterministic in ((dqn, True), (dqn, False), (dqn.policy, True)):
        # DQN has no distribution: greedy rows whatever `deterministic` says, never epsilon-random.
        np.testing.assert_array_equal(action_probabilities(policy, obs, 2, deterministic), np.eye(2)[greedy])
    ppo = PPO("MlpPolicy", env, policy_kwargs={"net_arch": [8]}, n_steps=8, batch_size=8, device="cpu", seed=0)
    probs = action_probabilities(ppo, obs, 2, deterministic=False)
    want = ppo.policy.get_distribution(ppo.policy.obs_to_tensor(obs)[0]).distribution.probs.detach().numpy()
    np.testing.assert_allclose(probs, want, rtol=1e-6)
    greedy_ppo, _ = ppo.predict(obs, deterministic=True)
    np.testing.assert_array_equal(action_probabilities(ppo.policy, obs, 2), np.eye(2)[greedy_ppo])


def test_tree_backup_start_estimate_is_the_data_return_for_the_data_policy() -> None:
    """Where pi follows the data to a terminal state, the start estimate is the discounted sum itself: exact
    even for an untrained network, which the network-only readout is not."""
    features = onehot_features(3, 2)
    obs, acts, nxt = np.array([0, 1, 2, 2, 0]), np.array([0, 1, 0, 0, 0]), np.array([1, 2, 0, 0, 1])
    ends = np.array([0, 0, 1, 0, 1], dtype=bool)
    buffer = DemonstrationBuffer(
        spaces.Discrete(3), spaces.Discrete(2), obs, acts, nxt, ends, np.zeros(5, bool), device="cpu"
    )

    def data_policy(o: np.ndarray) -> np.ndarray:
        return (np.asarray(o).reshape(-1) == 1).astype(np.int64)  # action 1 in state 1, else 0: the data's choice

    truth = expert_feature_expectations(buffer, features, GAMMA)
    results = {}
    for start in ("tree_backup", "network"):
        dsfn = DSFN(
            buffer, features, gamma=GAMMA, max_steps=1, eval_interval=1, start_estimate=start, seed=0, device="cpu"
        )
        results[start] = dsfn.evaluate(data_policy).mu
    np.testing.assert_allclose(results["tree_backup"], truth, rtol=1e-5, atol=1e-6)
    assert max_relative_error(results["network"], truth) > 0.05  # one step of training is far from it
    with pytest.raises(ValueError, match="start_estimate"):
        DSFN(buffer, features, start_estimate="magic", device="cpu")


@pytest.mark.parametrize(
    ("given", "want"),
    [({}, 1.0), ({"support_weight": None}, 1.0), ({"support_weight": 0.25}, 0.25), ({"mode": "plain"}, 0.0)],
)
def test_batchirl_dsfn_adds_the_one_deviation_prior_unless_told(given: dict, want: float) -> None:
    from sb3_batchirl.irl.estimators import make_estimator

    buffer, features = tabular_buffer(5), onehot_features()
    dsfn = make_estimator("dsfn", buffer, buffer, features, GAMMA, 0, th.device("cpu"), given)
    assert dsfn.support_weight == want
