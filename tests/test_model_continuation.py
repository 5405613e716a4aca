"""The model continuation of DSFN's estimate: exact on the data, as good as the model off them."""

from __future__ import annotations

import numpy as np
import pytest
import torch as th
from gymnasium import spaces

from sb3_batchirl.data import DemonstrationBuffer
from sb3_batchirl.dsfn import DSFN
from sb3_batchirl.dsfn.model_continuation import DataWalk, default_horizon, model_continuation
from sb3_batchirl.dynamics import DynamicsEnsemble
from tests.test_dsfn import onehot_features
from tests.test_dsfn_intervals import END, GAMMA, N_A, N_S, ONE_STEP, P, eps_policy, expert_data, table_policy, true_mu


class ExactModel:
    """The tabular MDP's own dynamics as a :class:`~sb3_batchirl.dynamics.DynamicsModel`."""

    def step(self, observations: np.ndarray, actions: np.ndarray, generator: np.random.Generator):
        s, a = np.asarray(observations, dtype=np.int64), np.asarray(actions, dtype=np.int64)
        cumulative = np.cumsum(P[s, a], axis=1)
        nxt = np.minimum((cumulative <= generator.random(len(s))[:, None]).sum(axis=1), N_S - 1)
        return nxt, generator.random(len(s)) < END, np.zeros(len(s))


def walk(probs: np.ndarray, buffer, **kwargs):
    return model_continuation(
        table_policy(probs),
        DataWalk.from_buffer(buffer),
        ExactModel(),
        onehot_features(N_S, N_A),
        buffer.observation_space,
        GAMMA,
        N_A,
        **kwargs,
    )


@pytest.mark.parametrize("eps", [0.1, 0.3, 1.0])
def test_walks_match_the_closed_form_with_an_exact_model(eps: float) -> None:
    """Off the data the walks are Monte Carlo in the model: with the true model they find the closed-form mu, where
    the data alone (one action per state) cannot."""
    buffer = expert_data(1000, seed=1)
    estimate = walk(eps_policy(eps), buffer, n_walkers=20, seed=0)
    truth = true_mu(eps_policy(eps))
    assert np.linalg.norm(estimate.per_start.mean(axis=0) - truth) / np.linalg.norm(truth) < 0.05
    assert 0.0 < estimate.model_share <= 1.0


def test_the_data_own_policy_gets_the_data_discounted_sums() -> None:
    """Where pi takes the logged action everywhere the walk is the data's trajectory itself: no model step."""
    buffer = expert_data(30, seed=2)
    estimate = walk(eps_policy(0.0), buffer, n_walkers=3, seed=0)
    fm = onehot_features(N_S, N_A)
    flat = buffer.flat()
    phi = fm(th.nn.functional.one_hot(th.as_tensor(flat["observations"]), N_S).float(), th.as_tensor(flat["actions"]))
    sums = np.zeros((buffer.n_trajectories, fm.dim))
    for k, (start, end) in enumerate(zip(buffer.traj_starts, buffer.traj_ends, strict=True)):
        sums[k] = (GAMMA ** np.arange(end - start))[:, None].T @ phi[start:end].double().numpy()
    assert estimate.model_share == 0.0
    np.testing.assert_allclose(estimate.per_start, sums, rtol=1e-10, atol=1e-12)


def test_dsfn_with_dynamics_returns_the_walks_and_keeps_the_network_estimate() -> None:
    buffer = expert_data(200, seed=3)
    dsfn = DSFN(buffer, onehot_features(N_S, N_A), gamma=GAMMA, seed=0, dynamics=ExactModel(), **ONE_STEP)
    result = dsfn.evaluate(table_policy(eps_policy(1.0)))
    truth = true_mu(eps_policy(1.0))
    assert result.mu_network is not None and not np.allclose(result.mu, result.mu_network)
    assert np.linalg.norm(result.mu - truth) / np.linalg.norm(truth) < 0.08
    assert result.model_share is not None and result.model_share > 0.3 and result.model_seconds > 0.0
    plain = DSFN(buffer, onehot_features(N_S, N_A), gamma=GAMMA, seed=0, **ONE_STEP).evaluate(
        table_policy(eps_policy(1.0))
    )
    assert plain.model_share is None and np.array_equal(plain.mu, plain.mu_network)


def test_start_states_off_the_data_start_in_the_model() -> None:
    buffer = expert_data(50, seed=4)
    starts = np.repeat(np.arange(N_S), 50)
    estimate = walk(eps_policy(0.0), buffer, n_walkers=4, seed=0, start_observations=starts)
    assert estimate.per_start.shape == (len(starts), N_S + N_A) and estimate.model_share == 1.0


def test_the_same_seed_gives_the_same_walks() -> None:
    buffer = expert_data(20, seed=5)
    first, second = (walk(eps_policy(0.5), buffer, n_walkers=2, seed=7) for _ in range(2))
    np.testing.assert_array_equal(first.per_start, second.per_start)


def test_default_horizon_leaves_under_a_thousandth() -> None:
    steps = default_horizon(0.99)
    assert 0.99**steps < 1e-3 <= 0.99 ** (steps - 1)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [({"horizon": 0}, "horizon"), ({"horizon": 2.5}, "horizon"), ({"n_walkers": 0}, "n_walkers")],
)
def test_bad_walk_settings_name_themselves(kwargs: dict, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        DSFN(
            expert_data(5, seed=0), onehot_features(N_S, N_A), gamma=GAMMA, dynamics=ExactModel(), **ONE_STEP, **kwargs
        )


def test_dynamics_without_step_is_refused() -> None:
    with pytest.raises(TypeError, match="dynamics must have step"):
        DSFN(expert_data(5, seed=0), onehot_features(N_S, N_A), gamma=GAMMA, dynamics=object(), **ONE_STEP)


def chain_buffer(terminate: bool, n_trajectories: int = 6) -> DemonstrationBuffer:
    """Trajectories on a line: x goes 0, 0.1, ..., and ends at x' = 1.0 (terminal) or is cut there."""
    obs = np.tile(np.arange(10) / 10.0, n_trajectories)[:, None].astype(np.float32)
    nxt = np.tile(np.arange(1, 11) / 10.0, n_trajectories)[:, None].astype(np.float32)
    ends = np.tile(np.arange(10) == 9, n_trajectories)
    return DemonstrationBuffer(
        spaces.Box(-5.0, 5.0, (1,), np.float32),
        spaces.Discrete(2),
        obs,
        np.zeros(len(obs), dtype=np.int64),
        nxt,
        ends & terminate,
        ends & (not terminate),
        device="cpu",
    )


def test_box_walks_end_where_most_nearest_data_next_states_are_terminal() -> None:
    """The boundary lies between the data's last non-terminal next states (0.9) and the terminal ones (1.0),
    whatever the model's own termination flag says."""
    walk_view = DataWalk.from_buffer(chain_buffer(terminate=True))
    states = np.array([[-1.0], [0.5], [0.93], [0.97], [2.0]])
    never = np.zeros(len(states), dtype=bool)
    np.testing.assert_array_equal(walk_view.ends(states, never), [False, False, False, True, True])
    np.testing.assert_array_equal(walk_view.ends(states, ~never), [False, False, False, True, True])


def test_one_terminal_neighbour_among_five_does_not_end_a_walk() -> None:
    """Two terminal rows (two trajectories) are outvoted by the non-terminal ones next to them."""
    walk_view = DataWalk.from_buffer(chain_buffer(terminate=True, n_trajectories=2))
    assert not walk_view.ends(np.array([[0.97]]), np.ones(1, dtype=bool)).any()


def test_data_without_terminal_transitions_never_end_a_walk() -> None:
    walk_view = DataWalk.from_buffer(chain_buffer(terminate=False))
    states = np.array([[0.5], [1.0], [3.0]])
    assert not walk_view.ends(states, np.ones(3, dtype=bool)).any()


def test_ensemble_sample_is_one_members_prediction() -> None:
    """``sample`` computes only the drawn member per row, and returns exactly what ``predict`` gives for it."""
    rng = np.random.default_rng(0)
    obs = rng.uniform(-1.0, 1.0, size=(200, 2)).astype(np.float32)
    actions = rng.integers(2, size=200)
    nxt = (0.9 * obs + 0.1 * (2.0 * actions[:, None] - 1.0)).astype(np.float32)
    demos = DemonstrationBuffer(
        spaces.Box(-10.0, 10.0, (2,), np.float32),
        spaces.Discrete(2),
        observations=obs,
        actions=actions,
        next_observations=nxt,
        terminations=np.zeros(200, dtype=bool),
        truncations=np.ones(200, dtype=bool),
        device="cpu",
    )
    model = DynamicsEnsemble(demos, n_members=3, n_features=32, seed=0)
    drawn = model.sample(obs[:50], actions[:50], np.random.default_rng(5))
    member = np.random.default_rng(5).integers(3, size=50)
    every, _ = model.predict(obs[:50], actions[:50])
    np.testing.assert_allclose(drawn, every[member, np.arange(50)], rtol=1e-12, atol=1e-12)


def test_the_walked_mu_is_clamped_to_the_feasible_box_like_the_networks() -> None:
    """A box tighter than the walks' sums (a feature bound the walks exceed) clamps ``mu`` unless
    ``clip_targets=False``."""
    buffer = expert_data(100, seed=6)
    bounds = (np.zeros(N_S + N_A), np.full(N_S + N_A, 0.01))  # phi reaches 1/sqrt(2): the sums exceed the box
    policy = table_policy(eps_policy(0.5))
    kwargs = dict(gamma=GAMMA, seed=0, dynamics=ExactModel(), feature_bounds=bounds, **ONE_STEP)
    clamped = DSFN(buffer, onehot_features(N_S, N_A), **kwargs).evaluate(policy)
    free = DSFN(buffer, onehot_features(N_S, N_A), clip_targets=False, **kwargs).evaluate(policy)
    assert np.all(clamped.mu <= clamped.feasible_high + 1e-12) and np.all(clamped.mu >= clamped.feasible_low - 1e-12)
    assert np.any(free.mu > free.feasible_high + 1e-6)
