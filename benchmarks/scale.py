"""Scale: BatchIRL (default settings, or ``--set`` overrides) on the bundled CartPole-v1 trajectories tiled to N.

The 100 bundled expert trajectories (50k transitions) are repeated, whole trajectories at a time, until there
are N transitions (the last copy cut by a time limit where N is not a multiple), so every size holds the same
states in the same proportions and the score should not move with N. Each size runs in a fresh process (one torch
thread, one BLAS thread), so its peak RSS (``ru_maxrss``) is its own: it reports ``learn()`` wall time and CPU
time (the two agree on an idle machine; on a shared one the CPU time is what an idle core would take), the whole
run's time (data, learn, scoring), peak RSS, the load average, and the learned policy's greedy return on the
simulator (20 episodes), normalised as ``(R - R_random) / (R_expert - R_random)``. The 100-trajectory reference
(50k transitions, the data untiled) runs first unless ``--no-reference``.

    python -m benchmarks.scale --sizes 200000 500000 1000000
    python -m benchmarks.scale --sizes 10000000 --no-reference --out-name scale_1e7.json
    python -m benchmarks.scale --sizes 10000000 --no-reference --memory-only --out-dir /tmp --out-name memory_1e7.json
"""

from __future__ import annotations

import argparse
import json
import multiprocessing
import os
import platform
import resource
import sys
import time
from collections.abc import Sequence
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np
import torch as th

from sb3_batchirl.cli.zoo import parse_overrides
from sb3_batchirl.data.buffer import DemonstrationBuffer
from sb3_batchirl.data.bundled import load_demonstrations

ENV_ID = "CartPole-v1"
RESULTS = Path("benchmarks/results/scale")
#: ``--memory-only``: a few gradient steps per learner, so a run makes every data-sized pass and table (its peak
#: RSS is the data's) in a fraction of the default run's time; its time and score say nothing.
MEMORY_ONLY: dict[str, Any] = {
    "n_iterations": 2,
    "solver_steps": 10,
    "accuracy_change_tol": 0.0,
    "epsilon": 0.0,
    "tril_kwargs": {"max_steps": 10, "eval_interval": 10},
    "estimator_kwargs": {"max_steps": 10, "eval_interval": 10},
    "solver_kwargs": {"behaviour_steps": 10},
}


def tiled(buffer: DemonstrationBuffer, n_transitions: int) -> DemonstrationBuffer:
    """``buffer``'s trajectories repeated in order until ``n_transitions``; a cut last one ends by time limit.

    :param buffer: the trajectories to repeat
    :param n_transitions: transitions of the result (>= 1)
    """
    if n_transitions < 1:
        raise ValueError(f"n_transitions must be >= 1, got {n_transitions}")
    flat = buffer.flat()
    copies = -(-n_transitions // buffer.n_transitions)

    def tile(name: str) -> np.ndarray:
        column = flat[name]
        return np.concatenate([column] * copies)[:n_transitions]

    truncations = tile("truncations")
    terminations = tile("terminations")
    truncations[-1] |= not terminations[-1]
    return DemonstrationBuffer(
        buffer.observation_space,
        buffer.action_space,
        observations=tile("observations"),
        actions=tile("actions"),
        next_observations=tile("next_observations"),
        terminations=terminations,
        truncations=truncations,
        rewards=tile("rewards"),
        env_id=buffer.env_id,
        expert_return=buffer.expert_return,
        random_return=buffer.random_return,
    )


def _peak_rss_mb() -> float:
    scale = 1.0 if platform.system() == "Darwin" else 1024.0  # ru_maxrss: KiB on Linux, bytes on macOS
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * scale / 2**20


def run_size(
    n_transitions: int | None,
    seed: int = 0,
    episodes: int = 20,
    verbose: int = 0,
    memory_only: bool = False,
    overrides: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """One BatchIRL run on the tiled data (None: the bundled 100 trajectories as they are), at the defaults or with
    ``overrides``.

    Meant for a fresh process (see :func:`run_isolated`).
    """
    import gymnasium as gym
    from stable_baselines3.common.evaluation import evaluate_policy

    from sb3_batchirl.irl.batch_irl import BatchIRL

    began = time.perf_counter()
    th.set_num_threads(1)
    bundled = load_demonstrations(ENV_ID)
    buffer = bundled if n_transitions is None else tiled(bundled, n_transitions)
    del bundled
    rss_data = _peak_rss_mb()
    load_before = os.getloadavg()[0]
    learn_began, cpu_began = time.perf_counter(), time.process_time()
    settings = {**(overrides or {}), **(MEMORY_ONLY if memory_only else {})}
    model = BatchIRL("MlpPolicy", buffer, seed=seed, device="cpu", verbose=verbose, **settings).learn()
    learn_seconds, learn_cpu = time.perf_counter() - learn_began, time.process_time() - cpu_began
    env = gym.make(ENV_ID)
    env.reset(seed=10_000 + seed)
    ret, _ = evaluate_policy(model, env, n_eval_episodes=episodes, deterministic=True)
    expert, random = float(buffer.expert_return or 500.0), float(buffer.random_return or 0.0)
    return {
        "transitions": buffer.n_transitions,
        "trajectories": buffer.n_trajectories,
        "learn_seconds": learn_seconds,
        # CPU seconds of this (one-thread) process: what learn() takes on an idle core, whatever else the
        # machine runs meanwhile; the wall time above also counts the waits for a core on a loaded machine.
        "learn_cpu_seconds": learn_cpu,
        "load_average": [load_before, os.getloadavg()[0]],
        "seconds_per_iteration": [row.seconds for row in model.history],
        "iterations": len(model.history) - 1,
        "end_to_end_seconds": time.perf_counter() - began,
        "peak_rss_mb": _peak_rss_mb(),
        "rss_after_data_mb": rss_data,
        "return": float(ret),  # type: ignore[arg-type]
        "score": (float(ret) - random) / (expert - random),  # type: ignore[arg-type]
        "seed": seed,
        "memory_only": memory_only,
        "blas_threads": os.environ.get("OPENBLAS_NUM_THREADS"),
    }


#: The spawned run's native thread pools, read once when numpy loads (a variable already set is kept). One thread,
#: as ``th.set_num_threads(1)`` does for torch: OpenBLAS otherwise starts a thread per core, and where another job
#: holds the second core its threads wait for each other (a (2e5, 257) Gram matrix took 2.8 s with two threads
#: beside a busy core, 0.46 s with one).
ONE_THREAD = {"OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}


def run_isolated(
    n_transitions: int | None,
    seed: int,
    verbose: int,
    memory_only: bool = False,
    overrides: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """:func:`run_size` in a fresh spawned process, so the peak RSS is that run's alone; its numpy BLAS runs on one
    thread (:data:`ONE_THREAD`)."""
    for name, value in ONE_THREAD.items():
        os.environ.setdefault(name, value)  # the spawned process inherits the environment before it loads numpy
    with ProcessPoolExecutor(max_workers=1, mp_context=multiprocessing.get_context("spawn")) as pool:
        return pool.submit(run_size, n_transitions, seed, 20, verbose, memory_only, overrides).result()


def print_table(rows: Sequence[dict[str, Any]]) -> None:
    """The results as a table."""
    print(
        f"{'transitions':>12}{'learn s':>9}{'learn CPU s':>12}{'total s':>9}{'iters':>6}{'peak RSS MB':>12}"
        f"{'return':>8}{'score':>7}{'load':>6}"
    )
    for r in rows:
        print(
            f"{r['transitions']:>12}{r['learn_seconds']:>9.1f}{r['learn_cpu_seconds']:>12.1f}"
            f"{r['end_to_end_seconds']:>9.1f}{r['iterations']:>6}{r['peak_rss_mb']:>12.0f}{r['return']:>8.1f}"
            f"{r['score']:>7.3f}{max(r['load_average']):>6.1f}"
        )


def main(argv: Sequence[str] | None = None) -> list[dict[str, Any]]:
    """Entry point."""
    parser = argparse.ArgumentParser(
        prog="python -m benchmarks.scale", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--sizes", type=int, nargs="*", default=[200_000, 500_000, 1_000_000])
    parser.add_argument("--no-reference", action="store_true", help="skip the 100-trajectory reference run")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--verbose", type=int, default=1)
    parser.add_argument("--memory-only", action="store_true", help="tiny step budgets: the peak RSS only")
    parser.add_argument("--out-dir", default=str(RESULTS))
    parser.add_argument("--out-name", default="scale.json")
    parser.add_argument("--set", nargs="*", default=[], metavar="KEY:VALUE", help="BatchIRL overrides")
    args = parser.parse_args(argv)
    overrides = parse_overrides(args.set)
    out = Path(args.out_dir) / args.out_name
    out.parent.mkdir(parents=True, exist_ok=True)
    sizes: list[int | None] = ([] if args.no_reference else [None]) + list(args.sizes)
    rows: list[dict[str, Any]] = []
    for n in sizes:
        rows.append(run_isolated(n, args.seed, args.verbose, args.memory_only, overrides))
        print_table(rows[-1:])
        meta = {"machine": platform.machine(), "cpu_count": multiprocessing.cpu_count(), "torch": th.__version__}
        out.write_text(
            json.dumps(
                {"environment": meta, "argv": sys.argv[1:] if argv is None else list(argv), "rows": rows}, indent=1
            )
            + "\n"
        )
    print_table(rows)
    print(f"wrote {out}")
    return rows


if __name__ == "__main__":
    main()
