"""The transform the data call for: a gain is capped at a quantile of its values on the data, a cost is not."""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from gymnasium import spaces

from sb3_batchirl.data.buffer import DemonstrationBuffer
from sb3_batchirl.features import StateActionFeatures
from sb3_batchirl.irl.batch_irl import BatchIRL
from sb3_batchirl.irl.reward_transform import fit_reward_transform, parse_reward_transform, transformed_reward
from sb3_batchirl.rewards import LEGACY_TAIL_SHARE, TAIL_SHARE, LearnedReward, transition_rewards


def _raw() -> LearnedReward:
    th.manual_seed(0)
    layer = th.nn.Sequential(th.nn.Linear(4, 8), th.nn.Tanh())
    fm = StateActionFeatures(layer, state_dim=8, n_actions=2, state_norm_bound=np.sqrt(8))
    w = np.random.default_rng(0).normal(size=fm.dim)
    return LearnedReward(fm, w / np.linalg.norm(w), gym.make("CartPole-v1").observation_space)


def _demos(terminated: bool, n_traj: int = 20, length: int = 50) -> DemonstrationBuffer:
    rng = np.random.default_rng(1)
    n = n_traj * length
    ends = np.arange(n) % length == length - 1
    walks = np.cumsum(rng.normal(scale=0.02, size=(n_traj, length + 1, 4)), axis=1).astype(np.float32)
    if terminated:  # each ends in a goal: a state of its own kind, so the sign rule reads the ending as one
        walks[:, -1, 0] = 1.0
    return DemonstrationBuffer(
        gym.make("CartPole-v1").observation_space,
        spaces.Discrete(2),
        observations=walks[:, :-1].reshape(n, 4),
        actions=rng.integers(0, 2, size=n),
        next_observations=walks[:, 1:].reshape(n, 4),
        terminations=ends & terminated,
        truncations=ends & (not terminated),
    )


def _values(raw: LearnedReward, demos: DemonstrationBuffer) -> np.ndarray:
    flat = demos.flat()
    return transition_rewards(raw, flat["observations"], flat["actions"], flat["next_observations"])


@pytest.mark.parametrize("quantile", [0.5, 0.9, 1.0])
def test_a_gain_is_capped_at_the_quantile_of_its_values_on_the_data(quantile: float) -> None:
    raw, demos = _raw(), _demos(terminated=False)
    t = fit_reward_transform(raw, demos, cap_quantile=quantile)
    values = _values(raw, demos).astype(np.float64)
    assert t["sign"] == "gain" and t["cap_quantile"] == quantile
    assert t["low"] == pytest.approx(values.min()) and t["high"] == pytest.approx(np.quantile(values, quantile))
    reward = transformed_reward(raw, t)
    flat = demos.flat()
    paid = reward(flat["observations"], flat["actions"], flat["next_observations"]).astype(np.float64)
    # Every step at or above the cap pays the unit; the rest keep their order, on [0, 1].
    expected = (np.minimum(values, t["high"]) - t["low"]) / (t["high"] - t["low"])
    np.testing.assert_allclose(paid, expected, atol=1e-5)
    assert paid.min() == pytest.approx(0.0, abs=1e-6) and paid.max() == pytest.approx(1.0, abs=1e-5)
    assert np.mean(paid >= 1.0 - 1e-5) == pytest.approx(1.0 - quantile, abs=0.01)


def test_a_cost_keeps_its_largest_value_whatever_the_quantile() -> None:
    raw, demos = _raw(), _demos(terminated=True)
    capped, plain = (fit_reward_transform(raw, demos, cap_quantile=q) for q in (0.5, 1.0))
    assert capped == plain and capped["sign"] == "cost" and capped["cap_quantile"] == 1.0
    assert capped["shift"] == capped["high"] >= _values(raw, demos).max() - 1e-6  # the goal states count too


@pytest.mark.parametrize("bad", [0.0, -0.1, 1.5, float("nan"), "0.9", True])
def test_a_bad_cap_quantile_is_refused_naming_it(bad: Any) -> None:
    demos = _demos(terminated=False)
    with pytest.raises(ValueError, match="reward_cap_quantile must be a number in"):
        BatchIRL("MlpPolicy", demos, reward_cap_quantile=bad)
    with pytest.raises(ValueError, match="cap_quantile must be a number in"):
        fit_reward_transform(_raw(), demos, cap_quantile=bad)
    saved = {"shift": 0.0, "scale": 1.0, "sign": "gain", "low": 0.0, "high": 1.0, "tail": "clip"}
    with pytest.raises(ValueError, match="reward_transform's cap_quantile"):
        parse_reward_transform({**saved, "cap_quantile": bad})
    assert parse_reward_transform(saved) == saved  # a file from before the cap: capped at the data's largest value


@pytest.mark.parametrize("terminated", [True, False])
def test_an_explicit_sign_overrides_the_rule_and_centred_has_mean_zero_on_the_data(terminated: bool) -> None:
    raw, demos = _raw(), _demos(terminated=terminated)
    auto = fit_reward_transform(raw, demos)
    assert auto == fit_reward_transform(raw, demos, sign="cost" if terminated else "gain")
    flipped = fit_reward_transform(raw, demos, sign="gain" if terminated else "cost")
    assert flipped["sign"] != auto["sign"]
    t = fit_reward_transform(raw, demos, sign="centred")
    assert t["sign"] == "centred" and t["cap_quantile"] == 1.0 and t["low"] < t["shift"] < t["high"]
    values = _values(raw, demos).astype(np.float64)
    flat = demos.flat()
    paid = transformed_reward(raw, t)(flat["observations"], flat["actions"], flat["next_observations"])
    np.testing.assert_allclose(paid, (values - t["shift"]) / (t["high"] - t["low"]), atol=1e-5)
    if not terminated:  # no goal states: the mean over the steps is the shift
        assert float(np.mean(paid)) == pytest.approx(0.0, abs=1e-5)
    assert paid.max() - paid.min() <= 1.0 + 1e-5 and paid.min() < 0.0 < paid.max()
    soft = transformed_reward(raw, {**t, "tail": "soft"})
    soft_paid = soft(flat["observations"], flat["actions"], flat["next_observations"]).astype(np.float64)
    assert np.all(np.diff(soft_paid[np.argsort(values)]) >= -1e-6)  # the soft tail keeps the order on the data
    if not terminated:
        assert float(np.mean(soft_paid)) == pytest.approx(0.0, abs=1e-5)
    assert parse_reward_transform(t) == t


@pytest.mark.parametrize("bad", ["none", "Cost", None, 1])
def test_a_bad_reward_sign_is_refused_naming_it(bad: Any) -> None:
    demos = _demos(terminated=False)
    with pytest.raises(ValueError, match="reward_sign must be one of"):
        BatchIRL("MlpPolicy", demos, reward_sign=bad)
    with pytest.raises(ValueError, match="reward_sign must be one of"):
        fit_reward_transform(_raw(), demos, sign=bad)
    saved = {"shift": 0.0, "scale": 1.0, "sign": bad, "low": 0.0, "high": 1.0, "tail": "clip"}
    with pytest.raises(ValueError, match="reward_transform's sign must be one of"):
        parse_reward_transform(saved)


@pytest.mark.parametrize("bad", ["Soft", "none", None, 0])
def test_a_bad_reward_tail_is_refused_naming_it(bad: Any) -> None:
    demos = _demos(terminated=False)
    with pytest.raises(ValueError, match="reward_tail must be one of"):
        BatchIRL("MlpPolicy", demos, reward_tail=bad)
    with pytest.raises(ValueError, match="reward_tail must be one of"):
        fit_reward_transform(_raw(), demos, tail=bad)


@pytest.mark.parametrize("terminated", [True, False])
def test_the_tail_changes_only_the_map_below_the_datas_least_value(terminated: bool) -> None:
    demos, raw = _demos(terminated), _raw()
    clip = fit_reward_transform(raw, demos)
    soft = fit_reward_transform(raw, demos, tail="soft")
    assert clip["tail"] == "clip" and soft == {**clip, "tail": "soft"}
    probes = np.random.default_rng(2).normal(scale=3.0, size=(2000, 4)).astype(np.float32)
    values = raw(probes, np.zeros(len(probes), dtype=np.int64)).astype(np.float64)
    far = probes[values < clip["low"] - 1e-3]
    assert len(far), "the probe states should lie below the data's range"
    clipped = transformed_reward(raw, clip)(far, np.zeros(len(far), dtype=np.int64))
    sloped = transformed_reward(raw, soft)(far, np.zeros(len(far), dtype=np.int64))
    floor = -1.0 if clip["sign"] == "cost" else 0.0
    np.testing.assert_allclose(clipped, floor, atol=1e-6)  # flat at the floor
    assert np.all((sloped > floor) & (sloped < floor + TAIL_SHARE))  # above it, inside the tail's share


@pytest.mark.parametrize("terminated", [True, False])
def test_the_soft_tails_share_is_saved_and_an_older_file_keeps_its_own(terminated: bool) -> None:
    demos, raw = _demos(terminated), _raw()
    soft = fit_reward_transform(raw, demos, tail="soft")
    assert soft["tail_share"] == TAIL_SHARE and parse_reward_transform(soft) == soft
    older = {k: v for k, v in soft.items() if k != "tail_share"}  # a file from before version 6
    flat = demos.flat()
    steps = flat["observations"], flat["actions"], flat["next_observations"]
    values = _values(raw, demos).astype(np.float64)
    u = (np.minimum(values, soft["high"]) - soft["low"]) / soft["scale"]
    top = 1.0 if soft["sign"] == "cost" else 0.0
    for transform, share in ((soft, TAIL_SHARE), (older, LEGACY_TAIL_SHARE)):
        paid = transformed_reward(raw, parse_reward_transform(transform))(*steps)  # type: ignore[arg-type]
        np.testing.assert_allclose(paid, share + (1 - share) * u - top, atol=1e-5)  # the data's range: linear
    for bad in (0.0, 1.0, -0.5, float("nan"), "0.25", True):
        with pytest.raises(ValueError, match="tail_share in"):
            parse_reward_transform({**soft, "tail_share": bad})
        with pytest.raises(ValueError, match="tail_share must be a number in"):
            LearnedReward(raw.feature_map, raw.weights, raw.observation_space, clip=(0.0, 1.0), tail_share=bad)
