"""Memory-mapped demonstrations: a :class:`~sb3_batchirl.data.DemonstrationBuffer` on disk as plain ``.npy`` arrays.

``np.load(..., mmap_mode="r")`` maps each array read-only, so a buffer larger than memory samples as any other:
the OS pages in the rows that are read. Only plain numeric arrays and a JSON header are written (no pickle).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from sb3_batchirl.common.save_util import space_from_dict, space_to_dict, to_jsonable

if TYPE_CHECKING:
    from sb3_batchirl.data.buffer import DemonstrationBuffer

MEMMAP_FORMAT = "sb3_batchirl.demonstrations.memmap/1"
_ARRAYS = ("observations", "final_observations", "actions", "terminations", "truncations", "trajectory_ids")


def write_memmap(buffer: DemonstrationBuffer, directory: str | Path) -> None:
    """Write ``buffer``'s arrays and header into ``directory`` (new or empty).

    :raises FileExistsError: ``directory`` holds files already
    """
    folder = Path(directory)
    if folder.exists() and any(folder.iterdir()):
        raise FileExistsError(f"{folder} is not empty: give a new or empty folder for the memory-mapped buffer")
    folder.mkdir(parents=True, exist_ok=True)
    flat = buffer.flat()
    arrays = {
        "observations": flat["observations"],
        "final_observations": buffer.final_observations.reshape(-1, *flat["observations"].shape[1:]),
        "actions": flat["actions"],
        "terminations": flat["terminations"],
        "truncations": flat["truncations"],
        "trajectory_ids": buffer.trajectory_ids,
        **({"rewards": flat["rewards"]} if buffer.has_rewards else {}),
    }
    for name, array in arrays.items():
        np.save(folder / f"{name}.npy", array, allow_pickle=False)
    header = {
        "format": MEMMAP_FORMAT,
        "observation_space": space_to_dict(buffer.observation_space),
        "action_space": space_to_dict(buffer.action_space),
        "env_id": buffer.env_id,
        "expert_return": buffer.expert_return,
        "random_return": buffer.random_return,
        "metadata": to_jsonable(buffer.metadata),
        "arrays": sorted(arrays),
    }
    (folder / "header.json").write_text(json.dumps(header))


def read_memmap(directory: str | Path) -> dict[str, Any]:
    """The constructor arguments of the buffer in ``directory``, its arrays memory-mapped read-only.

    :raises FileNotFoundError: the folder or one of its arrays is missing
    :raises ValueError: its header or arrays are not a memory-mapped DemonstrationBuffer's
    """
    folder = Path(directory)
    if not (folder / "header.json").is_file():
        raise FileNotFoundError(f"{folder} holds no header.json: not a folder written by DemonstrationBuffer.to_memmap")
    try:
        header = json.loads((folder / "header.json").read_text())
        if header.get("format") != MEMMAP_FORMAT:
            raise ValueError(f"format {header.get('format')!r}, expected {MEMMAP_FORMAT!r}")
        spaces_ = space_from_dict(header["observation_space"]), space_from_dict(header["action_space"])
        names = [*_ARRAYS, *(["rewards"] if "rewards" in header["arrays"] else [])]  # fixed names: no paths read
        arrays = {name: np.load(folder / f"{name}.npy", mmap_mode="r") for name in names}
    except FileNotFoundError:
        raise
    except (ValueError, KeyError, TypeError, AttributeError) as err:
        raise ValueError(f"{folder}: not a memory-mapped DemonstrationBuffer ({type(err).__name__}: {err})") from err
    return dict(
        observation_space=spaces_[0],
        action_space=spaces_[1],
        observations=arrays["observations"],
        actions=arrays["actions"],
        next_observations=None,
        final_observations=arrays["final_observations"],
        terminations=arrays["terminations"],
        truncations=arrays["truncations"],
        rewards=arrays.get("rewards"),
        trajectory_ids=arrays["trajectory_ids"],
        env_id=header.get("env_id"),
        expert_return=header.get("expert_return"),
        random_return=header.get("random_return"),
        metadata=header.get("metadata"),
    )
