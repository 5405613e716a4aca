"""How much room does BCQ leave the reward? The width of OfflineDDQN's support mask on held-out expert states.

Every IRL method in this project hands its learned reward to the same OfflineDDQN, whose BCQ mask keeps action
``a`` only where ``pi_b(a|s) / max_a' pi_b(a'|s) >= threshold``. Where the mask keeps one action the policy is
the behaviour model's choice whatever the reward says; only where it keeps several can a reward change an action.
This measures, per env, number of trajectories, threshold and seed, the share of validation states (the same
70/30 trajectory split BatchIRL makes) whose mask keeps exactly one action, and the mean number kept.

    python -m benchmarks.bcq_support --envs CartPole-v1 MountainCar-v0 Acrobot-v1 --n-trajectories 1 10
"""

from __future__ import annotations

import argparse
import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from sb3_batchirl.data.bundled import load_demonstrations
from sb3_batchirl.offline_dqn.offline_dqn import OfflineDDQN
from sb3_batchirl.offline_dqn.policies import DEFAULT_BCQ_THRESHOLD


def mask_width(env_id: str, n_trajectories: int, threshold: float, seed: int) -> dict[str, Any]:
    """Fit OfflineDDQN's behaviour network as BatchIRL would and measure its mask on the validation states."""
    buffer = load_demonstrations(env_id).subsample(n_trajectories, seed=seed)
    train, val = buffer.split((0.7, 0.3), seed=seed)
    model = OfflineDDQN("MlpPolicy", train, bcq_threshold=threshold, seed=seed, device="cpu")
    model.learn(1)  # the first training fits the behaviour network (behaviour_steps minibatches), then one Q step
    allowed = model.allowed_actions(val.flat()["observations"])
    kept = allowed.sum(axis=1)
    return {
        "env": env_id,
        "n_trajectories": n_trajectories,
        "threshold": threshold,
        "seed": seed,
        "states": len(kept),
        "one_action": float(np.mean(kept == 1)),
        "mean_kept": float(kept.mean()),
        "n_actions": int(allowed.shape[1]),
    }


def main(argv: Sequence[str] | None = None) -> list[dict[str, Any]]:
    """Entry point: prints one line per (env, size, threshold), the mean over seeds, and writes the rows as JSON."""
    parser = argparse.ArgumentParser(
        prog="python -m benchmarks.bcq_support",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--envs", nargs="+", default=["CartPole-v1", "MountainCar-v0", "Acrobot-v1"])
    parser.add_argument("--n-trajectories", type=int, nargs="+", default=[1, 10])
    parser.add_argument("--thresholds", type=float, nargs="+", default=[0.3, DEFAULT_BCQ_THRESHOLD])
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--out", default="benchmarks/results/bcq_support.json")
    args = parser.parse_args(argv)
    rows = [
        mask_width(env, n, thr, seed)
        for env in args.envs
        for n in args.n_trajectories
        for thr in args.thresholds
        for seed in args.seeds
    ]
    print(f"{'env':<16}{'trajectories':>13}{'threshold':>10}{'one action kept':>17}{'actions kept':>14}")
    for env in args.envs:
        for n in args.n_trajectories:
            for thr in args.thresholds:
                group = [r for r in rows if (r["env"], r["n_trajectories"], r["threshold"]) == (env, n, thr)]
                one, kept = np.mean([r["one_action"] for r in group]), np.mean([r["mean_kept"] for r in group])
                print(f"{env:<16}{n:>13}{thr:>10.2f}{one:>17.1%}{kept:>9.2f} of {group[0]['n_actions']}")
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({"argv": list(argv) if argv is not None else None, "rows": rows}, indent=1) + "\n")
    print(f"wrote {out}")
    return rows


if __name__ == "__main__":
    main()
