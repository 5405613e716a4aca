"""The reward-ranking benchmark: epsilon-expert roll-outs, the ranking rule, the table, a tiny run."""

from __future__ import annotations

import numpy as np
import pytest

from benchmarks import reward_ranking
from benchmarks import transfer_plots as results


class Always:
    def predict(self, obs, deterministic=True):
        return np.array(1), None


def test_epsilon_policy() -> None:
    assert all(reward_ranking.EpsilonPolicy(Always(), 3, 0.0, seed=0)(None) == 1 for _ in range(50))
    random = reward_ranking.EpsilonPolicy(None, 3, 1.0, seed=0)
    counts = np.bincount([random(None) for _ in range(3000)], minlength=3)
    assert np.all(np.abs(counts / 3000 - 1 / 3) < 0.03)
    eps = reward_ranking.EpsilonPolicy(Always(), 3, 0.3, seed=1)
    mixed = [eps(None) for _ in range(3000)]
    assert np.mean(np.asarray(mixed) != 1) == pytest.approx(0.3 * 2 / 3, abs=0.03)  # random draws may pick 1 too
    with pytest.raises(ValueError, match="epsilon"):
        reward_ranking.EpsilonPolicy(None, 3, 0.5, seed=0)


def test_ranking_rule_and_table() -> None:
    rows = [
        {
            "source": "learned",
            "env": "E",
            "n_demos": 10,
            "reward_expert": 3,
            "reward_expert_30pct_random": 2,
            "reward_random": 1,
        },
        {
            "source": "learned",
            "env": "E",
            "n_demos": 10,
            "reward_expert": 1,
            "reward_expert_30pct_random": 2,
            "reward_random": 0,
        },
    ]  # the rule is strict at both steps
    for row in rows:
        row["ranked"] = reward_ranking.ranked(row)
    assert [r["ranked"] for r in rows] == [True, False]
    table = reward_ranking.markdown_table(rows)
    assert "| learned | E | 10 | 2 | 2.000 | 2.000 | 0.500 | 1/2 |" in table and "Ranked in 1 of 2 models." in table


def test_tiny_run_writes_rows_and_resumes(tmp_path, capsys) -> None:
    argv = [
        "--quick",
        "--envs",
        "CartPole-v1",
        "--n-demos",
        "2",
        "--seeds",
        "0",
        "--episodes",
        "1",
        "--out",
        str(tmp_path),
    ]
    reward_ranking.main(argv)
    (row,) = results.read_rows(tmp_path / "ranking.csv")
    assert row["ranked"] in ("True", "False") and np.isfinite(float(row["reward_random"]))
    capsys.readouterr()
    reward_ranking.main(argv)
    assert "0 models to rank" in capsys.readouterr().out
