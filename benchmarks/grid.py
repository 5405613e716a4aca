"""The paper's control experiment (Fig. 3): every method x env x |D_e| x seed, scored on the simulator.

Each run subsamples |D_e| expert trajectories (seeded), trains one method on the 70/30 split of them, and scores
its policy by the mean return of ``--episodes`` seeded simulator episodes. One CSV row per run is appended to
``OUT/runs.csv`` (config as JSON, library versions); runs already there with the same config hash are skipped,
so an interrupted grid resumes. The runner then writes ``OUT/table.md``, ``OUT/summary.json`` and ``OUT/fig3.png``.

    python -m benchmarks.grid --envs MountainCar-v0 --sizes 1 10 --seeds 0 1 --workers 2
    python -m benchmarks.grid --quick --envs MountainCar-v0      # a smoke run with tiny budgets

More than the 100 bundled trajectories (|D_e| = 1000) come from a file generated once with the bundled expert
and cached under ``OUT/data``; runs of that size use all of it, so only the split and training vary by seed.
"""

from __future__ import annotations

import argparse
import contextlib
import csv
import hashlib
import json
import os
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch as th

from benchmarks import methods as registry
from benchmarks.methods import BASELINE_FEATURES, METHOD_NAMES, RunSpec, method_config, run_method
from benchmarks.plots import write_reports

DEFAULT_ENVS = ("CartPole-v1", "MountainCar-v0", "Acrobot-v1")
DEFAULT_SIZES = (1, 10, 100, 1000)
DEFAULT_SEEDS = (0, 1, 2, 3, 4)
EVAL_SEED_OFFSET = 10_000  # scoring episodes start from seed + this: never a training seed, same for every method
QUICK = {"seeds": [0, 1], "sizes": [1, 10]}
QUICK_OVERRIDES: dict[str, Any] = {
    "n_iterations": 2,
    "solver_steps": 200,
    "tril_kwargs": {"max_steps": 400, "eval_interval": 100},
    "estimator_kwargs": {"max_steps": 200, "eval_interval": 100},
    "scirl": {"n_iterations": 200},
}
FIELDS = (
    "env",
    "n_trajectories",
    "method",
    "seed",
    "config_hash",
    "status",
    "return_mean",
    "return_std",
    "episodes",
    "score",
    "expert_return",
    "random_return",
    "seconds",
    "error",
    "info",
    "config",
    "versions",
    "finished_at",
)


@dataclass(frozen=True)
class Job:
    """One run of the grid.

    :param env_id: gymnasium id
    :param n_trajectories: |D_e|
    :param method: one of ``METHOD_NAMES``
    :param seed: seeds the subsample, the split, training and (offset) the scoring episodes
    :param config: everything else that changes the result (hashed for resuming)
    :param reference: the expert's and the random policy's returns, for the normalised score
    :param data_path: a generated demonstration file, or None for the bundled data
    """

    env_id: str
    n_trajectories: int
    method: str
    seed: int
    config: dict[str, Any] = field(hash=False)
    reference: tuple[float, float] = (float("nan"), float("nan"))
    data_path: str | None = None

    @property
    def key(self) -> tuple[str, int, str, int, str]:
        """``(env, |D_e|, method, seed, config hash)``: what identifies a finished run in the CSV."""
        return self.env_id, self.n_trajectories, self.method, self.seed, config_hash(self.config)


def config_hash(config: dict[str, Any]) -> str:
    """A short, order-independent hash of a JSON-able config.

    :param config: the run's config
    """
    return hashlib.sha256(json.dumps(config, sort_keys=True).encode()).hexdigest()[:12]


def build_jobs(
    envs: Sequence[str],
    sizes: Sequence[int],
    methods: Sequence[str],
    seeds: Sequence[int],
    overrides: dict[str, Any],
    baseline_features: str,
    episodes: int,
    out: str | Path,
    refs: dict[str, tuple[float, float]] | None = None,
) -> list[Job]:
    """Every run of the grid, in env, size, method, seed order.

    :param overrides: parsed ``--set`` overrides (see :func:`~benchmarks.methods.method_config`)
    :param baseline_features: feature map of LSTD-mu and SCIRL
    :param episodes: scoring episodes per run
    :param out: output folder (holds generated data)
    :param refs: ``env -> (expert return, random return)``
    """
    jobs = []
    for env_id in envs:
        for n in sizes:
            path = None if n <= registry.BUNDLED_TRAJECTORIES else str(registry.generated_path(out, env_id, n))
            for method in methods:
                cfg = {
                    "method": method_config(method, overrides, baseline_features),
                    "episodes": episodes,
                    "data": registry.data_source(n),
                }
                ref = (refs or {}).get(env_id, (float("nan"), float("nan")))
                jobs += [Job(env_id, n, method, s, cfg, ref, path) for s in seeds]
    return jobs


def read_rows(path: str | Path) -> list[dict[str, str]]:
    """The rows of a results CSV (empty when it does not exist).

    :param path: the CSV
    """
    path = Path(path)
    if not path.is_file():
        return []
    with path.open(newline="") as fh:
        return list(csv.DictReader(fh))


def row_key(row: dict[str, Any]) -> tuple[str, int, str, int, str]:
    """The identity of a CSV row, comparable with :attr:`Job.key`."""
    return row["env"], int(row["n_trajectories"]), row["method"], int(row["seed"]), row["config_hash"]


def pending_jobs(jobs: Sequence[Job], rows: Sequence[dict[str, Any]], retry_failed: bool = False) -> list[Job]:
    """The jobs without a finished row (same env, size, method, seed and config hash).

    :param jobs: the grid
    :param rows: the CSV's rows
    :param retry_failed: also redo runs whose row records an error (errors are deterministic per seed, so by
        default they count as finished rather than being retried on every resume)
    """
    done = {row_key(r) for r in rows if not retry_failed or r.get("status") == "ok"}
    return [job for job in jobs if job.key not in done]


def grid_rows(jobs: Sequence[Job], rows: Sequence[dict[str, Any]]) -> list[dict[str, Any]]:
    """The CSV rows of ``jobs`` (rows of other configs left out; of repeated runs, the last).

    :param jobs: the grid
    :param rows: the CSV's rows
    """
    wanted = {job.key for job in jobs}
    return list({row_key(r): r for r in rows if row_key(r) in wanted}.values())


def append_row(path: str | Path, row: dict[str, Any], fields: Sequence[str] = FIELDS) -> None:
    """Append one run's row, writing the header first into a new file (dict values stored as JSON).

    :param path: the CSV
    :param row: the run's row (keys of ``fields``; others are left out of the file)
    :param fields: the CSV's columns, :data:`FIELDS` for the grid
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    new = not path.is_file() or path.stat().st_size == 0
    with path.open("a", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=list(fields), extrasaction="ignore")
        if new:
            writer.writeheader()
        writer.writerow({k: json.dumps(v) if isinstance(v, dict) else v for k, v in row.items()})


@contextlib.contextmanager
def _single_thread() -> Iterator[None]:
    # Parallel runs share the cores: one intra-op thread each avoids oversubscription (and is fastest here).
    before = th.get_num_threads()
    th.set_num_threads(1)
    try:
        yield
    finally:
        th.set_num_threads(before)


def run_job(job: Job) -> dict[str, Any]:
    """Train and score one run; a failure becomes a row with ``status="error"`` so the others' results survive.

    :param job: the run
    """
    from sb3_batchirl.data.bundled import load_demonstrations

    began = time.perf_counter()
    expert, random = job.reference
    row: dict[str, Any] = {
        "env": job.env_id,
        "n_trajectories": job.n_trajectories,
        "method": job.method,
        "seed": job.seed,
        "config_hash": config_hash(job.config),
        "episodes": job.config["episodes"],
        "expert_return": expert,
        "random_return": random,
        "config": job.config,
        "versions": registry.versions(),
    }
    try:
        with _single_thread():
            buffer = load_demonstrations(job.data_path or job.env_id).subsample(job.n_trajectories, seed=job.seed)
            output = run_method(job.method, RunSpec(job.env_id, buffer, job.seed, job.config["method"]))
            eval_seed = EVAL_SEED_OFFSET + job.seed
            mean, std = registry.score_policy(output.policy, job.env_id, job.config["episodes"], eval_seed)
        score = (mean - random) / (expert - random) if expert != random else float("nan")
        row.update(status="ok", return_mean=mean, return_std=std, score=score, info=output.info)
    except Exception as err:  # one failed run is recorded, not fatal to the grid
        row.update(status="error", error=f"{type(err).__name__}: {err}")
    row.update(seconds=time.perf_counter() - began, finished_at=time.strftime("%Y-%m-%dT%H:%M:%S"))
    return row


def require_ray() -> Any:
    """Import Ray, or fail with how to install it."""
    try:
        import ray
    except ImportError as err:
        raise RuntimeError(
            "--backend ray needs Ray, which is not installed: `pip install 'ray>=2.9'` "
            "(or use the default local process pool, --backend local)"
        ) from err
    return ray


def _run_local(jobs: Sequence[Job], workers: int, on_row: Callable[[dict[str, Any]], None]) -> None:
    if workers <= 1:  # in-process: no start-up cost, and easy to debug
        for job in jobs:
            on_row(run_job(job))
        return
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor, as_completed

    # spawn, not fork: a forked child of a process that already ran torch/OpenMP threads can deadlock.
    with ProcessPoolExecutor(max_workers=workers, mp_context=multiprocessing.get_context("spawn")) as pool:
        for future in as_completed([pool.submit(run_job, job) for job in jobs]):
            on_row(future.result())


def _run_ray(jobs: Sequence[Job], workers: int, on_row: Callable[[dict[str, Any]], None]) -> None:
    ray = require_ray()
    if not ray.is_initialized():  # RAY_ADDRESS joins an existing cluster; otherwise a local one of `workers` CPUs
        ray.init(**({} if os.environ.get("RAY_ADDRESS") else {"num_cpus": workers}))
    remote = ray.remote(num_cpus=1)(run_job)
    pending = [remote.remote(job) for job in jobs]
    while pending:
        done, pending = ray.wait(pending, num_returns=1)
        for ref in done:
            on_row(ray.get(ref))


def execute(jobs: Sequence[Job], backend: str, workers: int, on_row: Callable[[dict[str, Any]], None]) -> None:
    """Run ``jobs`` on ``backend`` (``"local"`` process pool or ``"ray"``), handing each row to ``on_row``.

    :param jobs: the runs
    :param backend: ``"local"`` or ``"ray"``
    :param workers: parallel runs (local pool size; CPUs of a local Ray)
    :param on_row: called in this process as each run finishes (the CSV has a single writer)
    """
    if backend == "ray":
        _run_ray(jobs, workers, on_row)
    elif backend == "local":
        _run_local(jobs, workers, on_row)
    else:
        raise ValueError(f"backend must be 'local' or 'ray', got {backend!r}")


def build_parser() -> argparse.ArgumentParser:
    """The runner's command line."""
    parser = argparse.ArgumentParser(
        prog="python -m benchmarks.grid",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--envs", nargs="+", default=list(DEFAULT_ENVS))
    parser.add_argument("--sizes", type=int, nargs="+", default=None, help="|D_e| values (default 1 10 100 1000)")
    parser.add_argument("--methods", nargs="+", choices=METHOD_NAMES, default=list(METHOD_NAMES))
    parser.add_argument("--seeds", type=int, nargs="+", default=None, help="default 0 1 2 3 4")
    parser.add_argument("--episodes", type=int, default=20, help="scoring episodes per run (the protocol: >= 20)")
    parser.add_argument(
        "--baseline-features",
        choices=BASELINE_FEATURES,
        default="handmade",
        help="features of lstd_mu and scirl: the paper's hand-made ones or TRIL's",
    )
    parser.add_argument(
        "--set",
        nargs="*",
        default=[],
        metavar="KEY:VALUE",
        help="BatchIRL overrides (dotted keys nest); METHOD.key:value reaches one method",
    )
    parser.add_argument("--quick", action="store_true", help="smoke run: seeds 0 1, sizes 1 10, tiny budgets")
    parser.add_argument("--workers", type=int, default=os.cpu_count() or 1)
    parser.add_argument("--backend", choices=("local", "ray"), default="local")
    parser.add_argument("--retry-failed", action="store_true", help="redo runs recorded with an error")
    parser.add_argument(
        "--out", default=None, help="output folder (default benchmarks/results/grid; --quick: ..._quick)"
    )
    return parser


def main(argv: list[str] | None = None) -> None:
    """Run the grid (resuming from ``OUT/runs.csv``) and write the reports.

    :param argv: command-line arguments (None: ``sys.argv``)
    """
    from sb3_batchirl.cli.zoo import parse_overrides

    args = build_parser().parse_args(argv)
    if args.episodes < 1 or args.workers < 1:
        raise SystemExit("error: --episodes and --workers must be >= 1")
    if args.backend == "ray":  # fail before any data is generated or any run starts
        try:
            require_ray()
        except RuntimeError as err:
            raise SystemExit(f"error: {err}") from err
    sizes = args.sizes or (QUICK["sizes"] if args.quick else list(DEFAULT_SIZES))
    seeds = args.seeds if args.seeds is not None else (QUICK["seeds"] if args.quick else list(DEFAULT_SEEDS))
    overrides = registry.deep_merge(QUICK_OVERRIDES if args.quick else {}, parse_overrides(args.set))
    out = Path(args.out or ("benchmarks/results/grid_quick" if args.quick else "benchmarks/results/grid"))
    jobs = build_jobs(
        args.envs,
        sizes,
        args.methods,
        seeds,
        overrides,
        args.baseline_features,
        args.episodes,
        out,
        registry.env_references(args.envs),
    )
    todo = pending_jobs(jobs, read_rows(out / "runs.csv"), args.retry_failed)
    print(f"{len(jobs)} runs in the grid, {len(jobs) - len(todo)} already in {out / 'runs.csv'}, {len(todo)} to do")
    registry.ensure_data({(job.env_id, job.n_trajectories, job.data_path) for job in todo if job.data_path})
    finished = 0

    def on_row(row: dict[str, Any]) -> None:
        nonlocal finished
        finished += 1
        append_row(out / "runs.csv", row)
        result = (
            f"return {row['return_mean']:.1f} (score {row['score']:.2f})"
            if row["status"] == "ok"
            else f"FAILED {row['error']}"
        )
        print(
            f"[{finished}/{len(todo)}] {row['env']} |D_e|={row['n_trajectories']} {row['method']} "
            f"seed {row['seed']}: {result}, {row['seconds']:.1f}s",
            flush=True,
        )

    execute(todo, args.backend, args.workers, on_row)
    settings = {
        "envs": args.envs,
        "sizes": sizes,
        "methods": args.methods,
        "seeds": seeds,
        "episodes": args.episodes,
        "baseline_features": args.baseline_features,
        "overrides": overrides,
        "quick": args.quick,
    }
    table = write_reports(out, grid_rows(jobs, read_rows(out / "runs.csv")), args.methods, settings)
    print(table)
    print(f"wrote {out / 'runs.csv'}, {out / 'table.md'}, {out / 'summary.json'} and {out / 'fig3.png'}")


if __name__ == "__main__":
    main()
