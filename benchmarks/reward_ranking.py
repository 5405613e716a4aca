"""Does the learned reward rank the expert first? Its mean per step over simulator roll-outs of the expert, the
expert with 30 % random actions and a uniform random policy.

For each task, |D_e| and seed, BatchIRL is trained on the bundled demonstrations (or read from the transfer
benchmark's cache: point ``--out`` at its folder to reuse its models), and ``model.learned_reward``, the reward users
get, is averaged over every step of ``--episodes`` roll-outs of each policy in the original task. The ranking holds
when expert > expert 30 % random > uniform random. The mean per step of any positive affine transform of the reward
ranks alike, so standardising or the sign rule does not change the verdict. ``--rewards paper_loop`` ranks the
paper's loop (``contrast=None``), ``lstd_mu`` its LSTD-mu version. Writes ``OUT/ranking.csv`` rows (resumable) and
``OUT/ranking.md``.

    python -m benchmarks.reward_ranking --envs CartPole-v1 MountainCar-v0 Acrobot-v1 --n-demos 10 100 \\
        --seeds 0 1 2 3 4 --out benchmarks/results/reward_ranking
"""

from __future__ import annotations

import argparse
import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

from benchmarks import grid
from benchmarks import transfer_plots as results
from benchmarks.grid import EVAL_SEED_OFFSET, QUICK_OVERRIDES, config_hash
from benchmarks.transfer import irl_path, train_irl
from benchmarks.transfer_rewards import BATCHIRL_SOURCES, source_config
from sb3_batchirl.cli.zoo import deep_merge, parse_overrides
from sb3_batchirl.data.collect import collect_demonstrations

POLICIES = ("expert", "expert_30pct_random", "random")
FIELDS = ("env", "n_demos", "seed", "source", "config_hash", *(f"reward_{p}" for p in POLICIES), "ranked", "steps")


class EpsilonPolicy:
    """The expert's greedy action, replaced by a uniform random one with probability ``epsilon`` (seeded).

    :param expert: anything with SB3's ``predict`` (None: always random)
    :param n_actions: number of actions
    :param epsilon: probability of a random action
    :param seed: seeds the coin and the random actions
    """

    def __init__(self, expert: Any, n_actions: int, epsilon: float, seed: int) -> None:
        if not 0.0 <= epsilon <= 1.0 or (expert is None and epsilon < 1.0):
            raise ValueError(f"epsilon must lie in [0, 1] (1 without an expert), got {epsilon}")
        self.expert, self.n_actions, self.epsilon = expert, n_actions, epsilon
        self._rng = np.random.default_rng(seed)

    def __call__(self, obs: Any) -> int:
        if self._rng.random() < self.epsilon:
            return int(self._rng.integers(self.n_actions))
        action, _ = self.expert.predict(obs, deterministic=True)
        return int(np.asarray(action).reshape(-1)[0])


def rollout_means(reward: Any, env_id: str, episodes: int, seed: int) -> dict[str, float]:
    """Mean ``reward(s, a)`` per step over ``episodes`` roll-outs of each of :data:`POLICIES` in ``env_id``."""
    from sb3_batchirl.data.experts import load_expert

    expert, env = load_expert(env_id), gym.make(env_id)
    n = int(env.action_space.n)  # type: ignore[attr-defined]
    makers = {"expert": 0.0, "expert_30pct_random": 0.3, "random": 1.0}
    out: dict[str, float] = {}
    for k, (name, eps) in enumerate(makers.items()):
        policy = EpsilonPolicy(expert if eps < 1.0 else None, n, eps, seed + k)
        flat = collect_demonstrations(policy, env, episodes, seed=seed + k).flat()
        out[f"reward_{name}"] = float(np.mean(reward(flat["observations"], flat["actions"])))
        out[f"steps_{name}"] = len(flat["actions"])
    return out


def ranked(row: dict[str, Any]) -> bool:
    """expert > expert 30 % random > random, in mean reward per step."""
    values = [float(row[f"reward_{p}"]) for p in POLICIES]
    return values[0] > values[1] > values[2]


def run(spec: tuple[str, int, int, str, dict[str, Any], str, int]) -> dict[str, Any]:
    """Train (or read) one model and rank the policies under its reward."""
    from sb3_batchirl.irl.batch_irl import BatchIRL

    env_id, n_demos, seed, source, config, out, episodes = spec
    path = irl_path(out, env_id, n_demos, seed, config)
    message = train_irl((env_id, n_demos, seed, config, str(path)))
    row: dict[str, Any] = {"env": env_id, "n_demos": n_demos, "seed": seed, "source": source}
    row["config_hash"] = config_hash(config)
    if message.startswith("FAILED"):
        return {**row, "ranked": "error", "steps": message}
    means = rollout_means(BatchIRL.load(path, device="cpu").learned_reward, env_id, episodes, EVAL_SEED_OFFSET + seed)
    row.update({k: v for k, v in means.items() if k.startswith("reward_")})
    row["steps"] = json.dumps({k: v for k, v in means.items() if k.startswith("steps_")})
    row["ranked"] = ranked(row)
    return row


def markdown_table(rows: Sequence[dict[str, Any]]) -> str:
    """Per (source, task, |D_e|): the mean reward per step of each policy (mean over seeds) and how often it ranks."""
    lines = [
        "Mean learned_reward per step over simulator roll-outs (mean over seeds); ranked: expert > expert 30% "
        "random > uniform random, in how many models.",
        "",
        "| reward | env | demos | models | expert | expert 30% random | random | ranked |",
        "|---|---|---:|---:|---:|---:|---:|---:|",
    ]
    ok = [r for r in rows if str(r["ranked"]) in ("True", "False")]
    for source, env_id, n in sorted({(r["source"], r["env"], int(r["n_demos"])) for r in ok}):
        group = [r for r in ok if (r["source"], r["env"], int(r["n_demos"])) == (source, env_id, n)]
        means = [np.mean([float(r[f"reward_{p}"]) for r in group]) for p in POLICIES]
        hits = sum(str(r["ranked"]) == "True" for r in group)
        lines.append(
            f"| {source} | {env_id} | {n} | {len(group)} | {means[0]:.3f} | {means[1]:.3f} | {means[2]:.3f} "
            f"| {hits}/{len(group)} |"
        )
    total = sum(str(r["ranked"]) == "True" for r in ok)
    lines += ["", f"Ranked in {total} of {len(ok)} models."]
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> None:
    """Rank every (task, |D_e|, seed, source) not yet in ``OUT/ranking.csv`` and write the table."""
    parser = argparse.ArgumentParser(prog="python -m benchmarks.reward_ranking", description=__doc__)
    parser.add_argument("--envs", nargs="+", default=["CartPole-v1", "MountainCar-v0", "Acrobot-v1"])
    parser.add_argument("--n-demos", type=int, nargs="+", default=[10, 100])
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2, 3, 4])
    parser.add_argument("--rewards", nargs="+", choices=BATCHIRL_SOURCES, default=["learned"])
    parser.add_argument("--episodes", type=int, default=10, help="roll-outs per policy")
    parser.add_argument("--set", nargs="*", default=[], metavar="KEY:VALUE", help="BatchIRL overrides")
    parser.add_argument("--quick", action="store_true", help="smoke run: tiny BatchIRL budgets")
    parser.add_argument("--workers", type=int, default=1)
    parser.add_argument("--out", default="benchmarks/results/reward_ranking")
    args = parser.parse_args(argv)
    quick = {k: v for k, v in QUICK_OVERRIDES.items() if k != "scirl"} if args.quick else {}
    overrides = deep_merge(quick, parse_overrides(args.set))
    out, csv_path = Path(args.out), Path(args.out) / "ranking.csv"
    done = {
        (r["env"], int(r["n_demos"]), int(r["seed"]), r["source"], r["config_hash"])
        for r in results.read_rows(csv_path)
    }
    specs = []
    for source in args.rewards:
        config = source_config(source, overrides)
        for env_id in args.envs:
            for n in args.n_demos:
                for seed in args.seeds:
                    if (env_id, n, seed, source, config_hash(config)) not in done:
                        specs.append((env_id, n, seed, source, config, str(out), args.episodes))
    print(f"{len(specs)} models to rank", flush=True)

    def on_row(spec: Any, row: dict[str, Any]) -> None:
        grid.append_row(csv_path, row, FIELDS)
        print(json.dumps(row), flush=True)

    results.execute(run, specs, args.workers, on_row)
    table = markdown_table(results.read_rows(csv_path))
    (out / "ranking.md").write_text(table)
    print(table)


if __name__ == "__main__":
    main()
