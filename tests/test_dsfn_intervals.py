"""DSFN's intervals and support score on a tabular MDP with closed-form ``mu^pi``; the benchmark's resume guard."""

from __future__ import annotations

import json
import warnings
from pathlib import Path

import numpy as np
import pytest
from gymnasium import spaces

from sb3_batchirl.data import DemonstrationBuffer
from sb3_batchirl.dsfn import DSFN, LowSupportWarning
from sb3_batchirl.irl.feature_expectations import expert_feature_expectations
from tests.test_dsfn import onehot_features

N_S, N_A, GAMMA, END = 4, 2, 0.9, 0.15  # END: chance that a step is terminal, whatever (s, a)
_rng = np.random.default_rng(123)
P = _rng.dirichlet(np.ones(N_S), size=(N_S, N_A))  # P[s, a] = distribution of s'
START = np.full(N_S, 1.0 / N_S)
EXPERT = np.array([0, 1, 1, 0])  # the data's deterministic policy
ONE_STEP = {"max_steps": 1, "eval_interval": 1, "device": "cpu"}  # the bounds use no network: skip training


def phi_table() -> np.ndarray:
    """(S, A, d) ``phi(s, a) = concat(onehot(s), onehot(a)) / sqrt(2)``, as ``onehot_features`` computes it."""
    table = np.zeros((N_S, N_A, N_S + N_A))
    for s in range(N_S):
        for a in range(N_A):
            table[s, a, s] = table[s, a, N_S + a] = 1.0 / np.sqrt(2.0)
    return table


def true_mu(probs: np.ndarray) -> np.ndarray:
    """Closed form: ``mu = (I - gamma (1 - END) P^pi)^{-1} phi`` over (s, a), averaged over START and ``pi``."""
    transition = np.einsum("sat,tb->satb", P, probs).reshape(N_S * N_A, N_S * N_A)
    mu_sa = np.linalg.solve(np.eye(N_S * N_A) - GAMMA * (1.0 - END) * transition, phi_table().reshape(N_S * N_A, -1))
    return np.einsum("s,sa,sad->d", START, probs, mu_sa.reshape(N_S, N_A, -1))


def expert_data(n_episodes: int, seed: int, limit: int = 10_000) -> DemonstrationBuffer:
    """Episodes of the deterministic expert, each ended by a terminal step (chance END per step) or cut by a time
    limit of ``limit`` steps."""
    rng = np.random.default_rng(seed)
    columns: dict[str, list] = {k: [] for k in ("obs", "act", "next", "term", "cut")}
    for _ in range(n_episodes):
        s, done, t = int(rng.choice(N_S, p=START)), False, 0
        while not done:
            a, s_next, done = int(EXPERT[s]), int(rng.choice(N_S, p=P[s, EXPERT[s]])), bool(rng.random() < END)
            t += 1
            cut = not done and t == limit
            for key, value in zip(columns, (s, a, s_next, done, cut), strict=True):
                columns[key].append(value)
            s, done = s_next, done or cut
    arrays = [np.array(columns[k]) for k in columns]
    return DemonstrationBuffer(spaces.Discrete(N_S), spaces.Discrete(N_A), *arrays, device="cpu")


def eps_policy(eps: float) -> np.ndarray:
    """(S, A) the expert's action with probability ``1 - eps``, else uniform."""
    return (1.0 - eps) * np.eye(N_A)[EXPERT] + eps / N_A


def table_policy(probs: np.ndarray):
    return lambda obs: probs[np.asarray(obs, dtype=np.int64).reshape(-1)]


def evaluate(probs: np.ndarray, buffer: DemonstrationBuffer, **kwargs):
    return DSFN(buffer, onehot_features(N_S, N_A), gamma=GAMMA, seed=0, **ONE_STEP, **kwargs).evaluate(
        table_policy(probs)
    )


@pytest.mark.parametrize(
    ("n_sets", "tolerance"), [(80, 0.1), pytest.param(300, 0.05, marks=pytest.mark.slow)], ids=["quick", "full"]
)
def test_intervals_cover_the_closed_form_at_the_nominal_rate(n_sets: int, tolerance: float) -> None:
    """The data's own policy on fresh data sets: every miss is sampling error, and coverage is the nominal rate
    within its own sampling error (``n_sets`` data sets x 6 coordinates, correlated within a data set)."""
    truth, levels = true_mu(eps_policy(0.0)), (0.5, 0.9)
    hits: dict[float, list[np.ndarray]] = {level: [] for level in levels}
    with warnings.catch_warnings():
        warnings.simplefilter("error", LowSupportWarning)  # the data's own policy is on the data throughout
        for seed in range(n_sets):
            result = evaluate(eps_policy(0.0), expert_data(25, seed))
            np.testing.assert_allclose(result.start_low, result.start_high, atol=1e-5)  # all seen: nothing to bound
            for level in levels:
                low, high = result.interval(level)
                hits[level].append((low <= truth) & (truth <= high))
    assert result.support == 1.0
    for level in levels:
        coverage = np.mean(hits[level])
        assert abs(coverage - level) <= tolerance, (level, coverage)
        assert np.all(np.mean(hits[level], axis=0) >= level - 2 * tolerance)  # every coordinate, not only the pool


def test_identification_bounds_hold_for_policies_that_leave_the_data() -> None:
    """On lots of data the sampling part vanishes: the truth sits between the mean bounds, the interval widens and
    the support falls as the policy leaves the data, and a policy wholly off the data gets support 0."""
    buffer = expert_data(2000, seed=1)
    widths, supports = [], []
    for eps in (0.0, 0.1, 0.3, 1.0):
        result = evaluate(eps_policy(eps), buffer, min_support=0.0)
        truth = true_mu(eps_policy(eps))
        low, high = result.interval(0.99)
        assert np.all(low <= truth) and np.all(truth <= high), eps
        widths.append(float(np.mean(high - low)))
        supports.append(result.support)
    assert widths == sorted(widths) and supports == sorted(supports, reverse=True)
    with pytest.warns(LowSupportWarning, match="support 0.00"):
        off = evaluate(1.0 - eps_policy(0.0), buffer)  # never the expert's action
    assert off.support == 0.0
    on = evaluate(eps_policy(0.0), buffer)
    assert np.all(np.subtract(*off.interval(0.9)[::-1]) > 10 * np.subtract(*on.interval(0.9)[::-1]))
    low, high = off.interval(0.9)
    assert np.all(off.feasible_low <= low) and np.all(high <= off.feasible_high)


def test_a_time_limit_cut_bounds_both_the_cut_sum_and_the_continuing_one() -> None:
    """Data cut at 3 steps: the bounds hold the sum that stops at the cut (what a Monte-Carlo return cut at the same
    limit measures) and the closed form that goes on (what DSFN estimates); leaving at the cut lowers the support."""
    buffer = expert_data(3000, seed=3, limit=3)
    result = evaluate(eps_policy(0.0), buffer, min_support=0.0)
    cut_sum = expert_feature_expectations(buffer, onehot_features(N_S, N_A), GAMMA)
    assert np.all(result.start_low.mean(axis=0) <= cut_sum + 1e-6)
    assert np.all(cut_sum <= result.start_high.mean(axis=0) + 1e-6)
    low, high = result.interval(0.99)
    assert np.all(low <= true_mu(eps_policy(0.0))) and np.all(true_mu(eps_policy(0.0)) <= high)
    survive = (1.0 - END) ** 3  # reaching the cut: the data leave at step 3
    assert result.support == pytest.approx(1.0 - survive * GAMMA**3, abs=0.02)


def test_start_observations_off_the_data_are_not_covered_and_bad_levels_are_refused() -> None:
    dsfn = DSFN(expert_data(30, seed=2), onehot_features(N_S, N_A), gamma=GAMMA, seed=0, **ONE_STEP)
    with pytest.warns(LowSupportWarning):
        result = dsfn.evaluate(table_policy(eps_policy(0.0)), start_observations=np.arange(N_S))
    assert result.support == 0.0 and result.start_low.shape == (N_S, N_S + N_A)
    for level in (0.0, 1.0, 90):
        with pytest.raises(ValueError, match="level"):
            result.interval(level)
    with pytest.raises(ValueError, match="min_support"):
        DSFN(expert_data(3, seed=2), onehot_features(N_S, N_A), min_support=1.5, device="cpu")


def test_the_benchmark_refuses_to_resume_a_case_made_with_other_settings(tmp_path: Path) -> None:
    from benchmarks import dsfn_intervals

    case = {"env": "CartPole-v1", "n_trajectories": 10, "seed": 0, "overrides": {}, "rows": []}
    (tmp_path / "CartPole-v1_n10_seed0.json").write_text(json.dumps(case) + "\n")
    common = ["--envs", "CartPole-v1", "--n-trajectories", "10", "--seeds", "0", "--out-dir", str(tmp_path)]
    with pytest.raises(SystemExit, match=r"made with BatchIRL overrides \{\}, not \{'contrast_kwargs'"):
        dsfn_intervals.main([*common, "--set", "contrast_kwargs.initial_share:0.0"])
