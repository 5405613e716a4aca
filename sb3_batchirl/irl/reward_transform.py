"""The transform the demonstrations call for, applied to ``w . phi`` before a user trains on it.

``w . phi`` is only defined up to a positive scale and, since the one-hot action features sum to a constant, up to
an offset. Neither changes which of two policies the reward prefers, but both change what a fresh agent learns when
episodes can end: a reward of one sign already says "keep going" (positive) or "finish" (negative). The sign is
information the data hold, so it is taken from them:

* **tail** (pessimism): no state off the data pays more than the best the data show, ``high``: an agent cannot find
  reward where the demonstrations give no evidence of it. Below the data's least value ``low`` the reward does not go
  flat: it falls softly, as one over the square root of the distance, within the lowest hundredth of the unit
  (``tail="soft"``, the default; :class:`~sb3_batchirl.rewards.LearnedReward`). The former hard clip at ``low``
  (``tail="clip"``) left the reward flat everywhere off the data, and an agent that started there saw no slope back.
  Measured on fixed-horizon CartPole (100 demonstrations), where the expert's pole stays within about 0.03 rad: fresh
  PPO scored 0.04 on seed 2 with the clip. A soft tail over the whole unit, ``1 / (1 + sqrt(d))``, fixed that seed
  but halved the data's share of the unit, and DQN then scored -0.03 on seed 0 (1.00 with the clip);
* **scale**: measure ``w . phi`` in units of its range on the demonstrations, so that the reward lies in one unit,
  (0, 1] or (-1, 0] after the sign rule (the data themselves fill [0.01, 1] or [-0.99, 0]): the size of the classic
  tasks' own per-step rewards, which agents' default hyperparameters are tuned to (a std-scaled reward sat some 10
  units above 0 on CartPole, in Q-values of 1000);
* **sign rule**: when most demonstrations end by termination (the expert reached its goal), shift so that the
  reward is <= 0 everywhere (a cost: ending sooner pays); when most are cut by a time limit (the expert kept
  going), so that it is >= 0 everywhere (surviving pays).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from sb3_batchirl.common.chunks import even_slices
from sb3_batchirl.common.policies import CHUNK_ROWS
from sb3_batchirl.data.buffer import DemonstrationBuffer
from sb3_batchirl.rewards import LearnedReward, transition_rewards

__all__ = [
    "demonstrations_end_by_termination",
    "fit_reward_transform",
    "goal_states",
    "parse_reward_transform",
    "transformed_reward",
]


def demonstrations_end_by_termination(demos: DemonstrationBuffer) -> bool:
    """Whether most trajectories end with a terminal transition (not a time-limit cut)."""
    return bool(demos.traj_terminated.mean() > 0.5)


def goal_states(demos: DemonstrationBuffer) -> np.ndarray:
    """The terminal next states of the trajectories that end by termination (their goals), (k, *obs_shape)."""
    return demos.flat()["next_observations"][demos.traj_ends[demos.traj_terminated] - 1]


def fit_reward_transform(raw: LearnedReward, demos: DemonstrationBuffer) -> dict[str, Any]:
    """``{"shift", "scale", "sign", "low", "high", "tail"}`` for ``raw`` (the untransformed ``w . phi``) from the
    demonstrations' steps (their next states, for a reward that scores them) and the goal states they end in.

    :param raw: the reward with ``shift=0, scale=1``
    :param demos: the demonstrations (BatchIRL's training split)
    :return: JSON-able transform: ``sign`` is ``"cost"`` (<= 0) or ``"gain"`` (>= 0), ``low`` and ``high`` the raw
        reward's range on the data, ``shift`` and ``scale`` the clipped tail's linear map (``scale`` is also the
        soft tail's unit), ``tail`` ``"soft"`` (:class:`~sb3_batchirl.rewards.LearnedReward` gives the formula)
    """
    flat = demos.flat()
    obs, actions, landed = flat["observations"], flat["actions"], flat["next_observations"]
    # A chunk at a time: one pass would hold phi(s, a) of every transition (1.8 GB in float32 on 7e6); 64-aligned
    # chunks give the values one pass gives (common.chunks)
    chunks = even_slices(len(actions), CHUNK_ROWS)
    values = np.concatenate([transition_rewards(raw, obs[r], actions[r], landed[r]) for r in chunks])
    values = values.astype(np.float64)
    goals = goal_states(demos)
    if len(goals):  # the goal states the demonstrations end in count as demonstration states (absorbing ones)
        values = np.concatenate([values, raw.all_actions(goals).reshape(-1).astype(np.float64)])
    scale = max(float(values.max() - values.min()), 1e-8)
    cost = demonstrations_end_by_termination(demos)
    shift = float(values.max() if cost else values.min())
    low, high = float(values.min()), float(values.max())
    return {
        "shift": shift,
        "scale": scale,
        "sign": "cost" if cost else "gain",
        "low": low,
        "high": high,
        "tail": "soft",
    }


def transformed_reward(raw: LearnedReward, transform: dict[str, Any]) -> LearnedReward:
    """``raw`` (the untransformed ``w . phi``) under a transform of :func:`fit_reward_transform` or a file: the
    soft tail, or (a transform without ``tail``, from file version 3 and before) the clipped one; a file from
    before the clip (version 2) is neither clipped nor bounded."""
    clip = None if transform.get("low") is None else (float(transform["low"]), float(transform["high"]))
    soft = transform.get("tail", "clip") == "soft"
    shift = (1.0 if transform["sign"] == "cost" else 0.0) if soft else transform["shift"]
    return LearnedReward(
        raw.feature_map,
        raw.weights,
        raw.observation_space,
        raw.device,
        shift,
        transform["scale"],
        clip,
        raw.next_state,
        "soft" if soft else "clip",
    )


def parse_reward_transform(value: Any) -> dict[str, Any] | None:
    """A saved transform, checked (a file is input); None stays None (a file from before the transform). A file
    from before the clip (version 2) has no ``low``/``high``: its reward is not clipped.

    :raises ValueError: naming what is wrong
    """
    if value is None:
        return None
    keys = {"shift", "scale", "sign"}
    ok = isinstance(value, dict) and set(value) in (keys, keys | {"low", "high"}, keys | {"low", "high", "tail"})
    names = [k for k in ("shift", "scale", "low", "high") if ok and k in value]
    numbers = ok and all(
        isinstance(value[k], int | float) and not isinstance(value[k], bool) and np.isfinite(value[k]) for k in names
    )
    if not (numbers and value["scale"] > 0 and value.get("low", 0.0) <= value.get("high", 0.0)):
        raise ValueError(
            f"reward_transform must hold a finite shift, a scale > 0, a sign and optional finite low <= high, "
            f"got {value!r}"
        )
    if value["sign"] not in ("cost", "gain"):
        raise ValueError(f"reward_transform's sign must be 'cost' or 'gain', got {value['sign']!r}")
    if value.get("tail", "clip") not in ("clip", "soft"):
        raise ValueError(f"reward_transform's tail must be 'clip' or 'soft', got {value['tail']!r}")
    return dict(value)
