"""Progress inside BatchIRL's stages: TRIL, DSFN and the solver report their steps to an active reporter."""

from __future__ import annotations

import time
from collections.abc import Callable

import pytest
import torch as th

from sb3_batchirl import BatchIRL
from sb3_batchirl.common import progress

TINY = {
    "n_iterations": 1,
    "solver_steps": 20,
    "tril_kwargs": {"max_steps": 50, "eval_interval": 25},
    "estimator_kwargs": {"max_steps": 40, "eval_interval": 20},
}


class Recorder:
    """A reporter that keeps each stage's name, budget, final count and duration."""

    def __init__(self) -> None:
        self.stages: list[tuple[str, int | None, int, float]] = []
        self._open: tuple[str, int | None, Callable[[], int], float] | None = None

    def begin(self, name: str, total: int | None, counter: Callable[[], int]) -> None:
        assert self._open is None, "stages do not nest"
        self._open = (name, total, counter, time.perf_counter())

    def end(self) -> None:
        assert self._open is not None
        name, total, counter, began = self._open
        self.stages.append((name, total, counter(), time.perf_counter() - began))
        self._open = None


@pytest.fixture(scope="module")
def recorded() -> tuple[BatchIRL, Recorder]:
    threads = th.get_num_threads()
    th.set_num_threads(1)
    recorder = Recorder()
    model = BatchIRL("MlpPolicy", "MountainCar-v0", n_trajectories=3, seed=0, device="cpu", verbose=0, **TINY)
    with progress.reporting(recorder):
        model.learn()
    th.set_num_threads(threads)
    return model, recorder


def test_every_stage_reports_its_steps(recorded: tuple[BatchIRL, Recorder]) -> None:
    model, recorder = recorded
    names = [stage[0] for stage in recorder.stages]
    assert names == [
        "TRIL warm start",
        "iteration 0: mu^pi (dsfn)",
        "iteration 1: solver (OfflineDDQN)",
        "iteration 1: mu^pi (dsfn)",
    ]
    tril, dsfn0, solver, dsfn1 = recorder.stages
    assert tril[1] == 50 and tril[2] == model.tril.num_steps > 0
    assert solver[1:3] == (20, 20)
    for stage in (dsfn0, dsfn1):
        assert stage[1] == 40 and 0 < stage[2] <= 40 and stage[2] % 20 == 0  # whole evaluation intervals
    assert dsfn0[2] == model.history[0].estimator_steps


def test_iteration_zero_counts_tril_training(recorded: tuple[BatchIRL, Recorder]) -> None:
    model, recorder = recorded
    tril_seconds, dsfn_seconds = recorder.stages[0][3], recorder.stages[1][3]
    assert model.history[0].seconds >= tril_seconds + dsfn_seconds


def test_no_reporter_no_cost_and_default_verbose_says_what_runs(capsys: pytest.CaptureFixture[str]) -> None:
    with progress.stage("anything", 3):  # no reporter: a no-op
        pass
    model = BatchIRL("MlpPolicy", "MountainCar-v0", n_trajectories=3, seed=0, device="cpu", **TINY)
    assert model.verbose == 1
    with progress.show_progress(overall=("IRL iterations", 1)) as display:
        model.learn(callback=lambda _l, _g: display.advance() or True)
    out = capsys.readouterr().out
    assert "BatchIRL: TRIL warm start on" in out and "IRL iteration 1 [OfflineDDQN]" in out
