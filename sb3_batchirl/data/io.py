"""Demonstration files: ``.npz`` arrays plus a JSON header, read with ``allow_pickle=False``.

Each trajectory's states are stored once (``T + 1`` rows), so ``s'`` is not duplicated; the header
keeps the spaces, env id, measured expert/random returns and the format version.
"""

from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path
from typing import Any

import numpy as np
import torch as th

from sb3_batchirl.common.save_util import space_from_dict, space_to_dict, to_jsonable
from sb3_batchirl.data.buffer import DemonstrationBuffer

FORMAT = "sb3_batchirl.demonstrations"
FORMAT_VERSION = 1
_ARRAYS = ("states", "actions", "lengths", "terminated", "trajectory_ids")


class DemonstrationFileError(ValueError):
    """A demonstration file is missing, truncated, corrupted, foreign or from a newer version."""


def save_buffer(buffer: DemonstrationBuffer, path: str | Path) -> None:
    """Write ``buffer`` to ``path`` (``.npz`` added if missing) atomically: temp file, then rename."""
    path = Path(path)
    if path.suffix != ".npz":
        path = path.with_name(path.name + ".npz")
    flat = buffer.flat()
    # The state sequence of each trajectory: its s_t for every step, then its final s'.
    pieces = []
    for start, end in zip(buffer.traj_starts, buffer.traj_ends):
        pieces += [flat["observations"][start:end], flat["next_observations"][end - 1 : end]]
    header = {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "observation_space": space_to_dict(buffer.observation_space),
        "action_space": space_to_dict(buffer.action_space),
        "env_id": buffer.env_id,
        "expert_return": buffer.expert_return,
        "random_return": buffer.random_return,
        "has_rewards": buffer.has_rewards,
        "n_trajectories": buffer.n_trajectories,
        "n_transitions": buffer.n_transitions,
        "metadata": to_jsonable(buffer.metadata),
    }
    arrays: dict[str, np.ndarray] = {
        "header": np.frombuffer(json.dumps(header).encode(), dtype=np.uint8),
        "states": np.concatenate(pieces),
        "actions": flat["actions"],
        "lengths": buffer.trajectory_lengths(),
        "terminated": buffer.traj_terminated,
        "trajectory_ids": buffer.trajectory_ids,
    }
    if buffer.has_rewards:
        arrays["rewards"] = flat["rewards"]
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            np.savez_compressed(f, **arrays)  # type: ignore[arg-type]
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, 0o644)  # mkstemp makes the file private; a data file is meant to be shared
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def load_buffer(path: str | Path, device: th.device | str = "auto") -> DemonstrationBuffer:
    """Read a file written by :func:`save_buffer`.

    :raises DemonstrationFileError: for a missing, truncated, corrupted, foreign or newer file
    """
    path = Path(path)
    if not path.is_file():
        raise DemonstrationFileError(f"demonstration file {str(path)!r} does not exist")
    try:
        with np.load(path, allow_pickle=False) as npz:
            data = {k: npz[k] for k in npz.files}
    # zipfile/zlib/numpy raise many types on damaged input (BadZipFile, zlib.error, NotImplementedError for a
    # flipped compression method, ...); every one of them means the same thing to the user.
    except Exception as exc:
        raise DemonstrationFileError(
            f"{str(path)!r} is not a readable demonstration file (truncated or corrupted?): {exc}"
        ) from exc
    header = _read_header(data, path)
    missing = [k for k in _ARRAYS if k not in data]
    if missing:
        raise DemonstrationFileError(f"{str(path)!r} lacks the arrays {missing}; it is truncated or not ours")
    try:
        arrays = _rows(data)
        spaces = (space_from_dict(header["observation_space"]), space_from_dict(header["action_space"]))
    except (ValueError, KeyError, TypeError, IndexError, OverflowError) as exc:
        raise DemonstrationFileError(f"{str(path)!r} holds inconsistent data (corrupted?): {exc}") from exc
    try:  # the arrays fit together: what the buffer refuses now is the data itself (float actions, NaN, ...)
        return _build(spaces, arrays, data, header, device)
    except (ValueError, KeyError, TypeError) as exc:
        raise DemonstrationFileError(f"{str(path)!r} holds invalid demonstrations: {exc}") from exc


def _read_header(data: dict[str, np.ndarray], path: Path) -> dict[str, Any]:
    if "header" not in data:
        raise DemonstrationFileError(f"{str(path)!r} has no sb3_batchirl header: it is a foreign .npz file")
    try:
        header = json.loads(data["header"].tobytes().decode())
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise DemonstrationFileError(f"{str(path)!r} has a corrupted header: {exc}") from exc
    if not isinstance(header, dict) or header.get("format") != FORMAT:
        raise DemonstrationFileError(f"{str(path)!r} is not an sb3_batchirl demonstration file")
    version = header.get("format_version")
    if not isinstance(version, int) or version > FORMAT_VERSION:
        raise DemonstrationFileError(
            f"{str(path)!r} was written in demonstration format v{version}, newer than this sb3_batchirl "
            f"reads (v{FORMAT_VERSION}); upgrade the package"
        )
    return header


def _rows(data: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """The flat transition arrays from the stored state sequences (the structure must add up)."""
    lengths = data["lengths"].astype(np.int64)
    if lengths.ndim != 1 or np.any(lengths < 1) or len(data["states"]) != lengths.sum() + len(lengths):
        raise ValueError("trajectory lengths do not match the stored states")
    ends = np.cumsum(lengths + 1)  # exclusive ends in the state sequence
    starts = ends - lengths - 1
    state_rows = np.concatenate([np.arange(a, b - 1) for a, b in zip(starts, ends)])
    states = data["states"]
    n = int(lengths.sum())
    terminated = data["terminated"]
    if terminated.shape != lengths.shape:
        raise ValueError(f"{len(lengths)} trajectories but {terminated.size} end flags")
    term = np.zeros(n, dtype=bool)
    trunc = np.zeros(n, dtype=bool)
    last = np.cumsum(lengths) - 1
    term[last] = terminated.astype(bool)
    trunc[last] = ~terminated.astype(bool)
    return {
        "observations": states[state_rows],
        "next_observations": states[state_rows + 1],
        "terminations": term,
        "truncations": trunc,
    }


def _build(
    spaces: tuple[Any, Any],
    arrays: dict[str, np.ndarray],
    data: dict[str, np.ndarray],
    header: dict[str, Any],
    device: th.device | str,
) -> DemonstrationBuffer:
    return DemonstrationBuffer(
        *spaces,
        observations=arrays["observations"],
        actions=data["actions"],
        next_observations=arrays["next_observations"],
        terminations=arrays["terminations"],
        truncations=arrays["truncations"],
        rewards=data["rewards"] if header.get("has_rewards") else None,
        trajectory_ids=data["trajectory_ids"],
        env_id=header.get("env_id"),
        expert_return=header.get("expert_return"),
        random_return=header.get("random_return"),
        metadata=header.get("metadata") or {},
        device=device,
    )
