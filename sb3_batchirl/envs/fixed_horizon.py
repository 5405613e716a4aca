"""Fixed-horizon versions of the classic-control tasks, as the seals benchmark suite makes them.

An episode never ends early, so a reward of one sign everywhere ("survive" or "finish fast") teaches nothing:
only a reward that ranks states can. Registered as gymnasium envs when :mod:`sb3_batchirl.envs` is imported:

| id | made from | after the original would end |
|---|---|---|
| ``sb3_batchirl/FixedHorizonCartPole-v1`` | ``CartPole-v1`` | the physics go on (the pole may fall and swing) |
| ``sb3_batchirl/FixedHorizonMountainCar-v0`` | ``MountainCar-v0`` | absorbing: the goal's observation, reward 0 |
| ``sb3_batchirl/FixedHorizonAcrobot-v1`` | ``Acrobot-v1`` | absorbing: the goal's observation, reward 0 |
| ``sb3_batchirl/FixedHorizon<Variant>`` | each changed-dynamics variant | as its original |

Every episode lasts the original time limit (500, 200, 500 steps): ``terminated`` is always False and the
TimeLimit wrapper truncates. Until the original would have ended, observations and dynamics are the
original's, bit for bit. The env's reward is the fixed-horizon true reward: CartPole pays 1 in every step
whose state is "ok" (pole within 12 degrees, cart within 2.4, as seals: the angle is wrapped to [-pi, pi), so
a pole that swings back up counts again) and 0 otherwise; MountainCar and Acrobot pay their original reward
until the goal and 0 in the absorbing state. Every ``info`` carries the ORIGINAL task's reward
``info["task_reward"]`` (0 once it would have ended) and ``info["task_ended"]``, so the original return is the
sum of ``task_reward`` over an episode. :data:`TASK_OF` names the env with early ends in which a policy
trained here is scored.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from gymnasium.envs.classic_control.acrobot import AcrobotEnv
from gymnasium.envs.classic_control.cartpole import CartPoleEnv
from gymnasium.envs.classic_control.mountain_car import MountainCarEnv

from sb3_batchirl.envs import variants

CONTINUE, ABSORB = "continue", "absorb"
_SOURCES: dict[str, Any] = {
    "CartPole-v1": CartPoleEnv,
    "MountainCar-v0": MountainCarEnv,
    "Acrobot-v1": AcrobotEnv,
    "sb3_batchirl/CartPoleLongPole-v1": variants.make_cartpole_long_pole,
    "sb3_batchirl/MountainCarWeak-v0": variants.make_mountain_car_weak,
    "sb3_batchirl/AcrobotHeavy-v1": variants.make_acrobot_heavy,
}


def _fixed_id(source: str) -> str:
    return f"sb3_batchirl/FixedHorizon{source.removeprefix('sb3_batchirl/')}"


#: Fixed-horizon id -> (the env it is made from, what happens after that env would end).
FIXED_HORIZON: dict[str, tuple[str, str]] = {
    _fixed_id(source): (source, CONTINUE if "CartPole" in source else ABSORB) for source in _SOURCES
}
#: Fixed-horizon id -> the env with early ends whose true return scores a policy trained in it.
TASK_OF: dict[str, str] = {env_id: source for env_id, (source, _) in FIXED_HORIZON.items()}
#: Env with early ends -> its fixed-horizon version.
FIXED_HORIZON_OF: dict[str, str] = {source: env_id for env_id, source in TASK_OF.items()}


class FixedHorizonWrapper(gym.Wrapper):
    """Never terminate: go on simulating (``after_end="continue"``) or absorb (``"absorb"``) where ``env`` ends.

    Wraps the bare env (no TimeLimit: the horizon is the registered ``max_episode_steps``). See the module
    docstring for the rewards and the ``info`` keys.

    :param env: a bare ``CartPoleEnv`` (continue), ``MountainCarEnv`` or ``AcrobotEnv`` (absorb), or a variant
    :param after_end: ``"continue"`` or ``"absorb"``
    """

    def __init__(self, env: gym.Env, after_end: str) -> None:
        if after_end not in (CONTINUE, ABSORB):
            raise ValueError(f"after_end must be {CONTINUE!r} or {ABSORB!r}, got {after_end!r}")
        if after_end == CONTINUE and not isinstance(env.unwrapped, CartPoleEnv):
            raise ValueError(f"after_end={CONTINUE!r} is defined for CartPole only, got {type(env.unwrapped).__name__}")
        super().__init__(env)
        self.after_end = after_end
        if after_end == CONTINUE:
            # After a fall the cart may leave the screen and the pole hang down: the bounds widen to what occurs.
            high = np.array([np.inf, np.inf, np.pi, np.inf], dtype=np.float32)
            self.observation_space = spaces.Box(-high, high, dtype=np.float32)
        self._ended = False
        self._absorbing_obs: np.ndarray | None = None

    def reset(self, **kwargs: Any) -> tuple[Any, dict[str, Any]]:
        self._ended = False
        self._absorbing_obs = None
        obs, info = self.env.reset(**kwargs)
        return obs, {**info, "task_ended": False}

    def step(self, action: Any) -> tuple[Any, float, bool, bool, dict[str, Any]]:
        if self._absorbing_obs is not None:  # absorbing: the action changes nothing, nothing more is paid
            return self._absorbing_obs.copy(), 0.0, False, False, {"task_reward": 0.0, "task_ended": True}
        if self.after_end == CONTINUE:
            # CartPole warns once when stepped after its termination; here that is the point, not a mistake.
            self.env.unwrapped.steps_beyond_terminated = None  # type: ignore[attr-defined]
        obs, reward, terminated, _, info = self.env.step(action)
        task_reward = 0.0 if self._ended else float(reward)
        self._ended = self._ended or bool(terminated)
        info = {**info, "task_reward": task_reward, "task_ended": self._ended}
        if self.after_end == CONTINUE:
            obs, reward = self._cartpole_step()
        elif self._ended:
            self._absorbing_obs = np.array(obs, copy=True)
        return obs, float(reward), False, False, info

    def _cartpole_step(self) -> tuple[np.ndarray, float]:
        env: Any = self.env.unwrapped
        state = np.array(env.state, dtype=np.float64)
        state[2] = (state[2] + np.pi) % (2 * np.pi) - np.pi  # identical before a fall: |theta| < 12 degrees
        env.state = state
        ok = abs(state[0]) < env.x_threshold and abs(state[2]) < env.theta_threshold_radians
        return state.astype(np.float32), 1.0 if ok else 0.0


def make_fixed_horizon(source: str, **kwargs: Any) -> FixedHorizonWrapper:
    """The fixed-horizon version of ``source`` (an id of :data:`TASK_OF`'s values), without its time limit.

    :param source: ``"CartPole-v1"``, ``"MountainCar-v0"``, ``"Acrobot-v1"`` or a changed-dynamics variant's id
    :param kwargs: passed to the env's constructor (e.g. ``render_mode``)
    """
    if source not in _SOURCES:
        raise ValueError(f"no fixed-horizon version of {source!r}; choose from {sorted(_SOURCES)}")
    return FixedHorizonWrapper(_SOURCES[source](**kwargs), FIXED_HORIZON[_fixed_id(source)][1])


def register_fixed_horizon() -> None:
    """Register every fixed-horizon env with gymnasium (idempotent), with its source's time limit."""
    for env_id, (source, _) in FIXED_HORIZON.items():
        if env_id in gym.registry:
            continue
        gym.register(
            id=env_id,
            entry_point=f"{__name__}:make_fixed_horizon",
            kwargs={"source": source},
            max_episode_steps=gym.spec(source).max_episode_steps,
        )
