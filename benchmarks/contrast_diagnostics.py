"""Where the default reward's evidence comes from: the discriminator on the model's roll-outs and on the simulator.

BatchIRL's default reward is a logistic discriminator, the demonstrations against contrast policies rolled out in a
dynamics ensemble fitted on them. Its reward depends on the data split, TRIL's ``pi_0`` and ``phi``, the settings
and the seed, not on any IRL iteration (``benchmarks.reward_ranking`` uses the same fact), so each run here trains
BatchIRL at the ``--set`` settings for zero IRL iterations (TRIL, the ensemble, the roll-outs, the discriminator)
and reports, for ``model.learned_reward``'s transform of that reward:

- **model side**: the reward per step of the training demonstrations and of each contrast policy's roll-outs (the
  steps a roll-out pays for: after its first step for a reward that scores next states), the AUC with which the
  reward tells the demonstrations' steps from each policy's, and whether it orders the expert above ``pi0:0.25``
  above ``pi0:0.5`` above random there;
- **simulator side** (gym envs): the reward per step of simulator episodes of the bundled expert, the expert with
  30% random actions and random (``benchmarks.reward_ranking``'s roll-outs, so the same data and seed give its
  ``default`` rows), and whether it orders them so;
- **fixed horizon** (gym envs): the same, with the same episode seeds, in the task's fixed-horizon version
  (:mod:`sb3_batchirl.envs.fixed_horizon`), where every episode lasts the time limit: a policy's mean is then its
  return over the horizon divided by the horizon, which adding a constant to the reward shifts alike for every
  policy. In the original task a policy's episode ends where the task does, and the per-step mean does not see how
  soon that is (the true reward, a constant per step, ties all three there);
- **terminations**: the share of roll-outs the model ends by termination before the horizon, against the share of
  the same starts from which the expert's own trajectory ends within as many steps; and the share of held-out
  demonstration transitions that the model calls terminal, against their true share.

``ICU-Sepsis-vaso`` and ``ICU-Sepsis-joint`` draw the clinician cohort of ``benchmarks.sepsis_reward`` (5 or 25
actions); they have no simulator side (``benchmarks.sepsis_reward`` ranks the clinicians exactly). Rows go to
``OUT/runs.jsonl`` as each run finishes (a rerun skips the runs there: the same task, data size, seed, overrides and
reward tail, whether an override or the default chose it), the report to ``OUT/summary.json`` and
``OUT/table.md``.

    python -m benchmarks.contrast_diagnostics --envs CartPole-v1 MountainCar-v0 Acrobot-v1 --n-demos 10 100 --seeds 0 1
    python -m benchmarks.contrast_diagnostics --envs ICU-Sepsis-vaso --seeds 0
    python -m benchmarks.contrast_diagnostics --report-only
"""

from __future__ import annotations

import argparse
import itertools
import json
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch as th

from benchmarks.methods import versions
from benchmarks.reward_ranking import EPISODES, POLICIES, simulator_steps
from benchmarks.transfer_rewards import default_reward_tail
from sb3_batchirl import BatchIRL, LearnedReward
from sb3_batchirl.cli.zoo import parse_overrides
from sb3_batchirl.data.buffer import DemonstrationBuffer
from sb3_batchirl.dynamics.ensemble import fit_dynamics
from sb3_batchirl.envs.fixed_horizon import FIXED_HORIZON_OF
from sb3_batchirl.irl import contrast as ctr
from sb3_batchirl.irl.discriminator import fit_discriminator
from sb3_batchirl.irl.reward_transform import fit_reward_transform, goal_states, transformed_reward
from sb3_batchirl.rewards import transition_rewards

RESULTS = Path(__file__).resolve().parent / "results" / "contrast_diagnostics"
SEPSIS = {"ICU-Sepsis-vaso": "vaso", "ICU-Sepsis-joint": "joint"}
#: The default contrast from most to least expert-like: a reward that knows the expert orders them so.
MODEL_ORDER = ("pi0:0.25", "pi0:0.5", "random")
#: The simulator sides: the original task, and its fixed-horizon version.
SIDES = ("sim", "fh")


def demonstrations(env_id: str, n_demos: int, seed: int) -> DemonstrationBuffer:
    """The bundled demonstrations of ``benchmarks.reward_ranking``, or an ICU-Sepsis clinician cohort."""
    if env_id in SEPSIS:
        from benchmarks.sepsis_reward import cohort

        return cohort(n_demos, seed, True, SEPSIS[env_id])
    from sb3_batchirl.data.bundled import load_demonstrations

    return load_demonstrations(env_id, n_trajectories=n_demos, seed=seed)


def auc(positive: np.ndarray, negative: np.ndarray) -> float:
    """P(a positive value > a negative one), ties counting one half (the Mann-Whitney statistic)."""
    neg = np.sort(np.asarray(negative, dtype=np.float64))
    pos = np.asarray(positive, dtype=np.float64)
    below = np.searchsorted(neg, pos, side="left")
    ties = np.searchsorted(neg, pos, side="right") - below
    return float(np.mean(below + 0.5 * ties) / len(neg))


def rollout_step_rewards(reward: LearnedReward, roll: ctr.ContrastRollouts) -> np.ndarray:
    """What each step of a policy's roll-outs pays: a next-state reward scores the states the policy's actions led
    to (after the first step), any other the roll-outs' own ``(s, a)``."""
    if reward.next_state:
        landed = roll.observations[roll.steps >= 1]
        return transition_rewards(reward, landed, np.zeros(len(landed), dtype=np.int64), landed)
    return transition_rewards(reward, roll.observations, roll.actions, roll.observations)


def terminations(
    rollouts: list[ctr.ContrastRollouts],
    train: DemonstrationBuffer,
    val: DemonstrationBuffer,
    settings: ctr.ContrastSettings,
    seed: int,
) -> dict[str, Any]:
    """Termination shares of the roll-outs and of the expert from the same starts; the model's on held-out rows."""
    h = settings.horizon
    lengths = train.trajectory_lengths()
    ends = np.repeat(train.traj_ends, lengths)
    ended = np.repeat(train.traj_terminated, lengths)
    out: dict[str, Any] = {}
    for roll in rollouts:
        starts = roll.starts[roll.steps == 0]
        alive = int(np.sum(roll.steps == h - 1))  # roll-outs that reached the horizon
        # A roll-out ends early by termination or by the ensemble's disagreement (its `stopped` share)
        out[roll.name] = (len(starts) - alive) / len(starts) - roll.stopped
        # The expert's own trajectory from the same start, over the same h - 1 model steps
        out.setdefault("expert", float(np.mean(ended[starts] & (ends[starts] - 1 <= starts + h - 2))))
    model = fit_dynamics(
        ctr.capped(train, settings, seed), settings.n_members, seed, n_features=settings.dynamics_features
    )
    held = ctr.capped(val, settings, seed).flat()
    _, done, _ = model.step(held["observations"], held["actions"], np.random.default_rng(seed))
    out["held_out_predicted"] = float(np.mean(done))
    out["held_out_true"] = float(np.mean(held["terminations"]))
    return out


def run_one(env_id: str, n_demos: int, seed: int, overrides: dict[str, Any], episodes: int) -> dict[str, Any]:
    """One model's contrast step and every figure of the module docstring."""
    th.set_num_threads(1)
    began = time.perf_counter()
    demos = demonstrations(env_id, n_demos, seed)
    model = BatchIRL("MlpPolicy", demos, seed=seed, device="cpu", **overrides).learn(total_timesteps=0)
    train, val = model.run_state.train, model.run_state.val
    assert model.tril is not None and model.feature_map is not None and train is not None and val is not None
    if model.weight_method != "discriminator" or model.contrast is None:
        raise ValueError("the diagnostics read the discriminator's reward: keep weight_method='discriminator'")
    settings = ctr.ContrastSettings.from_kwargs(model.contrast_kwargs)
    # The same call, with the same private generators, as BatchIRL's own contrast step
    w, rollouts, basis = fit_discriminator(
        model.contrast, train, val, model.tril.policy, model.feature_map, settings, seed, model.gamma
    )
    raw = LearnedReward(basis, w, model.observation_space, next_state=basis is not model.feature_map)
    transform = fit_reward_transform(raw, train, model.reward_cap_quantile, model.reward_sign, model.reward_tail)
    reward = transformed_reward(raw, transform)
    flat = train.flat()
    expert = transition_rewards(reward, flat["observations"], flat["actions"], flat["next_observations"])
    goals = goal_states(train)
    row: dict[str, Any] = {
        "env": env_id,
        "n_demos": n_demos,
        "seed": seed,
        "overrides": overrides,
        "reward_tail": model.reward_tail,
        "episodes": None if env_id in SEPSIS else episodes,
        "basis": "phi" if basis is model.feature_map else "quadratic",
        "sign": transform["sign"],
        "model_expert": float(np.mean(expert)),
        "model_goal": float(np.mean(reward.all_actions(goals))) if len(goals) else None,
    }
    for roll in rollouts:
        paid = rollout_step_rewards(reward, roll)
        row[f"model_{roll.name}"], row[f"auc_{roll.name}"] = float(np.mean(paid)), auc(expert, paid)
    order = ["expert", *[p for p in MODEL_ORDER if f"model_{p}" in row]]
    row["model_ordered"] = bool(all(row[f"model_{a}"] > row[f"model_{b}"] for a, b in itertools.pairwise(order)))
    row["terminations"] = terminations(rollouts, train, val, settings, seed)
    if env_id not in SEPSIS:
        for side, play_in in (("sim", env_id), ("fh", FIXED_HORIZON_OF[env_id])):
            for policy in POLICIES:
                steps = simulator_steps(env_id, policy, episodes, seed, play_in=play_in)
                row[f"{side}_{policy}"] = float(np.mean(transition_rewards(reward, *steps)))
            row[f"{side}_ordered"] = bool(row[f"{side}_expert"] > row[f"{side}_expert_eps0.3"] > row[f"{side}_random"])
    row["seconds"] = time.perf_counter() - began
    return row


def row_tail(row: dict[str, Any]) -> str:
    """The reward's tail: recorded, or for an older row its override or the clip, the default it was made under."""
    return str(row.get("reward_tail") or row["overrides"].get("reward_tail", "clip"))


def without_tail(overrides: dict[str, Any]) -> dict[str, Any]:
    """The overrides but the tail (:func:`row_tail` reads it)."""
    return {k: v for k, v in overrides.items() if k != "reward_tail"}


def row_episodes(row: dict[str, Any]) -> int | None:
    """Simulator episodes per policy: recorded, or for an older row the 10 it was made with (None without a
    simulator side)."""
    if row["env"] in SEPSIS:
        return None
    return int(row.get("episodes") or 10)


def _key(row: dict[str, Any]) -> tuple[str, int, int, str, str, int | None]:
    """A run's identity: the tail is part of it whether an override or the default chose it, and so are the
    simulator episodes."""
    return (
        row["env"],
        row["n_demos"],
        row["seed"],
        json.dumps(without_tail(row["overrides"]), sort_keys=True),
        row_tail(row),
        row_episodes(row),
    )


def read_rows(path: Path) -> list[dict[str, Any]]:
    """The rows of ``runs.jsonl`` (none if it does not exist)."""
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()] if path.is_file() else []


def _done(path: Path) -> set[tuple[str, int, int, str, str, int | None]]:
    return {_key(r) for r in read_rows(path)}


def _fmt(value: Any) -> str:
    return "" if value is None else f"{value:.3f}"


def markdown_table(rows: list[dict[str, Any]]) -> str:
    """One line per run: the reward per step on the model side and the simulator side, and the terminations."""
    head = (
        "| env | demos | seed | basis / sign / tail | episodes "
        "| model: expert / pi0:0.25 / pi0:0.5 / random (AUC vs random) | ordered "
        "| simulator: expert / 30% random / random | ordered "
        "| fixed horizon: expert / 30% random / random | ordered "
        "| ends early, model: expert / random | held-out terminal: model / true |"
    )
    lines = [head, "|---|---:|---:|---|---:|---|---|---|---|---|---|---|---|"]
    order = sorted(rows, key=lambda r: (r["env"], r["n_demos"], r["seed"], json.dumps(without_tail(r["overrides"]))))
    default = default_reward_tail()
    for r in sorted(order, key=lambda r: row_tail(r) != default):  # stable: the default tail's rows first
        model = " / ".join(_fmt(r.get(f"model_{p}")) for p in ("expert", *MODEL_ORDER))
        sides = [" / ".join(_fmt(r.get(f"{s}_{p}")) for p in POLICIES) if f"{s}_expert" in r else "-" for s in SIDES]
        ordered = [("yes" if r.get(f"{s}_ordered") else "no") if f"{s}_expert" in r else "-" for s in SIDES]
        t = r["terminations"]
        over = f" {json.dumps(without_tail(r['overrides']))}" if without_tail(r["overrides"]) else ""
        lines.append(
            f"| {r['env']}{over} | {r['n_demos']} | {r['seed']} | {r['basis']} / {r['sign']} / {row_tail(r)} "
            f"| {row_episodes(r) or '-'} "
            f"| {model} ({_fmt(r.get('auc_random'))}) | {'yes' if r['model_ordered'] else 'no'} "
            f"| {sides[0]} | {ordered[0]} | {sides[1]} | {ordered[1]} | {_fmt(t['expert'])} / {_fmt(t.get('random'))} "
            f"| {_fmt(t['held_out_predicted'])} / {_fmt(t['held_out_true'])} |"
        )
    return "\n".join(lines) + "\n"


def report(out: Path) -> None:
    """``summary.json`` (every row with its reward tail and simulator episodes, the default tail, the versions) and
    ``table.md`` from ``runs.jsonl``."""
    rows = [{**r, "reward_tail": row_tail(r), "episodes": row_episodes(r)} for r in read_rows(out / "runs.jsonl")]
    summary = {
        "settings": {"default_reward_tail": default_reward_tail()},
        "versions": versions(),
        "rows": rows,
    }
    (out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    (out / "table.md").write_text(markdown_table(rows))


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--envs", nargs="+", default=["CartPole-v1", "MountainCar-v0", "Acrobot-v1"])
    parser.add_argument("--n-demos", nargs="+", type=int, default=[10, 100], help="ICU-Sepsis: patients")
    parser.add_argument("--seeds", nargs="+", type=int, default=[0, 1])
    parser.add_argument("--episodes", type=int, default=EPISODES, help="simulator episodes per policy")
    parser.add_argument("--set", nargs="*", default=[], metavar="KEY:VALUE", help="BatchIRL overrides")
    parser.add_argument("--out", type=Path, default=RESULTS)
    parser.add_argument("--report-only", action="store_true")
    args = parser.parse_args(argv)
    overrides = parse_overrides(args.set)
    tail = overrides.get("reward_tail", default_reward_tail())  # what the run's model will have
    args.out.mkdir(parents=True, exist_ok=True)
    if not args.report_only:
        done = _done(args.out / "runs.jsonl")
        for seed in args.seeds:
            for env_id in args.envs:
                for n in args.n_demos:
                    run = {
                        "env": env_id,
                        "n_demos": n,
                        "seed": seed,
                        "overrides": overrides,
                        "reward_tail": tail,
                        "episodes": args.episodes,
                    }
                    if _key(run) in done:
                        continue
                    row = run_one(env_id, n, seed, overrides, args.episodes)
                    with (args.out / "runs.jsonl").open("a") as log:
                        log.write(json.dumps(row) + "\n")
                    print(json.dumps(row), flush=True)
    report(args.out)
    print((args.out / "table.md").read_text())


if __name__ == "__main__":
    main()
