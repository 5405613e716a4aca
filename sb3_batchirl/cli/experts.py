"""Expert DQN agents: train them with zoo hyperparameters, store them safely, load the bundled ones.

Experts are stored as a JSON header (env id, network, seed, measured return) plus the policy's
``state_dict`` read back with ``torch.load(weights_only=True)``; SB3's own zip format would
unpickle objects from the file, which we never do for data a user may have downloaded.

Command line::

    python -m sb3_batchirl.cli.experts train --env CartPole-v1 --seeds 0 1 2
    python -m sb3_batchirl.cli.experts evaluate            # measured returns of the bundled experts
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
from stable_baselines3 import DQN
from stable_baselines3.common.callbacks import EvalCallback
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.monitor import Monitor

from sb3_batchirl.cli.common import HelpFormatter
from sb3_batchirl.cli.zoo import CONFIG_DIR, env_hyperparams, read_yaml
from sb3_batchirl.data.experts import ASSETS_DIR, EXPERT_THRESHOLDS, expert_meta, load_expert, save_expert

#: Keys of a zoo DQN entry that are not DQN keyword arguments.
_ZOO_ONLY_KEYS = {"n_timesteps", "policy", "n_envs", "normalize", "env_wrapper"}


def expert_hyperparams(env_id: str, conf_file: str | Path | None = None) -> dict[str, Any]:
    """Zoo-style DQN hyperparameters for ``env_id`` (from ``zoo_configs/dqn_experts.yml``)."""
    path = Path(conf_file) if conf_file is not None else CONFIG_DIR / "dqn_experts.yml"
    return env_hyperparams(read_yaml(path), env_id, source=str(path))


def train_expert(
    env_id: str,
    seed: int,
    conf_file: str | Path | None = None,
    verbose: int = 0,
    eval_freq: int | None = None,
) -> DQN:
    """Train a DQN expert on ``env_id`` with the zoo hyperparameters and ``seed``.

    :param eval_freq: when set, evaluate greedily every ``eval_freq`` steps (10 episodes, as the
        zoo's ``--eval-freq``) and return the best checkpoint rather than the last one; DQN's
        return on MountainCar swings between checkpoints, so the zoo keeps its best model too
    """
    hp = expert_hyperparams(env_id, conf_file)
    n_timesteps = int(hp.pop("n_timesteps"))
    policy = hp.pop("policy", "MlpPolicy")
    dqn_kwargs = {k: v for k, v in hp.items() if k not in _ZOO_ONLY_KEYS}
    model = DQN(policy, gym.make(env_id), seed=seed, verbose=verbose, device="cpu", **dqn_kwargs)
    if eval_freq is None:
        model.learn(total_timesteps=n_timesteps)
        return model
    eval_env = gym.make(env_id)
    eval_env.reset(seed=seed + 1_000)
    with tempfile.TemporaryDirectory() as tmp:
        callback = EvalCallback(
            Monitor(eval_env), n_eval_episodes=10, eval_freq=eval_freq, best_model_save_path=tmp, verbose=0
        )
        model.learn(total_timesteps=n_timesteps, callback=callback)
        best = Path(tmp) / "best_model.zip"
        if best.is_file():
            # Our own checkpoint written moments ago in a private temp dir, so SB3's loader is safe here.
            model.set_parameters(str(best), device="cpu")
    return model


def evaluate_expert(model: Any, env_id: str, n_episodes: int = 50, seed: int = 0) -> tuple[float, float]:
    """Greedy mean and standard deviation of the return of ``model`` over ``n_episodes``."""
    env = Monitor(gym.make(env_id))  # evaluate_policy reads the returns through the Monitor (and warns without it)
    env.reset(seed=seed)
    mean, std = evaluate_policy(model, env, n_eval_episodes=n_episodes, deterministic=True)
    return float(mean), float(std)  # type: ignore[arg-type]  # (mean, std) without return_episode_rewards


def _cmd_train(args: argparse.Namespace) -> None:
    threshold = EXPERT_THRESHOLDS.get(args.env, -np.inf) if args.threshold is None else args.threshold
    out = Path(args.out)
    for seed in args.seeds:
        start = time.time()
        model = train_expert(args.env, seed, args.conf_file, eval_freq=args.eval_freq)
        mean, std = evaluate_expert(model, args.env, n_episodes=args.eval_episodes, seed=10_000 + seed)
        took = time.time() - start
        ok = mean >= threshold
        print(f"{args.env} seed={seed}: {mean:.1f} +/- {std:.1f} ({took:.0f}s) {'ACCEPTED' if ok else 'rejected'}")
        if ok:
            hp = expert_hyperparams(args.env, args.conf_file)
            meta = {
                "env_id": args.env,
                "seed": seed,
                "policy_kwargs": hp.get("policy_kwargs", {}),
                "hyperparams": hp,
                "mean_return": mean,
                "std_return": std,
                "n_eval_episodes": args.eval_episodes,
                "train_seconds": took,
                "eval_freq": args.eval_freq,
            }
            save_expert(model, out / f"{args.env}_expert", meta)
            return
    raise SystemExit(f"no seed in {args.seeds} reached {threshold} on {args.env}")


def _cmd_evaluate(args: argparse.Namespace) -> None:
    print(f"{'env':<16} {'seed':>4} {'episodes':>8} {'mean':>9} {'std':>7} {'threshold':>9}")
    for env_id in args.envs:
        model = load_expert(env_id)
        mean, std = evaluate_expert(model, env_id, n_episodes=args.eval_episodes, seed=args.seed)
        seed = expert_meta(env_id)["seed"]
        threshold = EXPERT_THRESHOLDS[env_id]
        print(f"{env_id:<16} {seed:>4} {args.eval_episodes:>8} {mean:>9.1f} {std:>7.1f} {threshold:>9.1f}")


def main(argv: list[str] | None = None) -> None:
    """Entry point of ``python -m sb3_batchirl.cli.experts``."""
    parser = argparse.ArgumentParser(
        prog="python -m sb3_batchirl experts", description=__doc__.split("\n")[0], formatter_class=HelpFormatter
    )
    sub = parser.add_subparsers(dest="command", required=True)
    train = sub.add_parser(
        "train", help="train experts, trying seeds until one reaches the threshold", formatter_class=HelpFormatter
    )
    train.add_argument("--env", required=True, choices=sorted(EXPERT_THRESHOLDS), help="env id")
    train.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2, 3, 4], help="seeds to try in turn")
    train.add_argument("--conf-file", default=None, help="zoo-style DQN YAML (None: the shipped dqn_experts.yml)")
    train.add_argument("--eval-episodes", type=int, default=50, help="greedy episodes that score a trained seed")
    train.add_argument("--eval-freq", type=int, default=None, help="keep the best of periodic evaluations")
    train.add_argument("--threshold", type=float, default=None, help="return to accept (None: the env's bar)")
    train.add_argument("--out", default=str(ASSETS_DIR), help="folder of <env>_expert.json/.pth")
    train.set_defaults(func=_cmd_train)
    ev = sub.add_parser(
        "evaluate", help="print the bundled experts' measured greedy returns", formatter_class=HelpFormatter
    )
    ev.add_argument("--envs", nargs="+", default=sorted(EXPERT_THRESHOLDS), help="env ids")
    ev.add_argument("--eval-episodes", type=int, default=50, help="greedy episodes per expert")
    ev.add_argument("--seed", type=int, default=0, help="seed of the first reset")
    ev.set_defaults(func=_cmd_evaluate)
    args = parser.parse_args(argv)
    args.func(args)


if __name__ == "__main__":
    main()
