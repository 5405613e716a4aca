"""The main job: BatchIRL on the bundled CartPole-v1 demonstrations, scored on the simulator.

    python -m sb3_batchirl quickstart [--env CartPole-v1] [--n-trajectories 10] [--seed 0] [--out runs/quickstart]
    python -m sb3_batchirl quickstart -params solver_steps:500 tril_kwargs.max_steps:5000   # smaller budgets

Prints expert, random, TRIL and BatchIRL returns with the iterations and time, saves the model
(``batchirl.zip``) and a plot of the IRL iterations (``iterations.png``, needs matplotlib).
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path
from typing import Any

import gymnasium as gym
import torch as th
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.monitor import Monitor

from sb3_batchirl.cli.common import learn_with_progress, make_parser
from sb3_batchirl.cli.configs import batchirl_kwargs, parse_params, validate_config
from sb3_batchirl.data.bundled import BUNDLED_ENVS, load_demonstrations
from sb3_batchirl.irl.batch_irl import BatchIRL


def _environment_line() -> str:
    """The hardware and versions a figure was made with."""
    import os
    import platform

    import stable_baselines3

    from sb3_batchirl.version import __version__

    return (
        f"{platform.machine()}, {os.cpu_count()} CPUs, torch {th.__version__}, stable-baselines3 "
        f"{stable_baselines3.__version__}, gymnasium {gym.__version__}, Python {platform.python_version()}, "
        f"sb3_batchirl {__version__}"
    )


def plot_iterations(model: BatchIRL, path: Path) -> bool:
    """Feature-expectation distance and validation accuracy per IRL iteration; False without matplotlib."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return False
    its = [row.iteration for row in model.history]
    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(9, 3.2))
    ax1.plot(its, [row.distance for row in model.history], "o-")
    ax1.set(xlabel="IRL iteration (0 = TRIL)", ylabel=r"$\|\mu_E - \mu^{\pi_i}\|_2$ (DSFN)", yscale="log")
    ax2.plot(its, [row.val_accuracy for row in model.history], "o-", color="C1")
    if model.best_iteration is not None:
        ax2.axvline(model.best_iteration, color="grey", ls="--", label="chosen iterate")
        ax2.legend()
    ax2.set(xlabel="IRL iteration (0 = TRIL)", ylabel="validation action accuracy")
    for ax in (ax1, ax2):
        ax.set_xticks(its)
    fig.tight_layout(rect=(0, 0.06, 1, 1))
    fig.text(0.01, 0.01, _environment_line(), fontsize=7, color="grey")  # what made the figure, on the figure
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return True


def main(argv: list[str] | None = None) -> None:
    """Entry point of ``python -m sb3_batchirl quickstart``."""
    parser = make_parser("quickstart", __doc__.split("\n")[0])
    parser.add_argument("--env", default="CartPole-v1", choices=BUNDLED_ENVS, help="bundled demonstrations of")
    parser.add_argument("--n-trajectories", type=int, default=10, help="expert trajectories to learn from")
    parser.add_argument("--seed", type=int, default=0, help="seed of the subsample and of BatchIRL")
    parser.add_argument("--eval-episodes", type=int, default=20, help="simulator episodes per score")
    parser.add_argument("--out", default="runs/quickstart", help="folder of the model and the plot")
    parser.add_argument(
        "-params",
        "--hyperparams",
        dest="params",
        nargs="+",
        action="extend",
        default=None,
        metavar="KEY:VALUE",
        help="BatchIRL keyword overrides, as in `train` (tril_kwargs.max_steps:5000)",
    )
    parser.add_argument("-P", "--progress", action=argparse.BooleanOptionalAction, default=True, help="stage bars")
    args = parser.parse_args(argv)
    th.set_num_threads(1)  # small networks: one thread is fastest, and far faster on a busy machine
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    full = load_demonstrations(args.env)
    buffer = full.subsample(args.n_trajectories, seed=args.seed)
    print(f"{args.env}: {buffer.n_trajectories} expert trajectories, {buffer.n_transitions} transitions")
    n_timesteps, policy, kwargs = batchirl_kwargs(validate_config(parse_params(args.params), where="-params"))
    began = time.perf_counter()
    model = BatchIRL(policy, buffer, seed=args.seed, device="cpu", verbose=1, **kwargs)
    learn_with_progress(model, args.progress, total_timesteps=n_timesteps)
    seconds = time.perf_counter() - began
    model.save(out / "batchirl.zip")
    env = Monitor(gym.make(args.env))  # evaluate_policy counts returns through the Monitor (and warns without it)
    env.reset(seed=10_000 + args.seed)
    irl, irl_std = evaluate_policy(model, env, n_eval_episodes=args.eval_episodes)
    assert model.tril is not None  # learn() trained it
    tril_model: Any = model.tril  # SB3's PolicyPredictor protocol is stricter than TRIL.predict's annotations
    tril, tril_std = evaluate_policy(tril_model, env, n_eval_episodes=args.eval_episodes)
    print(f"\n| policy | return ({args.eval_episodes} episodes) |\n|---|---|")
    print(f"| expert (bundled DQN) | {full.expert_return:.1f} |\n| random | {full.random_return:.1f} |")
    print(f"| TRIL (pi_0) | {tril:.1f} ± {tril_std:.1f} |\n| BatchIRL (TRIL + DSFN) | {irl:.1f} ± {irl_std:.1f} |")
    print(f"\nIRL iterations: {len(model.history) - 1} (chosen: {model.best_iteration}); learn time {seconds:.1f} s")
    print(f"saved the model to {out / 'batchirl.zip'}")
    if plot_iterations(model, out / "iterations.png"):
        print(f"saved the iteration plot to {out / 'iterations.png'}")
    else:
        print("matplotlib is not installed: no plot (pip install 'sb3_batchirl[plots]')")


if __name__ == "__main__":
    main()
