"""Feature maps that say what they are: ``config()`` plus ``state_dict()`` rebuild them, with no env id or data."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch as th
from gymnasium import spaces

from sb3_batchirl import TRIL, load_demonstrations
from sb3_batchirl.features import (
    HANDMADE_BASES,
    STATE_FEATURES,
    StateActionFeatures,
    feature_map_from_config,
    handmade_feature_map,
    quadratic_feature_map,
    random_fourier_basis,
    register_handmade_basis,
)
from sb3_batchirl.tril.policies import StateEncoder

OBS = th.as_tensor(np.random.default_rng(0).uniform(-1, 1, size=(16, 2)), dtype=th.float32)


def _round_trip(fm: StateActionFeatures) -> StateActionFeatures:
    """Through JSON and a state dict, as a model file carries the map."""
    config = json.loads(json.dumps(fm.config()))
    return feature_map_from_config(config, {k: v.clone() for k, v in fm.state_dict().items()})


def _assert_same_map(got: StateActionFeatures, want: StateActionFeatures, obs: th.Tensor) -> None:
    assert type(got) is type(want) and got.dim == want.dim and got.n_actions == want.n_actions
    assert got.scale == want.scale
    actions = th.arange(len(obs)) % want.n_actions
    assert th.equal(got(obs, actions), want(obs, actions))
    assert th.equal(got.all_actions(obs), want.all_actions(obs))


def test_every_builtin_kind_round_trips_bit_exactly() -> None:
    demos = load_demonstrations("MountainCar-v0", n_trajectories=2, seed=0)
    gaussian = handmade_feature_map("MountainCar-v0", n_actions=3)
    grid_by_space = handmade_feature_map(spaces.Box(-1, 1, (2,)), demos, seed=3)  # 2-d bounded: a Gaussian grid
    fourier_by_id = handmade_feature_map("CartPole-v1", load_demonstrations("CartPole-v1", n_trajectories=2), seed=3)
    tril = TRIL(demos, seed=0, device="cpu", max_steps=2, eval_interval=2, hidden_sizes=(8,), features_dim=4)
    learned = tril.learn().feature_map()
    assert [fm.config()["state_features"]["kind"] for fm in (gaussian, grid_by_space, fourier_by_id, learned)] == [
        "gaussian_grid",
        "gaussian_grid",
        "random_fourier",
        "tril_encoder",
    ]
    assert learned.config()["layout"] == "concat" and gaussian.config()["layout"] == "product"
    for fm in (gaussian, grid_by_space, learned):
        _assert_same_map(_round_trip(fm), fm, OBS)
    cartpole_obs = th.as_tensor(np.random.default_rng(1).normal(size=(8, 4)), dtype=th.float32)
    _assert_same_map(_round_trip(fourier_by_id), fourier_by_id, cartpole_obs)


def test_the_quadratic_basis_is_exact_named_and_round_trips() -> None:
    obs = np.array([[1.0, 2.0], [3.0, 6.0]])  # mean (2, 4), std (1, 2): z = (-1, -1) and (1, 1)
    fm = quadratic_feature_map(obs, n_actions=2)
    state = fm.state_features
    got = state(th.as_tensor(obs, dtype=th.float32))
    expected = th.tensor([[-1.0, -1.0, 1.0, 1.0, 1.0], [1.0, 1.0, 1.0, 1.0, 1.0]])  # z0, z1, z0^2, z0 z1, z1^2
    assert th.allclose(got, expected) and state.norm_bound == pytest.approx(5**0.5, rel=1e-6)
    assert state.feature_names() == ["s0", "s1", "s0*s0", "s0*s1", "s1*s1"]
    assert fm.dim == 5 + 2 and fm.config()["state_features"]["kind"] == "quadratic"
    _assert_same_map(_round_trip(fm), fm, OBS)


def test_a_registered_basis_is_used_and_recorded(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(HANDMADE_BASES, "MountainCar-v0", random_fourier_basis)  # a user's choice for the id
    demos = load_demonstrations("MountainCar-v0", n_trajectories=2, seed=0)
    fm = handmade_feature_map("MountainCar-v0", demos, seed=1)
    assert fm.config()["state_features"]["kind"] == "random_fourier" and fm.dim == 300
    monkeypatch.delitem(HANDMADE_BASES, "MountainCar-v0")  # the file needs no registry entry to be read back
    _assert_same_map(_round_trip(fm), fm, OBS)
    with pytest.raises(TypeError, match="register_handmade_basis"):
        register_handmade_basis("MyEnv-v0", "not callable")  # type: ignore[arg-type]


def test_configs_that_do_not_fit_the_tensors_are_refused_before_building() -> None:
    fm = handmade_feature_map(spaces.Box(-1, 1, (3,)), load_demonstrations("MountainCar-v0", n_trajectories=2))
    config, state = fm.config(), fm.state_dict()
    huge = {**config, "state_features": {**config["state_features"], "obs_dim": 2**40}}  # 2**47 floats if built
    with pytest.raises(ValueError, match="implies tensors"):
        feature_map_from_config(huge, state)
    with pytest.raises(ValueError, match=r"unknown state-feature kind 'mine'.*register_state_features"):
        feature_map_from_config({**config, "state_features": {"kind": "mine"}}, state)
    with pytest.raises(ValueError, match="not a feature-map config"):
        feature_map_from_config({**config, "layout": "diagonal"}, state)
    with pytest.raises(ValueError, match="state_dim"):
        feature_map_from_config({**config, "state_dim": 7}, state)
    assert STATE_FEATURES["tril_encoder"] is StateEncoder


def test_an_unregistered_basis_cannot_be_described() -> None:
    fm = StateActionFeatures(th.nn.Identity(), 2, 2, 1.0)
    with pytest.raises(TypeError, match="register_state_features"):
        fm.config()
