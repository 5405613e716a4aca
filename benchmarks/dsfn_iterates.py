"""Where DSFN's error on BatchIRL's iterates comes from: the untaken actions, or where the policy then goes.

For one BatchIRL run (default config) this re-evaluates the expert, ``pi_0`` and every iterate with three DSFN
variants built on the same data and features, each warm-started through the policies in order as BatchIRL's
own estimator is:

- ``data``: BatchIRL's default (the data's rows and the one-deviation prior for untaken actions);
- ``tril_model``: plus one model row per untaken action from TRIL's transition channel (``transition_model="tril"``);
- ``true_model``: the same rows from the simulator's own one-step dynamics, a bound no batch method can beat with
  one-step rows (the simulator is used only for this check and for the ground truth).

Each is compared with the Monte-Carlo ``mu^pi`` of the policy rolled out from the data's start states. For the
worst iterate it also prints the error per start state beside the simulated and the logged episode lengths.

    python -m benchmarks.dsfn_iterates --env CartPole-v1 --seed 4 --out benchmarks/results/dsfn_iterates/cp4.json
"""

from __future__ import annotations

import argparse
import json
from collections.abc import Callable
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch as th

from sb3_batchirl.common.policies import action_probabilities
from sb3_batchirl.data.bundled import load_demonstrations
from sb3_batchirl.dsfn.dsfn import DSFN
from sb3_batchirl.irl.estimators import EXPERT_DATA_DSFN
from sb3_batchirl.irl.feature_expectations import rollout_feature_sums, set_env_state

VARIANTS = ("data", "tril_model", "true_model")


def simulator_model(env_id: str) -> Callable[[np.ndarray, np.ndarray], np.ndarray]:
    """The simulator's one-step dynamics as a DSFN transition model (classic control: state from observation)."""
    env = gym.make(env_id).unwrapped
    env.reset(seed=0)

    def model(observations: np.ndarray, actions: np.ndarray) -> np.ndarray:
        out = []
        for obs, action in zip(observations, actions, strict=True):
            set_env_state(env, obs)
            out.append(env.step(int(action))[0])
        return np.asarray(out, dtype=observations.dtype)

    return model


def _variant_kwargs(variant: str, model: Any, env_id: str) -> dict[str, Any]:
    if variant == "data":
        return dict(EXPERT_DATA_DSFN)
    transition = model.tril.transition_model() if variant == "tril_model" else simulator_model(env_id)
    return {"support_weight": 0.0, "transition_model": transition}


def _relative(estimate: np.ndarray, truth: np.ndarray) -> np.ndarray:
    return np.linalg.norm(estimate - truth, axis=-1) / np.maximum(np.linalg.norm(truth, axis=-1), 1e-12)


def run(env_id: str, seed: int, n_trajectories: int) -> dict[str, Any]:
    """Train one BatchIRL run and measure every variant on its policies; a JSON-able dict."""
    from sb3_batchirl.data.experts import load_expert
    from sb3_batchirl.irl.batch_irl import BatchIRL

    th.set_num_threads(1)
    model = BatchIRL(
        "MlpPolicy", load_demonstrations(env_id).subsample(n_trajectories, seed=seed), seed=seed, device="cpu"
    ).learn()
    train = model.run_state.train
    fm = model.run_state.feature_map
    assert train is not None and fm is not None and model.run_state.val is not None  # learn() made them
    starts = train.flat()["observations"][train.traj_starts]
    policies: dict[str, Any] = {"expert": load_expert(env_id)}
    policies.update({f"iterate_{i}": model.iterate_policy(i) for i in range(len(model.history))})
    rollouts = {
        name: rollout_feature_sums(p, env_id, fm, model.gamma, start_states=starts, seed=seed)
        for name, p in policies.items()
    }
    errors: dict[str, dict[str, float]] = {}
    per_start: dict[str, list[float]] = {}
    for variant in VARIANTS:
        dsfn = DSFN(
            train,
            fm,
            gamma=model.gamma,
            validation_buffer=model.run_state.val,
            seed=seed,
            device="cpu",
            **_variant_kwargs(variant, model, env_id),
        )
        errors[variant] = {}
        for name, policy in policies.items():
            mu = dsfn.evaluate(policy, warm_start=True).mu
            errors[variant][name] = float(_relative(mu, rollouts[name].sums.mean(axis=0)))
            if variant == "data" and name != "expert":  # per start: E_{a ~ pi(s0)} mu(s0, a) from the network
                probs = action_probabilities(policy, starts, train.n_actions)
                estimate = (probs[:, :, None] * dsfn.mu_all(starts)).sum(axis=1)
                per_start[name] = _relative(estimate, rollouts[name].sums).tolist()
    worst = max((k for k in policies if k != "expert"), key=lambda k: errors["data"][k])
    return {
        "env": env_id,
        "seed": seed,
        "n_trajectories": n_trajectories,
        "errors": errors,
        "worst": worst,
        "worst_per_start": per_start[worst],
        "worst_sim_lengths": rollouts[worst].lengths.tolist(),
        "worst_sim_terminated": rollouts[worst].terminated.tolist(),
        "data_lengths": train.trajectory_lengths().tolist(),
    }


def print_report(row: dict[str, Any]) -> None:
    """Errors per policy and variant, then the worst iterate start by start."""
    names = list(row["errors"]["data"])
    print(f"{row['env']} seed {row['seed']}, {row['n_trajectories']} trajectories: relative error of mu^pi vs MC")
    print(f"{'variant':<12}" + "".join(f"{n:>13}" for n in names))
    for variant, errs in row["errors"].items():
        print(f"{variant:<12}" + "".join(f"{100 * errs[n]:>12.1f}%" for n in names))
    print(f"{row['worst']} per start state (data variant): error, simulated length, logged length")
    for err, sim, data in zip(row["worst_per_start"], row["worst_sim_lengths"], row["data_lengths"], strict=True):
        print(f"  {100 * err:>8.1f}%  {sim:>5}  {data:>5}")


def main(argv: list[str] | None = None) -> dict[str, Any]:
    """Entry point."""
    parser = argparse.ArgumentParser(prog="python -m benchmarks.dsfn_iterates", description=__doc__)
    parser.add_argument("--env", default="CartPole-v1")
    parser.add_argument("--seed", type=int, default=4)
    parser.add_argument("--n-trajectories", type=int, default=10)
    parser.add_argument("--out", default=None, help="JSON file to write")
    args = parser.parse_args(argv)
    row = run(args.env, args.seed, args.n_trajectories)
    print_report(row)
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(json.dumps(row, indent=1) + "\n")
    return row


if __name__ == "__main__":
    main()
