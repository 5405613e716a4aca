"""The transform the demonstrations call for, applied to ``w . phi`` before a user trains on it.

``w . phi`` is only defined up to a positive scale and, since the one-hot action features sum to a constant, up to
an offset. Neither changes which of two policies the reward prefers, but both change what a fresh agent learns when
episodes can end: a reward of one sign already says "keep going" (positive) or "finish" (negative). The sign is
information the data hold, so it is taken from them:

* **clip** (pessimism): bound the reward by its least and largest values on the demonstrations, so that no state off
  the data pays more than the best the data show (nor less than the worst): an agent cannot find reward where the
  demonstrations give no evidence of it (``tail="clip"``; BatchIRL's default keeps this bound above and softens it
  below, see the end of this item). A **gain** is capped lower, at the ``cap_quantile`` quantile of its values on the
  demonstrations (BatchIRL's ``reward_cap_quantile``, default 0.9): an expert that keeps going has no destination, so
  a step that pays more than its typical ones is a lure at the edge of the data, where a reward linear in a basis
  extrapolates. Measured on fixed-horizon CartPole (100 demonstrations, model seed 2): fresh PPO leaned the pole into
  the rare steps paying the data's largest value and fell (agent seeds 2-5: 0.04, 0.53, 0.14, 1.00 with the cap at the
  largest value; 1.00, 1.00, -0.01, 1.00 at the 0.9 quantile), while DQN, which climbs a flat top less reliably, lost
  one seed of three. A **cost** keeps its largest value: its best states are the goals the demonstrations end in, and
  a flat top short of them is a plateau to wait on (DQN on fixed-horizon MountainCar, seed 0: 0.00 with the 0.9 cap,
  0.75 without). Below the data's least value BatchIRL's default ``reward_tail="soft"``
  (:class:`~sb3_batchirl.rewards.LearnedReward`) keeps sloping back to the data in the lowest quarter of the unit
  instead of going flat: at a fixed horizon (100 demonstrations) fresh PPO succeeded on CartPole in 6 runs of 7 on it
  against 5 of 7 with the clip, DQN in 6 of 6 as with the clip, and PPO on the long pole scored 0.761 (0.633); on
  MountainCar PPO rose from 0.768 to 0.797 and DQN fell from 0.982 to 0.708 (the design notes);
* **scale**: divide by the reward's range on the demonstrations, so that it spans exactly one unit there, [0, 1]
  or [-1, 0] after the sign rule: the size of the classic tasks' own per-step rewards, which agents' default
  hyperparameters are tuned to (a std-scaled reward sat some 10 units above 0 on CartPole, in Q-values of 1000);
* **sign rule**: when most demonstrations end by termination in states that tell the ending apart (the expert
  reached its goal, :func:`~sb3_batchirl.irl.data_cues.endings_are_goals`), shift so that the reward is <= 0
  everywhere (a cost: ending sooner pays); when they end where the state does not tell (an outcome: a patient's
  stay ends by discharge or by death), so that it has zero mean on the demonstrations (``"centred"``, in
  ``[low - mean, high - mean]`` over the unit: neither ending nor going on pays by itself, only where the reward
  varies does); when most are cut by a time limit (the expert kept going), so that it is >= 0 everywhere
  (surviving pays). BatchIRL's ``reward_sign`` overrides it: ``"cost"``, ``"gain"`` or ``"centred"``.
  Measured on ICU-Sepsis (10,000 clinician patients, exact planning, ``benchmarks/sepsis_reward.py``): on
  ``phi(s, a)`` the planner survives 0.781 on the cost (seed 0) and 0.785 centred (5 actions, 3 seeds; 0.787 with
  all 25), against the clinicians' 0.782.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from sb3_batchirl.common.chunks import even_slices
from sb3_batchirl.common.policies import CHUNK_ROWS
from sb3_batchirl.data.buffer import DemonstrationBuffer
from sb3_batchirl.irl.data_cues import endings_are_goals
from sb3_batchirl.rewards import LEGACY_TAIL_SHARE, TAIL_SHARE, TAILS, LearnedReward, transition_rewards

__all__ = [
    "REWARD_CAP_QUANTILE",
    "REWARD_SIGNS",
    "auto_sign",
    "check_cap_quantile",
    "check_reward_settings",
    "check_reward_sign",
    "check_reward_tail",
    "demonstrations_end_by_termination",
    "fit_reward_transform",
    "goal_states",
    "parse_reward_transform",
    "transformed_reward",
]

#: The default quantile of a gain reward's values on the demonstrations at which it is capped (see above).
REWARD_CAP_QUANTILE = 0.9
#: BatchIRL's ``reward_sign`` choices: ``"auto"`` is the sign rule, the others override it (see above).
REWARD_SIGNS = ("auto", "cost", "gain", "centred")


def demonstrations_end_by_termination(demos: DemonstrationBuffer) -> bool:
    """Whether most trajectories end with a terminal transition (not a time-limit cut)."""
    return bool(demos.traj_terminated.mean() > 0.5)


def auto_sign(demos: DemonstrationBuffer, read_endings: bool = True) -> str:
    """The sign rule: ``"gain"`` when most demonstrations are cut by a time limit; when most end by termination,
    ``"cost"`` if the states they end in tell the endings apart (goals), else ``"centred"`` (outcomes); with
    ``read_endings=False`` every ending is a goal."""
    if not demonstrations_end_by_termination(demos):
        return "gain"
    return "cost" if not read_endings or endings_are_goals(demos) else "centred"


def goal_states(demos: DemonstrationBuffer) -> np.ndarray:
    """The terminal next states of the trajectories that end by termination (their goals), (k, *obs_shape)."""
    return demos.flat()["next_observations"][demos.traj_ends[demos.traj_terminated] - 1]


def fit_reward_transform(
    raw: LearnedReward,
    demos: DemonstrationBuffer,
    cap_quantile: float = REWARD_CAP_QUANTILE,
    sign: str = "auto",
    tail: str = "clip",
    read_endings: bool = True,
) -> dict[str, Any]:
    """``{"shift", "scale", "sign", "low", "high", "tail", "tail_share", "cap_quantile"}`` for ``raw`` (the
    untransformed ``w . phi``) from the demonstrations' steps (their next states, for a reward that scores them)
    and the goal states they end in.

    :param raw: the reward with ``shift=0, scale=1``
    :param demos: the demonstrations (BatchIRL's training split)
    :param cap_quantile: a gain's upper clip ``high``, as a quantile of its values on the data (1.0: the largest);
        a cost's and a centred reward's ``high`` is always the largest value
    :param sign: one of :data:`REWARD_SIGNS`; ``"auto"`` is the sign rule
    :param tail: one of :data:`~sb3_batchirl.rewards.TAILS`, the map below ``low``
    :param read_endings: the sign rule reads endings that the state does not tell apart as outcomes (a centred
        reward, :func:`~sb3_batchirl.irl.data_cues.endings_are_goals`); False reads every ending as a goal
    :return: JSON-able transform: ``sign`` is ``"cost"`` (<= 0), ``"gain"`` (>= 0) or ``"centred"`` (mean 0 on
        the data), ``low`` the raw reward's least value on the data and ``high`` its cap, ``shift`` and ``scale``
        the clipped tail's linear map (``scale`` is also the soft tail's unit), ``tail`` and the soft tail's share
        ``tail_share`` (:data:`~sb3_batchirl.rewards.TAIL_SHARE`; :class:`~sb3_batchirl.rewards.LearnedReward`
        gives both formulas), ``cap_quantile`` the quantile ``high`` is (1.0 but for a gain)
    """
    check_cap_quantile(cap_quantile)
    check_reward_sign(sign)
    check_reward_tail(tail)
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
    if sign == "auto":
        sign = auto_sign(demos, read_endings)
    quantile = float(cap_quantile) if sign == "gain" else 1.0
    low, high = float(values.min()), float(np.quantile(values, quantile))
    ends = {"cost": high, "gain": low}
    shift = float(np.clip(values, low, high).mean()) if sign == "centred" else ends[sign]
    return {
        "shift": shift,
        "scale": max(high - low, 1e-8),
        "sign": sign,
        "low": low,
        "high": high,
        "tail": tail,
        "tail_share": TAIL_SHARE,
        "cap_quantile": quantile,
    }


def check_cap_quantile(value: Any, name: str = "cap_quantile") -> None:
    """Refuse a cap quantile outside (0, 1], naming ``name``."""
    if isinstance(value, bool) or not isinstance(value, int | float | np.number) or not 0.0 < value <= 1.0:
        raise ValueError(f"{name} must be a number in (0, 1] (1.0 caps at the data's largest value), got {value!r}")


def check_reward_sign(value: Any, name: str = "reward_sign") -> None:
    """Refuse a sign choice outside :data:`REWARD_SIGNS`, naming ``name``."""
    if not isinstance(value, str) or value not in REWARD_SIGNS:
        raise ValueError(f"{name} must be one of {REWARD_SIGNS} ('auto': the sign rule), got {value!r}")


def check_reward_tail(value: Any, name: str = "reward_tail") -> None:
    """Refuse a tail outside :data:`~sb3_batchirl.rewards.TAILS`, naming ``name``."""
    if not isinstance(value, str) or value not in TAILS:
        raise ValueError(f"{name} must be one of {TAILS} ('clip': flat below the data's range), got {value!r}")


def check_reward_settings(cap_quantile: Any, sign: Any, tail: Any = "clip") -> None:
    """Refuse BatchIRL's ``reward_cap_quantile``, ``reward_sign`` or ``reward_tail``, naming the one that is
    wrong."""
    check_cap_quantile(cap_quantile, "reward_cap_quantile")
    check_reward_sign(sign)
    check_reward_tail(tail)


def _tail_share(transform: dict[str, Any]) -> float:
    """The soft tail's share of a transform; one that names none is from before the share was saved."""
    return float(transform.get("tail_share", LEGACY_TAIL_SHARE))


def _soft_shift(transform: dict[str, Any]) -> float:
    """The soft tail's offset: the mapped reward's top (a cost), bottom (a gain) or mean on the data (centred)."""
    if transform["sign"] != "centred":
        return 1.0 if transform["sign"] == "cost" else 0.0
    mean_u = (float(transform["shift"]) - float(transform["low"])) / float(transform["scale"])
    share = _tail_share(transform)
    return share + (1.0 - share) * mean_u


def transformed_reward(raw: LearnedReward, transform: dict[str, Any]) -> LearnedReward:
    """``raw`` (the untransformed ``w . phi``) under a transform of :func:`fit_reward_transform` or a file: its
    ``tail`` (``"clip"`` when it names none, as before file version 4) and its share (0.01 when it names none, as
    before version 6); a file from before the clip (version 2) is neither clipped nor bounded."""
    clip = None if transform.get("low") is None else (float(transform["low"]), float(transform["high"]))
    tail = transform.get("tail", "clip")
    shift = _soft_shift(transform) if tail == "soft" else transform["shift"]
    return LearnedReward(
        raw.feature_map,
        raw.weights,
        raw.observation_space,
        raw.device,
        shift,
        transform["scale"],
        clip,
        raw.next_state,
        tail,
        _tail_share(transform),
    )


def parse_reward_transform(value: Any) -> dict[str, Any] | None:
    """A saved transform, checked (a file is input); None stays None (a file from before the transform). A file
    from before the clip (version 2) has no ``low``/``high``: its reward is not clipped.

    :raises ValueError: naming what is wrong
    """
    if value is None:
        return None
    keys, bounds = {"shift", "scale", "sign"}, {"low", "high"}
    tails = keys | bounds | {"tail"}
    layouts = (keys, keys | bounds, tails, tails | {"cap_quantile"}, tails | {"cap_quantile", "tail_share"})
    ok = isinstance(value, dict) and set(value) in layouts
    names = [k for k in ("shift", "scale", "low", "high", "tail_share") if ok and k in value]
    numbers = ok and all(
        isinstance(value[k], int | float) and not isinstance(value[k], bool) and np.isfinite(value[k]) for k in names
    )
    share_ok = numbers and 0.0 < _tail_share(value) < 1.0
    if not (share_ok and value["scale"] > 0 and value.get("low", 0.0) <= value.get("high", 0.0)):
        raise ValueError(
            f"reward_transform must hold a finite shift, a scale > 0, a sign, optional finite low <= high and a "
            f"tail_share in (0, 1), got {value!r}"
        )
    if value["sign"] not in REWARD_SIGNS[1:]:
        raise ValueError(f"reward_transform's sign must be one of {REWARD_SIGNS[1:]}, got {value['sign']!r}")
    if value.get("tail", "clip") not in TAILS:
        raise ValueError(f"reward_transform's tail must be one of {TAILS}, got {value['tail']!r}")
    check_cap_quantile(value.get("cap_quantile", 1.0), "reward_transform's cap_quantile")
    return dict(value)
