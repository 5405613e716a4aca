"""Is a failed transfer run the reward's fault or the agent's? Reward models crossed with agent seeds.

``benchmarks.transfer`` ties the agent's seed to the seed of the BatchIRL model whose reward it trains on, so one
failing row cannot say which of the two failed. Here every reward model of ``--model-seeds`` (BatchIRL at the
defaults on ``--n-demos`` demonstrations; the transfer benchmark's cached model is used when there) trains a fresh
zoo agent for every seed of ``--agent-seeds`` in the fixed-horizon version of the task (of its changed-dynamics
variant with ``--variant``), in the transfer benchmark's own way (``state_action`` mode,
``zoo_configs/transfer_agents.yml``), and each agent is scored by the true return of the task (or variant) with
early ends. Then every agent's first scoring episode, replayed in the fixed-horizon env for its full length, is
summed under every model's reward: if each reward pays the agents that succeed more than those that fail, the
reward orders them and a failure is the agent's optimisation, not a reward that prefers failing.

``--set`` gives BatchIRL overrides (as ``benchmarks.transfer``'s); the file records them. One JSON file per call
(``--out``). Run:

    python -m benchmarks.transfer_seeds --env CartPole-v1 --agent ppo --model-seeds 0 2 --agent-seeds 2 3 4 5
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch as th

from benchmarks.grid import EVAL_SEED_OFFSET
from benchmarks.quality import normalised
from benchmarks.transfer import FULL, VARIANT_OF, irl_path, train_irl
from benchmarks.transfer_agents import agent_config, score, train_agent
from benchmarks.transfer_rewards import make_reward, source_config
from sb3_batchirl.cli.zoo import parse_overrides
from sb3_batchirl.data.bundled import BUNDLED_ENVS, load_demonstrations
from sb3_batchirl.envs.fixed_horizon import FIXED_HORIZON_OF

CACHE = Path("benchmarks/results/transfer_fixed_horizon")
OUT = Path("benchmarks/results/transfer_seeds")


def replay(policy: Any, target: str, seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(obs, actions, next_obs)`` of one greedy episode in the fixed-horizon ``target``, reset with ``seed``."""
    env = gym.make(target)
    obs, _ = env.reset(seed=seed)
    rows: list[tuple[np.ndarray, int, np.ndarray]] = []
    done = False
    while not done:
        action, _ = policy.predict(obs, deterministic=True)
        nxt, _, terminated, truncated, _ = env.step(int(action))
        rows.append((obs, int(action), nxt))
        obs, done = nxt, terminated or truncated
    return np.array([r[0] for r in rows]), np.array([r[1] for r in rows]), np.array([r[2] for r in rows])


def main(argv: list[str] | None = None) -> dict[str, Any]:
    """Entry point: train the agents, score them, and cross their episodes with every reward."""
    from sb3_batchirl.irl.batch_irl import BatchIRL

    parser = argparse.ArgumentParser(prog="python -m benchmarks.transfer_seeds", description=__doc__)
    parser.add_argument("--env", default="CartPole-v1", choices=BUNDLED_ENVS)
    parser.add_argument(
        "--variant", action="store_true", help="train and score in the env's changed-dynamics variant instead"
    )
    parser.add_argument("--agent", default="ppo", choices=("ppo", "dqn"))
    parser.add_argument("--n-demos", type=int, default=100)
    parser.add_argument("--model-seeds", type=int, nargs="+", default=[0, 2])
    parser.add_argument("--agent-seeds", type=int, nargs="+", default=[2, 3, 4, 5])
    parser.add_argument("--cache", default=str(CACHE), help="the transfer benchmark's --out (its models/ cache)")
    parser.add_argument("--set", nargs="*", default=[], metavar="KEY:VALUE", help="BatchIRL overrides")
    parser.add_argument("--out", default=None, help=f"JSON file (default {OUT}/<env>_<agent>.json)")
    args = parser.parse_args(argv)
    th.set_num_threads(1)
    overrides = parse_overrides(args.set)
    task = VARIANT_OF[args.env] if args.variant else args.env
    target, irl = FIXED_HORIZON_OF[task], source_config("learned", overrides)
    full = load_demonstrations(args.env)
    expert, random = float(full.expert_return), float(full.random_return)  # type: ignore[arg-type]
    rewards, runs = {}, []
    for m in args.model_seeds:
        path = irl_path(args.cache, args.env, args.n_demos, m, irl)
        print(f"model seed {m}: {train_irl((args.env, args.n_demos, m, irl, str(path)))}", flush=True)
        demos = full.subsample(args.n_demos, seed=m)
        rewards[m] = make_reward(BatchIRL.load(path, device="cpu").learned_reward, "state_action", demos)[0]
    for m in args.model_seeds:
        for s in args.agent_seeds:
            began = time.perf_counter()
            policy, norm = train_agent(agent_config(args.agent, target), target, s, rewards[m])
            mean, _ = score(policy, task, FULL["episodes"], EVAL_SEED_OFFSET + s, norm)
            episode = replay(policy, target, EVAL_SEED_OFFSET + s)
            sums = {str(k): float(np.sum(r(*episode))) for k, r in rewards.items()}
            runs.append(
                {
                    "model_seed": m,
                    "agent_seed": s,
                    "return": mean,
                    "score": normalised(mean, expert, random),
                    "episode_reward_sums": sums,
                    "seconds": time.perf_counter() - began,
                }
            )
            print(f"model {m} agent {s}: score {runs[-1]['score']:.3f}, reward sums {sums}", flush=True)
    result = {
        "env": args.env,
        "task": task,
        "target": target,
        "agent": args.agent,
        "n_demos": args.n_demos,
        "overrides": overrides,
        "reward_tail": irl["reward_tail"],
        "runs": runs,
    }
    out = Path(args.out) if args.out else OUT / f"{task.removeprefix('sb3_batchirl/')}_{args.agent}.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=1) + "\n")
    return result


if __name__ == "__main__":
    main()
