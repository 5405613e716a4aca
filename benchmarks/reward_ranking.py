"""Does the learned reward rank the expert first? Mean ``learned_reward`` per step of simulator roll-outs.

For each env, number of bundled demonstrations, seed and configuration: train BatchIRL, then roll out on the
simulator the bundled expert, the expert with 30% uniform random actions and a uniform random policy, and report
the mean ``model.learned_reward`` per step of each (all steps of all episodes pooled) and whether
expert > expert-30% > random. The simulator is used only to evaluate. Rows are appended to
``benchmarks/results/reward_ranking/runs.csv`` as each model finishes; a rerun skips rows already there (resumable).

Compute is scarce, so one ``contrast=None`` run (config ``paper``) gives two rows: its own, and the default
configuration's (``weight_method="discriminator"``, the default contrast), whose reward depends only on the data
split, TRIL's ``pi_0`` and ``phi`` and the seed, all identical in the two runs (the contrast roll-outs use private
generators). ``--cost`` trains a real default run beside a ``paper`` run and checks that the derived reward equals
the default run's (``derived_max_abs_diff`` in ``cost.json``). ``max_margin_contrast`` is always a run of its own.

    python -m benchmarks.reward_ranking --configs default paper --seeds 0 1 2
    python -m benchmarks.reward_ranking --cost   # wall time of a default CartPole 10-demo run vs contrast=None
"""

from __future__ import annotations

import argparse
import csv
import json
import time
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch as th

from sb3_batchirl import BatchIRL, LearnedReward
from sb3_batchirl.data.bundled import load_demonstrations
from sb3_batchirl.data.experts import load_expert
from sb3_batchirl.irl import contrast as ctr
from sb3_batchirl.irl.discriminator import fit_discriminator
from sb3_batchirl.irl.reward_transform import fit_reward_transform, transformed_reward
from sb3_batchirl.rewards import transition_rewards

RESULTS = Path(__file__).resolve().parent / "results" / "reward_ranking"
ENVS = ("CartPole-v1", "MountainCar-v0", "Acrobot-v1")
#: Named BatchIRL configurations: the new defaults, the paper's loop, and the QP with contrast constraints.
CONFIGS: dict[str, dict[str, Any]] = {
    "default": {},
    "paper": {"contrast": None, "weight_method": "max_margin"},
    "max_margin_contrast": {"weight_method": "max_margin"},
}
POLICIES = ("expert", "expert_eps0.3", "random")
#: Simulator episodes per policy. On Acrobot the per-step gap between the expert and the expert with 30% random
#: actions is a few thousandths, and a rare episode that runs to the time limit (one in 1000 of the expert's on
#: seeds 1, 2 and 4) moves a policy's pooled mean by as much: with 10 episodes the gap's sign changed with the draw.
EPISODES = 1000
FIELDS = [
    "env",
    "n_trajectories",
    "seed",
    "config",
    "weight_method",
    "reward_expert",
    "reward_expert_eps0.3",
    "reward_random",
    "gap_expert_eps",
    "gap_expert_eps_se",
    "gap_eps_random",
    "gap_eps_random_se",
    "episodes",
    "ranked",
    "expert_gt_random",
    "best_iteration",
    "iterations",
    "train_seconds",
    "source",
    "finished_at",
]


def simulator_episodes(
    env_id: str, policy: str, episodes: int, seed: int, play_in: str | None = None
) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """Observations, actions and next observations of each of ``episodes`` simulator episodes of ``policy``
    (``env_id``'s bundled expert with a share of uniform random actions: 0, 0.3 or 1), played in ``play_in``
    (default ``env_id``; e.g. its fixed-horizon version, whose episodes match ``env_id``'s until those would end).

    Episode ``i`` starts from reset seed ``1000 seed + i`` and draws its random actions from its own generator
    (``[seed, i]``), whatever the policy: the policies' episodes pair up by their first state, and an episode does
    not depend on how many are played. The episodes step in lockstep, so the expert acts on a batch.
    """
    eps = {"expert": 0.0, "expert_eps0.3": 0.3, "random": 1.0}[policy]
    expert = load_expert(env_id)
    envs = [gym.make(play_in or env_id) for _ in range(episodes)]
    rngs = [np.random.default_rng([seed, i]) for i in range(episodes)]
    obs = [env.reset(seed=seed * 1000 + i)[0] for i, env in enumerate(envs)]
    rows: list[tuple[list[Any], list[int], list[Any]]] = [([], [], []) for _ in range(episodes)]
    active = list(range(episodes))
    while active:
        greedy = expert.predict(np.stack([obs[i] for i in active]), deterministic=True)[0]
        playing = []
        for i, best in zip(active, greedy, strict=True):
            env, rng = envs[i], rngs[i]
            random_action = rng.random() < eps
            action = int(rng.integers(env.action_space.n)) if random_action else int(best)  # type: ignore[attr-defined]
            landed, _, terminated, truncated, _ = env.step(action)
            for column, value in zip(rows[i], (obs[i], action, landed), strict=True):
                column.append(value)
            obs[i] = landed
            if not (terminated or truncated):
                playing.append(i)
        active = playing
    for env in envs:
        env.close()
    return [(np.array(o), np.array(a), np.array(n)) for o, a, n in rows]


def simulator_steps(
    env_id: str, policy: str, episodes: int, seed: int, play_in: str | None = None
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """:func:`simulator_episodes` with every episode's steps concatenated, in order."""
    parts = simulator_episodes(env_id, policy, episodes, seed, play_in)
    return tuple(np.concatenate([part[i] for part in parts]) for i in range(3))  # type: ignore[return-value]


def per_step_gaps(
    reward: Any, episodes: dict[str, list[tuple[np.ndarray, np.ndarray, np.ndarray]]], n_boot: int = 1000
) -> dict[str, float]:
    """Each policy's mean reward per step (all steps of all its episodes pooled), the two gaps of the ranking
    (expert - 30%-random, 30%-random - random) and their standard errors over a paired bootstrap of the episodes
    (episode ``i`` of every policy drawn together: they share their first state), seeded, so exact."""
    sums = {p: np.array([transition_rewards(reward, *e).sum() for e in eps]) for p, eps in episodes.items()}
    lengths = {p: np.array([len(e[1]) for e in eps], dtype=np.float64) for p, eps in episodes.items()}
    n = len(next(iter(sums.values())))
    draws = np.random.default_rng(0).integers(n, size=(n_boot, n))

    def means(idx: np.ndarray | slice) -> dict[str, np.ndarray]:
        return {p: sums[p][idx].sum(axis=-1) / lengths[p][idx].sum(axis=-1) for p in POLICIES}

    point, boot = means(slice(None)), means(draws)
    out = {f"reward_{p}": float(point[p]) for p in POLICIES}
    for name, hi, lo in (("expert_eps", "expert", "expert_eps0.3"), ("eps_random", "expert_eps0.3", "random")):
        out[f"gap_{name}"] = float(point[hi] - point[lo])
        out[f"gap_{name}_se"] = float(np.std(boot[hi] - boot[lo]))
    return out


def default_reward_of(model: BatchIRL) -> LearnedReward:
    """The reward a default BatchIRL with this model's seed and data would learn: the discriminator on the
    default contrast, from this model's split, ``pi_0`` and ``phi`` (exactly what ``BatchIRL`` computes)."""
    train, val = model.run_state.train, model.run_state.val
    assert model.tril is not None and model.feature_map is not None and train is not None and val is not None
    settings = ctr.ContrastSettings()
    w, _, basis = fit_discriminator(
        ctr.DEFAULT_CONTRAST,
        train,
        val,
        model.tril.policy,
        model.feature_map,
        settings,
        model.seed,
        model.gamma,
    )
    # BatchIRL's rule (reward_scores_next_state): a basis of the discriminator's own scores next states
    raw = LearnedReward(basis, w, model.observation_space, next_state=basis is not model.feature_map)
    transform = fit_reward_transform(raw, train, model.reward_cap_quantile, model.reward_sign, model.reward_tail)
    return transformed_reward(raw, transform)


def _row(
    env_id: str, n: int, seed: int, config: str, model: BatchIRL, reward: Any, episodes: dict[str, Any], seconds: float
) -> dict[str, Any]:
    stats = per_step_gaps(reward, episodes)
    rewards = {p: stats[f"reward_{p}"] for p in POLICIES}
    derived = config == "default" and model.contrast is None  # a paper run's model: the default reward derived
    return {
        "env": env_id,
        "n_trajectories": n,
        "seed": seed,
        "config": config,
        "weight_method": "discriminator" if derived else model.weight_method,
        **stats,
        "episodes": len(episodes["expert"]),
        "ranked": rewards["expert"] > rewards["expert_eps0.3"] > rewards["random"],
        "expert_gt_random": rewards["expert"] > rewards["random"],
        "best_iteration": "" if derived else model.best_iteration,
        "iterations": "" if derived else len(model.history) - 1,
        "train_seconds": "" if derived else seconds,
        "source": "derived from the paper run" if derived else "run",
        "finished_at": time.strftime("%Y-%m-%dT%H:%M:%S"),
    }


def run_one(env_id: str, n_trajectories: int, seed: int, config: str, episodes: int) -> list[dict[str, Any]]:
    """Train one model and score the three policies under its learned reward (a ``paper`` run: two rows)."""
    th.set_num_threads(1)
    demos = load_demonstrations(env_id, n_trajectories=n_trajectories, seed=seed)
    began = time.perf_counter()
    model = BatchIRL("MlpPolicy", demos, seed=seed, device="cpu", **CONFIGS[config]).learn()
    seconds = time.perf_counter() - began
    played = {p: simulator_episodes(env_id, p, episodes, seed) for p in POLICIES}
    rows = [_row(env_id, n_trajectories, seed, config, model, model.learned_reward, played, seconds)]
    if config == "paper":
        rows.append(_row(env_id, n_trajectories, seed, "default", model, default_reward_of(model), played, seconds))
    return rows


def _append(path: Path, rows: list[dict[str, Any]]) -> None:
    new = not path.is_file()
    with path.open("a", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=FIELDS)
        if new:
            writer.writeheader()
        writer.writerows(rows)


def _key(row: dict[str, Any]) -> tuple[str, int, int, str]:
    return row["env"], int(row["n_trajectories"]), int(row["seed"]), row["config"]


def _done(path: Path) -> set[tuple[str, int, int, str]]:
    if not path.is_file():
        return set()
    with path.open() as handle:
        return {_key(r) for r in csv.DictReader(handle)}


def summarise(path: Path) -> dict[str, Any]:
    """Per configuration: how many models rank expert > expert-30% > random, and expert > random."""
    with path.open() as handle:
        rows = list(csv.DictReader(handle))
    summary: dict[str, Any] = {}
    for config in sorted({r["config"] for r in rows}):
        mine = [r for r in rows if r["config"] == config]
        summary[config] = {
            "models": len(mine),
            "ranked": sum(r["ranked"] == "True" for r in mine),
            "expert_gt_random": sum(r["expert_gt_random"] == "True" for r in mine),
        }
    return summary


def cost(seed: int = 0, episodes: int = EPISODES) -> tuple[dict[str, Any], list[dict[str, Any]]]:
    """Wall time of a default CartPole 10-demonstration run against ``contrast=None``, in one process, and the
    ranking rows of both models (the default one a real run)."""
    th.set_num_threads(1)
    demos = load_demonstrations("CartPole-v1", n_trajectories=10, seed=seed)
    times: dict[str, list[float]] = {}
    models = {}
    for config in ("paper", "default"):
        began = time.perf_counter()
        models[config] = BatchIRL("MlpPolicy", demos, seed=seed, device="cpu", **CONFIGS[config]).learn()
        times.setdefault(config, []).append(time.perf_counter() - began)
    ratio = float(np.mean(times["default"]) / np.mean(times["paper"]))
    flat = demos.flat()
    obs, landed = flat["observations"], flat["next_observations"]
    actions = np.random.default_rng(0).integers(demos.n_actions, size=len(obs))
    derived = transition_rewards(default_reward_of(models["paper"]), obs, actions, landed)
    diff = np.abs(derived - transition_rewards(models["default"].learned_reward, obs, actions, landed))
    played = {p: simulator_episodes("CartPole-v1", p, episodes, seed) for p in POLICIES}
    rows = [_row("CartPole-v1", 10, seed, c, m, m.learned_reward, played, times[c][0]) for c, m in models.items()]
    return {
        "seconds": times,
        "ratio_default_over_paper": ratio,
        "bar": 1.5,
        "derived_max_abs_diff": float(diff.max()),
        "iterations": {k: len(m.history) - 1 for k, m in models.items()},
    }, rows


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--envs", nargs="+", default=list(ENVS))
    parser.add_argument("--n-trajectories", nargs="+", type=int, default=[10, 100])
    parser.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2, 3, 4])
    parser.add_argument("--configs", nargs="+", default=["paper"], choices=list(CONFIGS))
    parser.add_argument("--episodes", type=int, default=EPISODES, help="simulator episodes per policy")
    parser.add_argument("--out", type=Path, default=RESULTS)
    parser.add_argument("--cost", action="store_true", help="measure the wall-time ratio only")
    args = parser.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    path = args.out / "runs.csv"
    if args.cost:
        result, rows = cost(episodes=args.episodes)
        (args.out / "cost.json").write_text(json.dumps(result, indent=2) + "\n")
        done = _done(path)  # a model already there keeps its one row
        _append(path, [r for r in rows if _key(r) not in done])
        print(json.dumps(result))
        return
    done = _done(path)
    for seed in args.seeds:  # seed-major: every cell gets its first seeds before any gets its last
        for env_id in args.envs:
            for n in args.n_trajectories:
                for config in args.configs:
                    if (env_id, n, seed, config) in done:
                        continue
                    rows = run_one(env_id, n, seed, config, args.episodes)
                    _append(path, rows)
                    print(json.dumps(rows), flush=True)
    summary = summarise(path)
    (args.out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    print(json.dumps(summary))


if __name__ == "__main__":
    main()
