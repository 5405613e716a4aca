"""Expert DQN agents on disk: a JSON header plus policy weights, read back without unpickling.

Experts are stored as a JSON header (env id, network, seed, measured return) plus the policy's
``state_dict`` read back with ``torch.load(weights_only=True)``; SB3's own zip format would
unpickle objects from the file, which we never do for data a user may have downloaded. Training
them is the command line's job (``python -m sb3_batchirl experts train``).
"""

from __future__ import annotations

import json
import pickle
from pathlib import Path
from typing import Any

import gymnasium as gym
import torch as th
from stable_baselines3 import DQN

from sb3_batchirl.common.save_util import ModelFileError

#: Where the bundled experts and demonstrations live inside the package.
ASSETS_DIR = Path(__file__).resolve().parent / "assets"

#: Greedy mean return (over >= 50 episodes) an expert must reach to be accepted.
EXPERT_THRESHOLDS: dict[str, float] = {
    "CartPole-v1": 500.0,
    "MountainCar-v0": -110.0,
    "Acrobot-v1": -85.0,
}


def save_expert(model: DQN, path_stem: str | Path, meta: dict[str, Any]) -> None:
    """Write ``<stem>.pth`` (policy weights) and ``<stem>.json`` (everything needed to rebuild)."""
    stem = Path(path_stem)
    stem.parent.mkdir(parents=True, exist_ok=True)
    th.save(model.policy.state_dict(), stem.with_suffix(".pth"))
    stem.with_suffix(".json").write_text(json.dumps(meta, indent=2, sort_keys=True) + "\n")


def load_expert(env_id: str, path_stem: str | Path | None = None, device: str = "cpu") -> DQN:
    """Rebuild an expert DQN from its JSON header and weights (bundled ones by default).

    :raises FileNotFoundError: when no expert is stored for ``env_id``
    :raises ModelFileError: for a header that is not JSON or weights that are not this expert's state dict
    """
    stem = Path(path_stem) if path_stem is not None else ASSETS_DIR / f"{env_id}_expert"
    header, weights = stem.with_suffix(".json"), stem.with_suffix(".pth")
    if not header.is_file() or not weights.is_file():
        raise FileNotFoundError(
            f"no expert stored at {str(stem)!r} (.json + .pth); train one with "
            f"`python -m sb3_batchirl.cli.experts train --env {env_id}`"
        )
    try:
        meta = json.loads(header.read_text())
    except (UnicodeDecodeError, json.JSONDecodeError) as err:
        raise ModelFileError(f"{str(header)!r} is not an expert header (JSON): {err}") from None
    if not isinstance(meta, dict) or meta.get("env_id") != env_id:
        found = meta.get("env_id") if isinstance(meta, dict) else None
        raise ValueError(f"expert at {str(stem)!r} is for {found!r}, not {env_id!r}")
    model = DQN("MlpPolicy", gym.make(env_id), policy_kwargs=meta.get("policy_kwargs"), buffer_size=1, device=device)
    try:  # weights_only: a crafted .pth cannot run code; whatever else it holds is refused as a bad file
        state = th.load(weights, map_location=device, weights_only=True)
        model.policy.load_state_dict(state)
    except Exception as err:  # UnpicklingError, RuntimeError (zip or shapes), KeyError, ...: all a bad weights file
        # torch's own text for a refused pickle suggests weights_only=False, the one thing never to do with it
        unsafe = isinstance(err, pickle.UnpicklingError)
        reason = "it holds objects other than tensors, which are never unpickled" if unsafe else str(err)
        reason = " ".join(reason.split())[:300]
        raise ModelFileError(
            f"{str(weights)!r} is not the policy weights of the expert its .json describes "
            f"({type(err).__name__}: {reason})"
        ) from None
    model.policy.set_training_mode(False)
    return model


def expert_meta(env_id: str, path_stem: str | Path | None = None) -> dict[str, Any]:
    """The JSON header of a stored expert (bundled by default)."""
    stem = Path(path_stem) if path_stem is not None else ASSETS_DIR / f"{env_id}_expert"
    return dict(json.loads(stem.with_suffix(".json").read_text()))
