"""The demonstrations shipped with the package, and the command that regenerates them.

``load_demonstrations("CartPole-v1", n_trajectories=10, seed=0)`` returns bundled data (100
expert trajectories per env, from the bundled DQN experts); any other string is a file path.
"""

from __future__ import annotations

from pathlib import Path

import torch as th

from sb3_batchirl.data.buffer import DemonstrationBuffer
from sb3_batchirl.data.collect import collect_demonstrations, random_return
from sb3_batchirl.data.io import load_buffer

ASSETS_DIR = Path(__file__).resolve().parent / "assets"

#: Env ids with bundled experts and demonstrations.
BUNDLED_ENVS = ("CartPole-v1", "MountainCar-v0", "Acrobot-v1")


def bundled_path(env_id: str) -> Path:
    """Path of the bundled demonstration file of ``env_id``."""
    return ASSETS_DIR / f"{env_id}_demos.npz"


def load_demonstrations(
    name_or_path: str | Path,
    n_trajectories: int | None = None,
    seed: int | None = 0,
    device: th.device | str = "auto",
) -> DemonstrationBuffer:
    """Load bundled demonstrations by env id, or a file saved with ``DemonstrationBuffer.save``.

    :param name_or_path: one of :data:`BUNDLED_ENVS`, or a path to a ``.npz`` file
    :param n_trajectories: how many trajectories to keep (drawn without replacement with ``seed``);
        all of them when None
    :param seed: seed of that draw
    :param device: device of the returned buffer's tensors
    """
    name = str(name_or_path)
    if name in BUNDLED_ENVS:
        path = bundled_path(name)
        if not path.is_file():
            raise FileNotFoundError(
                f"bundled demonstrations for {name} are missing at {path}; regenerate them with "
                f"`python -m sb3_batchirl.data generate --env {name}`"
            )
    else:
        path = Path(name)
        if not path.is_file():
            raise FileNotFoundError(
                f"{name!r} is neither a bundled env id {list(BUNDLED_ENVS)} nor an existing demonstration file"
            )
    buffer = load_buffer(path, device=device)
    if n_trajectories is None:
        return buffer
    if n_trajectories > buffer.n_trajectories:
        raise ValueError(
            f"{name} holds {buffer.n_trajectories} trajectories, {n_trajectories} were asked for; generate more "
            f"with `python -m sb3_batchirl.data generate --env <ENV> --n-trajectories {n_trajectories} --out FILE`"
        )
    return buffer.subsample(n_trajectories, seed=seed)


def generate_demonstrations(env_id: str, n_trajectories: int = 100, seed: int = 0) -> DemonstrationBuffer:
    """Roll out the bundled expert of ``env_id`` and measure a random policy's return beside it."""
    from sb3_batchirl.data.experts import expert_meta, load_expert

    expert = load_expert(env_id)
    buffer = collect_demonstrations(expert, env_id, n_trajectories, deterministic=True, seed=seed)
    buffer.random_return = random_return(env_id, n_episodes=100, seed=seed)
    buffer.metadata.update({"expert_seed": expert_meta(env_id)["seed"], "collection_seed": seed})
    return buffer
