"""DSFN's model rows: with an exact transition model, off-support actions are valued like the closed form."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
import torch as th

from benchmarks.dsfn_iterates import simulator_model
from sb3_batchirl import TRIL, BatchIRL, load_demonstrations
from sb3_batchirl.data import DemonstrationBuffer
from sb3_batchirl.dsfn import DSFN
from sb3_batchirl.dsfn.model_rows import with_model_rows
from sb3_batchirl.dsfn.policies import transition_tensors
from tests.test_batch_irl import TINY
from tests.test_dsfn import (
    EXPERT,
    FAST,
    GAMMA,
    N_ACTIONS,
    N_STATES,
    NEXT_STATE,
    TARGET_PROBS,
    all_phi,
    closed_form,
    max_relative_error,
    onehot_features,
    table_policy,
)
from tests.test_dsfn import expert_only_buffer as expert_only_data


def expert_only_buffer() -> DemonstrationBuffer:
    return expert_only_data(n_episodes=40)


def exact_model(obs: np.ndarray, actions: np.ndarray) -> np.ndarray:
    return NEXT_STATE[np.asarray(obs), np.asarray(actions)]


@pytest.mark.parametrize("model", [None, exact_model], ids=["data_only", "exact_model"])
def test_exact_model_recovers_off_support_successor_features(model) -> None:
    features = onehot_features()
    never_terminal = np.zeros((N_STATES, N_ACTIONS), dtype=bool)
    truth = closed_form(NEXT_STATE, never_terminal, TARGET_PROBS, all_phi(features, N_STATES))
    dsfn = DSFN(
        expert_only_buffer(),
        features,
        gamma=GAMMA,
        max_steps=2000,
        patience=100,
        seed=0,
        transition_model=model,
        **FAST,
    )
    result = dsfn.evaluate(table_policy(TARGET_PROBS))
    error = max_relative_error(dsfn.mu_all(np.arange(N_STATES)), truth)
    if model is None:  # the data alone say nothing about the untaken actions: far off (89% when measured)
        assert error > 0.3
    else:
        assert error <= 0.05
    assert result.off_support_mass > 0.2  # the policy does leave the data's support (a quarter of its mass)


def test_model_rows_follow_the_data_rows() -> None:
    buffer = expert_only_buffer()
    features = onehot_features()
    split = transition_tensors(buffer, features, th.device("cpu"))
    raw = buffer.flat()["observations"]
    extended = with_model_rows(split, raw, exact_model, features, buffer.observation_space)
    n = len(split.obs)
    assert len(extended.obs) == n * N_ACTIONS  # one extra row per untaken action
    assert (extended.obs[:n] == split.obs).all() and (extended.actions[:n] == split.actions).all()
    model_actions = extended.actions[n:].numpy()
    np.testing.assert_array_equal(model_actions, 1 - EXPERT[raw])  # the other action of each row's state
    np.testing.assert_array_equal(extended.raw_next_obs[n:], NEXT_STATE[raw, 1 - EXPERT[raw]])
    assert float(extended.next_known[n:].sum()) == 0.0 and float(extended.nonterminal[n:].min()) == 1.0


@pytest.mark.parametrize("bad", [lambda o, a: np.zeros((len(o), 3)), lambda o, a: np.full(len(o), np.nan)])
def test_a_model_with_the_wrong_output_is_refused(bad) -> None:
    with pytest.raises(ValueError, match="transition model must return finite next observations"):
        DSFN(expert_only_buffer(), onehot_features(), gamma=GAMMA, transition_model=bad, **FAST)


def test_tril_transition_model_predicts_the_data_next_states() -> None:
    demos = load_demonstrations("MountainCar-v0", n_trajectories=4, seed=0)
    tril = TRIL(demos, seed=0, device="cpu", max_steps=400, eval_interval=200).learn()
    flat = demos.flat()
    predicted = tril.transition_model()(flat["observations"], flat["actions"])
    assert predicted.shape == flat["next_observations"].shape
    spread = flat["next_observations"].std(axis=0)
    # a short fit already tracks s' far better than the spread of next states
    assert np.all(np.sqrt(((predicted - flat["next_observations"]) ** 2).mean(axis=0)) < 0.5 * spread)


def test_batchirl_takes_the_tril_model_by_name_and_saves_it_by_name(tmp_path) -> None:
    demos = load_demonstrations("MountainCar-v0", n_trajectories=4, seed=0)
    kwargs = {**TINY, "estimator_kwargs": {**TINY["estimator_kwargs"], "transition_model": "tril"}}
    model = BatchIRL("MlpPolicy", demos, seed=0, device="cpu", **kwargs).learn()
    assert model.run_state.estimator.support_weight == 0.0  # the model rows value untaken actions, not the prior
    assert len(model.run_state.estimator.train.obs) == 3 * len(model.run_state.train.flat()["observations"])
    model.save(tmp_path / "m.zip")
    loaded = BatchIRL.load(tmp_path / "m.zip", device="cpu")
    assert loaded.estimator_kwargs["transition_model"] == "tril"
    obs = demos.flat()["observations"][:32]
    np.testing.assert_array_equal(loaded.predict(obs)[0], model.predict(obs)[0])


def test_an_unknown_transition_model_name_is_refused() -> None:
    demos = load_demonstrations("MountainCar-v0", n_trajectories=2, seed=0)
    kwargs = {**TINY, "estimator_kwargs": {**TINY["estimator_kwargs"], "transition_model": "sim"}}
    with pytest.raises(ValueError, match='BatchIRL takes transition_model="tril"'):
        BatchIRL("MlpPolicy", demos, seed=0, device="cpu", **kwargs).learn()


def test_simulator_model_steps_from_the_given_states() -> None:
    model = simulator_model("CartPole-v1")
    env = gym.make("CartPole-v1")
    first, _ = env.reset(seed=3)
    want, *_ = env.step(1)
    got = model(first[None], np.array([1]))
    np.testing.assert_allclose(got[0], want, rtol=1e-6)
