"""Tests for OfflineDDQN: a known chain MDP, BCQ / CQL against extrapolation, relabelling, save/load, SB3 plumbing."""

from __future__ import annotations

import csv
import json
import os
import subprocess
import sys
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from gymnasium import spaces
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.callbacks import BaseCallback, EvalCallback
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.logger import configure

from sb3_batchirl.common.save_util import load_archive
from sb3_batchirl.data import DemonstrationBuffer, Trajectory
from sb3_batchirl.offline_dqn import OfflineDDQN

REPO_ROOT = Path(__file__).resolve().parent.parent
GAMMA = 0.9
N_STATES = 5  # states 0..4; 0 and 4 are terminal
END_REWARD = {0: 0.9, 4: 1.0}  # reward for entering an end state: left end near, right end richer
STATES = np.array([1, 2, 3])  # the non-terminal states
FAST = dict(
    gamma=GAMMA, learning_rate=3e-3, tau=0.1, seed=0, behaviour_steps=300, policy_kwargs=dict(net_arch=[32, 32])
)


def _step(s: int, a: int) -> int:
    return s - 1 if a == 0 else s + 1


def _trajectory(start: int, actions: list[int]) -> Trajectory:
    states, rewards = [start], []
    for a in actions:
        states.append(_step(states[-1], a))
        rewards.append(END_REWARD.get(states[-1], 0.0))
    terminal = states[-1] in END_REWARD
    return Trajectory(np.array(states), np.array(actions), terminal=terminal, rewards=np.array(rewards, np.float32))


def _buffer(*trajectories: Trajectory) -> DemonstrationBuffer:
    return DemonstrationBuffer.from_trajectories(trajectories, spaces.Discrete(N_STATES), spaces.Discrete(2))


def _covering_buffer() -> DemonstrationBuffer:
    # Right all the way from 1 and left all the way from 3: every (s, a) of the non-terminal states once.
    return _buffer(_trajectory(1, [1, 1, 1]), _trajectory(3, [0, 0, 0]))


def _expert_buffer() -> DemonstrationBuffer:
    return _buffer(_trajectory(3, [0, 0, 0]))  # only "left" is ever taken


def _value_iteration(reward: dict[int, float] = END_REWARD) -> np.ndarray:
    """Q* of the chain, (3, 2) for states 1..3."""
    v = np.zeros(N_STATES)
    for _ in range(100):
        q = np.array([[reward.get(_step(s, a), 0.0) + GAMMA * v[_step(s, a)] for a in (0, 1)] for s in STATES])
        v[STATES] = q.max(axis=1)  # terminal states keep value 0
    return q


class ChainEnv(gym.Env):
    """The chain as an env, starting in state 2; used only to evaluate."""

    observation_space = spaces.Discrete(N_STATES)
    action_space = spaces.Discrete(2)

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[int, dict]:
        super().reset(seed=seed)
        self.s = 2
        self.t = 0
        return self.s, {}

    def step(self, action: Any) -> tuple[int, float, bool, bool, dict]:
        self.s = _step(self.s, int(action))
        self.t = self.t + 1
        return self.s, END_REWARD.get(self.s, 0.0), self.s in END_REWARD, self.t >= 10, {}


@pytest.fixture(scope="module")
def trained() -> OfflineDDQN:
    return OfflineDDQN("MlpPolicy", _covering_buffer(), behaviour="none", **FAST).learn(600)


def test_recovers_optimal_policy_of_chain(trained: OfflineDDQN) -> None:
    q_star = _value_iteration()
    assert q_star.argmax(axis=1).tolist() == [0, 1, 1]  # left near the left end, right elsewhere
    np.testing.assert_allclose(trained.q_values(STATES), q_star, atol=0.05)
    assert trained.predict(STATES)[0].tolist() == [0, 1, 1]
    assert trained.action_probabilities(STATES).tolist() == [[1, 0], [0, 1], [0, 1]]
    mean_return, _ = evaluate_policy(trained, ChainEnv(), n_eval_episodes=2)
    assert mean_return == pytest.approx(1.0)


def test_bcq_mask_keeps_actions_in_support() -> None:
    model = OfflineDDQN("MlpPolicy", _expert_buffer(), behaviour="bcq", **FAST).learn(400)
    assert model.allowed_actions(STATES).tolist() == [[True, False]] * 3
    assert model.predict(STATES)[0].tolist() == [0, 0, 0]
    assert model.action_probabilities(STATES).tolist() == [[1, 0]] * 3
    # The target only bootstraps through "left": Q(s, left) is the discounted value of that path.
    np.testing.assert_allclose(model.q_values(STATES)[:, 0], [0.9, 0.81, 0.729], atol=0.05)


def test_bcq_behaviour_is_fitted_once_then_frozen(tmp_path: Path) -> None:
    model = OfflineDDQN("MlpPolicy", _covering_buffer(), behaviour="bcq", **FAST)
    assert not bool(model.policy.behaviour_fitted)
    model.learn(20)
    net = model.policy.behaviour_net
    assert bool(model.policy.behaviour_fitted) and np.isfinite(model.behaviour_loss)
    assert not any(p.requires_grad for p in net.parameters())
    fitted = {k: v.clone() for k, v in net.state_dict().items()}
    model.learn(20, reset_num_timesteps=False)  # Q-learning goes on; the behaviour model stays as fitted
    loaded = _save_and_reload(model, tmp_path / "model")
    loaded.set_buffer(_covering_buffer())
    loaded.learn(20, reset_num_timesteps=False)  # a loaded model does not refit it either
    for state in (net.state_dict(), loaded.policy.behaviour_net.state_dict()):
        for key, value in fitted.items():
            th.testing.assert_close(state[key], value, rtol=0, atol=0)
    # Its optimizer holds the Q-network only: the frozen network has no state to drift.
    assert len(model.policy.optimizer.param_groups[0]["params"]) == len(list(model.q_net.parameters()))


def test_bcq_masks_match_the_behaviour_network() -> None:
    model = OfflineDDQN("MlpPolicy", _covering_buffer(), behaviour="bcq", **FAST).learn(5)
    packed, _ = model._data
    d = model.policy.obs_dim
    next_obs = packed[:, d : 2 * d]
    with th.no_grad():
        expected = model.policy.allowed_actions(next_obs)
    assert th.equal(packed[:, 2 * d + 2 :] > 0.5, expected)


@pytest.mark.parametrize("steps", [0, -1, 2.5, True])
def test_behaviour_steps_must_be_a_positive_integer(steps: Any) -> None:
    with pytest.raises(ValueError, match="behaviour_steps"):
        OfflineDDQN("MlpPolicy", _covering_buffer(), behaviour_steps=steps)


@pytest.mark.parametrize(("given", "n", "want"), [(None, 500, 3000), (None, 100_000, 7813), (250, 100_000, 250)])
def test_default_behaviour_fit_is_3000_steps_or_5_passes(given: Any, n: int, want: int) -> None:
    model = OfflineDDQN("MlpPolicy", _covering_buffer(), behaviour_steps=given, batch_size=64)
    assert model.resolved_behaviour_steps(n) == want  # ceil(5 * 100000 / 64) = 7813


def test_cql_pushes_down_unseen_actions() -> None:
    plain = OfflineDDQN("MlpPolicy", _expert_buffer(), behaviour="none", **FAST).learn(400)
    cql = OfflineDDQN("MlpPolicy", _expert_buffer(), behaviour="cql", cql_alpha=1.0, **FAST).learn(400)
    q_plain, q_cql = plain.q_values(STATES), cql.q_values(STATES)
    assert np.all(q_cql[:, 1] < q_plain[:, 1] - 1.0)  # the never-taken "right"
    assert np.all(q_cql[:, 0] > q_cql[:, 1])
    assert cql.predict(STATES)[0].tolist() == [0, 0, 0]


def test_reward_fn_replaces_buffer_rewards() -> None:
    calls = []

    def left_end_only(obs: np.ndarray, actions: np.ndarray) -> np.ndarray:
        calls.append((obs.shape, actions.shape))
        return ((obs == 1) & (actions == 0)).astype(np.float32)  # only entering state 0 pays

    model = OfflineDDQN("MlpPolicy", _covering_buffer(), reward_fn=left_end_only, behaviour="none", **FAST)
    model.learn(600)
    assert calls == [((6,), (6,))]  # relabelled once, all transitions in one call
    q_star = _value_iteration({0: 1.0})
    assert q_star.argmax(axis=1).tolist() == [0, 0, 0]  # the buffer's own rewards would give [0, 1, 1]
    assert model.predict(STATES)[0].tolist() == [0, 0, 0]
    np.testing.assert_allclose(model.q_values(STATES), q_star, atol=0.05)


@pytest.mark.parametrize(
    ("reward_fn", "match"),
    [
        (lambda obs, acts: np.zeros((len(acts), 1)), "shape"),
        (lambda obs, acts: np.full(len(acts), np.nan), "non-finite"),
        (lambda obs, acts: np.where(acts == 0, np.inf, 0.0), "non-finite"),
    ],
)
def test_bad_reward_fn_is_refused(reward_fn: Any, match: str) -> None:
    model = OfflineDDQN("MlpPolicy", _covering_buffer(), reward_fn=reward_fn, **FAST)
    with pytest.raises(ValueError, match=match):
        model.learn(5)


def test_buffer_without_rewards_needs_reward_fn() -> None:
    trajs = [Trajectory(t.obs, t.acts, terminal=t.terminal) for t in _covering_buffer().trajectories()]
    model = OfflineDDQN("MlpPolicy", _buffer(*trajs), **FAST)
    with pytest.raises(ValueError, match="no rewards"):
        model.learn(5)


def _save_and_reload(model: OfflineDDQN, path: Path, **kwargs: Any) -> OfflineDDQN:
    model.save(path)
    return OfflineDDQN.load(path, **kwargs)


def test_save_load_same_predictions(tmp_path: Path) -> None:
    model = OfflineDDQN("MlpPolicy", _expert_buffer(), behaviour="bcq", **FAST).learn(50)
    loaded = _save_and_reload(model, tmp_path / "model")  # no buffer, no env: spaces come from the file
    np.testing.assert_array_equal(loaded.q_values(STATES), model.q_values(STATES))
    np.testing.assert_array_equal(loaded.allowed_actions(STATES), model.allowed_actions(STATES))
    np.testing.assert_array_equal(loaded.predict(STATES)[0], model.predict(STATES)[0])
    header, tensors = load_archive(tmp_path / "model.zip", expected_kind="OfflineDDQN")
    assert header["hyperparameters"]["policy_kwargs"] == {"net_arch": [32, 32]}
    assert header["num_timesteps"] == 50 and set(tensors) == {"policy", "optimizer", "rng"}
    assert loaded.num_timesteps == 50 and loaded.behaviour == "bcq"


def test_loaded_model_continues_training_like_the_original(tmp_path: Path) -> None:
    kwargs = dict(FAST, policy_kwargs=dict(net_arch=[32, 32], activation_fn="relu"))  # a name, as in a zoo YAML
    model = OfflineDDQN("MlpPolicy", _covering_buffer(), behaviour="cql", **kwargs).learn(30)
    loaded = _save_and_reload(model, tmp_path / "m.zip", buffer=_covering_buffer(), env=ChainEnv())
    assert model.policy.activation_fn is loaded.policy.activation_fn is th.nn.ReLU
    model.learn(20, reset_num_timesteps=False)
    loaded.learn(20, reset_num_timesteps=False)  # optimizer and minibatch RNG state were restored
    assert loaded.num_timesteps == 50
    for (name, a), b in zip(model.policy.state_dict().items(), loaded.policy.state_dict().values()):
        th.testing.assert_close(a, b, rtol=0, atol=0, msg=name)


def test_fresh_process_loads_identical_predictions(trained: OfflineDDQN, tmp_path: Path) -> None:
    trained.save(tmp_path / "model.zip")
    script = (
        "import json, sys, numpy as np\n"
        "from sb3_batchirl.offline_dqn import OfflineDDQN\n"
        "m = OfflineDDQN.load(sys.argv[1], device='cpu')\n"
        "s = np.array([1, 2, 3])\n"
        "print(json.dumps({'q': m.q_values(s).tolist(), 'a': m.predict(s)[0].tolist()}))\n"
    )
    env = {**os.environ, "PYTHONPATH": str(REPO_ROOT)}
    out = subprocess.run(
        [sys.executable, "-c", script, str(tmp_path / "model.zip")],
        capture_output=True,
        text=True,
        env=env,
        cwd=REPO_ROOT,
        timeout=600,
        check=True,
    )
    result = json.loads(out.stdout.strip().splitlines()[-1])
    np.testing.assert_array_equal(np.array(result["q"], dtype=np.float32), trained.q_values(STATES))
    assert result["a"] == trained.predict(STATES)[0].tolist()


def test_same_seed_same_weights() -> None:
    a, b = (OfflineDDQN("MlpPolicy", _covering_buffer(), behaviour="bcq", **FAST).learn(40) for _ in range(2))
    for (name, x), y in zip(a.policy.state_dict().items(), b.policy.state_dict().values()):
        th.testing.assert_close(x, y, rtol=0, atol=0, msg=name)
    c = OfflineDDQN("MlpPolicy", _covering_buffer(), behaviour="bcq", **{**FAST, "seed": 1}).learn(40)
    assert not th.equal(a.q_net[1].weight, c.q_net[1].weight)


def test_logger_writes_csv(tmp_path: Path) -> None:
    model = OfflineDDQN("MlpPolicy", _covering_buffer(), behaviour="cql", **FAST)
    model.set_logger(configure(str(tmp_path), ["csv"]))
    model.learn(30, log_interval=10)
    with open(tmp_path / "progress.csv") as f:
        rows = list(csv.DictReader(f))
    assert [int(r["time/total_timesteps"]) for r in rows] == [10, 20, 30]
    assert all(np.isfinite(float(r["train/loss"])) and float(r["train/cql_loss"]) != 0 for r in rows)


class _StopAt(BaseCallback):
    def __init__(self, n: int) -> None:
        super().__init__()
        self.n = n

    def _on_step(self) -> bool:
        return self.n_calls < self.n


def test_callback_returning_false_stops_training() -> None:
    callback = _StopAt(7)
    model = OfflineDDQN("MlpPolicy", _covering_buffer(), **FAST).learn(100, callback=callback)
    assert model.num_timesteps == 7 and callback.n_calls == 7


def test_progress_bar_and_eval_callback_without_env(tmp_path: Path) -> None:
    evaluation = EvalCallback(ChainEnv(), eval_freq=10, n_eval_episodes=1, log_path=str(tmp_path), verbose=0)
    model = OfflineDDQN("MlpPolicy", _covering_buffer(), **FAST)
    model.learn(20, callback=evaluation, progress_bar=True)
    assert model.num_timesteps == 20 and evaluation.evaluations_timesteps == [10, 20]
    assert model.get_env() is None  # the placeholder env only exists while learning


def test_validation_early_stopping() -> None:
    # min_delta = 1 can never be beaten, so learning stops after `patience` checks past the first.
    model = OfflineDDQN(
        "MlpPolicy",
        _covering_buffer(),
        validation_buffer=_expert_buffer(),
        validation_interval=10,
        patience=2,
        min_delta=1.0,
        **FAST,
    )
    model.learn(1000)
    assert model.num_timesteps == 30
    assert 0.0 <= model.best_validation_error <= 1.0


def test_spaces_mismatch_and_continuous_actions_are_refused() -> None:
    with pytest.raises(ValueError, match=r"Box\(.*Discrete\(5\)|Discrete\(5\).*Box\("):
        OfflineDDQN("MlpPolicy", _covering_buffer(), env=gym.make("CartPole-v1"))
    box_actions = ReplayBuffer(4, spaces.Discrete(3), spaces.Box(-1, 1, (1,)))
    with pytest.raises(ValueError, match="Discrete action space"):
        OfflineDDQN("MlpPolicy", box_actions)
    with pytest.raises(ValueError, match="Discrete action space"):
        OfflineDDQN("MlpPolicy", env=gym.make("Pendulum-v1"))
    with pytest.raises(ValueError, match="behaviour"):
        OfflineDDQN("MlpPolicy", _covering_buffer(), behaviour="bc")


def test_wrong_observation_shape_is_a_clear_error() -> None:
    model = OfflineDDQN("MlpPolicy", _covering_buffer(), **FAST)
    with pytest.raises(ValueError, match="observation"):
        model.predict(np.zeros((2, 3), dtype=np.int64))
    with pytest.raises(ValueError, match="outside"):
        model.predict(np.array(7))


def test_nan_loss_raises_floating_point_error() -> None:
    model = OfflineDDQN("MlpPolicy", _covering_buffer(), **FAST)
    with th.no_grad():
        model.q_net[1].weight[0, 0] = float("nan")  # [0] is the input standardiser
    with pytest.raises(FloatingPointError, match=r"NaN/inf loss at gradient step 1$"):
        model.learn(5)


def test_inputs_are_standardised_by_the_first_training_data(tmp_path: Path) -> None:
    from sb3_batchirl.data.bundled import load_demonstrations

    data = load_demonstrations("MountainCar-v0")
    first, second = data.subsample(2, seed=0), data.subsample(2, seed=1)
    model = OfflineDDQN("MlpPolicy", first, behaviour="bcq", **FAST).learn(5)
    obs = th.as_tensor(first.flat()["observations"], dtype=th.float32)
    scaler = model.q_net[0]
    th.testing.assert_close(scaler.mean, obs.mean(dim=0))
    th.testing.assert_close(scaler.std, obs.std(dim=0, unbiased=False))
    assert model.policy.behaviour_net[0] is scaler and model.q_net_target[0] is scaler  # one shared scale
    mean = scaler.mean.clone()
    model.set_buffer(second)  # warm-started training on new data keeps the scale its weights know
    model.learn(5)
    th.testing.assert_close(model.q_net[0].mean, mean, rtol=0, atol=0)
    loaded = _save_and_reload(model, tmp_path / "model")
    th.testing.assert_close(loaded.q_net[0].mean, mean, rtol=0, atol=0)
    assert bool(loaded.q_net[0].fitted)
    raw = OfflineDDQN("MlpPolicy", first, **{**FAST, "policy_kwargs": {"normalize_observations": False}})
    assert isinstance(raw.q_net[0], th.nn.Linear)
