"""Tests for TRIL (:mod:`sb3_batchirl.tril`): learning, early stopping, SB3 integration, files, determinism."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from gymnasium import spaces
from stable_baselines3 import DQN
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.monitor import Monitor

from sb3_batchirl.common.preprocessing import obs_array_to_tensor
from sb3_batchirl.common.save_util import ModelFileError, save_archive
from sb3_batchirl.data.buffer import DemonstrationBuffer
from sb3_batchirl.features import StateActionFeatures
from sb3_batchirl.tril import TRIL, ObservationNormalizer, TRILFeaturesExtractor, TRILNetwork, TRILPolicy

TOY_BOX = spaces.Box(low=-1.0, high=1.0, shape=(3,), dtype=np.float32)
CARTPOLE_BOX = gym.make("CartPole-v1").observation_space
SMALL = dict(hidden_sizes=(32, 32), features_dim=8, transition_hidden=16)


def rule_buffer(
    obs_space: spaces.Box = TOY_BOX, n_traj: int = 10, length: int = 30, seed: int = 0
) -> DemonstrationBuffer:
    """Noisy random-walk trajectories whose expert action is ``a = (s[0] > 0)``."""
    rng = np.random.default_rng(seed)
    dim, obs, acts, nxt = obs_space.shape[0], [], [], []
    for _ in range(n_traj):
        states = [rng.uniform(-0.2, 0.2, size=dim)]
        for _ in range(length):
            states.append(np.clip(0.7 * states[-1] + rng.normal(0.0, 0.03, size=dim), -0.2, 0.2))
        states = np.asarray(states, dtype=np.float32)
        obs.append(states[:-1])
        acts.append((states[:-1, 0] > 0).astype(np.int64))
        nxt.append(states[1:])
    ends = np.zeros(n_traj * length, dtype=bool)
    ends[length - 1 :: length] = True
    return DemonstrationBuffer(
        obs_space,
        spaces.Discrete(2),
        observations=np.concatenate(obs),
        actions=np.concatenate(acts),
        next_observations=np.concatenate(nxt),
        terminations=np.zeros_like(ends),
        truncations=ends,
    )


@pytest.fixture(scope="module")
def trained() -> TRIL:
    return TRIL(rule_buffer(), seed=0, learning_rate=3e-3, max_steps=300, eval_interval=100, **SMALL).learn()


@pytest.fixture(scope="module")
def cartpole_tril() -> TRIL:
    return TRIL(rule_buffer(CARTPOLE_BOX), seed=1, learning_rate=3e-3, max_steps=200, eval_interval=100).learn()


def test_learns_known_rule(trained: TRIL) -> None:
    assert trained.num_steps == 300
    assert [r["step"] for r in trained.history] == [100, 200, 300]
    assert set(trained.history[0]) >= {"step", "train_loss", "val_loss", "val_accuracy"}
    assert trained.history[-1]["val_accuracy"] > 0.95
    assert trained.validation_accuracy(rule_buffer(seed=7)) > 0.95
    assert isinstance(trained.policy, TRILPolicy)


def test_early_stopping_restores_best_weights() -> None:
    # The next-state noise puts a floor under the validation loss, so progress stalls within a few hundred steps.
    tril = TRIL(rule_buffer(), seed=0, learning_rate=3e-3, max_steps=20_000, eval_interval=50, patience=2)
    tril.learn()
    assert tril.stopped_early and tril.num_steps < 20_000
    best = min(tril.history, key=lambda r: r["val_loss"])
    assert tril.best_step == best["step"] < tril.num_steps
    assert tril._evaluate(tril._val_data)["val_loss"] == pytest.approx(best["val_loss"], rel=1e-6)


def test_same_seed_same_weights_other_seed_differs() -> None:
    buffer = rule_buffer()
    runs = [TRIL(buffer, seed=s, max_steps=60, eval_interval=30, **SMALL).learn() for s in (3, 3, 4)]
    first, second, other = (r.network.state_dict() for r in runs)
    assert all(th.equal(first[k], second[k]) for k in first)
    assert runs[0].history == runs[1].history
    assert not th.equal(first["action_head.weight"], other["action_head.weight"])


def test_transition_weight_zero_trains_no_transition_channel() -> None:
    tril = TRIL(rule_buffer(), seed=0, transition_weight=0.0, learning_rate=3e-3, max_steps=300, eval_interval=100)
    before = {k: v.clone() for k, v in tril.network.transition_net.state_dict().items()}
    tril.learn()
    assert all(th.equal(before[k], v) for k, v in tril.network.transition_net.state_dict().items())
    assert tril.history[-1]["val_loss"] == tril.history[-1]["val_ce"]
    assert tril.history[-1]["val_accuracy"] > 0.9


def test_predict_shapes_and_probabilities(trained: TRIL) -> None:
    obs = np.random.default_rng(0).uniform(-0.2, 0.2, size=(5, 3)).astype(np.float32)
    action, state = trained.predict(obs[0])
    assert np.shape(action) == () and state is None
    actions, _ = trained.predict(obs)
    np.testing.assert_array_equal(actions, (obs[:, 0] > 0).astype(np.int64))
    probs = trained.action_probabilities(obs)
    assert probs.shape == (5, 2) and np.allclose(probs.sum(axis=1), 1.0)
    np.testing.assert_array_equal(probs.argmax(axis=1), actions)
    sampled, _ = trained.predict(obs, deterministic=False)
    assert set(sampled.tolist()) <= {0, 1}


@pytest.mark.parametrize("bad", [np.zeros(4), np.zeros((2, 5)), np.zeros((2, 3, 1))])
def test_wrong_observation_shape_raises(trained: TRIL, bad: np.ndarray) -> None:
    with pytest.raises(ValueError, match="observation shape"):
        trained.predict(bad)
    with pytest.raises(ValueError, match="observation shape"):
        trained.action_probabilities(bad)


def test_save_load_identical_predictions(trained: TRIL, tmp_path) -> None:
    trained.save(tmp_path / "tril")
    loaded = TRIL.load(tmp_path / "tril.zip", device="cpu")
    obs = np.random.default_rng(1).uniform(-1, 1, size=(64, 3)).astype(np.float32)
    np.testing.assert_array_equal(loaded.action_probabilities(obs), trained.action_probabilities(obs))
    np.testing.assert_array_equal(loaded.predict(obs)[0], trained.predict(obs)[0])
    flat = th.as_tensor(obs)
    assert th.equal(loaded.state_features()(flat), trained.state_features()(flat))
    assert loaded.history == trained.history and loaded.best_step == trained.best_step
    assert loaded.hidden_sizes == [32, 32] and loaded.transition_weight == 1.4
    with pytest.raises(RuntimeError, match="without data"):
        loaded.learn()
    save_archive(tmp_path / "other.zip", {"kind": "DSFN"}, {})
    with pytest.raises(ModelFileError, match="not 'TRIL'"):
        TRIL.load(tmp_path / "other.zip")


def test_feature_map_and_state_features(trained: TRIL) -> None:
    obs = obs_array_to_tensor(rule_buffer(seed=3).flat()["observations"], TOY_BOX, th.device("cpu"))
    phi = trained.feature_map()
    assert isinstance(phi, StateActionFeatures) and phi.dim == 8 + 2
    feats = phi(obs, th.zeros(len(obs), dtype=th.long))
    assert feats.shape == (len(obs), 10) and float(feats.norm(dim=1).max()) <= 1.0
    copy_ = trained.state_features()
    assert not any(p.requires_grad for p in copy_.parameters())
    with th.no_grad():
        copy_.mlp[0].weight.add_(1.0)  # a copy: changing it leaves the model alone
    assert not th.equal(copy_(obs), trained.network.features(obs))


def test_features_extractor_frozen_and_trainable(trained: TRIL) -> None:
    kwargs = trained.features_extractor_kwargs()
    frozen = TRILFeaturesExtractor(TOY_BOX, **kwargs)
    assert frozen.features_dim == 8 and not any(p.requires_grad for p in frozen.parameters())
    obs = th.rand(6, 3)
    with th.no_grad():
        assert th.equal(frozen(obs), trained.network.features(obs))
    tuned = TRILFeaturesExtractor(TOY_BOX, **{**kwargs, "freeze": False})
    tuned(obs).sum().backward()
    assert all(p.requires_grad and p.grad is not None for p in tuned.parameters())
    blank = TRILFeaturesExtractor(TOY_BOX, hidden_sizes=[32, 32], features_dim=8)  # a loader's path
    blank.load_state_dict(frozen.state_dict())
    assert th.equal(blank(obs), frozen(obs))


def test_features_extractor_inside_dqn(cartpole_tril: TRIL) -> None:
    env = gym.make("CartPole-v1")
    kwargs = cartpole_tril.features_extractor_kwargs()
    policy_kwargs = dict(
        features_extractor_class=TRILFeaturesExtractor, features_extractor_kwargs=kwargs, net_arch=[16]
    )
    model = DQN("MlpPolicy", env, policy_kwargs=policy_kwargs, learning_starts=32, batch_size=16, seed=0, device="cpu")
    head = model.q_net.q_net[0].weight.detach().clone()
    model.learn(total_timesteps=64)
    assert not th.equal(model.q_net.q_net[0].weight, head)  # DQN did train its head...
    for extractor in (model.q_net.features_extractor, model.q_net_target.features_extractor):
        assert isinstance(extractor, TRILFeaturesExtractor)
        for key, value in kwargs["trunk_state"].items():  # ...and left the frozen trunk alone
            assert th.equal(extractor.encoder.state_dict()[key], value)
    obs = th.as_tensor(env.reset(seed=0)[0]).unsqueeze(0)
    assert model.q_net(obs).shape == (1, 2)


def test_evaluate_policy_on_cartpole(cartpole_tril: TRIL) -> None:
    mean, _ = evaluate_policy(cartpole_tril, Monitor(gym.make("CartPole-v1")), n_eval_episodes=1)
    assert 1 <= mean <= 500
    mean, _ = evaluate_policy(cartpole_tril.policy, Monitor(gym.make("CartPole-v1")), n_eval_episodes=1)
    assert 1 <= mean <= 500


def test_discrete_observations_and_shifted_actions() -> None:
    obs = np.tile(np.arange(6), 20)
    acts = 1 + obs % 2  # actions in Discrete(2, start=1)
    ends = np.zeros(len(obs), dtype=bool)
    ends[5::6] = True
    buffer = DemonstrationBuffer(
        spaces.Discrete(6),
        spaces.Discrete(2, start=1),
        observations=obs,
        actions=acts,
        next_observations=np.tile(np.r_[np.arange(1, 6), 0], 20),
        terminations=ends,
        truncations=np.zeros_like(ends),
    )
    tril = TRIL(buffer, seed=0, learning_rate=1e-2, max_steps=200, eval_interval=100, **SMALL).learn()
    np.testing.assert_array_equal(tril.predict(np.arange(6))[0], 1 + np.arange(6) % 2)
    with pytest.raises(ValueError, match=r"\[0, 6\)"):
        tril.predict(np.array([7]))


def test_accepts_sb3_replay_buffer_and_validation_buffer() -> None:
    demo = rule_buffer().flat()
    rb = ReplayBuffer(len(demo["actions"]), TOY_BOX, spaces.Discrete(2), device="cpu")
    for k in range(len(demo["actions"])):
        done = demo["truncations"][k]
        rb.add(demo["observations"][k], demo["next_observations"][k], demo["actions"][k], 0.0, done, [{}])
    tril = TRIL(rb, validation_buffer=rule_buffer(seed=5), seed=0, max_steps=10, eval_interval=10, **SMALL).learn()
    assert tril.history[0]["step"] == 10
    with pytest.raises(ValueError, match="validation_buffer has spaces"):
        TRIL(rule_buffer(), validation_buffer=rule_buffer(CARTPOLE_BOX), **SMALL)


def test_invalid_arguments() -> None:
    buffer = rule_buffer(n_traj=3, length=5)
    with pytest.raises(TypeError, match="learning_rat"):
        TRIL(buffer, learning_rat=1e-3)
    with pytest.raises(ValueError, match="batch_size"):
        TRIL(buffer, batch_size=0)
    with pytest.raises(ValueError, match="transition_weight"):
        TRIL(buffer, transition_weight=-1.0)
    with pytest.raises(TypeError, match="DemonstrationBuffer"):
        TRIL(np.zeros((3, 3)))
    box_actions = ReplayBuffer(8, TOY_BOX, spaces.Box(-1, 1, (1,)), device="cpu")
    with pytest.raises(ValueError, match="Discrete action space"):
        TRIL(box_actions)


def test_nan_loss_raises_floating_point_error() -> None:
    tril = TRIL(rule_buffer(n_traj=4, length=10), seed=0, max_steps=20, eval_interval=10, **SMALL)
    with th.no_grad():
        tril.network.action_head.bias.fill_(float("nan"))
    with pytest.raises(FloatingPointError, match=r"TRIL.*step 1\b"):
        tril.learn()


def test_network_parts() -> None:
    norm = ObservationNormalizer(3).fit(th.tensor([[1.0, 5.0, 0.0], [3.0, 5.0, 1e-5]]))
    assert th.allclose(norm.mean, th.tensor([2.0, 5.0, 5e-6])) and th.allclose(norm.std, th.tensor([1.0, 1.0, 1e-3]))
    net = TRILNetwork(3, 4, hidden_sizes=(16,), features_dim=5, activation="relu", transition_hidden=7)
    obs, acts = th.rand(2, 3), th.tensor([0, 3])
    mean, log_std = net.transition(obs, acts)
    assert net.features(obs).shape == (2, 5) and net.logits(obs).shape == (2, 4)
    assert mean.shape == log_std.shape == (2, 3)
    assert net.encoder.norm_bound is None  # relu features have no fixed bound
