"""DemonstrationBuffer: constructors, bookkeeping, splits, SB3 sampling semantics and bad input."""

from __future__ import annotations

import mmap
from pathlib import Path

import numpy as np
import pytest
from gymnasium import spaces
from stable_baselines3.common.buffers import ReplayBuffer

from sb3_batchirl.data import DemonstrationBuffer, Trajectory
from tests.conftest import ACTS, BOX, make_trajectories


def _arrays(trajs: list[Trajectory]) -> dict[str, np.ndarray]:
    ends = np.cumsum([len(t) for t in trajs]) - 1
    term = np.zeros(ends[-1] + 1, dtype=bool)
    trunc = np.zeros_like(term)
    term[ends] = [t.terminal for t in trajs]
    trunc[ends] = [not t.terminal for t in trajs]
    return {
        "observations": np.concatenate([t.obs[:-1] for t in trajs]),
        "actions": np.concatenate([t.acts for t in trajs]),
        "next_observations": np.concatenate([t.obs[1:] for t in trajs]),
        "terminations": term,
        "truncations": trunc,
    }


def test_bookkeeping(buffer: DemonstrationBuffer, trajectories: list[Trajectory]) -> None:
    assert isinstance(buffer, ReplayBuffer)
    assert buffer.n_trajectories == 4 and buffer.n_transitions == 20
    np.testing.assert_array_equal(buffer.traj_starts, [0, 5, 10, 15])
    np.testing.assert_array_equal(buffer.traj_ends, [5, 10, 15, 20])
    np.testing.assert_array_equal(buffer.traj_terminated, [True, False, True, False])
    np.testing.assert_array_equal(buffer.trajectory_ids, [100, 101, 102, 103])
    for got, want in zip(buffer.trajectories(), trajectories):
        np.testing.assert_array_equal(got.obs, want.obs)
        np.testing.assert_array_equal(got.acts, want.acts)
        assert got.terminal == want.terminal and got.traj_id == want.traj_id
        np.testing.assert_array_equal(got.rewards, want.rewards)
    np.testing.assert_allclose(buffer.trajectory_returns(), [t.rewards.sum() for t in trajectories], rtol=1e-6)


def test_from_arrays_equals_from_trajectories(buffer: DemonstrationBuffer, trajectories: list[Trajectory]) -> None:
    direct = DemonstrationBuffer(BOX, ACTS, **_arrays(trajectories))
    for key in ("observations", "actions", "next_observations", "terminations", "truncations"):
        np.testing.assert_array_equal(direct.flat()[key], buffer.flat()[key])
    assert not direct.has_rewards


def test_sample_dones_terminal_versus_time_limit(buffer: DemonstrationBuffer) -> None:
    # SB3's sample() returns dones * (1 - timeouts): 1 only at true terminations.
    samples = buffer._get_samples(np.arange(buffer.n_transitions))
    expected = np.zeros(buffer.n_transitions)
    expected[[4, 14]] = 1.0  # ends of the two terminal trajectories; 9 and 19 are time-limit ends
    np.testing.assert_array_equal(samples.dones.numpy()[:, 0], expected)
    assert buffer.sample(7).observations.shape == (7, 3)


def test_from_replay_buffer_recovers_episodes(trajectories: list[Trajectory]) -> None:
    rb = ReplayBuffer(100, BOX, ACTS, device="cpu", handle_timeout_termination=True)
    for traj in trajectories:
        for t in range(len(traj)):
            last = t == len(traj) - 1
            info = {"TimeLimit.truncated": last and not traj.terminal}
            rb.add(
                traj.obs[t],
                traj.obs[t + 1],
                np.array([traj.acts[t]]),
                np.array([traj.rewards[t]]),
                np.array([last]),
                [info],
            )
    buf = DemonstrationBuffer.from_replay_buffer(rb)
    np.testing.assert_array_equal(buf.traj_terminated, [t.terminal for t in trajectories])
    np.testing.assert_array_equal(buf.flat()["rewards"], np.concatenate([t.rewards for t in trajectories]))


def test_from_replay_buffer_wrapped_around(trajectories: list[Trajectory]) -> None:
    rb = ReplayBuffer(10, BOX, ACTS, device="cpu")
    for traj in trajectories:  # 20 transitions into 10 slots: the last two trajectories survive
        for t in range(len(traj)):
            last = t == len(traj) - 1
            rb.add(
                traj.obs[t],
                traj.obs[t + 1],
                np.array([traj.acts[t]]),
                np.array([0.0]),
                np.array([last]),
                [{"TimeLimit.truncated": last and not traj.terminal}],
            )
    buf = DemonstrationBuffer.from_replay_buffer(rb)
    np.testing.assert_array_equal(buf.flat()["observations"][0], trajectories[2].obs[0])
    assert buf.n_trajectories == 2


def test_one_step_trajectories() -> None:
    trajs = [Trajectory(obs=np.zeros((2, 3), np.float32) + k, acts=np.array([k % 2]), terminal=True) for k in range(3)]
    buf = DemonstrationBuffer.from_trajectories(trajs, BOX, ACTS)
    assert buf.n_trajectories == 3 and buf.n_transitions == 3


def test_discrete_observation_space() -> None:
    obs_space = spaces.Discrete(4)
    traj = Trajectory(obs=np.array([0, 1, 2, 3]), acts=np.array([1, 1, 0]), terminal=True)
    buf = DemonstrationBuffer.from_trajectories([traj], obs_space, ACTS)
    tensors = buf.to_tensors("cpu")
    assert tensors.observations.shape == (3, 4)  # one-hot
    np.testing.assert_array_equal(tensors.observations.argmax(1).numpy(), [0, 1, 2])
    np.testing.assert_array_equal(tensors.next_actions.numpy(), [1, 0, -1])


@pytest.mark.parametrize("seed", [0, 1])
def test_split_by_trajectory(buffer: DemonstrationBuffer, seed: int) -> None:
    train, val = buffer.split((0.7, 0.3), seed=seed)
    assert train.n_trajectories + val.n_trajectories == 4 and val.n_trajectories >= 1
    assert set(train.trajectory_ids).isdisjoint(val.trajectory_ids)
    again = buffer.split((0.7, 0.3), seed=seed)
    np.testing.assert_array_equal(again[0].trajectory_ids, train.trajectory_ids)
    parts = buffer.split((0.5, 0.25, 0.25), seed=seed)
    assert [p.n_trajectories for p in parts] == [2, 1, 1]


def test_single_trajectory_splits_by_time() -> None:
    traj = make_trajectories(n=1, length=10)[0]
    buf = DemonstrationBuffer.from_trajectories([traj], BOX, ACTS)
    first, second = buf.split((0.7, 0.3))
    assert (first.n_transitions, second.n_transitions) == (7, 3)
    assert not first.traj_terminated[0]  # the cut bootstraps like a time limit
    assert second.traj_terminated[0] == traj.terminal
    np.testing.assert_array_equal(second.flat()["observations"][0], traj.obs[7])


def test_subsample_and_select(buffer: DemonstrationBuffer) -> None:
    sub = buffer.subsample(2, seed=3)
    assert sub.n_trajectories == 2
    np.testing.assert_array_equal(buffer.subsample(2, seed=3).trajectory_ids, sub.trajectory_ids)
    picked = buffer.select([3, 0])
    np.testing.assert_array_equal(picked.trajectory_ids, [103, 100])
    with pytest.raises(ValueError, match="n_trajectories"):
        buffer.subsample(5)
    with pytest.raises(ValueError, match="unique"):
        buffer.select([1, 1])


def test_minari_style_episodes(trajectories: list[Trajectory]) -> None:
    from types import SimpleNamespace

    from sb3_batchirl.data import from_minari

    episodes = []
    for k, t in enumerate(trajectories):
        term = np.zeros(len(t), dtype=bool)
        trunc = np.zeros(len(t), dtype=bool)
        (term if t.terminal else trunc)[-1] = True
        episodes.append(
            SimpleNamespace(
                id=k, observations=t.obs, actions=t.acts, rewards=t.rewards, terminations=term, truncations=trunc
            )
        )
    buf = from_minari(episodes, observation_space=BOX, action_space=ACTS)
    np.testing.assert_array_equal(buf.traj_terminated, [t.terminal for t in trajectories])
    bad = SimpleNamespace(
        id=9,
        observations=trajectories[0].obs,
        actions=trajectories[0].acts,
        rewards=None,
        terminations=np.zeros(5, bool),
        truncations=np.zeros(5, bool),
    )
    with pytest.raises(ValueError, match="no end marker"):
        from_minari([bad], observation_space=BOX, action_space=ACTS)


def test_imitation_style_trajectories(trajectories: list[Trajectory]) -> None:
    from types import SimpleNamespace

    from sb3_batchirl.data import from_imitation

    objs = [
        SimpleNamespace(obs=t.obs, acts=t.acts, infos=None, terminal=t.terminal, rews=t.rewards) for t in trajectories
    ]
    buf = from_imitation(objs, BOX, ACTS)
    assert buf.has_rewards and buf.n_trajectories == 4
    with pytest.raises(ValueError, match="attribute 'acts'"):
        from_imitation([SimpleNamespace(obs=trajectories[0].obs, terminal=True)], BOX, ACTS)


def test_real_imitation_types_when_installed(trajectories: list[Trajectory]) -> None:
    types = pytest.importorskip("imitation.data.types")
    from sb3_batchirl.data import from_imitation

    objs = [
        types.TrajectoryWithRew(obs=t.obs, acts=t.acts, infos=None, terminal=t.terminal, rews=t.rewards)
        for t in trajectories
    ]
    assert from_imitation(objs, BOX, ACTS).n_transitions == 20


def test_real_minari_dataset_when_installed(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    minari = pytest.importorskip("minari")
    import gymnasium as gym
    from minari.data_collector import EpisodeBuffer

    from sb3_batchirl.data import from_minari

    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path))
    rng = np.random.default_rng(0)
    episodes = [
        EpisodeBuffer(
            id=k,
            observations=rng.uniform(-0.05, 0.05, (6, 4)).astype(np.float32),
            actions=rng.integers(0, 2, 5),
            rewards=np.ones(5),
            terminations=np.array([0, 0, 0, 0, k == 0], bool),
            truncations=np.array([0, 0, 0, 0, k == 1], bool),
            infos={},
        )
        for k in range(2)
    ]
    with pytest.warns(UserWarning):  # minari warns that no eval_env was given
        dataset = minari.create_dataset_from_buffers(
            "cartpole/test-v0", buffer=episodes, env=gym.make("CartPole-v1"), algorithm_name="random"
        )
    buf = from_minari(dataset)
    assert buf.n_trajectories == 2 and buf.env_id == "CartPole-v1"
    np.testing.assert_array_equal(buf.traj_terminated, [True, False])
    np.testing.assert_array_equal(buf.flat()["observations"][:5], episodes[0].observations[:5])


# ----- bad input -------------------------------------------------------------------------------
def _bad(trajectories: list[Trajectory], **changes: object) -> dict[str, object]:
    arrays: dict[str, object] = dict(_arrays(trajectories))
    arrays.update(changes)
    return arrays


@pytest.mark.parametrize(
    ("change", "match"),
    [
        (lambda a: {"observations": np.where(np.arange(20)[:, None] == 3, np.nan, a["observations"])}, "NaN"),
        (lambda a: {"observations": a["observations"][:, :2]}, "shape"),
        (lambda a: {"actions": a["actions"][:-1]}, "mismatched lengths"),
        (lambda a: {"actions": a["actions"] + 5}, "outside the action space"),
        (lambda a: {"actions": a["actions"].astype(float)}, "must be integers"),
        (lambda a: {"observations": a["observations"] * 100}, "outside the observation space"),
        (lambda a: {"truncations": np.zeros(20, bool), "terminations": np.zeros(20, bool)}, "no end marker"),
        (lambda a: {"next_observations": a["next_observations"][::-1].copy()}, "differs from"),
        (lambda a: {"terminations": np.full(20, 2)}, "booleans"),
    ],
)
def test_bad_arrays(trajectories: list[Trajectory], change, match: str) -> None:  # type: ignore[no-untyped-def]
    arrays = _arrays(trajectories)
    with pytest.raises(ValueError, match=match):
        DemonstrationBuffer(BOX, ACTS, **_bad(trajectories, **change(arrays)))  # type: ignore[arg-type]


def test_bad_spaces_and_empty(trajectories: list[Trajectory]) -> None:
    with pytest.raises(ValueError, match="Discrete"):
        DemonstrationBuffer(BOX, spaces.Box(-1, 1, (1,)), **_arrays(trajectories))
    with pytest.raises(ValueError, match="observation space"):
        DemonstrationBuffer(spaces.MultiBinary(3), ACTS, **_arrays(trajectories))
    with pytest.raises(ValueError, match="no trajectories"):
        DemonstrationBuffer.from_trajectories([], BOX, ACTS)
    empty = {k: v[:0] for k, v in _arrays(trajectories).items()}
    with pytest.raises(ValueError, match="no transitions"):
        DemonstrationBuffer(BOX, ACTS, **empty)


def test_bad_trajectory_objects() -> None:
    with pytest.raises(ValueError, match="len\\(acts\\) \\+ 1"):
        Trajectory(obs=np.zeros((3, 3)), acts=np.array([0, 1, 0]), terminal=True)
    with pytest.raises(ValueError, match="no transitions"):
        Trajectory(obs=np.zeros((1, 3)), acts=np.array([], dtype=int), terminal=True)
    with pytest.raises(ValueError, match="rewards"):
        Trajectory(obs=np.zeros((3, 3)), acts=np.array([0, 1]), terminal=True, rewards=np.zeros(3))


def test_bad_rewards_and_ids(trajectories: list[Trajectory]) -> None:
    arrays = _arrays(trajectories)
    with pytest.raises(ValueError, match="rewards\\[2\\] is NaN"):
        DemonstrationBuffer(BOX, ACTS, **arrays, rewards=np.where(np.arange(20) == 2, np.inf, 0.0))
    with pytest.raises(ValueError, match="unique"):
        DemonstrationBuffer(BOX, ACTS, **arrays, trajectory_ids=[1, 1, 2, 3])
    mixed = [trajectories[0], Trajectory(obs=trajectories[1].obs, acts=trajectories[1].acts, terminal=False)]
    with pytest.raises(ValueError, match="rewards for all or none"):
        DemonstrationBuffer.from_trajectories(mixed, BOX, ACTS)


# ----- states stored once, memory-mapped buffers ------------------------------------------------
def _mapped(array: np.ndarray) -> bool:
    """Whether ``array`` reads a memory-mapped file (itself or through the views it was made from)."""
    while array is not None:
        if isinstance(array, np.memmap | mmap.mmap):
            return True
        array = array.base  # type: ignore[assignment]
    return False


def test_next_observations_are_a_view_indexed_as_sb3_indexes_them(
    buffer: DemonstrationBuffer, trajectories: list[Trajectory]
) -> None:
    want = np.concatenate([t.obs[1:] for t in trajectories]).reshape(20, 1, 3)
    view = buffer.next_observations
    assert buffer.final_observations.shape == (4, 1, 3)  # the only states stored besides observations
    np.testing.assert_array_equal(np.asarray(view), want)
    rows = np.array([4, 0, 19, 9, 9, -1])
    np.testing.assert_array_equal(view[rows, np.zeros(6, dtype=np.int64), :], want[rows, 0, :])  # SB3's sample
    np.testing.assert_array_equal(view[rows, 0], want[rows, 0])
    np.testing.assert_array_equal(view[3:12], want[3:12])
    np.testing.assert_array_equal(view[want[:, 0, 0] > 0], want[want[:, 0, 0] > 0])
    np.testing.assert_array_equal(view[19], want[19])
    samples = buffer._get_samples(np.arange(20))
    np.testing.assert_array_equal(samples.next_observations.numpy(), want[:, 0])
    assert view.shape == (20, 1, 3) and len(view) == 20 and view.dtype == np.float32
    with pytest.raises(TypeError, match="read-only"):
        view[0] = 0.0
    with pytest.raises(AttributeError, match="view of observations"):
        buffer.next_observations = want
    with pytest.raises(TypeError, match="fixed data"):
        buffer.add(want[0], want[0], np.zeros(1), np.zeros(1), np.zeros(1), [{}])
    with pytest.raises(IndexError):
        view[np.array([20])]


def test_final_observations_build_the_same_buffer(trajectories: list[Trajectory]) -> None:
    arrays = _arrays(trajectories)
    finals = np.stack([t.obs[-1] for t in trajectories])
    direct = DemonstrationBuffer(BOX, ACTS, **{**arrays, "next_observations": None}, final_observations=finals)
    for key in ("observations", "actions", "next_observations", "terminations", "truncations"):
        np.testing.assert_array_equal(direct.flat()[key], arrays[key])
    with pytest.raises(ValueError, match="exactly one of"):
        DemonstrationBuffer(BOX, ACTS, **arrays, final_observations=finals)
    with pytest.raises(ValueError, match="one row per trajectory"):
        DemonstrationBuffer(BOX, ACTS, **{**arrays, "next_observations": None}, final_observations=finals[:2])


def test_memory_mapped_buffer_samples_as_the_one_in_memory(buffer: DemonstrationBuffer, tmp_path: Path) -> None:
    mapped = buffer.to_memmap(tmp_path / "demos")
    assert _mapped(mapped.observations) and _mapped(mapped.actions) and _mapped(mapped.final_observations)
    assert not mapped.observations.flags.writeable
    for key in ("observations", "actions", "next_observations", "terminations", "truncations", "rewards"):
        np.testing.assert_array_equal(mapped.flat()[key], buffer.flat()[key])
    np.testing.assert_array_equal(mapped.trajectory_ids, buffer.trajectory_ids)
    assert (mapped.env_id, mapped.has_rewards, mapped.metadata) == (buffer.env_id, True, buffer.metadata)
    for key in ("observations", "actions", "next_observations", "rewards", "dones"):
        np.random.seed(3)
        want = getattr(buffer.sample(8), key)
        np.random.seed(3)
        np.testing.assert_array_equal(getattr(mapped.sample(8), key).numpy(), want.numpy())
    again = DemonstrationBuffer.from_memmap(tmp_path / "demos")
    np.testing.assert_array_equal(again.flat()["next_observations"], buffer.flat()["next_observations"])
    with pytest.raises(FileExistsError, match="not empty"):
        buffer.to_memmap(tmp_path / "demos")
    with pytest.raises(FileNotFoundError, match=r"header\.json"):
        DemonstrationBuffer.from_memmap(tmp_path)
    (tmp_path / "demos" / "header.json").write_text('{"format": "other"}')
    with pytest.raises(ValueError, match="not a memory-mapped DemonstrationBuffer"):
        DemonstrationBuffer.from_memmap(tmp_path / "demos")
