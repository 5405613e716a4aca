"""The contrast diagnostics benchmark's statistics, on inputs whose answers are known."""

from __future__ import annotations

import numpy as np
import pytest
from gymnasium import spaces

from benchmarks.contrast_diagnostics import _key, auc, markdown_table, row_tail, terminations
from sb3_batchirl.data import DemonstrationBuffer
from sb3_batchirl.irl import contrast as ctr


@pytest.mark.parametrize(
    ("positive", "negative", "expected"),
    [([1.0, 2.0], [0.0], 1.0), ([0.0], [1.0, 2.0], 0.0), ([0.0], [0.0], 0.5), ([0.0, 2.0], [1.0, 1.0], 0.5)],
)
def test_auc_counts_pairs_and_halves_ties(positive: list[float], negative: list[float], expected: float) -> None:
    assert auc(np.array(positive), np.array(negative)) == expected


def _line_demos() -> DemonstrationBuffer:
    """Two trajectories on states 0..3, each walking right and ending by termination at 3 (3 steps each)."""
    obs = np.array([0, 1, 2, 0, 1, 2])
    return DemonstrationBuffer(
        spaces.Discrete(4),
        spaces.Discrete(2),
        observations=obs,
        actions=np.ones(6, dtype=np.int64),
        next_observations=obs + 1,
        terminations=np.array([False, False, True, False, False, True]),
        truncations=np.zeros(6, dtype=bool),
    )


def test_termination_shares_of_the_rollouts_and_of_the_expert() -> None:
    demos = _line_demos()
    settings = ctr.ContrastSettings(horizon=3, n_starts=4, n_members=2)
    # Four roll-outs from data transitions 0, 1, 2, 2: two reach the horizon (steps 0-2), one ends after one step
    # by the disagreement (stopped 1/4), one after one step by termination
    steps = np.array([0, 0, 0, 0, 1, 1, 1, 2, 2])
    starts = np.array([0, 1, 2, 2, 0, 1, 2, 0, 1])
    roll = ctr.ContrastRollouts("random", np.zeros(9), np.zeros(9), np.zeros(9), steps, starts, stopped=0.25)
    out = terminations([roll], demos, demos, settings, seed=0)
    assert out["random"] == pytest.approx(0.25)
    # The expert from transitions 0, 1, 2, 2 ends within 2 steps from 1 and from 2 (twice): 3 of 4
    assert out["expert"] == pytest.approx(0.75)
    assert out["held_out_true"] == pytest.approx(2 / 6)


def test_the_table_has_one_line_per_run() -> None:
    row = {
        "env": "Acrobot-v1",
        "n_demos": 10,
        "seed": 0,
        "overrides": {},
        "basis": "quadratic",
        "sign": "cost",
        "model_expert": -0.5,
        "model_pi0:0.25": -0.6,
        "model_pi0:0.5": -0.7,
        "model_random": -0.8,
        "auc_random": 0.9,
        "model_ordered": True,
        "terminations": {"expert": 0.1, "random": 0.05, "held_out_predicted": 0.01, "held_out_true": 0.02},
    }
    lines = markdown_table([row, {**row, "seed": 1, "sim_expert": -0.5, "sim_expert_eps0.3": -0.6}]).splitlines()
    assert len(lines) == 4 and "-0.500 / -0.600 / -0.700 / -0.800 (0.900)" in lines[2]


def test_a_runs_identity_holds_its_tail_however_it_was_chosen() -> None:
    base = {"env": "Acrobot-v1", "n_demos": 10, "seed": 0}
    older_default = {**base, "overrides": {}}  # made before rows recorded the tail, under the clip default
    chosen = {**base, "overrides": {"reward_tail": "soft"}}  # the soft tail by --set, before rows recorded it
    recorded = {**base, "overrides": {}, "reward_tail": "soft"}  # the soft tail as the default, recorded
    assert (row_tail(older_default), row_tail(chosen), row_tail(recorded)) == ("clip", "soft", "soft")
    assert _key(chosen) == _key(recorded) == ("Acrobot-v1", 10, 0, "{}", "soft", 10) != _key(older_default)
    other = {**base, "overrides": {"contrast_kwargs": {"initial_share": 0.0}}}
    assert _key(other)[3:] == ('{"contrast_kwargs": {"initial_share": 0.0}}', "clip", 10)
    assert "quadratic / cost / soft | 10 " in markdown_table([{**row_fields(), **recorded}]).splitlines()[2]


def test_a_runs_identity_holds_its_simulator_episodes() -> None:
    # A row without the field was made with 10 episodes per policy; more episodes are another run
    older = {"env": "Acrobot-v1", "n_demos": 10, "seed": 0, "overrides": {}, "reward_tail": "soft"}
    assert _key(older)[-1] == 10 and _key({**older, "episodes": 200})[-1] == 200
    sepsis = {**older, "env": "ICU-Sepsis-vaso"}  # no simulator side, no episodes
    assert _key(sepsis)[-1] is None and "| - |" in markdown_table([{**row_fields(), **sepsis}]).splitlines()[2]


def row_fields() -> dict[str, object]:
    """The fields of a table line other than the run's identity."""
    return {
        "basis": "quadratic",
        "sign": "cost",
        "model_expert": -0.5,
        "model_ordered": True,
        "terminations": {"expert": 0.1, "random": 0.05, "held_out_predicted": 0.01, "held_out_true": 0.02},
    }


def test_fixed_horizon_episodes_follow_the_original_then_run_to_the_limit() -> None:
    from benchmarks.reward_ranking import simulator_steps
    from sb3_batchirl.envs.fixed_horizon import FIXED_HORIZON_OF

    # Random on CartPole falls within tens of steps; its fixed-horizon episode replays those steps, then goes on
    short = simulator_steps("CartPole-v1", "random", 1, seed=3)
    long = simulator_steps("CartPole-v1", "random", 1, seed=3, play_in=FIXED_HORIZON_OF["CartPole-v1"])
    n = len(short[0])
    assert n < 100 and len(long[0]) == 500
    for original, fixed in zip(short, long, strict=True):
        np.testing.assert_array_equal(original, fixed[:n])
