"""Where do the model walks' ranking errors come from? The walks alone, in variants, against the cases' Monte Carlo.

``benchmarks.dsfn_intervals`` writes, per case, the Monte-Carlo ``mu`` of every policy of its set. This script re-runs
the case's BatchIRL (at the case file's ``overrides``; deterministic on a CPU; the weights are checked against the
case file) and walks every policy of the same set (:func:`~sb3_batchirl.dsfn.model_continuation.model_continuation`,
the walk DSFN's ``mu`` comes from, before the feasible-box clamp) under each variant:

- ``default``: the walks' own ensemble (``WALK_DYNAMICS``) and termination rule (the data's nearest next states);
- ``features_4096``: members with 4,096 random features instead of 2,048;
- ``true_ends`` and ``features_4096_true_ends`` (Acrobot only): walks that end by the task's own rule (the tip above
  the bar, read from the observation's cosines and sines) instead of the data's neighbours, which isolates the
  dynamics' share of the error from the termination rule's.

Per variant: the ranking of the policy set by ``w . mu`` against Monte Carlo (Kendall tau) and every policy's
``w . mu``. One JSON file per case under ``--out-dir``. Run:

    nice -n 5 python -m benchmarks.dsfn_walk_ablation --env Acrobot-v1 --n-trajectories 100 --seeds 2,4
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch as th
from scipy.stats import kendalltau

from benchmarks.dsfn_intervals import OUT as CASES
from benchmarks.dsfn_intervals import policy_set
from sb3_batchirl.data.bundled import load_demonstrations
from sb3_batchirl.dsfn.model_continuation import WALK_DYNAMICS, DataWalk, model_continuation
from sb3_batchirl.dynamics import fit_dynamics
from sb3_batchirl.irl.contrast import ContrastSettings, capped

OUT = Path("benchmarks/results/dsfn_walk_ablation")


@dataclasses.dataclass(frozen=True)
class AcrobotEnds(DataWalk):
    """Acrobot's own termination (``-cos t1 - cos(t1 + t2) > 1``) in place of the data's neighbours."""

    def ends(self, next_obs: np.ndarray, model_ends: np.ndarray | None) -> np.ndarray:
        o = np.asarray(next_obs, dtype=np.float64).reshape(len(next_obs), -1)
        cos_sum = o[:, 0] * o[:, 2] - o[:, 1] * o[:, 3]  # cos(t1 + t2) from the observation's cos/sin pairs
        return np.asarray(-o[:, 0] - cos_sum > 1.0)


def variants(env_id: str, train: Any, model: Any, seed: int) -> dict[str, tuple[Any, DataWalk]]:
    """``name -> (dynamics, walk)`` for the case."""
    settings = ContrastSettings.from_kwargs(model.contrast_kwargs)
    rows = capped(train, settings, seed)
    default = fit_dynamics(rows, settings.n_members, seed, **WALK_DYNAMICS)
    wide = fit_dynamics(rows, settings.n_members, seed, **{**WALK_DYNAMICS, "n_features": 4096})
    walk = DataWalk.from_buffer(train, seed)
    out = {"default": (default, walk), "features_4096": (wide, walk)}
    if env_id.startswith("Acrobot"):
        true_ends = AcrobotEnds(**{f.name: getattr(walk, f.name) for f in dataclasses.fields(walk)})
        out.update({"true_ends": (default, true_ends), "features_4096_true_ends": (wide, true_ends)})
    return out


def run_case(env_id: str, n_trajectories: int, seed: int, cases: Path) -> dict[str, Any]:
    """Every variant's walked ``w . mu`` of the case's policy set, beside the case file's Monte Carlo."""
    from sb3_batchirl.irl.batch_irl import BatchIRL

    th.set_num_threads(1)
    case = json.loads((cases / f"{env_id}_n{n_trajectories}_seed{seed}.json").read_text())
    demos = load_demonstrations(env_id).subsample(n_trajectories, seed=seed)
    overrides = case.get("overrides", {})  # the case's own BatchIRL settings, so its Monte Carlo applies
    model = BatchIRL("MlpPolicy", demos, seed=seed, device="cpu", verbose=0, **overrides).learn()
    train, fm, w = model.run_state.train, model.reward_features, model.weights
    assert train is not None and fm is not None  # learn() made them
    if not np.allclose(w, case["weights"]):
        raise RuntimeError(f"BatchIRL's weights differ from the case file's ({env_id}, n={n_trajectories}, {seed})")
    monte_carlo = {r["policy"]: float(w @ np.asarray(r["mc_mu"])) for r in case["rows"]}
    horizon = gym.spec(env_id).max_episode_steps
    result: dict[str, Any] = {"env": env_id, "n_trajectories": n_trajectories, "seed": seed, "mc": monte_carlo}
    for name, (dynamics, walk) in variants(env_id, train, model, seed).items():
        began, walked = time.perf_counter(), {}
        for policy_name, (policy, _) in policy_set(model, env_id).items():
            est = model_continuation(
                policy, walk, dynamics, fm, train.observation_space, model.gamma, train.n_actions,
                horizon=horizon, n_walkers=10, seed=seed,
            )  # fmt: skip
            walked[policy_name] = float(w @ est.mean)
        names = list(monte_carlo)
        tau = float(kendalltau([walked[k] for k in names], [monte_carlo[k] for k in names]).statistic)
        result[name] = {"kendall_tau": tau, "walked": walked, "seconds": time.perf_counter() - began}
        print(f"{env_id} n={n_trajectories} seed={seed} {name}: tau {tau:.3f}", flush=True)
    return result


def main(argv: list[str] | None = None) -> None:
    """Entry point: one JSON file per case (a case already there is skipped)."""
    parser = argparse.ArgumentParser(prog="python -m benchmarks.dsfn_walk_ablation", description=__doc__)
    parser.add_argument("--env", default="Acrobot-v1")
    parser.add_argument("--n-trajectories", type=int, default=100)
    parser.add_argument("--seeds", default="2,4", help="comma-separated")
    parser.add_argument("--cases", default=str(CASES), help="benchmarks.dsfn_intervals' output (for Monte Carlo)")
    parser.add_argument("--out-dir", default=str(OUT))
    args = parser.parse_args(argv)
    out = Path(args.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    for seed in (int(s) for s in args.seeds.split(",")):
        path = out / f"{args.env}_n{args.n_trajectories}_seed{seed}.json"
        if not path.exists():
            path.write_text(json.dumps(run_case(args.env, args.n_trajectories, seed, Path(args.cases))) + "\n")
        print(json.dumps(json.loads(path.read_text()), indent=1))


if __name__ == "__main__":
    main()
