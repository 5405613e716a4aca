"""Classic-control tasks with changed physics, for testing whether a learned reward transfers.

Registered as gymnasium envs when :mod:`sb3_batchirl.envs` is imported:

| id | change (default -> variant) |
|---|---|
| ``sb3_batchirl/CartPoleLongPole-v1`` | pole half-length 0.5 -> 1.0 m, pole mass 0.1 -> 0.2 kg |
| ``sb3_batchirl/MountainCarWeak-v0`` | engine force 0.001 -> 0.0008 (a weaker engine: more swings needed) |
| ``sb3_batchirl/AcrobotHeavy-v1`` | both link masses 1.0 -> 1.5 kg (heavier links) |

Observation and action spaces, rewards and time limits are those of the original task, so a
policy or a reward learned on the original applies unchanged.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
from gymnasium.envs.classic_control.acrobot import AcrobotEnv
from gymnasium.envs.classic_control.cartpole import CartPoleEnv
from gymnasium.envs.classic_control.mountain_car import MountainCarEnv

#: Variant id -> (original id, physics changes applied to the unwrapped env).
VARIANTS: dict[str, tuple[str, dict[str, float]]] = {
    "sb3_batchirl/CartPoleLongPole-v1": ("CartPole-v1", {"length": 1.0, "masspole": 0.2}),
    "sb3_batchirl/MountainCarWeak-v0": ("MountainCar-v0", {"force": 0.0008}),
    "sb3_batchirl/AcrobotHeavy-v1": ("Acrobot-v1", {"LINK_MASS_1": 1.5, "LINK_MASS_2": 1.5}),
}


def _apply(env: Any, changes: dict[str, float]) -> Any:
    for name, value in changes.items():
        if not hasattr(env, name):
            raise AttributeError(f"{type(env).__name__} has no physics parameter {name!r}")
        setattr(env, name, value)
    if isinstance(env, CartPoleEnv):
        # CartPole caches these products of the masses and the length at construction.
        env.total_mass = env.masspole + env.masscart
        env.polemass_length = env.masspole * env.length
    return env


def make_cartpole_long_pole(**kwargs: Any) -> CartPoleEnv:
    """CartPole with a pole twice as long and twice as heavy."""
    return _apply(CartPoleEnv(**kwargs), VARIANTS["sb3_batchirl/CartPoleLongPole-v1"][1])


def make_mountain_car_weak(**kwargs: Any) -> MountainCarEnv:
    """MountainCar with a 20% weaker engine."""
    return _apply(MountainCarEnv(**kwargs), VARIANTS["sb3_batchirl/MountainCarWeak-v0"][1])


def make_acrobot_heavy(**kwargs: Any) -> AcrobotEnv:
    """Acrobot with links 50% heavier."""
    return _apply(AcrobotEnv(**kwargs), VARIANTS["sb3_batchirl/AcrobotHeavy-v1"][1])


_FACTORIES = {
    "sb3_batchirl/CartPoleLongPole-v1": make_cartpole_long_pole,
    "sb3_batchirl/MountainCarWeak-v0": make_mountain_car_weak,
    "sb3_batchirl/AcrobotHeavy-v1": make_acrobot_heavy,
}


def register_variants() -> None:
    """Register every variant with gymnasium (idempotent), with its original's time limit."""
    for env_id, (original, _) in VARIANTS.items():
        if env_id in gym.registry:
            continue
        spec = gym.spec(original)
        gym.register(
            id=env_id,
            entry_point=f"{__name__}:{_FACTORIES[env_id].__name__}",
            max_episode_steps=spec.max_episode_steps,
            reward_threshold=spec.reward_threshold,
        )
