"""Demonstration files (bit-exact round trips, damaged and foreign files), collection and bundled data."""

from __future__ import annotations

import json
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

from sb3_batchirl.data import (
    BUNDLED_ENVS,
    DemonstrationBuffer,
    DemonstrationFileError,
    collect_demonstrations,
    load_demonstrations,
)


def _assert_same(a: DemonstrationBuffer, b: DemonstrationBuffer) -> None:
    for key, value in a.flat().items():
        other = b.flat()[key]
        assert value.dtype == other.dtype and value.tobytes() == other.tobytes(), key
    np.testing.assert_array_equal(a.trajectory_ids, b.trajectory_ids)
    assert a.observation_space == b.observation_space and a.action_space == b.action_space
    assert (a.env_id, a.expert_return, a.random_return, a.has_rewards) == (
        b.env_id,
        b.expert_return,
        b.random_return,
        b.has_rewards,
    )


def test_round_trip_bit_exact(buffer: DemonstrationBuffer, tmp_path: Path) -> None:
    buffer.metadata["note"] = "hello"
    buffer.save(tmp_path / "demos")  # suffix added
    loaded = DemonstrationBuffer.load(tmp_path / "demos.npz")
    _assert_same(buffer, loaded)
    assert loaded.metadata == {"note": "hello"}


def test_no_pickle_in_file(buffer: DemonstrationBuffer, tmp_path: Path) -> None:
    path = tmp_path / "d.npz"
    buffer.save(path)
    with np.load(path, allow_pickle=False) as npz:  # would raise if any member needed pickle
        assert all(npz[k].dtype != object for k in npz.files)


def test_truncated_corrupted_and_foreign_files(buffer: DemonstrationBuffer, tmp_path: Path) -> None:
    path = tmp_path / "d.npz"
    buffer.save(path)
    raw = path.read_bytes()
    (tmp_path / "cut.npz").write_bytes(raw[: len(raw) // 2])
    with pytest.raises(DemonstrationFileError, match="truncated or corrupted"):
        DemonstrationBuffer.load(tmp_path / "cut.npz")
    np.savez(tmp_path / "foreign.npz", x=np.zeros(3))
    with pytest.raises(DemonstrationFileError, match="foreign"):
        DemonstrationBuffer.load(tmp_path / "foreign.npz")
    (tmp_path / "text.npz").write_text("not a zip")
    with pytest.raises(DemonstrationFileError):
        DemonstrationBuffer.load(tmp_path / "text.npz")
    with pytest.raises(DemonstrationFileError, match="does not exist"):
        DemonstrationBuffer.load(tmp_path / "missing.npz")


def test_bit_flips_never_crash_or_load_wrong_data(buffer: DemonstrationBuffer, tmp_path: Path) -> None:
    path = tmp_path / "d.npz"
    buffer.save(path)
    raw = bytearray(path.read_bytes())
    for pos in range(0, len(raw), max(1, len(raw) // 60)):
        flipped = bytearray(raw)
        flipped[pos] ^= 0xFF
        target = tmp_path / "flip.npz"
        target.write_bytes(bytes(flipped))
        try:
            loaded = DemonstrationBuffer.load(target)
        except DemonstrationFileError:
            continue
        _assert_same(buffer, loaded)  # zip CRCs catch data damage, so a load must give the same data


def test_newer_format_refused(buffer: DemonstrationBuffer, tmp_path: Path) -> None:
    path = tmp_path / "d.npz"
    buffer.save(path)
    with np.load(path) as npz:
        arrays = {k: npz[k] for k in npz.files}
    header = json.loads(arrays["header"].tobytes())
    header["format_version"] = 99
    arrays["header"] = np.frombuffer(json.dumps(header).encode(), dtype=np.uint8)
    np.savez(path, **arrays)
    with pytest.raises(DemonstrationFileError, match="newer"):
        DemonstrationBuffer.load(path)


def test_collect_demonstrations_records_ends_and_return() -> None:
    env = gym.make("CartPole-v1", max_episode_steps=20)
    buf = collect_demonstrations(lambda obs: int(obs[2] > 0), env, n_trajectories=3, seed=0)
    assert buf.n_trajectories == 3 and buf.env_id == "CartPole-v1"
    lengths = buf.trajectory_lengths()
    # The angle-following policy balances for 20 steps: every episode is cut by the time limit.
    assert np.all(lengths == 20) and not buf.traj_terminated.any()
    assert buf.expert_return == pytest.approx(20.0)
    again = collect_demonstrations(
        lambda obs: int(obs[2] > 0), gym.make("CartPole-v1", max_episode_steps=20), 3, seed=0
    )
    np.testing.assert_array_equal(again.flat()["observations"], buf.flat()["observations"])
    falls = collect_demonstrations(lambda obs: 0, "CartPole-v1", n_trajectories=2, seed=1)
    assert falls.traj_terminated.all()  # always pushing left ends by termination


def test_collect_rejects_bad_policy() -> None:
    with pytest.raises(TypeError, match="predict"):
        collect_demonstrations(object(), "CartPole-v1", 1)
    with pytest.raises(ValueError, match="n_trajectories"):
        collect_demonstrations(lambda o: 0, "CartPole-v1", 0)


@pytest.mark.parametrize("env_id", BUNDLED_ENVS)
def test_bundled_demonstrations(env_id: str) -> None:
    full = load_demonstrations(env_id)
    assert full.n_trajectories >= 100 and full.env_id == env_id
    assert full.expert_return is not None and full.random_return is not None
    ten = load_demonstrations(env_id, n_trajectories=10, seed=0)
    assert ten.n_trajectories == 10
    np.testing.assert_array_equal(load_demonstrations(env_id, 10, seed=0).trajectory_ids, ten.trajectory_ids)
    env = gym.make(env_id)
    assert full.observation_space == env.observation_space and full.action_space == env.action_space


def test_load_demonstrations_errors(tmp_path: Path) -> None:
    with pytest.raises(FileNotFoundError, match="bundled env id"):
        load_demonstrations("NoSuchEnv-v0")
    with pytest.raises(ValueError, match="generate more"):
        load_demonstrations("CartPole-v1", n_trajectories=100_000)
