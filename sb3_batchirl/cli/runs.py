"""Run folders in the zoo's log layout, made visible only once their model is written.

A run is written in ``<log>/<algo>/<env>_<id>.incomplete/`` and renamed to ``<env>_<id>/`` after its model
file is saved, so a crashed or running ``train`` never becomes the "latest run" that ``evaluate``, ``enjoy``
or the zoo's ``enjoy`` pick (the zoo counts only ``<env>_<digits>`` folders). The id is reserved by creating
the ``.incomplete`` folder, which fails for all but one of several ``train`` commands racing for it; the
losers take the next id.
"""

from __future__ import annotations

import glob
import os
from pathlib import Path

#: Suffix of a run folder whose model is not written yet (a running, crashed or killed ``train``).
INCOMPLETE = ".incomplete"


def _run_ids(log_path: str | Path, env_id: str, suffix: str = "") -> list[int]:
    """The ``<id>`` of each ``<env>_<id><suffix>`` entry in ``log_path``, parsed as the zoo parses them."""
    ids = []
    pattern = os.path.join(glob.escape(str(log_path)), f"{glob.escape(env_id)}_[0-9]*{suffix}")
    for path in glob.glob(pattern):
        name = os.path.basename(path)[: len(os.path.basename(path)) - len(suffix)]
        prefix, _, run_id = name.rpartition("_")
        if prefix == env_id and run_id.isdigit():
            ids.append(int(run_id))
    return ids


def latest_run_id(log_path: str | Path, env_id: str) -> int:
    """Greatest ``<id>`` of the finished ``<env>_<id>`` folders in ``log_path`` (0 if none), as the zoo counts."""
    return max(_run_ids(log_path, env_id), default=0)


def new_run_dir(log_folder: str | Path, env_id: str, algo: str) -> Path:
    """Reserve the next run id: create ``<log_folder>/<algo>/<env>_<id>.incomplete/<env>/`` and return the run part.

    The id is one above every finished and incomplete run; creating the folder is atomic, so of several
    commands racing for an id exactly one gets it and the others move on to the next.
    """
    log_path = Path(log_folder) / algo
    log_path.mkdir(parents=True, exist_ok=True)
    run_id = max(latest_run_id(log_path, env_id), *_run_ids(log_path, env_id, INCOMPLETE), 0) + 1
    while True:
        run_dir = log_path / f"{env_id}_{run_id}{INCOMPLETE}"
        if not (log_path / f"{env_id}_{run_id}").exists():
            try:
                run_dir.mkdir()
                break
            except FileExistsError:  # another `train` reserved it between our look and our mkdir
                pass
        run_id += 1
    (run_dir / env_id).mkdir()
    return run_dir


def final_dir(run_dir: Path) -> Path:
    """Where a run folder ends up once its model is written (itself, for a folder without the suffix)."""
    return run_dir.with_name(run_dir.name.removesuffix(INCOMPLETE))


def finish_run(run_dir: Path, env_id: str) -> Path:
    """Rename a run folder whose model is written to ``<env>_<id>``; return the new path.

    When that name was taken meanwhile (by the zoo's own ``train``, which does not see our reservations),
    the run takes the next free id.
    """
    target = final_dir(run_dir)
    if target == run_dir:
        return run_dir
    log_path, run_id = run_dir.parent, int(target.name.rpartition("_")[2])
    while True:
        if not target.exists():
            try:
                run_dir.rename(target)
                return target
            except OSError:  # created between the check and the rename
                pass
        run_id += 1
        target = log_path / f"{env_id}_{run_id}"
