"""What the model walks cost: DSFN's ``evaluate`` with and without a dynamics model, side by side in one process.

One BatchIRL run (defaults) gives the data split, the reward basis and the policy set of
:mod:`benchmarks.dsfn_intervals`. Two DSFNs with the same seed and settings, one plain and one with
``dynamics=`` (``WALK_DYNAMICS``, fitted here and timed), are warm-started through the set in turn, so both train
the same network on the same minibatches; the difference is the walks (and the ensemble's fit). Writes
``benchmarks/results/dsfn_intervals/cost_<env>_n<n>.json``. Run:

    python -m benchmarks.dsfn_cost --env CartPole-v1 --n-trajectories 10 --seed 0
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path
from typing import Any

import gymnasium as gym
import torch as th

from benchmarks.dsfn_intervals import OUT, policy_set, walk_dynamics
from sb3_batchirl.data.bundled import load_demonstrations
from sb3_batchirl.dsfn import DSFN
from sb3_batchirl.irl.batch_irl import BatchIRL
from sb3_batchirl.irl.estimators import EXPERT_DATA_DSFN


def main(argv: list[str] | None = None) -> dict[str, Any]:
    parser = argparse.ArgumentParser(prog="python -m benchmarks.dsfn_cost", description=__doc__)
    parser.add_argument("--env", default="CartPole-v1")
    parser.add_argument("--n-trajectories", type=int, default=10)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--n-walkers", type=int, default=10)
    args = parser.parse_args(argv)
    th.set_num_threads(1)
    demos = load_demonstrations(args.env).subsample(args.n_trajectories, seed=args.seed)
    model = BatchIRL("MlpPolicy", demos, seed=args.seed, device="cpu").learn()
    train, val = model.run_state.train, model.run_state.val
    assert train is not None and val is not None  # learn() made them
    common = dict(gamma=model.gamma, validation_buffer=val, seed=args.seed, device="cpu", **EXPERT_DATA_DSFN)
    began = time.perf_counter()
    dynamics = walk_dynamics(model, train, args.seed)
    fit_seconds = time.perf_counter() - began
    plain = DSFN(train, model.reward_features, **common)  # type: ignore[arg-type]
    horizon = gym.spec(args.env).max_episode_steps
    walking = DSFN(train, model.reward_features, dynamics=dynamics, horizon=horizon, n_walkers=args.n_walkers, **common)  # type: ignore[arg-type]
    rows: list[dict[str, Any]] = []
    for name, (policy, _) in policy_set(model, args.env).items():
        timed: dict[str, tuple[float, int]] = {}
        for label, dsfn in (("plain", plain), ("walking", walking)):
            start = time.perf_counter()
            result = dsfn.evaluate(policy, warm_start=True)
            timed[label] = (time.perf_counter() - start, result.n_steps)
        rows.append({"policy": name, **{f"{k}_seconds": v[0] for k, v in timed.items()}})
        rows[-1].update({f"{k}_steps": v[1] for k, v in timed.items()})
        print(f"{name:>11}: plain {timed['plain'][0]:6.1f}s  walking {timed['walking'][0]:6.1f}s", flush=True)
    plain_total = sum(float(r["plain_seconds"]) for r in rows)
    walking_total = sum(float(r["walking_seconds"]) for r in rows) + fit_seconds
    out = {
        "env": args.env,
        "n_trajectories": args.n_trajectories,
        "seed": args.seed,
        "dynamics_fit_seconds": fit_seconds,
        "plain_seconds": plain_total,
        "walking_seconds": walking_total,
        "ratio": walking_total / plain_total,
        "rows": rows,
    }
    Path(OUT).mkdir(parents=True, exist_ok=True)
    (Path(OUT) / f"cost_{args.env}_n{args.n_trajectories}.json").write_text(json.dumps(out, indent=1) + "\n")
    print(
        f"total: plain {plain_total:.1f}s, walking {walking_total:.1f}s (fit {fit_seconds:.1f}s): {out['ratio']:.2f}x"
    )
    return out


if __name__ == "__main__":
    main()
