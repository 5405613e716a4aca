"""The learned reward ``R_w(s, a) = w . phi(s, a)`` and wrappers that put it into gymnasium and SB3 envs.

``LearnedReward`` is a plain callable ``(obs, actions) -> rewards`` (numpy in, numpy out, batched), a
:class:`~sb3_batchirl.common.type_aliases.RewardFn`, so any code can use it; it also takes imitation's
``(obs, acts, next_obs, dones)`` call, so it can stand wherever imitation wants a ``RewardFn``. A reward made
with ``next_state=True`` pays a transition for the state it leads to, ``R(s, a, s') = w . phi(s')``: the wrappers
and the offline learners hand it ``s'`` (they read the reward's ``next_state`` attribute).
``LearnedRewardWrapper`` (a gymnasium env) and ``LearnedRewardVecEnvWrapper`` (an SB3 VecEnv) replace the
env's reward by it and keep the original in ``info["original_reward"]``, so any SB3 algorithm can train
online on the learned reward while you still score the true return.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.vec_env import VecEnv, VecEnvWrapper
from stable_baselines3.common.vec_env.base_vec_env import VecEnvStepReturn

from sb3_batchirl.common.preprocessing import obs_array_to_tensor
from sb3_batchirl.common.type_aliases import RewardFn
from sb3_batchirl.features import StateActionFeatures

__all__ = [  # RewardFn: common.type_aliases
    "LearnedReward",
    "LearnedRewardVecEnvWrapper",
    "LearnedRewardWrapper",
    "transition_rewards",
]


def transition_rewards(
    reward_fn: RewardFn, observations: np.ndarray, actions: np.ndarray, next_observations: np.ndarray
) -> np.ndarray:
    """``reward_fn``'s rewards of a batch of transitions: ``(obs, actions, next_obs, None)`` for a reward that
    declares ``next_state = True`` (it scores where the action leads), ``(obs, actions)`` for any other."""
    if getattr(reward_fn, "next_state", False):
        return np.asarray(reward_fn(observations, actions, next_observations, None))  # type: ignore[call-arg]
    return np.asarray(reward_fn(observations, actions))


TAILS = ("clip", "soft")
#: The share of the reward's unit that the soft tail takes below the data's range (a transform's ``tail_share``).
TAIL_SHARE = 0.25
#: The share of a saved soft tail that names none (BatchIRL files before version 6).
LEGACY_TAIL_SHARE = 0.01


class LearnedReward:
    """``R(s, a) = (clip(w . phi(s, a), low, high) - shift) / scale`` with a fixed feature map (the IRL output),
    or with ``tail="soft"``, for ``u = (min(w . phi, high) - low) / scale`` and ``t = tail_share``::

        R = t + (1 - t) u - shift        where u >= 0 (the data's range: linear)
        R = t / (1 + sqrt(-u)) - shift   below it

    The soft tail is continuous and bounded like the clipped map (in ``(-shift, 1 - shift]``, never above its value
    at ``high``), but never flat: below the data's least value ``low`` the reward keeps falling, as one over the
    square root of the distance, so far from the data it still points back to them. The data's range keeps
    ``1 - t`` of the unit. BatchIRL's ``reward_tail`` chooses between the two (the soft tail by default); both are
    measured in :mod:`sb3_batchirl.irl.reward_transform`.

    :param feature_map: ``phi(s, a)``
    :param weights: (d,) reward weights ``w``
    :param observation_space: the space observations come from (for preprocessing)
    :param device: where ``phi`` is computed
    :param shift: subtracted from ``w . phi`` (0: the raw reward); with the soft tail, from the mapped value
    :param scale: then divides it (> 0, so the ranking of any two policies is that of the raw reward); with the
        soft tail, the unit of ``u``
    :param clip: ``(low, high)`` bounds of ``w . phi``, applied first (None: unbounded); the soft tail needs them
    :param next_state: score a transition by the state it leads to: with ``next_observations`` given, ``phi`` is
        computed on them (``phi`` should then be a state basis, whose action part carries no weight). Called with
        ``(obs, actions)`` alone, such a reward scores ``obs`` itself. An action's effect then shows in the
        reward of the step it is taken in, not one step later; this is how BatchIRL's discriminator reward is
        defined (it is fitted to the states actions lead to)
    :param tail: ``"clip"`` or ``"soft"``, the two formulas above
    :param tail_share: the soft tail's ``t``, in (0, 1)
    """

    def __init__(
        self,
        feature_map: StateActionFeatures,
        weights: np.ndarray,
        observation_space: spaces.Space,
        device: th.device | str = "cpu",
        shift: float = 0.0,
        scale: float = 1.0,
        clip: tuple[float, float] | None = None,
        next_state: bool = False,
        tail: str = "clip",
        tail_share: float = TAIL_SHARE,
    ) -> None:
        w = np.asarray(weights, dtype=np.float64)
        if w.shape != (feature_map.dim,) or not np.all(np.isfinite(w)):
            raise ValueError(f"weights must be {feature_map.dim} finite numbers, got shape {w.shape}")
        if not (np.isfinite(shift) and np.isfinite(scale) and scale > 0):
            raise ValueError(f"shift must be finite and scale finite and > 0, got {shift}, {scale}")
        if clip is not None and not (len(clip) == 2 and np.all(np.isfinite(clip)) and clip[0] <= clip[1]):
            raise ValueError(f"clip must be finite (low, high) with low <= high, got {clip!r}")
        if tail not in TAILS or (tail == "soft" and clip is None):
            raise ValueError(f"tail must be one of {TAILS} (and 'soft' needs clip=(low, high)), got {tail!r}")
        if (
            isinstance(tail_share, bool)
            or not isinstance(tail_share, int | float | np.number)
            or not 0.0 < tail_share < 1.0
        ):
            raise ValueError(f"tail_share must be a number in (0, 1), got {tail_share!r}")
        self.tail, self.tail_share = tail, float(tail_share)
        self.shift, self.scale = float(shift), float(scale)
        self.clip = None if clip is None else (float(clip[0]), float(clip[1]))
        self.feature_map = feature_map
        self.next_state = bool(next_state)
        self.weights = w
        self.observation_space = observation_space
        self.device = th.device(device)
        self._w = th.as_tensor(w, dtype=th.float32, device=self.device)

    def __call__(
        self,
        observations: np.ndarray,
        actions: np.ndarray,
        next_observations: np.ndarray | None = None,
        dones: np.ndarray | None = None,
    ) -> np.ndarray:
        """Rewards of (B, *obs_shape) observations and (B,) actions, as a (B,) float32 array; one observation
        with one action (``reward(obs[0], actions[0])``) gives one float32.

        :param observations: the states ``s`` the actions were taken in
        :param actions: the actions ``a``
        :param next_observations: the states ``s'`` the actions led to (imitation's ``RewardFn`` call ``(obs, acts,
            next_obs, dones)``); scored instead of ``observations`` when the reward was made with ``next_state``,
            otherwise only its length is checked
        :param dones: accepted and only checked for length
        """
        raw = np.asarray(observations)
        single = raw.shape == tuple(self.observation_space.shape or ()) and np.ndim(actions) == 0
        if self.next_state and next_observations is not None:
            landed = np.asarray(next_observations)
            if landed.shape != raw.shape:
                raise ValueError(f"next_observations must have the observations' shape {raw.shape}, got {landed.shape}")
            raw = landed
        obs = obs_array_to_tensor(raw[None] if single else raw, self.observation_space, self.device)
        acts = th.as_tensor(np.asarray(actions).reshape(-1), device=self.device).long()
        if acts.shape[0] != obs.shape[0]:
            shape = tuple(self.observation_space.shape or ())
            raise ValueError(
                f"got {obs.shape[0]} observations but {acts.shape[0]} actions: pass a batch of observations of shape "
                f"(B, {', '.join(map(str, shape))}) with B actions, or one observation of shape {shape} with one action"
            )
        for name, extra in (("next_observations", next_observations), ("dones", dones)):
            if extra is not None and not single and len(extra) != obs.shape[0]:
                raise ValueError(f"got {obs.shape[0]} observations but {len(extra)} {name}")
        if acts.numel() and (acts.min() < 0 or acts.max() >= self.feature_map.n_actions):
            raise ValueError(f"actions must be in [0, {self.feature_map.n_actions})")
        with th.no_grad():
            values = (self.feature_map(obs, acts) @ self._w).cpu().numpy().astype(np.float64)
        rewards = self._transform(values)
        return rewards[0] if single else rewards

    def all_actions(self, observations: np.ndarray) -> np.ndarray:
        """Rewards of every action: (B, n_actions)."""
        obs = obs_array_to_tensor(np.asarray(observations), self.observation_space, self.device)
        with th.no_grad():
            raw = (self.feature_map.all_actions(obs) @ self._w).cpu().numpy().astype(np.float64)
        return self._transform(raw)

    def _transform(self, values: np.ndarray) -> np.ndarray:
        if self.tail == "soft":
            assert self.clip is not None  # checked at construction
            u = (np.minimum(values, self.clip[1]) - self.clip[0]) / self.scale
            t = self.tail_share
            inside = t + (1.0 - t) * u
            below = t / (1.0 + np.sqrt(np.maximum(-u, 0.0)))
            return (np.where(u >= 0, inside, below) - self.shift).astype(np.float32)
        if self.clip is not None:
            values = np.clip(values, *self.clip)
        return ((values - self.shift) / self.scale).astype(np.float32)


class LearnedRewardWrapper(gym.Wrapper):
    """Replace a gymnasium env's reward by ``reward_fn(s, a)`` (``reward_fn(s, a, s')`` for a reward with
    ``next_state``); the env's own reward goes to ``info``.

    :param env: the env to wrap
    :param reward_fn: a batched reward ``(obs, actions) -> rewards`` such as ``model.learned_reward``
    """

    def __init__(self, env: gym.Env, reward_fn: RewardFn) -> None:
        super().__init__(env)
        self.reward_fn = reward_fn
        self._last_obs: Any = None

    def reset(self, **kwargs: Any) -> tuple[Any, dict[str, Any]]:
        obs, info = self.env.reset(**kwargs)
        self._last_obs = obs
        return obs, info

    def step(self, action: Any) -> tuple[Any, float, bool, bool, dict[str, Any]]:
        if self._last_obs is None:
            raise RuntimeError("call reset() before step()")
        obs, reward, terminated, truncated, info = self.env.step(action)
        landed = np.asarray(obs)[None]
        learned = float(
            transition_rewards(self.reward_fn, np.asarray(self._last_obs)[None], np.reshape(action, 1), landed)[0]
        )
        info = dict(info)
        info["original_reward"] = reward
        self._last_obs = obs
        return obs, learned, terminated, truncated, info


class LearnedRewardVecEnvWrapper(VecEnvWrapper):
    """The VecEnv version of :class:`LearnedRewardWrapper`, computing all envs' rewards in one call."""

    def __init__(self, venv: VecEnv, reward_fn: RewardFn) -> None:
        super().__init__(venv)
        self.reward_fn = reward_fn
        self._last_obs: np.ndarray | None = None
        self._actions: np.ndarray | None = None

    def reset(self) -> Any:
        self._last_obs = self.venv.reset()  # type: ignore[assignment]
        return self._last_obs

    def step_async(self, actions: np.ndarray) -> None:
        self._actions = np.asarray(actions)
        self.venv.step_async(actions)

    def step_wait(self) -> VecEnvStepReturn:
        obs, rewards, dones, infos = self.venv.step_wait()
        if self._last_obs is None or self._actions is None:
            raise RuntimeError("call reset() before step()")
        landed = np.array(obs, copy=True)
        for i in np.flatnonzero(dones):  # after an auto-reset, where the action led is the terminal observation
            landed[i] = infos[i]["terminal_observation"]
        actions = self._actions.reshape(len(rewards))
        learned = transition_rewards(self.reward_fn, self._last_obs, actions, landed).astype(np.float32)
        for info, original in zip(infos, rewards):
            info["original_reward"] = float(original)
        # After an auto-reset ``obs`` is already the next episode's first state, which is where the
        # next action is taken, so it is the right "last observation" either way.
        self._last_obs = obs  # type: ignore[assignment]
        return obs, learned, dones, infos
