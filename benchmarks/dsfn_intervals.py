"""Does DSFN know what it does not know? Its intervals and support score against Monte Carlo.

For each task, number of demonstrations and seed, one BatchIRL run (default settings, or those of ``--set``, recorded
in the case file as ``overrides``) gives the data split, ``pi_0`` (TRIL), the IRL iterates, the reward weights ``w``
and their basis ``phi`` (``model.reward_features``), so that ``w . mu`` is a policy's value under the learned (raw)
reward. A fresh DSFN with BatchIRL's estimator settings and a dynamics ensemble fitted on the same training split
(``WALK_DYNAMICS``; the walks last the task's time limit, as the Monte-Carlo returns do) is then warm-started through
the policy set in order: the bundled expert, ``pi_0``, every iterate, the expert with 10% and 30% uniformly random
actions, uniform random and "always action 0". Each result (``mu``, the nominal-90% interval, ``support``, whether
:class:`~sb3_batchirl.dsfn.LowSupportWarning` fired, the time and the parts of it spent on the interval and on the
model walks, and the network's own estimate ``mu_network``) is written beside the Monte-Carlo ``mu`` of the same
policy rolled out from the data's start states (``--mc-episodes`` episodes per start for stochastic policies, one
otherwise; as many model walks per start for every policy).

One JSON file per case under ``--out-dir`` (a case already there is skipped: the run resumes; one made with other
``--set`` overrides stops the run, naming them); ``summary.json`` pools every file found there. Run:

    nice -n 10 python -m benchmarks.dsfn_intervals --n-trajectories 100 --seeds 0,1,2
"""

from __future__ import annotations

import argparse
import json
import time
import warnings
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch as th

from benchmarks.dsfn_accuracy import epsilon_greedy
from sb3_batchirl.cli.zoo import parse_overrides
from sb3_batchirl.data.bundled import load_demonstrations
from sb3_batchirl.data.experts import load_expert
from sb3_batchirl.dsfn import DSFN, LowSupportWarning
from sb3_batchirl.dsfn.model_continuation import WALK_DYNAMICS
from sb3_batchirl.dynamics import fit_dynamics
from sb3_batchirl.irl.contrast import ContrastSettings, capped
from sb3_batchirl.irl.estimators import EXPERT_DATA_DSFN
from sb3_batchirl.irl.feature_expectations import rollout_feature_sums

ENVS = ("CartPole-v1", "MountainCar-v0", "Acrobot-v1")
OUT = Path("benchmarks/results/dsfn_intervals")
LEVEL = 0.9


def policy_set(model: Any, env_id: str) -> dict[str, tuple[Any, bool]]:
    """``name -> (policy, stochastic)`` in the order DSFN is warm-started through them."""
    expert, n_actions = load_expert(env_id), model.action_space.n
    policies: dict[str, tuple[Any, bool]] = {"expert": (expert, False), "pi_0": (model.iterate_policy(0), False)}
    policies.update({f"iterate_{i}": (model.iterate_policy(i), False) for i in range(1, len(model.history))})
    policies.update({"eps0.1": (epsilon_greedy(expert, n_actions, 0.1), True)})
    policies.update({"eps0.3": (epsilon_greedy(expert, n_actions, 0.3), True)})
    policies.update({"uniform": (epsilon_greedy(expert, n_actions, 1.0), True)})
    policies.update({"always0": (lambda obs: np.zeros(len(obs), dtype=np.int64), False)})
    return policies


def policy_class(name: str) -> str:
    """The class a policy is pooled in: ``iterate`` for every IRL iterate, else its own name."""
    return "iterate" if name.startswith("iterate_") else name


def walk_dynamics(model: Any, train: Any, seed: int) -> Any:
    """The walks' ensemble: ``WALK_DYNAMICS`` on the rows the model's contrast step fits its own ensemble on."""
    settings = ContrastSettings.from_kwargs(model.contrast_kwargs)
    return fit_dynamics(capped(train, settings, seed), settings.n_members, seed, **WALK_DYNAMICS)


def run_case(env_id: str, n_trajectories: int, seed: int, args: argparse.Namespace) -> dict[str, Any]:
    """One BatchIRL run and every policy of the set through one DSFN; a JSON-able dict."""
    from sb3_batchirl.irl.batch_irl import BatchIRL

    th.set_num_threads(1)
    began = time.perf_counter()
    demos = load_demonstrations(env_id).subsample(n_trajectories, seed=seed)
    options = {} if args.n_iterations is None else {"n_iterations": args.n_iterations}
    model = BatchIRL("MlpPolicy", demos, seed=seed, device="cpu", **{**args.overrides, **options}).learn()
    irl_seconds = time.perf_counter() - began
    train, fm, val = model.run_state.train, model.reward_features, model.run_state.val
    assert train is not None and fm is not None and val is not None  # learn() made them
    starts = train.flat()["observations"][train.traj_starts]
    dynamics = walk_dynamics(model, train, seed)
    dsfn = DSFN(
        train,
        fm,
        gamma=model.gamma,
        validation_buffer=val,
        seed=seed,
        device="cpu",
        dynamics=dynamics,
        horizon=gym.spec(env_id).max_episode_steps,
        n_walkers=args.mc_episodes,
        **EXPERT_DATA_DSFN,
    )
    rows = []
    for name, (policy, stochastic) in policy_set(model, env_id).items():
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always", LowSupportWarning)
            result = dsfn.evaluate(policy, warm_start=True)
        runs = rollout_feature_sums(
            policy, env_id, fm, model.gamma, start_states=starts, n_episodes=args.mc_episodes if stochastic else 1
        )
        low, high = result.interval(LEVEL)
        rows.append(
            {
                "policy": name,
                "mu": result.mu.tolist(),
                "mu_network": np.asarray(result.mu_network).tolist(),
                "low": low.tolist(),
                "high": high.tolist(),
                "mc_mu": runs.sums.mean(axis=0).tolist(),
                "mc_se": (runs.sums.std(axis=0, ddof=1) / np.sqrt(len(runs.sums))).tolist()
                if len(runs.sums) > 1
                else None,
                "support": result.support,
                "warned": any(issubclass(w.category, LowSupportWarning) for w in caught),
                "seconds": result.train_seconds,
                "interval_seconds": result.interval_seconds,
                "model_seconds": result.model_seconds,
                "model_share": result.model_share,
                "steps": result.n_steps,
            }
        )
        print(f"{env_id} n={n_trajectories} seed={seed} {format_row(rows[-1])}", flush=True)
    return {
        "env": env_id,
        "n_trajectories": n_trajectories,
        "seed": seed,
        "overrides": args.overrides,
        "n_train_trajectories": train.n_trajectories,
        "gamma": model.gamma,
        "weights": model.weights.tolist(),
        "irl_seconds": irl_seconds,
        "seconds": time.perf_counter() - began,
        "rows": rows,
    }


def row_scores(row: dict[str, Any]) -> dict[str, Any]:
    """Coverage, error and relative half-width of one policy's result."""
    mu, low, high, mc = (np.asarray(row[k]) for k in ("mu", "low", "high", "mc_mu"))
    norm = max(float(np.linalg.norm(mc)), 1e-12)
    return {
        "covered": float(np.mean((low <= mc) & (mc <= high))),
        "rel_err": float(np.linalg.norm(mu - mc)) / norm,
        "half_width": float(np.linalg.norm((high - low) / 2.0)) / max(float(np.linalg.norm(mu)), 1e-12),
    }


def format_row(row: dict[str, Any]) -> str:
    scores = row_scores(row)
    return (
        f"{row['policy']:>11}: covered {scores['covered']:.2f}  err {100 * scores['rel_err']:6.1f}%  "
        f"half-width {100 * scores['half_width']:7.1f}%  support {row['support']:.3f}  warned {row['warned']!s:5}  "
        f"{row['seconds']:6.1f}s (interval {row['interval_seconds']:.3f}s, model {row['model_seconds']:.1f}s)"
    )


def kendall_tau(case: dict[str, Any], key: str = "mu") -> float:
    """Kendall's tau-b between the policy set ranked by ``w . mu`` from DSFN (``key``: ``"mu"``, or the network's
    ``"mu_network"``) and from Monte Carlo."""
    from scipy.stats import kendalltau

    w = np.asarray(case["weights"])
    model = [float(w @ np.asarray(r[key])) for r in case["rows"]]
    truth = [float(w @ np.asarray(r["mc_mu"])) for r in case["rows"]]
    return float(kendalltau(model, truth).statistic)


def monotone(case: dict[str, Any]) -> dict[str, bool]:
    """Along epsilon = 0 (expert), 0.1, 0.3, 1 (uniform): the mean width never falls and the support never rises."""
    by_name = {r["policy"]: r for r in case["rows"]}
    chain = [by_name[k] for k in ("expert", "eps0.1", "eps0.3", "uniform")]
    widths = [float(np.mean(np.subtract(r["high"], r["low"]))) for r in chain]
    supports = [r["support"] for r in chain]
    return {"width": widths == sorted(widths), "support": supports == sorted(supports, reverse=True)}


def summarize(cases: list[dict[str, Any]]) -> dict[str, Any]:
    """Pooled coverage and per class, accuracy, ranking, monotonicity and cost over every case."""
    hits: dict[str, list[float]] = {}
    expert_err, tight, ratios = [], [], []
    warned: dict[str, list[bool]] = {}
    for case in cases:
        d = len(case["weights"])
        for row in case["rows"]:
            scores, cls = row_scores(row), policy_class(row["policy"])
            hits.setdefault(cls, []).extend([scores["covered"]] * d)
            warned.setdefault(cls, []).append(row["warned"])
            if cls == "expert":
                expert_err.append(scores["rel_err"])
            if scores["half_width"] <= 0.1:
                tight.append(scores["rel_err"])
            added = row["interval_seconds"] + row["model_seconds"]
            ratios.append(row["seconds"] / max(row["seconds"] - added, 1e-12))
    taus: dict[str, list[float]] = {}
    network_taus: dict[str, list[float]] = {}
    for case in cases:
        taus.setdefault(f"{case['env']}/{case['n_trajectories']}", []).append(kendall_tau(case))
        network_taus.setdefault(f"{case['env']}/{case['n_trajectories']}", []).append(kendall_tau(case, "mu_network"))
    mono = [monotone(c) for c in cases]
    return {
        "cases": [f"{c['env']}/{c['n_trajectories']}/seed{c['seed']}" for c in cases],
        "coverage_pooled": float(np.mean([h for v in hits.values() for h in v])) if hits else None,
        "coverage_by_class": {k: float(np.mean(v)) for k, v in hits.items()},
        "warned_by_class": {k: float(np.mean(v)) for k, v in warned.items()},
        "expert_rel_err_max": max(expert_err, default=None),
        "tight_rows": len(tight),
        "tight_rel_err_max": max(tight, default=None),
        "tight_within_10pct": float(np.mean(np.asarray(tight) <= 0.1)) if tight else None,
        "kendall_tau": taus,
        "kendall_tau_network_only": network_taus,
        "monotone_width": float(np.mean([m["width"] for m in mono])) if mono else None,
        "monotone_support": float(np.mean([m["support"] for m in mono])) if mono else None,
        "cost_ratio_median": float(np.median(ratios)) if ratios else None,
        "cost_ratio_max": max(ratios, default=None),
    }


def main(argv: list[str] | None = None) -> dict[str, Any]:
    """Entry point: run the missing cases, then summarise every case in ``--out-dir``."""
    parser = argparse.ArgumentParser(prog="python -m benchmarks.dsfn_intervals", description=__doc__)
    parser.add_argument("--envs", default=",".join(ENVS))
    parser.add_argument("--n-trajectories", default="100,10", help="comma-separated")
    parser.add_argument("--seeds", default="0,1,2,3,4", help="comma-separated")
    parser.add_argument("--n-iterations", type=int, default=None, help="BatchIRL iterations; default BatchIRL's")
    parser.add_argument("--mc-episodes", type=int, default=10, help="simulated episodes per start (stochastic)")
    parser.add_argument("--out-dir", default=str(OUT))
    parser.add_argument("--set", nargs="*", default=[], metavar="KEY:VALUE", help="BatchIRL overrides")
    parser.add_argument("--summary-only", action="store_true", help="summarise the cases already written")
    args = parser.parse_args(argv)
    args.overrides = parse_overrides(args.set)
    out = Path(args.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    for n in (int(x) for x in args.n_trajectories.split(",")):
        for seed in (int(x) for x in args.seeds.split(",")):
            for env_id in args.envs.split(","):
                path = out / f"{env_id}_n{n}_seed{seed}.json"
                if args.summary_only:
                    continue
                if path.exists():
                    made_with = json.loads(path.read_text()).get("overrides", {})
                    if made_with != args.overrides:
                        raise SystemExit(
                            f"error: {path} was made with BatchIRL overrides {made_with}, not {args.overrides}: "
                            "pass the same --set, or another --out-dir"
                        )
                    continue
                case = run_case(env_id, n, seed, args)
                path.write_text(json.dumps(case) + "\n")
    cases = [json.loads(p.read_text()) for p in sorted(out.glob("*_n*_seed*.json"))]
    summary = summarize(cases)
    (out / "summary.json").write_text(json.dumps(summary, indent=1) + "\n")
    print(json.dumps(summary, indent=1))
    return summary


if __name__ == "__main__":
    main()
