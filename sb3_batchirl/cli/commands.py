"""``python -m sb3_batchirl collect | evaluate | enjoy``: demonstrations in, saved runs out onto the simulator.

    python -m sb3_batchirl collect --env MountainCar-v0 --n-trajectories 20 --out mc_20.npz
    python -m sb3_batchirl evaluate --env MountainCar-v0 -f logs --n-episodes 20
    python -m sb3_batchirl enjoy --env MountainCar-v0 -f logs --exp-id 1 --no-render --n-episodes 1

``evaluate`` and ``enjoy`` find ``<folder>/<algo>/<env>_<id>/<env>.zip`` as the zoo's ``enjoy.py`` does
(``--exp-id 0``: the latest finished run). Model files are read without unpickling anything. ``enjoy``
renders when it can; without pygame (or another rendering dependency) it says so in one line and runs
unrendered.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import sys
import zipfile
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

from sb3_batchirl.cli.common import check_env_id, make_parser
from sb3_batchirl.cli.runs import INCOMPLETE, latest_run_id
from sb3_batchirl.cli.train import ALGO, NUM_THREADS_HELP, set_num_threads
from sb3_batchirl.cli.zoo import parse_overrides

COLLECT_DESCRIPTION = "Roll out the bundled expert or a saved model and save the demonstrations (.npz)."

#: Model kinds (the header's ``kind``) that ``--model`` and ``--algo`` can load, by zoo name.
ALGO_KINDS = {"batchirl": "BatchIRL", "offline_ddqn": "OfflineDDQN"}


def model_class(kind: str) -> Any:
    """The class of a saved model kind (``BatchIRL``, ``OfflineDDQN`` or ``TRIL``)."""
    from sb3_batchirl.irl.batch_irl import BatchIRL
    from sb3_batchirl.offline_dqn.offline_dqn import OfflineDDQN
    from sb3_batchirl.tril.tril import TRIL

    classes: dict[str, Any] = {"BatchIRL": BatchIRL, "OfflineDDQN": OfflineDDQN, "TRIL": TRIL}
    if kind not in classes:
        raise SystemExit(f"cannot load a {kind!r} model; supported: {sorted(classes)}")
    return classes[kind]


def saved_kind(path: Path) -> str:
    """The ``kind`` in a model file's JSON header (read alone: no tensors, nothing unpickled)."""
    from sb3_batchirl.common.save_util import HEADER_MEMBER

    try:
        with zipfile.ZipFile(path) as archive:
            header = json.loads(archive.read(HEADER_MEMBER).decode("utf-8"))
    except (OSError, KeyError, ValueError, zipfile.BadZipFile) as err:
        raise SystemExit(f"{path}: not an sb3_batchirl model file ({type(err).__name__}: {err})") from None
    return str(header.get("kind")) if isinstance(header, dict) else "unknown"


def load_policy(path: str | Path, env_id: str, device: str = "cpu") -> Any:
    """Anything with ``predict``: a BatchIRL / OfflineDDQN / TRIL ``.zip``, or an expert's ``.json``/``.pth`` stem."""
    from sb3_batchirl.data.experts import load_expert

    path = Path(path)
    stem = path.with_suffix("") if path.suffix in (".json", ".pth") else path
    if stem.with_suffix(".json").is_file() and stem.with_suffix(".pth").is_file():
        return load_expert(env_id, stem, device=device)
    if not path.is_file():
        raise SystemExit(f"--model {str(path)!r}: no such file (a .zip model, or an expert's .json + .pth)")
    kind = saved_kind(path)
    if kind == "TRIL":
        return model_class(kind).load(path, device=device)
    return model_class(kind).load(path, device=device, verbose=0)  # verbose 0: no SB3 chatter when loading


def run_path(folder: str, algo: str, env_id: str, exp_id: int) -> Path:
    """``<folder>/<algo>/<env>_<id>/<env>.zip`` (``exp_id`` 0: the latest run; -1: ``<folder>/<algo>/<env>.zip``)."""
    log_path = Path(folder) / algo
    if exp_id == 0:
        exp_id = latest_run_id(log_path, env_id)
        if exp_id == 0:
            raise SystemExit(f"no {algo} runs for {env_id} in {log_path} (train one: python -m sb3_batchirl train)")
    run_dir = log_path / f"{env_id}_{exp_id}" if exp_id > 0 else log_path
    model = run_dir / f"{env_id}.zip"
    if not model.is_file():
        unfinished = run_dir.with_name(run_dir.name + INCOMPLETE)
        if exp_id > 0 and unfinished.is_dir():
            raise SystemExit(f"run {exp_id} has no model yet ({unfinished}: running, or crashed; see --resume)")
        raise SystemExit(f"no model at {model}")
    return model


def make_env(env_id: str, render: bool, record: Path | None, env_kwargs: dict[str, Any]) -> gym.Env:
    """The simulator, with human rendering or a ``RecordVideo`` wrapper (checked up front, with clear messages)."""
    if record is not None and importlib.util.find_spec("moviepy") is None:
        raise SystemExit("--record needs moviepy for gymnasium's RecordVideo: pip install moviepy")
    render_mode = "rgb_array" if record is not None else ("human" if render else None)
    env = gym.make(env_id, render_mode=render_mode, **env_kwargs)
    if render_mode == "human":
        try:  # human rendering starts on the first reset, and needs pygame for gymnasium's own envs
            env.reset()
        except gym.error.DependencyNotInstalled as err:
            env.close()
            print(f"cannot render {env_id} ({' '.join(str(err).split())}): running without rendering", file=sys.stderr)
            env = gym.make(env_id, **env_kwargs)
    if record is not None:
        env = gym.wrappers.RecordVideo(env, str(record), episode_trigger=lambda _: True, name_prefix=env_id)
    return env


def _reset(env: gym.Env, seed: int | None) -> Any:
    return env.reset(seed=seed)[0]


def load_run(args: argparse.Namespace) -> tuple[Any, gym.Env, Path]:
    """The saved model of the chosen run, loaded with the env it will act in (spaces are checked)."""
    check_env_id(args.env)
    path = run_path(args.folder, args.algo, args.env, args.exp_id)
    record = path.parent / "videos" if args.record else None
    env = make_env(args.env, args.render, record, parse_overrides(args.env_kwargs))
    kind = saved_kind(path)
    if kind != ALGO_KINDS[args.algo]:
        raise SystemExit(f"{path} holds a {kind} model, not {ALGO_KINDS[args.algo]} (--algo)")
    model = model_class(kind).load(path, env=env, device=args.device, verbose=0)  # quiet: it only acts
    if args.verbose >= 1:
        print(f"Loaded {path}")
    return model, env, path


def evaluate(args: argparse.Namespace) -> tuple[float, float]:
    """Mean and standard deviation of the true return of a saved run (SB3's ``evaluate_policy``)."""
    from stable_baselines3.common.evaluation import evaluate_policy
    from stable_baselines3.common.monitor import Monitor

    model, env, _ = load_run(args)
    _reset(env, args.seed)  # seeds the env's stream; evaluate_policy's own resets continue it
    result = evaluate_policy(model, Monitor(env), n_eval_episodes=args.n_episodes, deterministic=args.deterministic)
    mean, std = float(result[0]), float(result[1])  # type: ignore[arg-type]  # floats unless per-episode lists
    env.close()
    print(f"{args.env}: mean return {mean:.2f} +/- {std:.2f} over {args.n_episodes} episodes")
    return mean, std


def enjoy(args: argparse.Namespace) -> list[float]:
    """Run a saved model episode by episode (rendered unless ``--no-render``), printing each return."""
    model, env, _ = load_run(args)
    returns: list[float] = []
    obs = _reset(env, args.seed)
    for episode in range(args.n_episodes):
        total, length, done = 0.0, 0, False
        while not done:
            action, _ = model.predict(obs, deterministic=args.deterministic)
            obs, reward, terminated, truncated, _ = env.step(int(np.asarray(action).reshape(-1)[0]))
            total, length, done = total + float(reward), length + 1, terminated or truncated
        returns.append(total)
        print(f"episode {episode + 1}: return {total:.2f}, length {length}")
        if episode + 1 < args.n_episodes:
            obs = _reset(env, None)
    env.close()
    return returns


def collect(args: argparse.Namespace) -> Path:
    """Roll out the bundled expert (or ``--model``) and save the demonstrations as ``.npz``."""
    from sb3_batchirl.data.collect import collect_demonstrations, random_return
    from sb3_batchirl.data.experts import EXPERT_THRESHOLDS, load_expert

    check_env_id(args.env)
    if args.model is None and args.env not in EXPERT_THRESHOLDS:
        raise SystemExit(
            f"no bundled expert for {args.env!r} (bundled: {sorted(EXPERT_THRESHOLDS)}); pass --model: a saved "
            "BatchIRL/OfflineDDQN/TRIL .zip or an expert's .json + .pth stem"
        )
    policy = load_expert(args.env) if args.model is None else load_policy(args.model, args.env)
    buffer = collect_demonstrations(
        policy, args.env, args.n_trajectories, deterministic=args.deterministic, seed=args.seed
    )
    if args.random_episodes > 0:
        buffer.random_return = random_return(args.env, n_episodes=args.random_episodes, seed=args.seed)
    buffer.metadata.update({"source": args.model or "bundled expert", "collection_seed": args.seed})
    out = Path(args.out or f"{args.env}_{args.n_trajectories}_demos.npz")
    out.parent.mkdir(parents=True, exist_ok=True)
    buffer.save(out)
    if args.verbose >= 1:
        print(
            f"wrote {buffer.n_trajectories} trajectories ({buffer.n_transitions} steps, mean return "
            f"{np.mean(buffer.trajectory_returns()):.1f}) to {out}"
        )
    return out


def _run_parser(prog: str, description: str, n_episodes: int, render: bool) -> argparse.ArgumentParser:
    parser = make_parser(prog, description)
    parser.add_argument("--env", default="CartPole-v1", help="env id")
    parser.add_argument("-f", "--folder", "--log-folder", dest="folder", default="logs", help="log folder")
    parser.add_argument("--algo", default=ALGO, choices=sorted(ALGO_KINDS), help="algorithm folder")
    parser.add_argument("--exp-id", type=int, default=0, help="run id (0: latest, -1: no run folder)")
    parser.add_argument("--n-episodes", type=int, default=n_episodes, help="episodes to run")
    parser.add_argument(
        "--render", action=argparse.BooleanOptionalAction, default=render, help="human rendering (needs pygame)"
    )
    parser.add_argument("--record", action="store_true", help="save videos to <run>/videos (needs moviepy)")
    parser.add_argument(
        "--deterministic",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="greedy actions (default; --no-deterministic samples)",
    )
    parser.add_argument("--seed", type=int, default=0, help="seed of the first reset")
    parser.add_argument("--env-kwargs", nargs="+", default=None, metavar="KEY:VALUE", help="env keyword arguments")
    parser.add_argument("--device", default="cpu", help="torch device")
    parser.add_argument("--verbose", type=int, default=1, help="0: only the results")
    return parser


def _collect_parser() -> argparse.ArgumentParser:
    parser = make_parser("collect", COLLECT_DESCRIPTION)
    parser.add_argument("--env", default="CartPole-v1", help="env id")
    parser.add_argument("--n-trajectories", type=int, default=10, help="episodes to record")
    parser.add_argument("--seed", type=int, default=0, help="seed of the first reset")
    parser.add_argument("--out", default=None, help="output .npz (None: <env>_<n>_demos.npz)")
    parser.add_argument("--model", default=None, help="a BatchIRL/OfflineDDQN/TRIL .zip or an expert .json stem")
    parser.add_argument("--deterministic", action=argparse.BooleanOptionalAction, default=True, help="greedy")
    parser.add_argument("--random-episodes", type=int, default=100, help="episodes for the random baseline (0: none)")
    parser.add_argument("--verbose", type=int, default=1, help="0 quiet")
    return parser


def _main(func: Any, parser: argparse.ArgumentParser, argv: list[str] | None) -> None:
    parser.add_argument("--num-threads", type=int, default=1, help=NUM_THREADS_HELP)
    args = parser.parse_args(argv)
    set_num_threads(args.num_threads)
    func(args)  # user errors become one line in the dispatcher (sb3_batchirl.cli.common), tracebacks with --debug


def main_collect(argv: list[str] | None = None) -> None:
    """Entry point of ``python -m sb3_batchirl collect``."""
    _main(collect, _collect_parser(), argv)


def main_evaluate(argv: list[str] | None = None) -> None:
    """Entry point of ``python -m sb3_batchirl evaluate``."""
    _main(
        evaluate, _run_parser("evaluate", "Mean true return of a saved run on the simulator.", 10, render=False), argv
    )


def main_enjoy(argv: list[str] | None = None) -> None:
    """Entry point of ``python -m sb3_batchirl enjoy``."""
    _main(enjoy, _run_parser("enjoy", "Watch or record a saved run, episode by episode.", 5, render=True), argv)
