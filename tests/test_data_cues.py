"""The data's cues behind BatchIRL's "auto" settings: endings the state tells apart are goals (else outcomes, and the
reward is centred), and a state reward is kept only where actions decide where they lead (else ``phi(s, a)``)."""

from __future__ import annotations

import numpy as np
import pytest
from gymnasium import spaces

from sb3_batchirl.data.buffer import DemonstrationBuffer
from sb3_batchirl.dynamics import DynamicsEnsemble
from sb3_batchirl.irl import data_cues as cues
from sb3_batchirl.irl.contrast import ContrastSettings
from sb3_batchirl.irl.reward_transform import auto_sign

BOX = spaces.Box(-10.0, 10.0, shape=(2,), dtype=np.float32)


def walks(ending: str, n_traj: int = 60, length: int = 30, seed: int = 0) -> DemonstrationBuffer:
    """Random walks that end in a goal (``"goal"``: the last step leads to a state of its own kind), at a random
    step with nothing to show for it (``"outcome"``: the last state repeated, as logged stays end), or by a time
    limit (``"cut"``)."""
    rng = np.random.default_rng(seed)
    obs, nxt, term, trunc = [], [], [], []
    for _ in range(n_traj):
        steps = int(rng.integers(length // 2, length)) if ending == "outcome" else length
        path = np.cumsum(rng.normal(scale=0.1, size=(steps + 1, 2)), axis=0)
        landed = path[1:].copy()
        if ending == "goal":
            landed[-1] = [3.0, 3.0]
        elif ending == "outcome":
            landed[-1] = path[-2]
        obs.append(path[:-1])
        nxt.append(landed)
        last = np.arange(steps) == steps - 1
        term.append(last & (ending != "cut"))
        trunc.append(last & (ending == "cut"))
    n = sum(map(len, obs))
    return DemonstrationBuffer(
        BOX,
        spaces.Discrete(2),
        observations=np.concatenate(obs).astype(np.float32),
        actions=rng.integers(0, 2, size=n),
        next_observations=np.concatenate(nxt).astype(np.float32),
        terminations=np.concatenate(term),
        truncations=np.concatenate(trunc),
    )


def test_endings_in_states_of_their_own_are_goals_and_others_outcomes() -> None:
    goal, outcome, cut = walks("goal"), walks("outcome"), walks("cut")
    assert cues.ending_auc(goal) == pytest.approx(1.0, abs=0.01)
    outcome_auc = cues.ending_auc(outcome)
    assert outcome_auc is not None and outcome_auc < cues.GOAL_AUC
    assert cues.ending_auc(cut) is None  # nothing terminates
    assert (auto_sign(goal), auto_sign(outcome), auto_sign(cut)) == ("cost", "centred", "gain")
    assert auto_sign(outcome, read_endings=False) == "cost"  # the first rules read every ending as a goal


def steered(noise: float, effect: float, seed: int = 0) -> DemonstrationBuffer:
    """``s' = s + effect * (2a - 1) e_0 + noise * N(0, I)`` from states spread over the box (one transition per
    trajectory, each cut by a time limit)."""
    rng = np.random.default_rng(seed)
    n = 2000
    obs = rng.uniform(-2.0, 2.0, size=(n, 2))
    actions = rng.integers(0, 2, size=n)
    nxt = obs + effect * (2 * actions - 1)[:, None] * np.array([1.0, 0.0]) + noise * rng.normal(size=(n, 2))
    return DemonstrationBuffer(
        BOX,
        spaces.Discrete(2),
        observations=obs.astype(np.float32),
        actions=actions,
        next_observations=nxt.astype(np.float32),
        terminations=np.zeros(n, dtype=bool),
        truncations=np.ones(n, dtype=bool),
    )


@pytest.mark.parametrize(("noise", "effect", "steers"), [(0.0, 0.2, True), (1.0, 0.05, False)])
def test_actions_steer_where_they_decide_the_next_state(noise: float, effect: float, steers: bool) -> None:
    train, val = steered(noise, effect).split((0.7, 0.3), seed=0)
    model = DynamicsEnsemble(train, n_members=3, n_features=128, seed=0)
    ratio = cues.action_effect_ratio(model, val)
    assert (ratio >= cues.STEER_RATIO) == steers and cues.actions_steer(model, val) == steers
    assert ratio > 5 if steers else ratio < 0.5, ratio  # ideally 0.08: the ensemble fits some noise as effect
    settings = ContrastSettings()
    assert settings.discriminator_basis(BOX, lambda: steers) == ("quadratic" if steers else "phi")
    explicit = ContrastSettings(discriminator_features="quadratic")
    assert explicit.discriminator_basis(BOX, lambda: False) == "quadratic"  # asked for: not overridden


def test_one_action_steers_nothing_but_loses_nothing() -> None:
    flat = steered(1.0, 0.0).flat()
    one = DemonstrationBuffer(
        BOX,
        spaces.Discrete(1),
        observations=flat["observations"],
        actions=np.zeros(len(flat["actions"]), dtype=np.int64),
        next_observations=flat["next_observations"],
        terminations=flat["terminations"],
        truncations=flat["truncations"],
    )
    train, val = one.split((0.7, 0.3), seed=0)
    assert cues.action_effect_ratio(DynamicsEnsemble(train, n_members=2, n_features=32, seed=0), val) == np.inf


def test_the_auc_counts_ties_one_half_and_few_endings_are_not_judged() -> None:
    positive = np.array([False, False, True, True])
    assert cues._auc(np.array([0.1, 0.2, 0.3, 0.4]), positive) == 1.0
    assert cues._auc(np.array([0.4, 0.3, 0.2, 0.1]), positive) == 0.0
    assert cues._auc(np.array([0.5, 0.5, 0.5, 0.5]), positive) == 0.5
    assert cues._auc(np.array([0.1, 0.3, 0.3, 0.4]), positive) == 0.875  # one tied pair of the four
    few = walks("outcome", n_traj=cues.MIN_ENDINGS - 1)
    assert cues.ending_auc(few) is None and auto_sign(few) == "cost"  # too few to doubt: read as goals
