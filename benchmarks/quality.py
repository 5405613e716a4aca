"""Quality of BatchIRL on the bundled demonstrations, and DSFN's accuracy against simulator ground truth.

For each env, number of trajectories and seed: train BatchIRL (default config plus ``--set`` overrides),
score its policy and TRIL's ``pi_0`` on the simulator, normalised as ``(R - R_random) / (R_expert - R_random)``,
and compare the estimator's ``mu^pi`` of the expert, of ``pi_0`` and of every IRL iterate with the Monte-Carlo
``mu^pi`` of the same policy rolled out from the same start states (the simulator is used only to check).

    python -m benchmarks.quality --envs CartPole-v1 --n-trajectories 10 --seeds 0 1 2 3 4
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch as th
from stable_baselines3.common.evaluation import evaluate_policy

from sb3_batchirl.cli.zoo import parse_overrides
from sb3_batchirl.data.bundled import load_demonstrations
from sb3_batchirl.irl.feature_expectations import monte_carlo_feature_expectations


def normalised(value: float, expert: float, random: float) -> float:
    """``(R - R_random) / (R_expert - R_random)``."""
    return (value - random) / (expert - random)


def _score(policy: Any, env_id: str, episodes: int, seed: int) -> float:
    env = gym.make(env_id)
    env.reset(seed=seed)
    mean, _ = evaluate_policy(policy, env, n_eval_episodes=episodes, deterministic=True)
    return float(mean)  # type: ignore[arg-type]  # a float without return_episode_rewards


def _rel_error(estimate: np.ndarray, truth: np.ndarray) -> float:
    return float(np.linalg.norm(estimate - truth)) / max(float(np.linalg.norm(truth)), 1e-12)


def _dsfn_accuracy(model: Any, env_id: str, seed: int) -> dict[str, float]:
    """Relative error of the estimator's mu for the expert, pi_0 and each iterate vs Monte Carlo."""
    from sb3_batchirl.data.experts import load_expert

    run = model.run_state  # the split, feature map and estimator of the run just made
    assert run.train is not None and run.feature_map is not None and run.estimator is not None
    starts = run.train.flat()["observations"][run.train.traj_starts]
    fm = run.feature_map
    errors = {}
    policies = {"expert": load_expert(env_id)}
    policies.update({f"iterate_{i}": model.iterate_policy(i) for i in range(len(model.history))})
    for name, policy in policies.items():
        estimate = run.estimator.evaluate(policy, warm_start=True).mu
        truth, _ = monte_carlo_feature_expectations(policy, env_id, fm, model.gamma, start_states=starts, seed=seed)
        errors[name] = _rel_error(np.asarray(estimate), truth)
    return errors


def run_one(
    env_id: str, n_trajectories: int, seed: int, overrides: dict[str, Any], episodes: int, check_dsfn: bool
) -> dict[str, Any]:
    """Train and score one BatchIRL run; returns a JSON-able row."""
    from sb3_batchirl.irl.batch_irl import BatchIRL

    th.set_num_threads(1)
    full = load_demonstrations(env_id)
    buffer = full.subsample(n_trajectories, seed=seed)
    began = time.perf_counter()
    model = BatchIRL("MlpPolicy", buffer, seed=seed, device="cpu", **overrides).learn()
    seconds = time.perf_counter() - began
    expert, random = float(full.expert_return), float(full.random_return)  # type: ignore[arg-type]
    irl = _score(model, env_id, episodes, 10_000 + seed)
    tril = _score(model.tril, env_id, episodes, 10_000 + seed)
    row = {
        "env": env_id,
        "n_trajectories": n_trajectories,
        "seed": seed,
        "seconds": seconds,
        "iterations": len(model.history) - 1,
        "best_iteration": model.best_iteration,
        "return_batchirl": irl,
        "return_tril": tril,
        "expert": expert,
        "random": random,
        "score_batchirl": normalised(irl, expert, random),
        "score_tril": normalised(tril, expert, random),
        "history": [r.to_dict() for r in model.history],
        "overrides": overrides,
    }
    if check_dsfn:
        row["dsfn_rel_error"] = _dsfn_accuracy(model, env_id, seed)
    return row


def summarise(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Mean and standard error of the normalised scores per (env, n_trajectories)."""
    out = []
    for key in sorted({(r["env"], r["n_trajectories"]) for r in rows}):
        group = [r for r in rows if (r["env"], r["n_trajectories"]) == key]
        entry: dict[str, Any] = {"env": key[0], "n_trajectories": key[1], "seeds": len(group)}
        for name in ("score_batchirl", "score_tril", "seconds"):
            values = np.array([r[name] for r in group])
            entry[name] = float(values.mean())
            entry[name + "_se"] = float(values.std(ddof=1) / np.sqrt(len(values))) if len(values) > 1 else 0.0
        if all("dsfn_rel_error" in r for r in group):
            entry["dsfn_expert_max"] = max(r["dsfn_rel_error"]["expert"] for r in group)
            entry["dsfn_policies_max"] = max(v for r in group for k, v in r["dsfn_rel_error"].items() if k != "expert")
        out.append(entry)
    return out


def print_table(summary: list[dict[str, Any]]) -> None:
    """One line per (env, n)."""
    print(
        f"{'env':<16}{'n':>5}{'seeds':>6}{'BatchIRL':>16}{'TRIL':>16}{'seconds':>9}{'DSFN err: expert':>18}"
        f"{'pi_0+iterates':>15}"
    )
    for e in summary:
        dsfn = (
            f"{100 * e['dsfn_expert_max']:>17.2f}%{100 * e['dsfn_policies_max']:>14.2f}%"
            if "dsfn_expert_max" in e
            else ""
        )
        print(
            f"{e['env']:<16}{e['n_trajectories']:>5}{e['seeds']:>6}"
            f"{e['score_batchirl']:>9.3f} ± {e['score_batchirl_se']:.3f}{e['score_tril']:>9.3f} ± "
            f"{e['score_tril_se']:.3f}{e['seconds']:>9.1f}{dsfn}"
        )


def main(argv: list[str] | None = None) -> None:
    """Entry point."""
    parser = argparse.ArgumentParser(prog="python -m benchmarks.quality", description=__doc__)
    parser.add_argument("--envs", nargs="+", default=["CartPole-v1", "MountainCar-v0", "Acrobot-v1"])
    parser.add_argument("--n-trajectories", type=int, nargs="+", default=[10, 1])
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2, 3, 4])
    parser.add_argument("--episodes", type=int, default=20)
    parser.add_argument("--set", nargs="*", default=[], help="BatchIRL overrides key:value (dotted for nested)")
    parser.add_argument("--no-dsfn-check", action="store_true")
    parser.add_argument("--workers", type=int, default=min(2, os.cpu_count() or 1))
    parser.add_argument("--out", default="benchmarks/results/quality.json")
    args = parser.parse_args(argv)
    overrides = parse_overrides(args.set)
    jobs = [(e, n, s) for e in args.envs for n in args.n_trajectories for s in args.seeds]
    with ProcessPoolExecutor(max_workers=args.workers) as pool:
        futures = [pool.submit(run_one, e, n, s, overrides, args.episodes, not args.no_dsfn_check) for e, n, s in jobs]
        rows = [f.result() for f in futures]
    summary = summarise(rows)
    print_table(summary)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    given = sys.argv[1:] if argv is None else argv
    out.write_text(json.dumps({"summary": summary, "runs": rows, "argv": given}, indent=1) + "\n")
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
