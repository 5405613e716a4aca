"""Agents of the reward-transfer benchmark (:mod:`benchmarks.transfer`): rl-baselines3-zoo's DQN and PPO, trained
online on a reward and scored by a TRUE return.

A changed-dynamics variant and a fixed-horizon env take their original task's zoo entry; a policy trained in a
fixed-horizon env is scored in :func:`scoring_env`, the env with early ends it was made from, by that task's true
return.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from stable_baselines3 import DQN, PPO
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.vec_env import VecEnv, VecNormalize

import sb3_batchirl.envs  # noqa: F401  (registers the variants and fixed-horizon envs, also in spawned workers)
from benchmarks.transfer_rewards import ModeReward, PotentialShaping
from sb3_batchirl.cli.zoo import CONFIG_DIR, env_hyperparams, read_yaml
from sb3_batchirl.common.activations import resolve_activation
from sb3_batchirl.common.kwargs_check import ConfigError
from sb3_batchirl.envs.fixed_horizon import TASK_OF
from sb3_batchirl.envs.variants import VARIANTS
from sb3_batchirl.rewards import LearnedRewardVecEnvWrapper

AGENTS_YML = CONFIG_DIR / "transfer_agents.yml"
ALGOS: dict[str, type[DQN] | type[PPO]] = {"dqn": DQN, "ppo": PPO}


def scoring_env(target: str) -> str:
    """Where a policy trained in ``target`` is scored: the env with early ends a fixed-horizon env was made from."""
    return TASK_OF.get(target, target)


def original_task(target: str) -> str:
    """The original classic-control task behind a target (through fixed horizon and changed dynamics)."""
    task = scoring_env(target)
    return VARIANTS[task][0] if task in VARIANTS else task


def agent_config(agent: str, env_id: str, scale: float = 1.0, path: str | Path = AGENTS_YML) -> dict[str, Any]:
    """The zoo entry of ``agent`` for ``env_id`` (a variant or fixed-horizon env takes its original's), budget scaled;
    JSON-able."""
    data = read_yaml(path)
    if agent not in data:
        raise ConfigError(f"{path} has no {agent!r} section; has {sorted(data)}")
    hyper = env_hyperparams(data[agent], original_task(env_id), f"{path}:{agent}")
    n_timesteps = max(int(float(hyper.pop("n_timesteps")) * scale), 1)
    if "learning_starts" in hyper:  # a scaled-down smoke budget must still train at all
        hyper["learning_starts"] = min(int(hyper["learning_starts"]), n_timesteps // 5)
    return {
        "algo": agent,
        "n_timesteps": n_timesteps,
        "n_envs": int(hyper.pop("n_envs", 1)),
        "normalize": bool(hyper.pop("normalize", False)),
        "policy": hyper.pop("policy", "MlpPolicy"),
        "kwargs": hyper,
    }


def _decode(kwargs: dict[str, Any]) -> dict[str, Any]:
    """Zoo strings to objects: ``lin_x`` schedules, activation names."""
    out = dict(kwargs)
    for key, value in kwargs.items():
        if isinstance(value, str) and value.startswith("lin_"):
            start = float(value.removeprefix("lin_"))
            out[key] = lambda progress, start=start: progress * start  # progress_remaining runs from 1 to 0
    if "activation_fn" in out.get("policy_kwargs", {}):
        out["policy_kwargs"] = {
            **out["policy_kwargs"],
            "activation_fn": resolve_activation(out["policy_kwargs"]["activation_fn"]),
        }
    return out


def train_agent(
    cfg: dict[str, Any], env_id: str, seed: int, reward: ModeReward | None = None, shaped: bool = False
) -> tuple[Any, VecNormalize | None]:
    """Train a fresh agent on ``env_id``, on ``reward`` when given (else the true reward)."""
    kwargs = _decode(cfg["kwargs"])
    venv: VecEnv = make_vec_env(env_id, n_envs=cfg["n_envs"], seed=seed)  # Monitor inside: logs the TRUE return
    if reward is not None:
        venv = LearnedRewardVecEnvWrapper(venv, reward)
        if shaped:
            venv = PotentialShaping(venv, reward.state_value, kwargs.get("gamma", 0.99))
    norm = VecNormalize(venv, gamma=kwargs.get("gamma", 0.99)) if cfg["normalize"] else None
    model = ALGOS[cfg["algo"]](cfg["policy"], norm or venv, seed=seed, device="cpu", verbose=0, **kwargs)
    model.learn(cfg["n_timesteps"])
    return model, norm


def score(policy: Any, env_id: str, episodes: int, seed: int, norm: VecNormalize | None = None) -> tuple[float, float]:
    """Mean and std of the TRUE return of ``episodes`` deterministic episodes (observations normalised as trained)."""
    venv: VecEnv = make_vec_env(env_id, n_envs=1, seed=seed)
    if norm is not None:
        venv = VecNormalize(venv, training=False, norm_reward=False)
        venv.obs_rms = norm.obs_rms
    mean, std = evaluate_policy(policy, venv, n_eval_episodes=episodes, deterministic=True)
    return float(mean), float(std)  # type: ignore[arg-type]  # floats without return_episode_rewards
