"""The ICU-Sepsis reward benchmark: reward tables on the model's observations, and a quick run end to end."""

from __future__ import annotations

import importlib.util
import json

import numpy as np
import pytest

from benchmarks import sepsis_reward
from benchmarks.transfer_rewards import ConstantReward
from sb3_batchirl.envs import sepsis

pytestmark = pytest.mark.skipif(importlib.util.find_spec("icu_sepsis") is None, reason="icu-sepsis not installed")


class FluidAware:
    """R(s, a) = the fluid bin of the observation (last column) plus a tenth of the vaso action: known tables."""

    def __call__(self, observations: np.ndarray, actions: np.ndarray) -> np.ndarray:
        return (np.asarray(observations)[:, -1] + 0.1 * np.asarray(actions)).astype(np.float32)

    def all_actions(self, observations: np.ndarray) -> np.ndarray:
        obs = np.asarray(observations)
        return np.stack([self(obs, np.full(len(obs), a)) for a in range(5)], axis=1)


def test_reward_tables_follow_the_joint_action_index() -> None:
    model = sepsis.load_sepsis_model()
    demos = sepsis_reward.cohort(30, 0, True, "vaso")
    table = sepsis_reward.reward_table(FluidAware(), "state_action", demos, model, "vaso", True)
    f, v = np.divmod(np.arange(25), 5)
    np.testing.assert_allclose(table, np.tile(f + 0.1 * v, (713, 1)), rtol=1e-6)  # R(s, 5 f + v) = f + v / 10
    joint = sepsis_reward.cohort(30, 0, True, "joint")
    const = sepsis_reward.reward_table(ConstantReward(-1.0, 25), "state_action", joint, model, "joint", True)
    assert const.shape == (713, 25) and np.all(const == -1.0)
    with pytest.raises(ValueError, match="shaped"):
        sepsis_reward.reward_table(FluidAware(), "shaped", demos, model, "vaso", True)


def test_a_rows_sign_and_basis_are_what_its_run_chose() -> None:
    recorded = {"overrides": {}, "reward_sign": "centred", "reward_basis": "tril_encoder"}
    assert sepsis_reward.choices(recorded) == "centred / phi"  # phi is whatever feature map the IRL ran on
    assert sepsis_reward.choices({**recorded, "reward_basis": "quadratic"}) == "centred / quadratic"
    assert sepsis_reward.choices({"overrides": {}}) == "cost / quadratic"  # made before the cues: what auto chose
    older = {"overrides": {"reward_sign": "centred", "contrast_kwargs": {"discriminator_features": "phi"}}}
    assert sepsis_reward.choices(older) == "centred / phi"
    assert sepsis_reward.choices({"source": "red"}) == "-"  # not a BatchIRL row


@pytest.mark.slow
def test_quick_run_end_to_end(tmp_path) -> None:
    out = tmp_path / "sepsis"
    sepsis_reward.main(["--quick", "--controls", "vaso", "joint", "--rewards", "sign", "red", "--out", str(out)])
    record = json.loads((out / "sepsis_reward.json").read_text())
    assert len(record["runs"]) == 4 and len((out / "runs.jsonl").read_text().splitlines()) == 4
    for row in record["runs"]:
        assert 0.5 < row["optimal_survival"] < 0.9 and row["R_optimal"] >= row["R_clinicians"] - 1e-9
    assert record["references"]["joint"]["optimal"]["survival"] == pytest.approx(0.88, abs=0.01)
    sign = [r for r in record["runs"] if r["source"] == "sign"]
    assert all(r["mode"] == "-" and r["R_per_step_clinicians"] == pytest.approx(-1.0) for r in sign)
    table = (out / "table.md").read_text()
    # a constant ranks nothing (no sign or basis, no tail)
    assert "| vaso (5) | sign | - | - | - | 1 |" in table and "0/1 |" in table
    (out / "table.md").unlink()
    sepsis_reward.main(["--quick", "--report-only", "--out", str(out)])  # runs nothing, tabulates every run
    assert (out / "table.md").read_text() == table
