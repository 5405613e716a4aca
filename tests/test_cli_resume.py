"""`train` killed with SIGKILL inside an IRL iteration and continued with `--resume` ends as an uninterrupted run."""

from __future__ import annotations

import csv
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from sb3_batchirl.irl.checkpoint import read_checkpoint

ROOT = Path(__file__).resolve().parent.parent
# Iteration 2's solver takes a few seconds, long enough to kill the run inside it.
PARAMS = [
    "n_timesteps:2",
    "solver_steps:3000",
    "accuracy_change_tol:0",
    "tril_kwargs.max_steps:200",
    "tril_kwargs.eval_interval:100",
    "estimator_kwargs.max_steps:120",
    "estimator_kwargs.eval_interval:60",
]
ARGS = [
    "train",
    "--env",
    "MountainCar-v0",
    "--n-trajectories",
    "4",
    "--seed",
    "0",
    "--device",
    "cpu",
    "--verbose",
    "0",
    "-params",
    *PARAMS,
]


def _env() -> dict[str, str]:
    return {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")])}


def _train(folder: Path, *extra: str) -> None:
    out = subprocess.run(
        [sys.executable, "-m", "sb3_batchirl", *ARGS, "-f", str(folder), *extra],
        env=_env(),
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert out.returncode == 0, out.stderr[-3000:]


def _rows(path: Path, drop: str = "seconds") -> list[dict[str, str]]:
    with path.open() as f:
        return [{k: v for k, v in row.items() if k != drop} for row in csv.DictReader(f)]


@pytest.mark.slow
def test_sigkill_mid_iteration_then_resume_matches_uninterrupted(tmp_path: Path) -> None:
    killed = tmp_path / "killed"
    proc = subprocess.Popen(
        [sys.executable, "-m", "sb3_batchirl", *ARGS, "-f", str(killed)],
        env=_env(),
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
    )
    run_dir = killed / "batchirl" / "MountainCar-v0_1"  # its name once finished; until then it is .incomplete
    unfinished = killed / "batchirl" / "MountainCar-v0_1.incomplete"
    checkpoint = unfinished / "checkpoint.zip"
    try:
        deadline = time.monotonic() + 300
        while not (checkpoint.exists() and read_checkpoint(checkpoint).iterations_done >= 1):
            if proc.poll() is not None:
                pytest.fail(f"the run ended before it could be killed:\n{proc.communicate()[1][-3000:]}")
            assert time.monotonic() < deadline, "the run never finished its first IRL iteration"
            time.sleep(0.02)
        proc.send_signal(signal.SIGKILL)  # inside iteration 2: its solver is training
        assert proc.wait(timeout=30) == -signal.SIGKILL
    finally:
        if proc.poll() is None:
            proc.kill()
        proc.communicate()
    state = read_checkpoint(checkpoint)
    assert (state.iterations_done, state.finished) == (1, False)
    assert not (unfinished / "MountainCar-v0.zip").exists() and not run_dir.exists(), "not the latest run yet"

    out = subprocess.run(  # the run as the user will call it: --resume finds its .incomplete folder
        [sys.executable, "-m", "sb3_batchirl", "train", "--resume", str(run_dir)],
        env=_env(),
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert out.returncode == 0, out.stderr[-3000:]
    assert (run_dir / "MountainCar-v0.zip").is_file() and not unfinished.exists()
    _train(tmp_path / "straight")
    reference = tmp_path / "straight" / "batchirl" / "MountainCar-v0_1"
    assert _rows(run_dir / "history.csv") == _rows(reference / "history.csv")
    assert (run_dir / "reward_weights.csv").read_text() == (reference / "reward_weights.csv").read_text()
    assert len(_rows(run_dir / "history.csv")) == 3  # TRIL and both IRL iterations


def test_resume_of_a_folder_that_is_not_a_run(tmp_path: Path) -> None:
    out = subprocess.run(
        [sys.executable, "-m", "sb3_batchirl", "train", "--resume", str(tmp_path)],
        env=_env(),
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert out.returncode != 0 and "not a run folder" in out.stderr
