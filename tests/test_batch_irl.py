"""BatchIRL end to end with tiny budgets: the SB3 API, save/load, determinism, stopping and bad input."""

from __future__ import annotations

import json
import subprocess
import sys
import zipfile
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from gymnasium import spaces
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.logger import configure

from sb3_batchirl import BatchIRL, DemonstrationBuffer, LearnedRewardWrapper, load_demonstrations
from sb3_batchirl.common.type_aliases import Estimator, FeatureExpectationEstimate
from sb3_batchirl.irl.checkpoint import data_fingerprint

TINY: dict[str, Any] = {
    "n_iterations": 2,
    "solver_steps": 60,
    "tril_kwargs": {"max_steps": 200, "eval_interval": 100},
    "estimator_kwargs": {"max_steps": 120, "eval_interval": 60},
}


@pytest.fixture(scope="module")
def demos() -> DemonstrationBuffer:
    full = load_demonstrations("MountainCar-v0", n_trajectories=4, seed=0)
    return full


@pytest.fixture(scope="module")
def model(demos: DemonstrationBuffer) -> BatchIRL:
    return BatchIRL("MlpPolicy", demos, seed=0, device="cpu", **TINY).learn()


def test_learn_records_every_iteration(model: BatchIRL) -> None:
    assert [row.iteration for row in model.history] == [0, 1, 2]
    assert model.history[0].policy == "TRIL" and model.history[0].weights is None
    for row in model.history[1:]:
        assert len(row.mu) == model.feature_map.dim  # DSFN's phi; the default reward has a basis of its own
        assert model.reward_features is not None and len(row.weights) == model.reward_features.dim
        assert row.margin is None  # the discriminator's w is not in mu's units: no margin over the iterates
        assert np.linalg.norm(row.weights) == pytest.approx(1.0, abs=1e-6)
        assert row.qp_status in ("optimal", "infeasible", "degenerate")
        assert 0.0 <= row.val_accuracy <= 1.0
    for row in model.history:  # DSFN's support and nominal-90% interval for mu, per iteration
        assert 0.0 <= row.extra["support"] <= 1.0
        assert np.all(np.asarray(row.extra["mu_low_90"]) <= np.asarray(row.extra["mu_high_90"]))
        assert len(row.extra["mu_low_90"]) == len(row.mu)
    best = max(model.history[1:], key=lambda r: (r.val_accuracy, -r.iteration))
    assert model.best_iteration == best.iteration
    np.testing.assert_array_equal(model.weights, best.weights)


def test_predict_and_evaluate_policy(model: BatchIRL) -> None:
    env = gym.make("MountainCar-v0", max_episode_steps=30)
    mean, _ = evaluate_policy(model, env, n_eval_episodes=1)
    assert mean == -30.0
    obs = model.buffer.flat()["observations"][:5]
    actions, _ = model.predict(obs, deterministic=True)
    assert actions.shape == (5,)
    probs = model.iterate_policy(model.best_iteration)  # the chosen iterate acts like the model
    np.testing.assert_array_equal(probs.predict(obs)[0], actions)
    with pytest.raises(ValueError):
        model.predict(np.zeros((5, 3), dtype=np.float32))


def test_learned_reward_and_wrapper(model: BatchIRL) -> None:
    reward = model.learned_reward
    env = LearnedRewardWrapper(gym.make("MountainCar-v0"), reward)
    obs, _ = env.reset(seed=0)
    landed, r, _, _, info = env.step(2)
    # The default reward pays a step for where it leads (the discriminator scores next states).
    assert model.reward_scores_next_state
    assert r == pytest.approx(float(reward(obs[None], np.array([2]), landed[None])[0]))
    assert info["original_reward"] == -1.0


def test_save_load_round_trip(model: BatchIRL, tmp_path: Path) -> None:
    path = tmp_path / "irl.zip"
    model.save(path)
    loaded = BatchIRL.load(path, device="cpu")
    obs = np.random.default_rng(0).uniform([-1.2, -0.07], [0.6, 0.07], size=(64, 2)).astype(np.float32)
    np.testing.assert_array_equal(loaded.predict(obs)[0], model.predict(obs)[0])
    zeros = np.zeros(64, dtype=np.int64)
    np.testing.assert_array_equal(loaded.learned_reward(obs, zeros), model.learned_reward(obs, zeros))
    assert [r.to_dict() for r in loaded.history] == [r.to_dict() for r in model.history]
    assert loaded.best_iteration == model.best_iteration
    np.testing.assert_array_equal(loaded.tril.predict(obs)[0], model.tril.predict(obs)[0])
    # A fresh process (nothing cached) predicts the same actions.
    code = (
        "import numpy as np, sys; from sb3_batchirl import BatchIRL; "
        f"m = BatchIRL.load({str(path)!r}, device='cpu'); "
        "obs = np.load(sys.argv[1]); print(''.join(map(str, m.predict(obs)[0])))"
    )
    np.save(tmp_path / "obs.npy", obs)
    out = subprocess.run(
        [sys.executable, "-c", code, str(tmp_path / "obs.npy")], capture_output=True, text=True, check=True
    )
    # verbose=1 (the default) makes SB3 print the device first; the actions are the last line.
    assert out.stdout.strip().splitlines()[-1] == "".join(map(str, model.predict(obs)[0]))


def _as_version_1(src: Path, dst: Path) -> None:
    """Rewrite a model file as format version 1 wrote it: no description of the feature map in the header."""
    with zipfile.ZipFile(src) as archive:
        members = {name: archive.read(name) for name in archive.namelist()}
    header = json.loads(members["header.json"])
    del header["feature_map"]
    members["header.json"] = json.dumps({**header, "format_version": 1}).encode()
    with zipfile.ZipFile(dst, "w") as archive:
        for name, data in members.items():
            archive.writestr(name, data)


@pytest.mark.parametrize("kind", ["dsfn_tril", "lstd_mu_handmade"])
def test_run_state_estimator_and_self_described_features(
    kind: str, model: BatchIRL, demos: DemonstrationBuffer, tmp_path: Path
) -> None:
    if kind == "lstd_mu_handmade":
        small = {"n_iterations": 1, "solver_steps": 20, "tril_kwargs": {"max_steps": 50, "eval_interval": 50}}
        model = BatchIRL("MlpPolicy", demos, seed=0, device="cpu", estimator="lstd_mu", features="handmade", **small)
        model.learn()
    run = model.run_state
    assert model.history is run.history and model.feature_map is run.feature_map and model.tril is run.tril
    assert run.train is not None and run.val is not None and run.fingerprint == data_fingerprint(run.train, run.val)
    assert isinstance(run.estimator, Estimator)
    assert isinstance(run.estimator.evaluate(model.policy), FeatureExpectationEstimate)
    extras = {tuple(sorted(row.extra)) for row in model.history}
    if kind == "lstd_mu_handmade":  # closed form: no steps, no TD error, no state to checkpoint
        assert extras == {("off_support_mass",)} and {row.estimator_steps for row in model.history} == {0}
        assert run.estimator.training_state() == {}
    else:
        dsfn_keys = ("mu_high_90", "mu_low_90", "off_support_mass", "support", "val_td_error")
        assert extras == {dsfn_keys} and model.history[1].estimator_steps > 0
    model.save(tmp_path / "v2.zip")
    with zipfile.ZipFile(tmp_path / "v2.zip") as archive:
        header = json.loads(archive.read("header.json"))
    basis = "gaussian_grid" if kind == "lstd_mu_handmade" else "tril_encoder"  # MountainCar's hand-made basis
    assert header["format_version"] == 2 and header["feature_map"]["state_features"]["kind"] == basis
    _as_version_1(tmp_path / "v2.zip", tmp_path / "v1.zip")
    obs = np.random.default_rng(0).uniform([-1.2, -0.07], [0.6, 0.07], size=(32, 2)).astype(np.float32)
    actions = np.arange(32) % 3
    for name in ("v2.zip", "v1.zip"):  # version 1 files are still read: the map is described from its tensors
        loaded = BatchIRL.load(tmp_path / name, device="cpu")
        assert loaded.feature_map is not None and loaded.feature_map.config() == header["feature_map"]
        np.testing.assert_array_equal(loaded.learned_reward(obs, actions), model.learned_reward(obs, actions))


def test_same_seed_same_result(demos: DemonstrationBuffer, model: BatchIRL) -> None:
    again = BatchIRL("MlpPolicy", demos, seed=0, device="cpu", **TINY).learn()
    assert [r.weights for r in again.history] == [r.weights for r in model.history]
    for key, value in model.policy.state_dict().items():
        assert th.equal(value, again.policy.state_dict()[key]), key


def test_callback_stops_and_logger_writes(demos: DemonstrationBuffer, tmp_path: Path) -> None:
    class StopAfterFirst(BaseCallback):
        def _on_step(self) -> bool:
            return False

    model = BatchIRL("MlpPolicy", demos, seed=1, device="cpu", **TINY)
    model.set_logger(configure(str(tmp_path), ["csv"]))
    model.learn(callback=StopAfterFirst())
    assert len(model.history) == 2 and model.best_iteration == 1
    assert "irl/val_accuracy" in (tmp_path / "progress.csv").read_text()


def test_env_argument(demos: DemonstrationBuffer) -> None:
    BatchIRL("MlpPolicy", demos, env=gym.make("MountainCar-v0"), device="cpu")
    with pytest.raises(ValueError, match="do not match"):
        BatchIRL("MlpPolicy", demos, env=gym.make("CartPole-v1"), device="cpu")
    bundled = BatchIRL("MlpPolicy", env="Acrobot-v1", n_trajectories=3, device="cpu")  # bundled data of the env
    assert bundled.buffer.n_trajectories == 3 and bundled.buffer.env_id == "Acrobot-v1"


def test_bad_input(demos: DemonstrationBuffer) -> None:
    with pytest.raises(TypeError, match="no_such_option"):
        BatchIRL("MlpPolicy", demos, no_such_option=1)  # type: ignore[call-arg]
    with pytest.raises(ValueError, match="weight_method"):
        BatchIRL("MlpPolicy", demos, weight_method="magic")
    with pytest.raises(ValueError, match="Discrete"):
        BatchIRL("MlpPolicy", env=gym.make("Pendulum-v1"), buffer=demos)
    with pytest.raises(ValueError, match="demonstrations"):
        BatchIRL("MlpPolicy")


def test_nan_stops_with_component_and_iteration(demos: DemonstrationBuffer, monkeypatch: pytest.MonkeyPatch) -> None:
    from sb3_batchirl.dsfn.dsfn import DSFN

    real = DSFN.evaluate
    calls = {"n": 0}

    def poisoned(self: DSFN, policy: Any, **kwargs: Any) -> Any:
        result = real(self, policy, **kwargs)
        calls["n"] += 1
        if calls["n"] == 2:  # the first IRL iterate
            return type(result)(**{**result.__dict__, "mu": np.full_like(result.mu, np.nan)})
        return result

    monkeypatch.setattr(DSFN, "evaluate", poisoned)
    with pytest.raises(FloatingPointError, match=r"iteration 1.*dsfn"):
        BatchIRL("MlpPolicy", demos, seed=0, device="cpu", **TINY).learn()


def test_continuous_action_buffer_refused() -> None:
    obs_space = spaces.Box(-1, 1, (2,), np.float32)
    with pytest.raises(ValueError, match="Discrete"):
        DemonstrationBuffer(
            obs_space,
            spaces.Box(-1, 1, (1,)),
            np.zeros((2, 2), np.float32),
            np.zeros(2, int),
            np.zeros((2, 2), np.float32),
            np.array([0, 1]),
            np.zeros(2),
        )
