"""How accurate is DSFN? Its ``mu^pi`` against Monte-Carlo ground truth from the simulator, plain and robust.

Expert demonstrations are collected, split 70/30 by trajectory as the IRL loop does, and ``phi(s, a)`` is built
from a fixed, seeded random tanh layer. Each policy is evaluated by DSFN from the training data only and by
simulation from the same start states (the simulator is used to check, never to learn). Policies: the expert
itself, epsilon-greedy experts (stochastic, leaving the data's support), a quickly behaviour-cloned MLP, and an
"anti-expert" that never takes the expert's action (a stress test: nothing in the data describes it, so its
estimate cannot be right; what matters is that it stays bounded instead of diverging).

Columns: ``rel_err = ||mu_hat - mu_MC|| / ||mu_MC||``; ``rel_err_surv`` the same against the mean over the
simulated episodes that reached the time limit (the data holds no terminal state, so no estimator trained on it
can see the policy fall; ``term`` is the fraction that did); ``gap_err = ||mu_hat - mu_surv|| / ||mu_surv -
mu_E||``, the error relative to how far the policy moved from the expert (the part IRL needs; the trivial
estimate ``mu_hat = mu_E`` scores 1). Each evaluation starts cold; ``warm`` rows re-evaluate the same policy
list in order with ``warm_start=True``, as the IRL loop does.

Run ``python -m benchmarks.dsfn_accuracy --env CartPole-v1 --n-trajectories 10 --out dsfn.json``.
"""

from __future__ import annotations

import argparse
import json
import os
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch as th
from torch import nn

from sb3_batchirl.common.policies import action_probabilities
from sb3_batchirl.data.buffer import DemonstrationBuffer
from sb3_batchirl.data.collect import collect_demonstrations
from sb3_batchirl.data.experts import load_expert
from sb3_batchirl.dsfn import DSFN
from sb3_batchirl.features import StateActionFeatures
from sb3_batchirl.irl.feature_expectations import expert_feature_expectations, rollout_feature_sums

COLUMNS = (
    "policy",
    "mode",
    "rel_err",
    "rel_err_surv",
    "gap_err",
    "norm",
    "mc_norm",
    "term",
    "steps",
    "seconds",
    "steps/s",
)


def random_features(obs_dim: int, n_actions: int, width: int = 64, seed: int = 0) -> StateActionFeatures:
    """``phi(s) = tanh(W s + b)`` with a seeded, frozen random layer, as ``StateActionFeatures``."""
    gen = th.Generator().manual_seed(seed)
    layer = nn.Linear(obs_dim, width)
    with th.no_grad():
        layer.weight.copy_(th.randn(width, obs_dim, generator=gen) / np.sqrt(obs_dim))
        layer.bias.copy_(0.1 * th.randn(width, generator=gen))
    return StateActionFeatures(
        nn.Sequential(layer, nn.Tanh()), width, n_actions, state_norm_bound=float(np.sqrt(width))
    )


def epsilon_greedy(expert: Any, n_actions: int, eps: float) -> Callable[[np.ndarray], np.ndarray]:
    """A stochastic policy: the expert's greedy action with probability ``1 - eps``, else uniform."""
    return lambda obs: (1.0 - eps) * action_probabilities(expert, obs, n_actions) + eps / n_actions


def anti_expert(expert: Any, n_actions: int) -> Callable[[np.ndarray], np.ndarray]:
    """A stress test wholly off the data's support: uniform over every action except the expert's."""
    return lambda obs: (1.0 - action_probabilities(expert, obs, n_actions)) / (n_actions - 1)


def behaviour_clone(buffer: DemonstrationBuffer, steps: int = 300, seed: int = 0) -> Callable[[np.ndarray], Any]:
    """A small MLP trained by cross-entropy on the demonstrations; returns greedy integer actions."""
    gen = th.Generator().manual_seed(seed)
    flat = buffer.flat()
    x, y = th.as_tensor(flat["observations"], dtype=th.float32), th.as_tensor(flat["actions"])
    mean, std = x.mean(dim=0), x.std(dim=0).clamp_min(1e-6)
    with th.random.fork_rng(devices=[]):
        th.manual_seed(seed)
        net = nn.Sequential(nn.Linear(x.shape[1], 32), nn.Tanh(), nn.Linear(32, buffer.n_actions))
    optimizer = th.optim.Adam(net.parameters(), lr=1e-2)
    for _ in range(steps):
        idx = th.randint(len(x), (256,), generator=gen)
        loss = nn.functional.cross_entropy(net((x[idx] - mean) / std), y[idx])
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()

    def policy(obs: np.ndarray) -> np.ndarray:
        with th.no_grad():
            return net((th.as_tensor(obs, dtype=th.float32) - mean) / std).argmax(dim=1).numpy()

    return policy


def ground_truth(
    policies: dict[str, tuple[Any, bool]], args: argparse.Namespace, phi: StateActionFeatures, starts: np.ndarray
):
    """Monte-Carlo ``mu`` of every policy from the data's start states: all episodes, survivors, terminated share."""
    truth = {}
    for name, (policy, stochastic) in policies.items():
        runs = rollout_feature_sums(
            policy,
            args.env,
            phi,
            args.gamma,
            start_states=starts,
            n_episodes=args.mc_episodes if stochastic else 1,
            seed=args.seed,
        )
        survived = ~runs.terminated
        truth[name] = {
            "mu": runs.sums.mean(axis=0),
            "mu_surv": runs.sums[survived].mean(axis=0) if survived.any() else np.full(runs.sums.shape[1], np.nan),
            "term": float(runs.terminated.mean()),
            "episodes": len(runs.sums),
        }
    return truth


def score(mu: np.ndarray, truth: dict[str, Any], mu_expert: np.ndarray) -> dict[str, float]:
    """The error columns of one estimate."""
    surv = truth["mu_surv"]
    gap = float(np.linalg.norm(surv - mu_expert))
    return {
        "rel_err": float(np.linalg.norm(mu - truth["mu"]) / np.linalg.norm(truth["mu"])),
        "rel_err_surv": float(np.linalg.norm(mu - surv) / np.linalg.norm(surv)),
        # Undefined for the expert itself, whose distance to mu_E is Monte-Carlo round-off.
        "gap_err": float(np.linalg.norm(mu - surv) / gap) if gap > 1e-3 * np.linalg.norm(surv) else float("nan"),
        "norm": float(np.linalg.norm(mu)),
        "mc_norm": float(np.linalg.norm(truth["mu"])),
        "term": truth["term"],
    }


def run_mode(
    mode: str,
    train: DemonstrationBuffer,
    val: DemonstrationBuffer,
    phi: StateActionFeatures,
    policies: dict,
    truth: dict,
    mu_expert: np.ndarray,
    args: argparse.Namespace,
) -> list[dict[str, Any]]:
    """Cold evaluations of every policy, then one warm-started pass over the same list."""
    rows = []

    def make() -> DSFN:
        return DSFN(
            train,
            phi,
            gamma=args.gamma,
            validation_buffer=val,
            mode=mode,
            max_steps=args.max_steps,
            seed=args.seed,
            num_threads=args.threads,
        )

    warm = make()
    for label, dsfn_for in (("cold", make), ("warm", lambda: warm)):
        for name, (policy, _) in policies.items():
            result = dsfn_for().evaluate(policy, warm_start=True)
            row = {"policy": name, "mode": f"{mode}/{label}", **score(result.mu, truth[name], mu_expert)}
            row.update(
                steps=result.n_steps,
                seconds=result.train_seconds,
                converged=result.converged,
                off_support=result.off_support_mass,
                clipped=result.clipped_fraction,
                **{"steps/s": result.n_steps / max(result.train_seconds, 1e-9)},
            )
            rows.append(row)
            print(format_row(row), flush=True)
    return rows


def format_row(row: dict[str, Any]) -> str:
    cells = [f"{row[c]:.4f}" if isinstance(row[c], float) else str(row[c]) for c in COLUMNS[:-2]]
    cells += [f"{row['seconds']:.1f}", f"{row['steps/s']:.0f}"]
    return " | ".join(f"{cell:>12s}" for cell in cells)


def _no_nan(obj: Any) -> Any:
    """NaN has no JSON form: write null instead."""
    if isinstance(obj, dict):
        return {k: _no_nan(v) for k, v in obj.items()}
    if isinstance(obj, list):
        return [_no_nan(v) for v in obj]
    return None if isinstance(obj, float) and not np.isfinite(obj) else obj


def main(argv: list[str] | None = None) -> dict[str, Any]:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--env", default="CartPole-v1")
    parser.add_argument("--n-trajectories", type=int, default=10)
    parser.add_argument("--expert", default=None, help="expert path stem (.json + .pth); default the bundled one")
    parser.add_argument("--gamma", type=float, default=0.99)
    parser.add_argument("--modes", default="plain,robust")
    parser.add_argument("--max-steps", type=int, default=50_000, help="DSFN step budget per evaluate call")
    parser.add_argument("--mc-episodes", type=int, default=20, help="simulated episodes per start (stochastic)")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", default=None, help="write the results as JSON here")
    args = parser.parse_args(argv)
    began = time.perf_counter()
    expert = load_expert(args.env, args.expert)
    buffer = collect_demonstrations(expert, args.env, args.n_trajectories, seed=args.seed)
    train, val = buffer.split((0.7, 0.3), seed=args.seed)
    n_actions, obs_dim = buffer.n_actions, train.to_tensors("cpu").observations.shape[1]
    phi = random_features(obs_dim, n_actions, seed=args.seed)
    starts = train.flat()["observations"][train.traj_starts]
    policies = {
        "expert": (expert, False),
        "eps0.1": (epsilon_greedy(expert, n_actions, 0.1), True),
        "eps0.3": (epsilon_greedy(expert, n_actions, 0.3), True),
        "bc": (behaviour_clone(train, seed=args.seed), False),
        "anti": (anti_expert(expert, n_actions), False),
    }
    truth = ground_truth(policies, args, phi, starts)
    mu_e = expert_feature_expectations(train, phi, args.gamma)
    mu_e_check = float(np.linalg.norm(mu_e - truth["expert"]["mu"]) / np.linalg.norm(truth["expert"]["mu"]))
    print(
        f"{args.env}: {args.n_trajectories} trajectories ({train.n_trajectories} train), d={phi.dim}; "
        f"mu_E (data) vs Monte Carlo: rel. error {mu_e_check:.2e}"
    )
    print(" | ".join(f"{c:>12s}" for c in COLUMNS))
    rows = [
        {
            "policy": name,
            "mode": "mu_E (trivial)",
            **score(mu_e, truth[name], mu_e),
            "steps": 0,
            "seconds": 0.0,
            "steps/s": 0.0,
        }
        for name in policies
    ]
    for row in rows:
        print(format_row(row))
    for mode in args.modes.split(","):
        rows += run_mode(mode, train, val, phi, policies, truth, mu_e, args)
    report = {
        "env": args.env,
        "n_trajectories": args.n_trajectories,
        "gamma": args.gamma,
        "seed": args.seed,
        "feature_dim": phi.dim,
        "mu_e_vs_mc": mu_e_check,
        "rows": rows,
        "seconds": time.perf_counter() - began,
        "load_average": os.getloadavg(),
        "threads": args.threads,
        "truth": {
            k: {"mu": v["mu"].tolist(), "mu_surv": v["mu_surv"].tolist(), "term": v["term"], "episodes": v["episodes"]}
            for k, v in truth.items()
        },
    }
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(json.dumps(_no_nan(report), indent=2))
    return report


if __name__ == "__main__":
    main()
