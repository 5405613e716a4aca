"""Each bad input a user can give gets one line naming the problem (the command line) or a documented error (Python).

The command-line cases run through the dispatcher in-process, as ``python -m sb3_batchirl`` does; one case runs
as a real subprocess to check stderr and ``--debug``.
"""

from __future__ import annotations

import os
import re
import subprocess
import sys
import threading
from pathlib import Path

import numpy as np
import pytest
import torch as th
from gymnasium import spaces
from torch import nn

from sb3_batchirl import BatchIRL, DemonstrationBuffer, Trajectory, cli, load_demonstrations
from sb3_batchirl.cli import runs
from sb3_batchirl.common.save_util import ModelFileError
from sb3_batchirl.data.experts import ASSETS_DIR, load_expert
from sb3_batchirl.features import StateActionFeatures
from sb3_batchirl.rewards import LearnedReward

ROOT = Path(__file__).resolve().parent.parent
ENV = "MountainCar-v0"


@pytest.fixture(autouse=True)
def _restore_torch_threads() -> object:
    previous = th.get_num_threads()
    yield
    th.set_num_threads(previous)


def _one_line(argv: list[str], match: str) -> str:
    """Run a command in-process; it must exit with one line matching ``match`` (and the --debug hint)."""
    with pytest.raises(SystemExit) as raised:
        cli.main(argv)
    message = str(raised.value.code)
    assert "\n" not in message and message.startswith(f"sb3_batchirl {argv[0]}: "), message
    assert re.search(match, message), message
    return message


def _demos(tmp_path: Path, **replace: np.ndarray) -> Path:
    """Two bundled MountainCar trajectories saved to a file, with some arrays replaced afterwards."""
    path = tmp_path / "demos.npz"
    load_demonstrations(ENV).subsample(2, seed=0).save(path)
    with np.load(path, allow_pickle=False) as npz:
        arrays = {k: npz[k] for k in npz.files}
    arrays.update(replace)
    np.savez(path, **arrays)  # type: ignore[arg-type]
    return path


def test_float_actions_in_a_demos_file_are_invalid_not_corrupted(tmp_path: Path) -> None:
    with np.load(_demos(tmp_path)) as npz:
        actions = npz["actions"].astype(np.float64)
    path = _demos(tmp_path, actions=actions)
    message = _one_line(["train", "--env", ENV, "--demos", str(path), "-f", str(tmp_path)], "invalid demonstrations")
    assert "DemonstrationFileError" in message and "actions must be integers" in message
    assert "corrupted" not in message


def test_nan_in_a_demos_file_is_invalid_not_corrupted(tmp_path: Path) -> None:
    with np.load(_demos(tmp_path)) as npz:
        states = npz["states"].copy()
    states[3, 0] = np.nan
    path = _demos(tmp_path, states=states)
    message = _one_line(["train", "--env", ENV, "--demos", str(path), "-f", str(tmp_path)], r"NaN or inf")
    assert "invalid demonstrations" in message and "corrupted" not in message


def test_a_bit_flipped_model_zip_is_one_line(tmp_path: Path) -> None:
    run = runs.new_run_dir(tmp_path, ENV, "batchirl")
    model = BatchIRL("MlpPolicy", ENV, n_trajectories=2, seed=0, verbose=0, device="cpu")
    path = run / f"{ENV}.zip"
    model.save(path)
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0x10
    path.write_bytes(bytes(data))
    runs.finish_run(run, ENV)
    _one_line(["evaluate", "--env", ENV, "-f", str(tmp_path)], r"ModelFileError: .*(corrupted|damaged|truncated)")


def test_unknown_env_in_collect(tmp_path: Path) -> None:
    _one_line(["collect", "--env", "NoSuchEnv-v0", "--out", str(tmp_path / "x.npz")], r"'NoSuchEnv-v0'.*doesn't exist")
    assert not (tmp_path / "x.npz").exists()


def test_unknown_params_key_blames_params_and_hints_the_nested_key(tmp_path: Path) -> None:
    message = _one_line(["train", "--env", ENV, "-params", "learning_rate:1e-3", "-f", str(tmp_path)], "-params")
    assert "unknown key 'learning_rate'" in message and "solver_kwargs.learning_rate" in message
    assert "batchirl.yml" not in message, "the file is not to blame"


def test_a_crashed_run_is_never_the_latest(tmp_path: Path) -> None:
    crashed = runs.new_run_dir(tmp_path, ENV, "batchirl")  # a train that died before writing its model
    _one_line(["evaluate", "--env", ENV, "-f", str(tmp_path)], "no batchirl runs for MountainCar-v0")
    _one_line(["enjoy", "--env", ENV, "-f", str(tmp_path), "--exp-id", "1", "--no-render"], "has no model yet")
    assert crashed.name == f"{ENV}_1{runs.INCOMPLETE}"


def test_racing_trains_get_distinct_run_ids(tmp_path: Path) -> None:
    got: list[Path] = []
    start = threading.Barrier(8)

    def reserve() -> None:
        start.wait()
        got.append(runs.new_run_dir(tmp_path, ENV, "batchirl"))

    threads = [threading.Thread(target=reserve) for _ in range(8)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    assert sorted(p.name for p in got) == sorted(f"{ENV}_{i}{runs.INCOMPLETE}" for i in range(1, 9))


def test_a_stale_run_id_moves_on(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    (tmp_path / "batchirl" / f"{ENV}_1{runs.INCOMPLETE}").mkdir(parents=True)
    (tmp_path / "batchirl" / f"{ENV}_2").mkdir()
    monkeypatch.setattr(runs, "_run_ids", lambda *_args, **_kw: [])  # as if both appeared after our look
    assert runs.new_run_dir(tmp_path, ENV, "batchirl").name == f"{ENV}_3{runs.INCOMPLETE}"


def test_learned_reward_of_one_observation_and_one_action() -> None:
    space = spaces.Box(-1.0, 1.0, shape=(3,), dtype=np.float32)
    reward = LearnedReward(StateActionFeatures(nn.Identity(), 3, 2, 1.0), np.arange(5.0), space)
    obs = np.array([[0.1, 0.2, 0.3], [0.0, 0.0, 0.5]], dtype=np.float32)
    batch = reward(obs, np.array([1, 0]))
    single = reward(obs[0], np.int64(1))
    assert np.shape(single) == () and single == pytest.approx(batch[0])
    with pytest.raises(ValueError, match=r"2 observations but 1 actions.*\(B, 3\)"):
        reward(obs, np.array([1]))


def test_huge_observations_in_an_unbounded_box_are_refused() -> None:
    space = spaces.Box(-np.inf, np.inf, shape=(2,), dtype=np.float32)
    obs = np.zeros((4, 2), dtype=np.float32)
    obs[2, 1] = 1e30
    trajectory = Trajectory(obs=obs, acts=np.zeros(3, dtype=np.int64), terminal=True)
    with pytest.raises(ValueError, match=r"observations\[2\].*beyond 1e\+15.*rescale"):
        DemonstrationBuffer.from_trajectories([trajectory], space, spaces.Discrete(2))
    obs[2, 1] = 1e12  # large but safe: kept
    DemonstrationBuffer.from_trajectories([trajectory], space, spaces.Discrete(2))


def test_handmade_features_with_an_unknown_env_id_fail_at_construction() -> None:
    buffer = load_demonstrations(ENV).subsample(2, seed=0)
    buffer.env_id = "NoSuchEnv-v0"
    with pytest.raises(ValueError, match=r"hand-made features for env id 'NoSuchEnv-v0'.*does not know it"):
        BatchIRL("MlpPolicy", buffer, features="handmade", verbose=0)


def test_a_payload_pth_beside_an_expert_json_is_a_model_file_error(tmp_path: Path) -> None:
    marker = tmp_path / "ran"

    class Payload:
        def __reduce__(self) -> tuple[object, tuple[str, str]]:
            return (open, (str(marker), "w"))

    stem = tmp_path / "CartPole-v1_expert"
    stem.with_suffix(".json").write_text((ASSETS_DIR / "CartPole-v1_expert.json").read_text())
    th.save({"q_net": Payload()}, stem.with_suffix(".pth"))
    with pytest.raises(ModelFileError, match="not the policy weights"):
        load_expert("CartPole-v1", stem)
    assert not marker.exists(), "loading ran code from the file"
    args = ["collect", "--env", "CartPole-v1", "--model", str(stem), "--out", str(tmp_path / "d.npz")]
    _one_line(args, "ModelFileError")
    assert not marker.exists()


def test_a_single_one_step_trajectory_is_refused_at_construction() -> None:
    space = spaces.Box(-1.0, 1.0, shape=(2,), dtype=np.float32)
    one = Trajectory(obs=np.zeros((2, 2), dtype=np.float32), acts=np.zeros(1, dtype=np.int64), terminal=True)
    buffer = DemonstrationBuffer.from_trajectories([one], space, spaces.Discrete(2))
    with pytest.raises(ValueError, match="needs 2 trajectories or a trajectory of at least 2 steps"):
        BatchIRL("MlpPolicy", buffer, verbose=0)


def test_stderr_has_one_line_and_debug_has_the_traceback(tmp_path: Path) -> None:
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")])}
    argv = [sys.executable, "-m", "sb3_batchirl", "train", "-params", "learning_rate:1e-3", "-f", str(tmp_path)]
    plain = subprocess.run(argv, cwd=tmp_path, env=env, capture_output=True, text=True, timeout=300)
    assert plain.returncode == 1 and len(plain.stderr.strip().splitlines()) == 1, plain.stderr
    assert "--debug" in plain.stderr and "Traceback" not in plain.stderr
    debug = subprocess.run([*argv, "--debug"], cwd=tmp_path, env=env, capture_output=True, text=True, timeout=300)
    assert debug.returncode == 1 and "Traceback" in debug.stderr and "ConfigError" in debug.stderr


def test_help_shows_the_defaults_and_where_the_config_is(capsys: pytest.CaptureFixture[str]) -> None:
    from sb3_batchirl.cli.configs import DEFAULT_CONFIG

    for command in ("train", "collect", "evaluate", "enjoy", "quickstart"):
        with pytest.raises(SystemExit):
            cli.main([command, "--help"])
        text = " ".join(capsys.readouterr().out.split())
        assert "(default: " in text and "--debug" in text, command
        if command == "train":
            assert f"(default: {DEFAULT_CONFIG})" in text and DEFAULT_CONFIG.is_file()
