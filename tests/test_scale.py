"""What keeps big data within budget: passes done a chunk at a time give what one pass gives, and the caps on what
the learners see leave every size up to the caps untouched (tiny data, chunk sizes and caps shrunk)."""

from __future__ import annotations

import itertools
from typing import Any

import numpy as np
import pytest
import torch as th

import sb3_batchirl.base_class as base_class
import sb3_batchirl.common.policies as common_policies
import sb3_batchirl.features.base as features
import sb3_batchirl.irl.contrast as ctr
import sb3_batchirl.irl.discriminator as disc
import sb3_batchirl.irl.estimators as estimators
import sb3_batchirl.irl.feature_expectations as feature_expectations
import sb3_batchirl.irl.reward_transform as reward_transform
import sb3_batchirl.tril.tril as tril_module
from benchmarks.scale import tiled
from sb3_batchirl import DemonstrationBuffer, load_demonstrations
from sb3_batchirl.common.chunks import ALIGN, even_slices
from sb3_batchirl.rewards import LearnedReward
from sb3_batchirl.tril.tril import TRIL


@pytest.fixture(scope="module")
def demos() -> DemonstrationBuffer:
    return load_demonstrations("MountainCar-v0", n_trajectories=6, seed=0)


@pytest.fixture(scope="module")
def tril(demos: DemonstrationBuffer) -> TRIL:
    return TRIL(demos, max_steps=20, eval_interval=10, seed=0, device="cpu").learn()


@pytest.mark.parametrize(("n", "limit"), [(1, 5), (64, 64), (700_001, 262_144), (1000, 1), (607, 128)])
def test_even_slices_cover_the_rows_in_aligned_even_chunks(n: int, limit: int) -> None:
    slices = even_slices(n, limit)
    sizes = [s.stop - s.start for s in slices]
    assert slices[0].start == 0 and slices[-1].stop == n
    assert all(a.stop == b.start for a, b in itertools.pairwise(slices))
    assert len(slices) <= -(-n // limit)  # never more pieces than needed
    assert all(size % ALIGN == 0 for size in sizes[:-1]) and max(sizes) < limit + ALIGN
    assert even_slices(0, 5) == []


def test_features_in_chunks_equal_one_pass(tril: TRIL, demos: DemonstrationBuffer, monkeypatch: Any) -> None:
    fm = tril.feature_map()
    obs = th.as_tensor(demos.flat()["observations"])
    actions = th.as_tensor(demos.flat()["actions"])
    whole = fm(obs, actions), fm.all_actions(obs), fm.expected(obs, th.full((len(obs), 3), 1 / 3))
    monkeypatch.setattr(features, "CHUNK_ROWS", 100)  # aligned chunks round as one pass
    chunked = fm(obs, actions), fm.all_actions(obs), fm.expected(obs, th.full((len(obs), 3), 1 / 3))
    assert all(th.equal(a, b) for a, b in zip(whole, chunked, strict=True))


def test_mu_e_in_chunks_of_trajectories_equals_one_pass(
    tril: TRIL, demos: DemonstrationBuffer, monkeypatch: Any
) -> None:
    fm = tril.feature_map()
    whole = feature_expectations.expert_feature_expectations(demos, fm, 0.99)
    for rows in (1, 100, 333):  # a chunk smaller than a trajectory, and chunks cutting trajectories
        monkeypatch.setattr(feature_expectations, "_CHUNK_ROWS", rows)
        np.testing.assert_array_equal(feature_expectations.expert_feature_expectations(demos, fm, 0.99), whole)


def test_rewards_and_probabilities_in_chunks_equal_one_pass(
    tril: TRIL, demos: DemonstrationBuffer, monkeypatch: Any
) -> None:
    reward = LearnedReward(tril.feature_map(), np.linspace(-1, 1, tril.feature_map().dim) / 5, demos.observation_space)
    obs = demos.flat()["observations"]
    whole = base_class.relabel_rewards(demos, reward, th.device("cpu")), tril.action_probabilities(obs)
    whole_probs = common_policies.action_probabilities(tril, obs, 3)
    monkeypatch.setattr(base_class, "_REWARD_CHUNK", 50)
    monkeypatch.setattr(common_policies, "CHUNK_ROWS", 50)
    assert th.equal(base_class.relabel_rewards(demos, reward, th.device("cpu")), whole[0])
    np.testing.assert_array_equal(common_policies.action_probabilities(tril, obs, 3), whole_probs)
    with pytest.raises(ValueError, match=f"reward_fn must return {demos.n_transitions} numbers"):
        base_class.relabel_rewards(demos, lambda o, a: np.zeros(len(a) + 1), th.device("cpu"))


def test_tril_evaluates_on_evenly_spaced_validation_rows(demos: DemonstrationBuffer, monkeypatch: Any) -> None:
    train, val = demos.split(seed=0)
    full = TRIL(train, val, seed=0, device="cpu")._val_data
    monkeypatch.setattr(tril_module, "MAX_VALIDATION_TRANSITIONS", 100)
    capped = TRIL(train, val, seed=0, device="cpu")._val_data
    assert full is not None and capped is not None
    stride = -(-val.n_transitions // 100)
    assert len(capped[0]) <= 100 < len(full[0])
    assert all(th.equal(c, f[::stride]) for c, f in zip(capped, full, strict=True))
    monkeypatch.setattr(tril_module, "MAX_VALIDATION_TRANSITIONS", val.n_transitions)  # at the cap: all of it
    at_cap = TRIL(train, val, seed=0, device="cpu")._val_data
    assert at_cap is not None and all(th.equal(a, f) for a, f in zip(at_cap, full, strict=True))


def test_subsample_transitions_keeps_whole_trajectories(demos: DemonstrationBuffer) -> None:
    assert demos.subsample_transitions(demos.n_transitions) is demos
    lengths = dict(zip(demos.trajectory_ids.tolist(), demos.trajectory_lengths().tolist(), strict=True))
    part = demos.subsample_transitions(demos.n_transitions // 2, seed=3)
    assert part.n_transitions <= demos.n_transitions // 2 and part.n_trajectories >= 1
    assert list(part.trajectory_ids) == sorted(part.trajectory_ids)  # in their original order
    assert all(lengths[int(i)] == n for i, n in zip(part.trajectory_ids, part.trajectory_lengths(), strict=True))
    assert list(demos.subsample_transitions(demos.n_transitions // 2, seed=3).trajectory_ids) == list(
        part.trajectory_ids
    )
    assert demos.subsample_transitions(1).n_trajectories == 1  # one trajectory, however long
    with pytest.raises(ValueError, match="max_transitions"):
        demos.subsample_transitions(0)


def test_dsfn_sees_at_most_its_caps(tril: TRIL, demos: DemonstrationBuffer, monkeypatch: Any) -> None:
    train, val = demos.split(seed=0)
    kwargs: dict[str, Any] = {"max_steps": 1}
    make = estimators.make_estimator
    uncapped = make("dsfn", train, val, tril.feature_map(), 0.99, 0, th.device("cpu"), kwargs, tril)
    assert len(uncapped.train.obs) == train.n_transitions and len(uncapped.val.obs) == val.n_transitions
    monkeypatch.setattr(estimators, "DSFN_MAX_TRAIN_TRANSITIONS", train.n_transitions // 2)
    monkeypatch.setattr(estimators, "DSFN_MAX_VALIDATION_TRANSITIONS", val.n_transitions - 1)
    capped = make("dsfn", train, val, tril.feature_map(), 0.99, 0, th.device("cpu"), kwargs, tril)
    assert 0 < len(capped.train.obs) <= train.n_transitions // 2
    assert 0 < len(capped.val.obs) < val.n_transitions  # whole trajectories: at least one of the two
    again = make("dsfn", train, val, tril.feature_map(), 0.99, 0, th.device("cpu"), kwargs, tril)
    assert th.equal(again.train.obs, capped.train.obs)  # the same draw every time (a resumed run rebuilds it)


def test_contrast_fits_see_at_most_their_cap_and_all_data_below_it(
    tril: TRIL, demos: DemonstrationBuffer, monkeypatch: Any
) -> None:
    train, val = demos.split(seed=0)
    seen: dict[str, list[int]] = {"dynamics": [], "discriminator": []}
    fit, weights = ctr.fit_dynamics, disc.discriminator_weights

    def fit_spy(buffer: DemonstrationBuffer, *args: Any, **kwargs: Any) -> Any:
        seen["dynamics"].append(buffer.n_transitions)
        return fit(buffer, *args, **kwargs)

    def weights_spy(rollouts: Any, buffer: DemonstrationBuffer, *args: Any, **kwargs: Any) -> Any:
        seen["discriminator"].append(buffer.n_transitions)
        return weights(rollouts, buffer, *args, **kwargs)

    monkeypatch.setattr(ctr, "fit_dynamics", fit_spy)
    monkeypatch.setattr(disc, "discriminator_weights", weights_spy)

    def run(cap: int) -> np.ndarray:
        settings = ctr.ContrastSettings(n_starts=20, horizon=3, dynamics_features=16, max_fit_transitions=cap)
        return disc.fit_discriminator(ctr.DEFAULT_CONTRAST, train, val, tril.policy, tril.feature_map(), settings, 0)[0]

    whole, at_cap = run(10**9), run(train.n_transitions)
    np.testing.assert_array_equal(whole, at_cap)  # up to the cap: every transition, the same weights
    assert seen["dynamics"] == seen["discriminator"] == [train.n_transitions] * 2
    small = train.n_transitions // 2
    capped, again = run(small), run(small)
    assert 0 < seen["dynamics"][-1] == seen["discriminator"][-1] <= small  # the same seeded draw for both fits
    np.testing.assert_array_equal(capped, again)


def test_contrast_calibrates_on_at_most_the_cap_of_held_out_rows(tril: TRIL, demos: DemonstrationBuffer) -> None:
    train, val = demos.split(seed=0)
    model = ctr.fit_dynamics(train, 2, 0, n_features=8)
    calls: list[int] = []

    class Spy:
        def step(self, obs: np.ndarray, actions: np.ndarray, generator: np.random.Generator) -> Any:
            calls.append(len(obs))
            return model.step(obs, actions, generator)

    for cap in (val.n_transitions, val.n_transitions - 1):
        settings = ctr.ContrastSettings(n_starts=5, horizon=2, max_fit_transitions=cap)
        ctr.rollout_contrast(["random"], train, val, tril.policy, settings, 0, model=Spy())
    assert calls[0] == val.n_transitions  # the first step of each call is the calibration pass
    # (calls[1] is the first call's one roll-out step); whole trajectories: at least one of the two
    assert 0 < calls[2] < val.n_transitions


def test_reward_transform_in_chunks_equals_one_pass(tril: TRIL, demos: DemonstrationBuffer, monkeypatch: Any) -> None:
    reward = LearnedReward(tril.feature_map(), np.linspace(-1, 1, tril.feature_map().dim) / 5, demos.observation_space)
    whole = reward_transform.fit_reward_transform(reward, demos)
    monkeypatch.setattr(reward_transform, "CHUNK_ROWS", 100)
    assert reward_transform.fit_reward_transform(reward, demos) == whole


def test_tiled_data_repeat_whole_trajectories_and_cut_the_last(demos: DemonstrationBuffer) -> None:
    n = 2 * demos.n_transitions + 7
    big = tiled(demos, n)
    assert big.n_transitions == n and big.n_trajectories == 2 * demos.n_trajectories + 1
    np.testing.assert_array_equal(big.flat()["observations"][: demos.n_transitions], demos.flat()["observations"])
    assert big.flat()["truncations"][-1] and not big.traj_terminated[-1]  # the cut copy ends by time limit
    assert big.trajectory_lengths()[-1] == 7
