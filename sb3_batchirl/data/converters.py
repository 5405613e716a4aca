"""Build a :class:`DemonstrationBuffer` from other libraries' data types.

- imitation: a list of ``imitation.data.types.Trajectory`` (``obs`` with one more row than
  ``acts``, ``terminal``, optional ``rews`` on ``TrajectoryWithRew``). The objects are read by
  attribute, so imitation itself need not be importable (it pins an older gymnasium than ours).
- Minari: a ``MinariDataset`` (or any iterable of ``EpisodeData``-like objects with
  ``observations`` (N+1), ``actions``, ``rewards``, ``terminations``, ``truncations``).
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from typing import Any

import numpy as np
from gymnasium import spaces

from sb3_batchirl.data.buffer import DemonstrationBuffer
from sb3_batchirl.data.trajectory import Trajectory


def from_imitation(
    trajectories: Sequence[Any], observation_space: spaces.Space, action_space: spaces.Space, **kwargs: Any
) -> DemonstrationBuffer:
    """Convert imitation ``Trajectory`` / ``TrajectoryWithRew`` objects (rewards kept when present)."""
    converted = []
    for k, traj in enumerate(trajectories):
        for attr in ("obs", "acts", "terminal"):
            if not hasattr(traj, attr):
                raise ValueError(f"trajectory {k} has no attribute {attr!r}; expected imitation's Trajectory")
        if isinstance(traj.obs, dict):
            raise ValueError("dict observations are not supported; flatten them first")
        rews = getattr(traj, "rews", None)
        converted.append(
            Trajectory(
                obs=np.asarray(traj.obs),
                acts=np.asarray(traj.acts),
                terminal=bool(traj.terminal),
                rewards=None if rews is None else np.asarray(rews),
                traj_id=k,
            )
        )
    return DemonstrationBuffer.from_trajectories(converted, observation_space, action_space, **kwargs)


def _episodes_of(dataset: Any) -> Iterable[Any]:
    return dataset.iterate_episodes() if hasattr(dataset, "iterate_episodes") else dataset


def _minari_spaces(dataset: Any, kwargs: dict[str, Any]) -> tuple[spaces.Space, spaces.Space]:
    obs_space = kwargs.pop("observation_space", None) or getattr(dataset, "observation_space", None)
    act_space = kwargs.pop("action_space", None) or getattr(dataset, "action_space", None)
    if obs_space is None or act_space is None:
        raise ValueError("pass observation_space and action_space: the episodes do not carry them")
    return obs_space, act_space


def from_minari(dataset: Any, **kwargs: Any) -> DemonstrationBuffer:
    """Convert a Minari dataset; each episode's last step must be a termination or a truncation.

    The env id is taken from the dataset's spec where it has one. An episode whose last step
    carries neither flag is refused (its end would be unknown), as is one with both flags unset at
    the end; inner steps with flags set are refused too, since an episode ends only once.
    """
    obs_space, act_space = _minari_spaces(dataset, kwargs)
    trajs = []
    for k, ep in enumerate(_episodes_of(dataset)):
        term = np.asarray(ep.terminations, dtype=bool)
        trunc = np.asarray(ep.truncations, dtype=bool)
        if len(term) == 0:
            raise ValueError(f"Minari episode {getattr(ep, 'id', k)} is empty")
        if np.any((term | trunc)[:-1]):
            raise ValueError(f"Minari episode {getattr(ep, 'id', k)} terminates or truncates before its last step")
        if not (term[-1] or trunc[-1]):
            raise ValueError(f"Minari episode {getattr(ep, 'id', k)} has no end marker on its last step")
        trajs.append(
            Trajectory(
                obs=np.asarray(ep.observations),
                acts=np.asarray(ep.actions),
                terminal=bool(term[-1]),
                rewards=None if getattr(ep, "rewards", None) is None else np.asarray(ep.rewards),
                traj_id=int(getattr(ep, "id", k)),
            )
        )
    if "env_id" not in kwargs:
        spec = getattr(dataset, "env_spec", None)
        kwargs["env_id"] = getattr(spec, "id", None)
    return DemonstrationBuffer.from_trajectories(trajs, obs_space, act_space, **kwargs)
