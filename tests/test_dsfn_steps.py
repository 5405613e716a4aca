"""DSFN's folded minibatch targets equal the tree-backup formula they fold, in every mode, and the scan is exact."""

from __future__ import annotations

import numpy as np
import pytest
import torch as th

from benchmarks.dsfn_accuracy import random_features
from sb3_batchirl.data.bundled import load_demonstrations
from sb3_batchirl.dsfn import DSFN
from sb3_batchirl.dsfn.policies import TargetRule, policy_tables, reverse_linear_scan
from sb3_batchirl.dsfn.steps import predict, set_returns, step_batch, step_plan


def _setup(residual: bool, trace: float) -> tuple[DSFN, TargetRule, object]:
    buffer = load_demonstrations("CartPole-v1").subsample(3, seed=0)
    phi = random_features(4, 2, width=8, seed=0)
    dsfn = DSFN(buffer, phi, residual=residual, trace=trace, clip_targets=True, seed=0, device="cpu")
    probs = np.random.default_rng(0).dirichlet([1.0, 1.0], size=buffer.n_transitions).astype(np.float32)
    table = {tuple(o): p for o, p in zip(buffer.flat()["next_observations"].tolist(), probs, strict=True)}

    def policy(obs: np.ndarray) -> np.ndarray:  # a fixed stochastic policy, different at every next state
        return np.stack([table[tuple(o)] for o in obs.tolist()])

    return dsfn, dsfn.rule, policy_tables(policy, dsfn.train, dsfn.feature_map, False)


@pytest.mark.parametrize("residual", [False, True])
@pytest.mark.parametrize("with_returns", [False, True])
def test_folded_targets_equal_the_formula(residual: bool, with_returns: bool) -> None:
    dsfn, rule, tables = _setup(residual, trace=1.0)
    split = dsfn.train
    plan = step_plan(rule, split, tables)
    next_returns = None
    if with_returns:
        returns = th.randn_like(split.phi)
        set_returns(plan, rule, split, tables, returns)
        next_returns = th.cat([returns[1:], th.zeros_like(returns[:1])])  # G of each row's successor
    idx = th.randint(len(split.obs), (64,), generator=th.Generator().manual_seed(1))
    obs, actions, target = step_batch(plan, rule, dsfn.target, idx)
    assert th.equal(obs, split.obs[idx]) and th.equal(actions, split.actions[idx])
    with th.no_grad():
        rows = slice(0, len(split.obs))
        value, taken, _ = rule.next_values(dsfn.target, split, tables, rows)
        value, taken, nt = value[idx], taken[idx], split.nonterminal[idx]
        expected = split.phi[idx] + rule.gamma * nt * value  # Eqn. 2
        if next_returns is not None:  # tree-backup continuation
            expected += rule.gamma * nt * rule.trace * tables.next_prob[idx] * (next_returns[idx] - taken)
        out = dsfn.network(obs)
        # Same squared error: prediction minus target in mu units, whichever side phi is on.
        folded = predict(plan, out, actions) - target
        reference = rule.predict(out, split, idx) - expected
    th.testing.assert_close(folded, reference, rtol=1e-5, atol=1e-5)


def test_scan_solves_the_recursion() -> None:
    gen = th.Generator().manual_seed(0)
    b, c = th.randn(37, 3, generator=gen), th.rand(37, 1, generator=gen)
    c[[5, 20, 36]] = 0.0  # trajectory ends
    expected, running = th.zeros_like(b), th.zeros(3)
    for t in reversed(range(len(b))):
        running = b[t] + c[t] * running
        expected[t] = running
    th.testing.assert_close(reverse_linear_scan(b, c), expected)
    th.testing.assert_close(reverse_linear_scan(b, c, max_run=16), expected)
