"""``python -m sb3_batchirl train``: BatchIRL from a zoo-style config, written in the zoo's log layout.

    python -m sb3_batchirl train --env MountainCar-v0 --n-trajectories 3 -params n_timesteps:2 solver_steps:200

A run writes ``<log-folder>/batchirl/<env>_<id>/``: ``<env>.zip`` (the model), ``<env>/config.yml`` (the
merged hyperparameters), ``<env>/args.yml`` (the command-line arguments), ``<env>/command.txt``,
``reward_weights.csv`` (the chosen ``w``) and ``history.csv`` (one row per IRL iteration). ``<id>``
increments as the zoo's does.
"""

from __future__ import annotations

import argparse
import contextlib
import csv
import glob
import importlib.util
import os
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from sb3_batchirl.cli.configs import DEFAULT_CONFIG, batchirl_kwargs, load_config, parse_params
from sb3_batchirl.common.activations import ACTIVATIONS
from sb3_batchirl.common.kwargs_check import ConfigError
from sb3_batchirl.data.buffer import DemonstrationBuffer

ALGO = "batchirl"
RESUME_HELP = "continue a killed run in RUN_DIR from its checkpoint, with the arguments it was started with"
CHECKPOINT = "checkpoint.zip"  # written after TRIL and after every IRL iteration; `--resume RUN_DIR` reads it
HISTORY_COLUMNS = ("iteration", "policy", "distance", "val_accuracy", "margin", "qp_status", "seconds")
DESCRIPTION = "Train BatchIRL from a zoo-style config; write the run in the zoo's log layout."
NUM_THREADS_HELP = "torch threads (-1: torch's default); 1 is fastest for these small networks, on a busy CPU by far"


def set_num_threads(n_threads: int) -> None:
    """As the zoo's ``--num-threads``; acting with a small network on a loaded 2-core CPU was ~30x faster with 1."""
    if n_threads > 0:
        import torch as th

        th.set_num_threads(n_threads)


def latest_run_id(log_path: str | Path, env_id: str) -> int:
    """Greatest ``<id>`` of the ``<env>_<id>`` folders in ``log_path`` (0 if none), as the zoo counts."""
    best = 0
    for path in glob.glob(os.path.join(glob.escape(str(log_path)), f"{glob.escape(env_id)}_[0-9]*")):
        prefix, _, run_id = path.rpartition("_")
        if prefix.endswith(env_id) and run_id.isdigit():
            best = max(best, int(run_id))
    return best


def new_run_dir(log_folder: str | Path, env_id: str, algo: str = ALGO) -> Path:
    """Create ``<log_folder>/<algo>/<env>_<latest id + 1>/`` with its ``<env>/`` params folder; return the first."""
    log_path = Path(log_folder) / algo
    log_path.mkdir(parents=True, exist_ok=True)
    run_dir = log_path / f"{env_id}_{latest_run_id(log_path, env_id) + 1}"
    (run_dir / env_id).mkdir(parents=True)
    return run_dir


@contextlib.contextmanager
def activation_names(model: Any) -> Iterator[None]:
    """Put DSFN's activation class back to its config name while saving: the model file's header is JSON."""
    kwargs = getattr(model, "estimator_kwargs", {})
    cls = kwargs.get("activation_fn")
    names = {klass: name for name, klass in ACTIVATIONS.items()}
    if isinstance(cls, type) and cls in names:
        kwargs["activation_fn"] = names[cls]
    try:
        yield
    finally:
        if cls is not None:
            kwargs["activation_fn"] = cls


def write_history(model: Any, path: Path) -> None:
    """``history.csv``: one row per IRL iteration (iteration 0 is the TRIL warm start)."""
    with path.open("w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(HISTORY_COLUMNS)
        for row in model.history:
            writer.writerow(["" if getattr(row, c) is None else getattr(row, c) for c in HISTORY_COLUMNS])


def write_weights(model: Any, path: Path) -> None:
    """``reward_weights.csv``: the chosen iterate's ``w``, one feature per row."""
    with path.open("w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(("feature", "weight"))
        for index, weight in enumerate(np.asarray(model.weights, dtype=np.float64)):
            writer.writerow((index, repr(float(weight))))


def write_params(params_dir: Path, hp: dict[str, Any], args: argparse.Namespace) -> None:
    """``config.yml``, ``args.yml`` and ``command.txt``, as the zoo writes them (but with the safe dumper)."""
    with (params_dir / "config.yml").open("w") as f:
        yaml.safe_dump(hp, f, sort_keys=True)
    plain = {k: (str(v) if isinstance(v, Path) else v) for k, v in sorted(vars(args).items())}
    with (params_dir / "args.yml").open("w") as f:
        yaml.safe_dump(plain, f, sort_keys=True)
    (params_dir / "command.txt").write_text(" ".join(getattr(sys, "orig_argv", sys.argv)) + "\n")


def resolve_demos(demos: str, env_id: str) -> str | DemonstrationBuffer:
    """The demonstrations for BatchIRL: the env id for ``bundled`` (BatchIRL loads it), else the file's buffer."""
    from sb3_batchirl.data.bundled import BUNDLED_ENVS
    from sb3_batchirl.data.io import load_buffer

    if demos == "bundled":
        if env_id not in BUNDLED_ENVS:
            raise SystemExit(
                f"no bundled demonstrations for {env_id!r} (bundled: {list(BUNDLED_ENVS)}); pass --demos FILE.npz"
            )
        return env_id
    if not Path(demos).is_file():
        raise SystemExit(f"--demos {demos!r}: no such file (use 'bundled' or a .npz from `collect`)")
    buffer = load_buffer(demos)
    if buffer.env_id is not None and buffer.env_id != env_id:
        raise SystemExit(f"--demos {demos!r} holds {buffer.env_id} demonstrations, not {env_id}")
    return buffer


def evaluate_on_env(model: Any, env_id: str, n_episodes: int, seed: int, env_kwargs: dict[str, Any]) -> None:
    """Print the model's true return on the simulator (after training; training itself never steps it)."""
    import gymnasium as gym
    from stable_baselines3.common.evaluation import evaluate_policy
    from stable_baselines3.common.monitor import Monitor

    env = Monitor(gym.make(env_id, **env_kwargs))
    env.reset(seed=seed)
    mean, std = evaluate_policy(model, env, n_eval_episodes=n_episodes, deterministic=True)
    print(f"{env_id}: mean return {mean:.2f} +/- {std:.2f} over {n_episodes} episodes")


def run(args: argparse.Namespace) -> Path:
    """Train one BatchIRL model as ``args`` say and write the run folder; returns it."""
    from sb3_batchirl.irl.batch_irl import BatchIRL

    overrides = parse_params(args.params)
    if args.n_trajectories is not None:
        overrides["n_trajectories"] = args.n_trajectories
    hp = load_config(args.env, args.conf_file, overrides)
    n_timesteps, policy, kwargs = batchirl_kwargs(hp)
    env_kwargs = parse_params(args.env_kwargs)
    tb = None
    if args.tensorboard_log:
        if importlib.util.find_spec("tensorboard") is None:
            raise SystemExit("-tb/--tensorboard-log needs tensorboard: pip install tensorboard")
        tb = os.path.join(args.tensorboard_log, args.env)  # the zoo's layout: <tb>/<env>/<run>
    if args.seed < 0:  # as the zoo: -1 draws a seed, recorded in args.yml
        args.seed = int(np.random.randint(2**31 - 1))
    demos = resolve_demos(args.demos, args.env)
    try:  # bad values the signature check cannot see (too many trajectories, ...) end here, before any file
        model = BatchIRL(
            policy, demos, seed=args.seed, device=args.device, verbose=args.verbose, tensorboard_log=tb, **kwargs
        )
    except (ValueError, FileNotFoundError) as err:
        raise SystemExit(f"cannot build BatchIRL: {err}") from None
    if args.resume:
        run_dir = Path(args.resume)
    else:
        run_dir = new_run_dir(args.log_folder, args.env)
        write_params(run_dir / args.env, hp, args)
    if args.verbose >= 1:
        print(f"Log path: {run_dir}")
    checkpoint = run_dir / CHECKPOINT
    # A run killed before its first checkpoint (during TRIL) has nothing to resume: it starts again.
    resume_from = checkpoint if args.resume and checkpoint.is_file() else None
    model.learn(
        total_timesteps=n_timesteps,
        progress_bar=args.progress,
        checkpoint_path=str(checkpoint),
        resume_from=None if resume_from is None else str(resume_from),
    )
    with activation_names(model):
        model.save(run_dir / f"{args.env}.zip")
    write_history(model, run_dir / "history.csv")
    write_weights(model, run_dir / "reward_weights.csv")
    if args.verbose >= 1:
        print(f"Saved {run_dir / (args.env + '.zip')} (chosen iteration {model.best_iteration})")
    if args.eval_episodes > 0:
        evaluate_on_env(model, args.env, args.eval_episodes, args.seed + 10_000, env_kwargs)
    return run_dir


def resumed_args(run_dir: Path) -> argparse.Namespace:
    """The arguments a killed run was started with (its ``args.yml``), to rebuild the same model and resume it."""
    found = sorted(run_dir.glob("*/args.yml"))
    if not run_dir.is_dir() or len(found) != 1:
        raise SystemExit(f"--resume {run_dir}: not a run folder written by `train` (no single <env>/args.yml)")
    saved = yaml.safe_load(found[0].read_text())
    args = build_parser().parse_args([])
    for key, value in saved.items():
        setattr(args, key, value)
    args.resume = str(run_dir)
    return args


def build_parser() -> argparse.ArgumentParser:
    """The ``train`` flags, named as the zoo's ``train.py`` names them where they apply."""
    parser = argparse.ArgumentParser(prog="python -m sb3_batchirl train", description=DESCRIPTION)
    parser.add_argument("--env", default="CartPole-v1", help="env id: a top-level key of the config")
    parser.add_argument("--conf-file", default=str(DEFAULT_CONFIG), help="zoo-style YAML (zoo_configs/batchirl.yml)")
    parser.add_argument("--demos", default="bundled", help="'bundled' or a demonstrations .npz (see `collect`)")
    parser.add_argument("--n-trajectories", type=int, default=None, help="trajectories to keep (overrides config)")
    parser.add_argument("--seed", type=int, default=0, help="seed (-1: draw one, as the zoo)")
    parser.add_argument("-f", "--log-folder", default="logs", help="log folder")
    parser.add_argument("--eval-episodes", type=int, default=0, help="evaluate on the simulator after training")
    parser.add_argument("-tb", "--tensorboard-log", default="", help="tensorboard log dir")
    parser.add_argument(
        "-params",
        "--hyperparams",
        dest="params",
        nargs="+",
        default=None,
        metavar="KEY:VALUE",
        help="override hyperparameters (nested: tril_kwargs.max_steps:1000)",
    )
    parser.add_argument("--env-kwargs", nargs="+", default=None, metavar="KEY:VALUE", help="for the eval env")
    parser.add_argument("--verbose", type=int, default=1, help="0 quiet, 1 one line per IRL iteration")
    parser.add_argument("--device", default="auto", help="torch device (cpu, cuda, auto)")
    parser.add_argument("-P", "--progress", action="store_true", help="progress bar over IRL iterations (rich)")
    parser.add_argument("--num-threads", type=int, default=1, help=NUM_THREADS_HELP)
    parser.add_argument("--resume", default=None, metavar="RUN_DIR", help=RESUME_HELP)
    return parser


def main(argv: list[str] | None = None) -> None:
    """Entry point of ``python -m sb3_batchirl train``."""
    args = build_parser().parse_args(argv)
    if args.resume:
        args = resumed_args(Path(args.resume))
    set_num_threads(args.num_threads)
    try:
        run(args)
    except ConfigError as err:
        raise SystemExit(f"config error: {err}") from None


if __name__ == "__main__":
    main()
