"""Progress of the long stages (TRIL, DSFN, the solver) with an ETA, shown only while a reporter is active.

Training code marks its stages with :func:`stage`; without an active reporter that costs nothing. The
command line activates :class:`RichProgress` (``rich`` is a dependency); from Python::

    from sb3_batchirl.common.progress import show_progress

    with show_progress():
        model.learn()

A reporter reads each stage's step counter from a background thread a few times a second, so the training
loops pay nothing per step for it (a stage without its own counter counts its optimizer's steps with a
post-step hook).
"""

from __future__ import annotations

import contextlib
import threading
from collections.abc import Callable, Iterator
from typing import Any, Protocol

import torch as th


class Reporter(Protocol):
    """Shows one stage at a time: a name, a step budget (None when unknown) and a step counter to read."""

    def begin(self, name: str, total: int | None, counter: Callable[[], int]) -> None:
        """A stage starts."""

    def end(self) -> None:
        """The stage that began last is over."""


_active: list[Reporter] = []  # the innermost reporter is last; empty: stages are not shown


class _OptimizerSteps:
    """Counts an optimizer's steps with a post-step hook (for stages whose loops keep no counter)."""

    def __init__(self, optimizer: th.optim.Optimizer) -> None:
        self.steps = 0
        self._handle = optimizer.register_step_post_hook(self._count)

    def _count(self, *_: Any) -> None:
        self.steps += 1

    def remove(self) -> None:
        self._handle.remove()


@contextlib.contextmanager
def stage(
    name: str, total: int | None, counter: Callable[[], int] | None = None, optimizer: Any = None
) -> Iterator[None]:
    """Mark a stage for the active reporter (nothing at all without one).

    :param name: what the user reads (``"TRIL warm start"``, ``"iteration 3: OfflineDDQN"``)
    :param total: its step budget (it may stop early); None when unknown
    :param counter: steps done so far in this stage
    :param optimizer: count this optimizer's steps instead (when the stage has no counter of its own)
    """
    if not _active:
        yield
        return
    hooked = _OptimizerSteps(optimizer) if counter is None and isinstance(optimizer, th.optim.Optimizer) else None
    read: Callable[[], int] = counter or (lambda: hooked.steps if hooked is not None else 0)
    reporter = _active[-1]
    reporter.begin(name, total, read)
    try:
        yield
    finally:
        reporter.end()
        if hooked is not None:
            hooked.remove()


@contextlib.contextmanager
def reporting(reporter: Reporter) -> Iterator[Reporter]:
    """Make ``reporter`` show the stages run inside the block."""
    _active.append(reporter)
    try:
        yield reporter
    finally:
        _active.remove(reporter)


class RichProgress:
    """A ``rich`` display: the current stage's bar with steps, elapsed time and ETA, plus an optional overall task.

    :param interval: seconds between two reads of the stage's counter
    :param overall: name and total of an overall task (``("IRL iterations", 10)``) advanced with :meth:`advance`
    """

    def __init__(self, interval: float = 0.25, overall: tuple[str, int] | None = None) -> None:
        from rich.progress import (
            BarColumn,
            MofNCompleteColumn,
            Progress,
            TextColumn,
            TimeElapsedColumn,
            TimeRemainingColumn,
        )

        columns = (TextColumn("{task.description:<34}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn())
        self.progress = Progress(*columns, TextColumn("ETA"), TimeRemainingColumn())
        self.interval = interval
        self._overall = None if overall is None else self.progress.add_task(overall[0], total=overall[1])
        self._task: Any = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def __enter__(self) -> RichProgress:
        self.progress.start()
        return self

    def __exit__(self, *_: object) -> None:
        self.progress.stop()

    def advance(self, steps: int = 1) -> None:
        """Advance the overall task."""
        if self._overall is not None:
            self.progress.advance(self._overall, steps)

    def begin(self, name: str, total: int | None, counter: Callable[[], int]) -> None:
        """Show a new stage in the stage line, read by a background thread until :meth:`end`."""
        if self._task is None:
            self._task = self.progress.add_task(name, total=total)
        else:
            self.progress.reset(self._task, total=total, description=name)
        self._stop.clear()
        self._thread = threading.Thread(target=self._poll, args=(counter,), daemon=True)
        self._thread.start()

    def _poll(self, counter: Callable[[], int]) -> None:
        while not self._stop.wait(self.interval):
            self.progress.update(self._task, completed=counter())
        self.progress.update(self._task, completed=counter())

    def end(self) -> None:
        """Stop reading the stage's counter (its last value stays shown)."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join()
            self._thread = None


@contextlib.contextmanager
def show_progress(overall: tuple[str, int] | None = None) -> Iterator[RichProgress]:
    """Show the stages run inside the block with a ``rich`` progress display (see :class:`RichProgress`)."""
    with RichProgress(overall=overall) as display, reporting(display):
        yield display
