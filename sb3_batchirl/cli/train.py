"""``python -m sb3_batchirl train``: BatchIRL from a zoo-style config, written in the zoo's log layout.

    python -m sb3_batchirl train --env MountainCar-v0 --n-trajectories 3 -params n_timesteps:2 solver_steps:200

A run writes ``<log-folder>/batchirl/<env>_<id>/``: ``<env>.zip`` (the model), ``<env>/config.yml`` (the
merged hyperparameters), ``<env>/args.yml`` (the command-line arguments), ``<env>/command.txt``,
``reward_weights.csv`` (the chosen ``w``, by feature name) and ``history.csv`` (one row per IRL iteration).
``<id>`` increments as the zoo's does; until the model is written the folder is ``<env>_<id>.incomplete``
(see :mod:`sb3_batchirl.cli.runs`).
"""

from __future__ import annotations

import argparse
import contextlib
import csv
import importlib.util
import os
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from sb3_batchirl.cli.common import learn_with_progress, make_parser
from sb3_batchirl.cli.configs import DEFAULT_CONFIG, batchirl_kwargs, load_config, parse_params
from sb3_batchirl.cli.runs import INCOMPLETE, final_dir, finish_run, new_run_dir
from sb3_batchirl.common.activations import ACTIVATIONS
from sb3_batchirl.data.buffer import DemonstrationBuffer

ALGO = "batchirl"
RESUME_HELP = "continue a killed run in RUN_DIR from its checkpoint, with the arguments it was started with"
CHECKPOINT = "checkpoint.zip"  # written after TRIL and after every IRL iteration; `--resume RUN_DIR` reads it
HISTORY_COLUMNS = ("iteration", "policy", "distance", "val_accuracy", "margin", "qp_status", "seconds")
DESCRIPTION = "Train BatchIRL from a zoo-style config; write the run in the zoo's log layout."
NUM_THREADS_HELP = "torch threads (-1: torch's default); 1 is fastest for these small networks, on a busy CPU by far"
PROGRESS_HELP = "bars for TRIL, DSFN and the solver with an ETA, and for the IRL iterations (shown at --verbose 1)"


def set_num_threads(n_threads: int) -> None:
    """As the zoo's ``--num-threads``; acting with a small network on a loaded 2-core CPU was ~30x faster with 1."""
    if n_threads > 0:
        import torch as th

        th.set_num_threads(n_threads)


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


def feature_names(feature_map: Any, n_weights: int) -> list[str]:
    """A name per entry of ``phi(s, a)``: ``<basis>_<j>`` state features then ``action=<a>`` (TRIL's layout, basis
    ``tril``), or ``<basis>_<j>|action=<a>`` for the product layout of the hand-made bases; ``phi_<i>`` otherwise."""
    from sb3_batchirl.features import ProductStateActionFeatures, StateActionFeatures

    n_actions, state_dim = int(getattr(feature_map, "n_actions", 0)), int(getattr(feature_map, "state_dim", 0))
    kind = str(getattr(getattr(feature_map, "state_features", None), "kind", "phi"))
    kind = "tril" if kind == "tril_encoder" else kind
    if isinstance(feature_map, ProductStateActionFeatures) and n_weights == n_actions * state_dim:
        return [f"{kind}_{j}|action={a}" for a in range(n_actions) for j in range(state_dim)]
    if isinstance(feature_map, StateActionFeatures) and n_weights == n_actions + state_dim:
        names_of = getattr(feature_map.state_features, "feature_names", None)
        named = names_of() if callable(names_of) else None  # e.g. "s0*s2" (the quadratic basis)
        state = [f"{kind}_{n}" for n in named] if named else [f"{kind}_{j}" for j in range(state_dim)]
        return state + [f"action={a}" for a in range(n_actions)]
    return [f"phi_{i}" for i in range(n_weights)]


def write_weights(model: Any, path: Path) -> None:
    """``reward_weights.csv``: the chosen iterate's ``w``, one named feature per row."""
    weights = np.asarray(model.weights, dtype=np.float64)
    names = feature_names(getattr(model, "reward_features", None), len(weights))
    with path.open("w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(("feature", "weight"))
        for name, weight in zip(names, weights):
            writer.writerow((name, repr(float(weight))))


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


def _build(args: argparse.Namespace) -> tuple[Any, int | None, dict[str, Any], dict[str, Any]]:
    """The model the arguments describe, its IRL iteration budget, merged config and eval env kwargs."""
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
    # Bad values the signature check cannot see (too many trajectories, ...) raise here, before any file is written.
    model = BatchIRL(
        policy, demos, seed=args.seed, device=args.device, verbose=args.verbose, tensorboard_log=tb, **kwargs
    )
    return model, n_timesteps, hp, env_kwargs


def _learn(model: Any, args: argparse.Namespace, n_timesteps: int | None, checkpoint: Path, resume: bool) -> None:
    """``model.learn`` with the checkpoint in the run folder, under progress bars unless turned off."""
    # A run killed before its first checkpoint (during TRIL) has nothing to resume: it starts again.
    resume_from = str(checkpoint) if resume and checkpoint.is_file() else None
    show = bool(args.progress) and args.verbose >= 1
    learn_with_progress(
        model, show, total_timesteps=n_timesteps, checkpoint_path=str(checkpoint), resume_from=resume_from
    )


def run(args: argparse.Namespace) -> Path:
    """Train one BatchIRL model as ``args`` say and write the run folder; returns it (once its model is written)."""
    model, n_timesteps, hp, env_kwargs = _build(args)
    if args.resume:
        run_dir = Path(args.resume)
    else:
        run_dir = new_run_dir(args.log_folder, args.env, ALGO)
        write_params(run_dir / args.env, hp, args)
    if args.verbose >= 1:
        note = f" (written in {run_dir.name} until the model is saved)" if run_dir != final_dir(run_dir) else ""
        print(f"Log path: {final_dir(run_dir)}{note}")
    _learn(model, args, n_timesteps, run_dir / CHECKPOINT, bool(args.resume))
    with activation_names(model):
        model.save(run_dir / f"{args.env}.zip")
    write_history(model, run_dir / "history.csv")
    write_weights(model, run_dir / "reward_weights.csv")
    run_dir = finish_run(run_dir, args.env)  # only now does the run count as the latest one
    if args.verbose >= 1:
        print(f"Saved {run_dir / (args.env + '.zip')} (chosen iteration {model.best_iteration})")
    if args.eval_episodes > 0:
        evaluate_on_env(model, args.env, args.eval_episodes, args.seed + 10_000, env_kwargs)
    return run_dir


def resumed_args(run_dir: Path) -> argparse.Namespace:
    """The arguments a killed run was started with (its ``args.yml``), to rebuild the same model and resume it.

    ``run_dir`` may name the run as it will be called (``<env>_<id>``) or as it is while unfinished
    (``<env>_<id>.incomplete``).
    """
    if not run_dir.is_dir() and run_dir.with_name(run_dir.name + INCOMPLETE).is_dir():
        run_dir = run_dir.with_name(run_dir.name + INCOMPLETE)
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
    parser = make_parser("train", DESCRIPTION)
    parser.add_argument("--env", default="CartPole-v1", help="env id: a top-level key of the config")
    parser.add_argument(
        "--conf-file", default=str(DEFAULT_CONFIG), help="zoo-style YAML (the shipped one, wherever installed)"
    )
    parser.add_argument("--demos", default="bundled", help="'bundled' or a demonstrations .npz (see `collect`)")
    parser.add_argument("--n-trajectories", type=int, default=None, help="trajectories to keep (None: the config's)")
    parser.add_argument("--seed", type=int, default=0, help="seed (-1: draw one, as the zoo)")
    parser.add_argument("-f", "--log-folder", default="logs", help="log folder")
    parser.add_argument("--eval-episodes", type=int, default=0, help="evaluate on the simulator after training")
    parser.add_argument("-tb", "--tensorboard-log", default="", help="tensorboard log dir")
    parser.add_argument(
        "-params",
        "--hyperparams",
        dest="params",
        nargs="+",
        action="extend",  # repeated -params add up; a later value of a key wins
        default=None,
        metavar="KEY:VALUE",
        help="override hyperparameters (nested: tril_kwargs.max_steps:1000)",
    )
    parser.add_argument("--env-kwargs", nargs="+", default=None, metavar="KEY:VALUE", help="for the eval env")
    parser.add_argument("--verbose", type=int, default=1, help="0 quiet, 1 one line per IRL iteration")
    parser.add_argument("--device", default="auto", help="torch device (cpu, cuda, auto)")
    parser.add_argument("-P", "--progress", action=argparse.BooleanOptionalAction, default=True, help=PROGRESS_HELP)
    parser.add_argument("--num-threads", type=int, default=1, help=NUM_THREADS_HELP)
    parser.add_argument("--resume", default=None, metavar="RUN_DIR", help=RESUME_HELP)
    return parser


def main(argv: list[str] | None = None) -> None:
    """Entry point of ``python -m sb3_batchirl train``."""
    args = build_parser().parse_args(argv)
    if args.resume:
        args = resumed_args(Path(args.resume))
    set_num_threads(args.num_threads)
    run(args)  # user errors (ConfigError, ...) become one line in the dispatcher, tracebacks with --debug


if __name__ == "__main__":
    main()
