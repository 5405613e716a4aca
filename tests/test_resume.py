"""Resumable BatchIRL runs: a run killed anywhere (``kill -9`` included) and resumed from its checkpoint ends
bit-identical to the uninterrupted run; NaN/inf stops name the component and keep the last good checkpoint."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch as th

from sb3_batchirl import BatchIRL, DemonstrationBuffer, load_demonstrations
from sb3_batchirl.common.save_util import ModelFileError
from sb3_batchirl.dsfn.dsfn import DSFN
from sb3_batchirl.irl import max_margin
from sb3_batchirl.irl.checkpoint import CheckpointMismatchError, read_checkpoint
from sb3_batchirl.irl.data_cues import AUTO_RULES
from sb3_batchirl.offline_dqn.losses import DoubleDQNLoss
from sb3_batchirl.offline_dqn.offline_dqn import OfflineDDQN
from sb3_batchirl.tril.policies import TRILNetwork
from sb3_batchirl.tril.tril import TRIL
from tests.test_model_files import model_header, rewrite_zip

TINY: dict[str, Any] = {
    "n_iterations": 2,
    "solver_steps": 60,
    "tril_kwargs": {"max_steps": 200, "eval_interval": 100},
    "estimator_kwargs": {"max_steps": 120, "eval_interval": 60},
}


class SimulatedKillError(Exception):
    """Stands in for the process dying at that point."""


@pytest.fixture(scope="module")
def demos() -> DemonstrationBuffer:
    return load_demonstrations("MountainCar-v0", n_trajectories=4, seed=0)


def make(demos: DemonstrationBuffer, **kwargs: Any) -> BatchIRL:
    return BatchIRL("MlpPolicy", demos, seed=0, device="cpu", **{**TINY, **kwargs})


@pytest.fixture(scope="module")
def reference(demos: DemonstrationBuffer) -> BatchIRL:
    """The uninterrupted run, without checkpoints."""
    return make(demos).learn()


def _equal(a: Any, b: Any) -> bool:
    """Exact equality of nested state (tensors bit for bit)."""
    if isinstance(a, th.Tensor):
        return isinstance(b, th.Tensor) and a.dtype == b.dtype and a.shape == b.shape and th.equal(a, b)
    if isinstance(a, dict):
        return isinstance(b, dict) and a.keys() == b.keys() and all(_equal(a[k], b[k]) for k in a)
    if isinstance(a, list | tuple):
        return isinstance(b, list | tuple) and len(a) == len(b) and all(map(_equal, a, b))
    return a == b


def assert_same_run(got: BatchIRL, want: BatchIRL) -> None:
    """Same weights, iterates, solver/estimator state and history, timing fields aside."""

    def rows(model: BatchIRL) -> list[dict[str, Any]]:
        return [{k: v for k, v in row.to_dict().items() if k != "seconds"} for row in model.history]

    assert rows(got) == rows(want)
    assert (got.best_iteration, got.num_timesteps) == (want.best_iteration, want.num_timesteps)
    np.testing.assert_array_equal(got.mu_expert, want.mu_expert)
    assert _equal(got.policy.state_dict(), want.policy.state_dict())
    assert _equal(got.iterate_states, want.iterate_states)
    assert _equal(got.tril.network.state_dict(), want.tril.network.state_dict())
    assert _equal(got.run_state.solver.training_state(), want.run_state.solver.training_state())
    assert _equal(got.run_state.estimator.training_state(), want.run_state.estimator.training_state())


def crash_on_call(
    monkeypatch: pytest.MonkeyPatch, owner: type, name: str, call: int, after: bool = True
) -> dict[str, int]:
    """Make ``owner.name`` raise :class:`SimulatedKillError` on its ``call``-th call (after its work if ``after``)."""
    real = getattr(owner, name)
    calls = {"n": 0}

    def wrapper(*args: Any, **kwargs: Any) -> Any:
        calls["n"] += 1
        if calls["n"] == call and not after:
            raise SimulatedKillError
        out = real(*args, **kwargs)
        if calls["n"] == call:
            raise SimulatedKillError  # its state has moved past the checkpoint, as in a process killed mid-step
        return out

    monkeypatch.setattr(owner, name, wrapper)
    return calls


# Where the first run dies, and what its checkpoint then holds: (stage, IRL iterations finished).
CRASH_POINTS = {
    "after TRIL": ((DSFN, "evaluate", 1), ("tril", 0)),
    "after iteration 0": ((OfflineDDQN, "learn", 1), ("iteration", 0)),
    "after iteration 1": ((OfflineDDQN, "learn", 2), ("iteration", 1)),
}


@pytest.mark.parametrize("point", list(CRASH_POINTS))
def test_resume_after_each_checkpoint(
    point: str, demos: DemonstrationBuffer, reference: BatchIRL, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    (owner, name, call), (stage, done) = CRASH_POINTS[point]
    path = tmp_path / "run.zip"
    with monkeypatch.context() as patch:
        crash_on_call(patch, owner, name, call)
        with pytest.raises(SimulatedKillError):
            make(demos, checkpoint_path=path).learn()
    saved = read_checkpoint(path)
    assert (saved.stage, saved.iterations_done, saved.finished) == (stage, done, False)
    resumed = make(demos).learn(resume_from=path)  # a fresh model, as the CLI builds it
    assert_same_run(resumed, reference)
    assert read_checkpoint(path).finished  # the resumed call kept checkpointing to the same file

    # Resuming a finished run trains nothing and gives the same result again.
    crash_on_call(monkeypatch, OfflineDDQN, "learn", 1, after=False)
    crash_on_call(monkeypatch, TRIL, "learn", 1, after=False)
    again = make(demos).learn(resume_from=path)
    assert [r.to_dict() for r in again.history] == [r.to_dict() for r in resumed.history]
    assert _equal(again.policy.state_dict(), reference.policy.state_dict())


def test_write_killed_before_rename_keeps_previous_checkpoint(
    demos: DemonstrationBuffer, reference: BatchIRL, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from sb3_batchirl.common import save_util

    path = tmp_path / "run.zip"
    real_replace = os.replace
    writes = {"n": 0}

    def dying_replace(src: str, dst: str) -> None:
        writes["n"] += 1
        if writes["n"] == 3:  # the checkpoint after iteration 1: dies with the new file complete but not renamed
            raise SimulatedKillError
        real_replace(src, dst)

    with monkeypatch.context() as patch:
        patch.setattr(save_util.os, "replace", dying_replace)
        with pytest.raises(SimulatedKillError):
            make(demos, checkpoint_path=path).learn()
    saved = read_checkpoint(path)
    assert (saved.stage, saved.iterations_done) == ("iteration", 0)
    assert not list(tmp_path.glob(".run.zip.*.tmp"))  # the writer removed its temp file on the way out
    (tmp_path / ".run.zip.x1y2.tmp").write_bytes(b"left by a writer killed with -9")
    assert_same_run(make(demos).learn(resume_from=path), reference)
    assert not list(tmp_path.glob(".run.zip.*.tmp"))  # resuming cleans up what a killed writer left


_KILLED_RUN = """
import json, sys, time
from pathlib import Path
from sb3_batchirl import BatchIRL, load_demonstrations
from sb3_batchirl.offline_dqn.offline_dqn import OfflineDDQN

checkpoint, marker, config = sys.argv[1], Path(sys.argv[2]), json.loads(sys.argv[3])
real_learn, calls = OfflineDDQN.learn, []

def learn_then_hang(self, *args, **kwargs):
    out = real_learn(self, *args, **kwargs)
    calls.append(1)
    if len(calls) == 2:  # iteration 2's solver has trained past the checkpoint: now wait for SIGKILL
        marker.write_text("mid-iteration")
        time.sleep(300)
    return out

OfflineDDQN.learn = learn_then_hang
demos = load_demonstrations("MountainCar-v0", n_trajectories=4, seed=0)
BatchIRL("MlpPolicy", demos, seed=0, device="cpu", checkpoint_path=checkpoint, **config).learn()
"""


def test_kill_minus_nine_mid_iteration_then_resume(
    demos: DemonstrationBuffer, reference: BatchIRL, tmp_path: Path
) -> None:
    path, marker = tmp_path / "run.zip", tmp_path / "mid_iteration"
    proc = subprocess.Popen(
        [sys.executable, "-c", _KILLED_RUN, str(path), str(marker), json.dumps(TINY)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        deadline = time.monotonic() + 150
        while not (marker.exists() and path.exists() and read_checkpoint(path).iterations_done >= 1):
            if proc.poll() is not None:
                pytest.fail(f"the run ended before it could be killed:\n{proc.communicate()[1][-3000:]}")
            assert time.monotonic() < deadline, "the run never reached iteration 2"
            time.sleep(0.05)
        proc.send_signal(signal.SIGKILL)
        assert proc.wait(timeout=30) == -signal.SIGKILL
    finally:
        if proc.poll() is None:
            proc.kill()
        proc.communicate()
    saved = read_checkpoint(path)
    assert (saved.stage, saved.iterations_done, saved.finished) == ("iteration", 1, False)
    assert_same_run(make(demos).learn(resume_from=path), reference)


def older_checkpoint(demos: DemonstrationBuffer, tmp_path: Path, setting: str, **kwargs: Any) -> tuple[Path, Any]:
    """A checkpoint of a run killed in iteration 1, rewritten as an earlier version wrote it: its configuration
    without ``setting``; returns its path and the value the run had."""
    path = tmp_path / "run.zip"
    with pytest.MonkeyPatch.context() as patch:
        crash_on_call(patch, DSFN, "evaluate", 1)
        with pytest.raises(SimulatedKillError):
            make(demos, checkpoint_path=path, **kwargs).learn()
    header = model_header(path)
    value = header["config"].pop(setting)
    older = tmp_path / "older.zip"
    rewrite_zip(path, older, {"header.json": json.dumps(header).encode()})
    return older, value


def test_a_checkpoint_from_before_reward_tail_resumes_at_the_clip(
    demos: DemonstrationBuffer, reference: BatchIRL, tmp_path: Path
) -> None:
    older, tail = older_checkpoint(demos, tmp_path, "reward_tail", reward_tail="clip")  # the only tail there was
    assert tail == "clip"
    with pytest.raises(CheckpointMismatchError, match="reward_tail"):
        make(demos).learn(resume_from=older)  # today's default is the soft tail: not the run that wrote it
    resumed = make(demos, reward_tail="clip").learn(resume_from=older)
    assert_same_run(resumed, reference)  # the tail is the reward transform's alone: the same run otherwise
    assert resumed.reward_transform is not None and resumed.reward_transform["tail"] == "clip"


def test_a_checkpoint_from_before_the_data_cues_resumes_under_the_first_rules(
    demos: DemonstrationBuffer, reference: BatchIRL, tmp_path: Path
) -> None:
    older, rules = older_checkpoint(demos, tmp_path, "auto_rules")
    assert rules == AUTO_RULES
    resumed = make(demos, checkpoint_path=tmp_path / "again.zip").learn(resume_from=older)
    assert not resumed.run_state.reads_cues and resumed.run_state.config["auto_rules"] == 1
    assert model_header(tmp_path / "again.zip")["config"]["auto_rules"] == 1  # and its checkpoints keep them
    assert_same_run(resumed, reference)  # MountainCar's endings are goals and its actions steer: the same run


def test_resume_refuses_other_data_config_budget_and_files(demos: DemonstrationBuffer, tmp_path: Path) -> None:
    path = tmp_path / "run.zip"
    with pytest.MonkeyPatch.context() as patch:
        crash_on_call(patch, DSFN, "evaluate", 1)
        with pytest.raises(SimulatedKillError):
            make(demos, checkpoint_path=path).learn()
    with pytest.raises(CheckpointMismatchError, match="solver_steps"):
        make(demos, solver_steps=61).learn(resume_from=path)
    with pytest.raises(CheckpointMismatchError, match="seed"):
        BatchIRL("MlpPolicy", demos, seed=1, device="cpu", **TINY).learn(resume_from=path)
    other = load_demonstrations("MountainCar-v0", n_trajectories=4, seed=1)
    with pytest.raises(CheckpointMismatchError, match="other demonstrations"):
        make(other).learn(resume_from=path)
    with pytest.raises(CheckpointMismatchError, match="total_timesteps=2"):
        make(demos).learn(total_timesteps=5, resume_from=path)
    with pytest.raises(ModelFileError, match="no such model file"):
        make(demos).learn(resume_from=tmp_path / "missing.zip")
    model_file = tmp_path / "model.zip"
    make(demos).save(model_file)
    with pytest.raises(ModelFileError, match="'BatchIRL' model, not 'BatchIRLCheckpoint'"):
        make(demos).learn(resume_from=model_file)
    with pytest.raises(ModelFileError, match="'BatchIRLCheckpoint' model, not 'BatchIRL'"):
        BatchIRL.load(path)
    with pytest.MonkeyPatch.context() as patch:
        crash_on_call(patch, TRIL, "learn", 1, after=False)
        with pytest.warns(UserWarning, match="cannot be resumed"), pytest.raises(SimulatedKillError):
            BatchIRL("MlpPolicy", demos, device="cpu", checkpoint_path=tmp_path / "unseeded.zip", **TINY).learn()


def _nan_tril_loss(patch: pytest.MonkeyPatch) -> None:
    real = TRILNetwork.loss

    def loss(self: TRILNetwork, *args: Any) -> Any:
        per_step, total = real(self, *args)
        return per_step * float("nan"), total

    patch.setattr(TRILNetwork, "loss", loss)


def _nan_after_calls(owner: type, name: str, call: int, poison: Callable[[Any], Any]) -> Callable[..., None]:
    def apply(patch: pytest.MonkeyPatch) -> None:
        real, calls = getattr(owner, name), {"n": 0}

        def wrapper(*args: Any, **kwargs: Any) -> Any:
            calls["n"] += 1
            out = real(*args, **kwargs)
            return poison(out) if calls["n"] >= call else out

        patch.setattr(owner, name, wrapper)

    return apply


def _nan_mu(result: Any) -> Any:
    return type(result)(**{**result.__dict__, "mu": np.full_like(result.mu, np.nan)})


def _nan_loss(out: Any) -> Any:
    loss, stats = out
    return loss * float("nan"), stats * float("nan")


def _nan_weights(solution: Any) -> Any:
    return type(solution)(**{**solution.__dict__, "w": np.full_like(solution.w, np.nan)})


# component -> (poison, the iteration it fails in, what the kept checkpoint then holds: (stage, iterations))
NAN_CASES: dict[str, tuple[Callable[[pytest.MonkeyPatch], None], int, tuple[str, int] | None]] = {
    "TRIL": (_nan_tril_loss, 0, None),
    "QP": (_nan_after_calls(max_margin, "max_margin_weights", 1, _nan_weights), 1, ("iteration", 0)),
    "OfflineDDQN": (_nan_after_calls(DoubleDQNLoss, "__call__", 70, _nan_loss), 2, ("iteration", 1)),
    "DSFN": (_nan_after_calls(DSFN, "evaluate", 3, _nan_mu), 2, ("iteration", 1)),
}


@pytest.mark.parametrize("component", list(NAN_CASES))
def test_nan_names_component_and_iteration_and_keeps_checkpoint(
    component: str, demos: DemonstrationBuffer, reference: BatchIRL, tmp_path: Path
) -> None:
    poison, iteration, kept = NAN_CASES[component]
    path = tmp_path / "run.zip"
    with pytest.MonkeyPatch.context() as patch:
        poison(patch)
        with pytest.raises(FloatingPointError, match=rf"BatchIRL iteration {iteration}, {component}: ") as info:
            qp = {"weight_method": "max_margin"} if component == "QP" else {}  # the default weight step is no QP
            make(demos, **qp).learn(checkpoint_path=path)  # set per learn() call here, by the constructor elsewhere
    if kept is None:
        assert "no checkpoint was written" in str(info.value) and not path.exists()
        return
    assert f"last good checkpoint (after iteration {kept[1]}) is kept at {path}" in str(info.value)
    saved = read_checkpoint(path)
    assert (saved.stage, saved.iterations_done) == kept
    if component == "DSFN":  # the kept checkpoint is good: resuming without the fault ends as the clean run
        assert_same_run(make(demos).learn(resume_from=path), reference)


def test_result_does_not_depend_on_torch_threads_outside(demos: DemonstrationBuffer) -> None:
    # A resumed run may continue in a process with another torch thread count (pytest workers cap it at 1, a
    # fresh process has one per core); every learner runs its sums on its own cpu_threads, so both agree.
    previous = th.get_num_threads()
    try:
        runs = []
        for threads in (1, 2):
            th.set_num_threads(threads)
            runs.append(make(demos).learn())
    finally:
        th.set_num_threads(previous)
    assert_same_run(runs[0], runs[1])
