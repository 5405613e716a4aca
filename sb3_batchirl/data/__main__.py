"""``python -m sb3_batchirl.data``: regenerate bundled demonstrations or print their statistics."""

from __future__ import annotations

import argparse

import numpy as np

from sb3_batchirl.data.bundled import BUNDLED_ENVS, bundled_path, generate_demonstrations, load_demonstrations


def _stats(envs: list[str]) -> None:
    print(f"{'env':<16} {'trajs':>5} {'steps':>7} {'mean len':>8} {'expert':>8} {'random':>8} {'terminal':>8}")
    for env_id in envs:
        buf = load_demonstrations(env_id)
        rets = buf.trajectory_returns()
        print(
            f"{env_id:<16} {buf.n_trajectories:>5} {buf.n_transitions:>7} {np.mean(buf.trajectory_lengths()):>8.1f} "
            f"{np.mean(rets):>8.1f} {buf.random_return:>8.1f} {buf.traj_terminated.mean():>8.2f}"
        )


def main(argv: list[str] | None = None) -> None:
    """Entry point."""
    formatter = argparse.ArgumentDefaultsHelpFormatter  # --help shows every default
    parser = argparse.ArgumentParser(prog="python -m sb3_batchirl data", description=__doc__, formatter_class=formatter)
    sub = parser.add_subparsers(dest="command", required=True)
    gen = sub.add_parser(
        "generate", help="roll out the bundled expert and write demonstrations", formatter_class=formatter
    )
    gen.add_argument("--env", required=True, choices=BUNDLED_ENVS, help="env id")
    gen.add_argument("--n-trajectories", type=int, default=100, help="episodes to record")
    gen.add_argument("--seed", type=int, default=0, help="seed of the first reset")
    gen.add_argument("--out", default=None, help="output .npz (None: the bundled file inside the package)")
    stats = sub.add_parser("stats", help="print the bundled demonstrations' statistics", formatter_class=formatter)
    stats.add_argument("--envs", nargs="+", default=list(BUNDLED_ENVS), help="env ids")
    args = parser.parse_args(argv)
    if args.command == "generate":
        buf = generate_demonstrations(args.env, args.n_trajectories, args.seed)
        out = args.out or bundled_path(args.env)
        buf.save(out)
        print(f"wrote {buf} to {out}: expert {buf.expert_return:.1f}, random {buf.random_return:.1f}")
    else:
        _stats(args.envs)


if __name__ == "__main__":
    main()
