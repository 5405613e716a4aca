"""Table 1 of the paper on ICU-Sepsis: action matching on held-out clinician data, exact survival, and Fig. 4.

One clinician cohort is drawn from the ICU-Sepsis model (``--n-trajectories`` patients, ``--data-seed``), as the
paper had one MIMIC-III cohort. Each seed splits it 60/20/20 by trajectory: every method gets the first 80 % and
splits it 75/25 with the same seed (so 60 % train, 20 % validation, exactly the parts :func:`clinical_split`
returns) and is scored on the last 20 %, which no method sees. Per run:

- top-1: the greedy vasopressor bin is the clinicians'; top-3: their bin is among the policy's three best-scored.
  Scores are ``pi(a | s)`` for TRIL and IL, Q-values for BatchIRL, LSTD-mu and SCIRL (BCQ-allowed actions ranked
  first, so the top-1 is the action the policy takes), a uniformly random order for random (top-3 = 0.6 expected);
- survival: the exact probability of survival on the tabular model with the policy's greedy vasopressors and the
  clinicians' fluids, without a horizon (ICU-Sepsis's published 0.78 of the clinicians is computed alike);
- for BatchIRL, its learned reward on binned test patients (Fig. 4, see :mod:`.clinical_plots`).

References: the clinicians' own survival; the best action matching any policy could reach (the Bayes classifier of
the clinicians' ``p(v | s, f)``: exact over their occupancy, and realised on each test split); and the three most
frequent bins of the training split, since "no vasopressor" alone matches about 86 % of the clinicians' steps.
Baselines use TRIL's features (the paper's choice for this table). Writes ``OUT/clinical.json``, ``OUT/table.md``
and ``OUT/reward_fig4.png``.

    python -m benchmarks.clinical --seeds 0 1 2 --n-trajectories 10000 --out benchmarks/results/clinical
    python -m benchmarks.clinical --quick --out /tmp/clinical_quick      # smoke run, tiny budgets
"""

from __future__ import annotations

import argparse
import functools
import json
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch as th
from stable_baselines3.common.base_class import BaseAlgorithm

from benchmarks.clinical_plots import plot_reward_curves, reward_curves, reward_sentence
from benchmarks.methods import METHOD_NAMES, RandomPolicy, RunSpec, method_config, run_method, versions
from benchmarks.plots import mean_se
from sb3_batchirl.common.policies import action_probabilities
from sb3_batchirl.data.buffer import DemonstrationBuffer
from sb3_batchirl.envs import sepsis
from sb3_batchirl.offline_dqn.policies import OfflineQPolicy, raw_obs_to_flat

SPLIT = (0.6, 0.2, 0.2)
INNER_VALIDATION = SPLIT[1] / (SPLIT[0] + SPLIT[1])  # share of the methods' 80 % that is the validation 20 %
ENV_ID = "ICU-Sepsis"  # names the runs; the baselines' TRIL features need no env-specific basis
BASELINE_FEATURES = "tril"
LABELS = {
    "batchirl": "BatchIRL (TRIL+DSFN)",
    "lstd_mu": "LSTD-mu",
    "scirl": "SCIRL",
    "tril": "TRIL",
    "il": "IL unregularised",
    "random": "random",
}
#: Table 1 of the paper (MIMIC-III, %): (top-1 mean, s.e.), (top-3 mean, s.e.).
PAPER_TABLE1 = {
    "batchirl": ((79, 5), (90, 3)),
    "lstd_mu": ((39, 4), (69, 3)),
    "scirl": ((36, 5), (61, 4)),
    "tril": ((80, 2), (91, 1)),
    "il": ((29, 5), (58, 4)),
    "random": ((20, 1), (49, 6)),
}
QUICK = {"n_trajectories": 200, "seeds": [0]}
QUICK_OVERRIDES: dict[str, Any] = {
    "n_iterations": 1,
    "solver_steps": 50,
    "tril_kwargs": {"max_steps": 100, "eval_interval": 50},
    "estimator_kwargs": {"max_steps": 100, "eval_interval": 50},
    "scirl": {"n_iterations": 50},
}


@dataclass(frozen=True)
class ClinicalJob:
    """One (method, seed) run.

    :param method: one of ``METHOD_NAMES``
    :param seed: seeds the split and every network
    :param config: the method's settings, from :func:`~benchmarks.methods.method_config`
    :param data: keyword arguments of :func:`cohort`
    :param reward_bins: quantile bins of the reward curves
    """

    method: str
    seed: int
    config: dict[str, Any] = field(hash=False)
    data: dict[str, Any] = field(hash=False)
    reward_bins: int = 10


@functools.lru_cache(maxsize=2)
def cohort(n_trajectories: int, data_seed: int, jitter: float, drop_leaky: bool) -> DemonstrationBuffer:
    """The clinician cohort every run splits (cached: a process draws it once for all its runs)."""
    return sepsis.generate_sepsis_demonstrations(n_trajectories, seed=data_seed, jitter=jitter, drop_leaky=drop_leaky)


def dev_test_split(buffer: DemonstrationBuffer, seed: int) -> tuple[DemonstrationBuffer, DemonstrationBuffer]:
    """(the 80 % the methods see, the 20 % test split), by trajectory."""
    dev, test = buffer.split((SPLIT[0] + SPLIT[1], SPLIT[2]), seed=seed)
    return dev, test


def clinical_split(buffer: DemonstrationBuffer, seed: int) -> tuple[DemonstrationBuffer, ...]:
    """(train, validation, test) = 60/20/20 by trajectory: the parts the methods train, stop and are scored on.

    The methods split the 80 % themselves as ``split((0.75, 0.25), seed)``; this repeats that split.
    """
    dev, test = dev_test_split(buffer, seed)
    train, val = dev.split((1.0 - INNER_VALIDATION, INNER_VALIDATION), seed=seed)
    return train, val, test


def top_k_accuracy(scores: np.ndarray, actions: np.ndarray, k: int) -> float:
    """Share of rows whose action is among the ``k`` highest scores (ties: the lower action first, as argmax).

    :param scores: (N, A) action scores, higher is better
    :param actions: (N,) the data's actions
    :param k: how many of the best-scored actions count as a match
    """
    order = np.argsort(-np.asarray(scores), axis=1, kind="stable")[:, :k]
    return float(np.mean(np.any(order == np.asarray(actions).reshape(-1, 1), axis=1)))


def action_scores(policy: Any, observations: np.ndarray, n_actions: int, seed: int = 0) -> np.ndarray:
    """(N, A) scores ranking each observation's actions; their argmax is the policy's greedy action.

    Q-policies (BatchIRL, SCIRL's solver) rank the BCQ-allowed actions above the masked ones, each group by Q,
    since the policy never takes a masked action; policies with probabilities (TRIL, IL) rank by ``pi(a | s)``.

    :param policy: a method's policy
    :param observations: (N, obs_dim) raw observations
    :param n_actions: number of actions
    :param seed: seeds the random policy's order
    """
    if isinstance(policy, RandomPolicy):
        return np.random.default_rng([seed, 2]).random((len(observations), n_actions))
    net = policy.policy if isinstance(policy, BaseAlgorithm) else policy
    if isinstance(net, OfflineQPolicy):
        net.set_training_mode(False)
        flat, _ = raw_obs_to_flat(observations, net.observation_space, net.device)
        with th.no_grad():
            q = net.q_net(flat).cpu().numpy().astype(np.float64)
            mask = net.allowed_actions(flat)
        if mask is None:
            return q
        lift = q.max(axis=1, keepdims=True) - q.min(axis=1, keepdims=True) + 1.0
        return q + np.where(mask.cpu().numpy(), lift, 0.0)  # any allowed action above any masked one
    return action_probabilities(policy, observations, n_actions)


def _vaso_policy(policy: Any) -> np.ndarray | Callable[[np.ndarray], np.ndarray]:
    """What :func:`~sb3_batchirl.envs.sepsis.survival_rate` evaluates: uniform bins for random, else the greedy bin."""
    if isinstance(policy, RandomPolicy):  # the expectation over its draws, exactly
        return np.full((sepsis.ABSORBING + 1, sepsis.N_BINS, sepsis.N_BINS), 1.0 / sepsis.N_BINS)
    return lambda obs: action_scores(policy, obs, sepsis.N_BINS).argmax(axis=1)


def evaluate(policy: Any, test: DemonstrationBuffer, seed: int, drop_leaky: bool) -> dict[str, float]:
    """Top-1 / top-3 action matching on ``test`` and the exact survival rate of ``policy``'s vasopressors."""
    flat = test.flat()
    scores = action_scores(policy, flat["observations"], sepsis.N_BINS, seed)
    survival = sepsis.survival_rate(sepsis.load_sepsis_model(), _vaso_policy(policy), drop_leaky=drop_leaky)
    return {
        "top1": top_k_accuracy(scores, flat["actions"], 1),
        "top3": top_k_accuracy(scores, flat["actions"], 3),
        "survival": survival,
    }


def run_job(job: ClinicalJob) -> dict[str, Any]:
    """Train and score one run; a failure becomes a row with ``status="error"`` so the others' results survive."""
    th.set_num_threads(1)  # parallel runs share the cores; the networks are small
    row: dict[str, Any] = {"method": job.method, "seed": job.seed, "config": job.config}
    began = time.perf_counter()
    try:
        buffer = cohort(**job.data)
        dev, test = dev_test_split(buffer, job.seed)
        trained = time.perf_counter()  # training alone: the cohort is drawn once per process, then cached
        output = run_method(job.method, RunSpec(ENV_ID, dev, job.seed, job.config))
        row["train_seconds"] = time.perf_counter() - trained
        row.update(evaluate(output.policy, test, job.seed, job.data["drop_leaky"]), info=output.info)
        if job.method == "batchirl" and output.reward is not None:
            names = buffer.metadata["feature_names"]
            obs, everyone = test.flat()["observations"], buffer.flat()["observations"]
            row["reward_curves"] = reward_curves(output.reward, obs, everyone, names, job.reward_bins)
        row["status"] = "ok"
    except Exception as err:  # one failed run is recorded, not fatal to the table
        row.update(status="error", error=f"{type(err).__name__}: {err}")
    row["seconds"] = time.perf_counter() - began
    return row


def seed_references(buffer: DemonstrationBuffer, seed: int) -> dict[str, float]:
    """The ceiling realised on this seed's test split, and the train split's most frequent bins scored on it."""
    train, _, test = clinical_split(buffer, seed)
    ceiling = sepsis.empirical_action_matching_ceiling(test)
    counts = np.bincount(train.flat()["actions"], minlength=sepsis.N_BINS)
    frequent = np.argsort(-counts, kind="stable")
    actions = test.flat()["actions"]
    return {
        "seed": seed,
        "ceiling_top1": ceiling["top1_hits"],
        "ceiling_top3": ceiling["top3_hits"],
        "frequent_top1": float(np.mean(actions == frequent[0])),
        "frequent_top3": float(np.mean(np.isin(actions, frequent[:3]))),
        "test_trajectories": test.n_trajectories,
        "test_transitions": test.n_transitions,
    }


def references(buffer: DemonstrationBuffer, seeds: Sequence[int]) -> dict[str, Any]:
    """Clinicians' and uniform vasopressors' exact survival, the exact ceiling, and per-seed test references."""
    model = sepsis.load_sepsis_model()
    clin = model.clinician_vaso()
    return {
        "clinician_survival": sepsis.survival_rate(model, clin),
        "uniform_vaso_survival": sepsis.survival_rate(model, np.full_like(clin, 1.0 / sepsis.N_BINS)),
        "ceiling_exact": sepsis.clinician_action_matching_ceiling(model, int(buffer.metadata["max_steps"])),
        "per_seed": [seed_references(buffer, s) for s in seeds],
    }


def summarise(rows: Sequence[dict[str, Any]], methods: Sequence[str]) -> dict[str, dict[str, Any]]:
    """Per method: mean and standard error over seeds of top-1, top-3, survival and seconds (ok runs only)."""
    out = {}
    for method in methods:
        ok = [r for r in rows if r["method"] == method and r["status"] == "ok"]
        entry: dict[str, Any] = {"runs": len(ok), "failed": sum(r["method"] == method for r in rows) - len(ok)}
        for key in ("top1", "top3", "survival", "train_seconds"):
            entry[key], entry[key + "_se"] = mean_se([r[key] for r in ok])
        out[method] = entry
    return out


def _cell(mean: float, se: float | None, scale: float = 100.0, digits: int = 1) -> str:
    if not np.isfinite(mean):
        return "—"
    return f"{scale * mean:.{digits}f}" + ("" if se is None else f" ± {scale * se:.{digits}f}")


def markdown_table(summary: dict[str, dict[str, Any]], refs: dict[str, Any]) -> str:
    """Table 1's layout (a row per method; top-1, top-3 in %) plus survival, train seconds and the paper's numbers."""
    lines = ["| method | top-1 (%) | top-3 (%) | survival | train s | paper top-1 / top-3 (%) |", "|---" * 6 + "|"]
    for method, e in summary.items():
        (p1, s1), (p3, s3) = PAPER_TABLE1[method]
        lines.append(
            f"| {LABELS[method]} | {_cell(e['top1'], e['top1_se'])} | {_cell(e['top3'], e['top3_se'])} | "
            f"{_cell(e['survival'], e['survival_se'], 1.0, 3)} | {_cell(e['train_seconds'], None, 1.0, 0)} | "
            f"{p1}±{s1} / {p3}±{s3} |"
        )
    per_seed, exact = refs["per_seed"], refs["ceiling_exact"]
    stats = {
        k: mean_se([r[k] for r in per_seed]) for k in ("ceiling_top1", "ceiling_top3", "frequent_top1", "frequent_top3")
    }
    lines += [
        f"| ceiling: clinicians' p(v\\|s,f), exact | {_cell(exact['top1'], None)} | {_cell(exact['top3'], None)} | "
        f"{refs['clinician_survival']:.3f} (clinicians) | | |",
        f"| ceiling: Bayes classifier on the test split | {_cell(*stats['ceiling_top1'])} | "
        f"{_cell(*stats['ceiling_top3'])} | | | |",
        f"| most frequent bins of the train split | {_cell(*stats['frequent_top1'])} | "
        f"{_cell(*stats['frequent_top3'])} | {refs['uniform_vaso_survival']:.3f} (uniform vaso) | | |",
    ]
    return "\n".join(lines) + "\n"


def build_parser() -> argparse.ArgumentParser:
    """The runner's command line."""
    parser = argparse.ArgumentParser(
        prog="python -m benchmarks.clinical",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--seeds", type=int, nargs="+", default=None, help="split/training seeds (default 0 1 2)")
    parser.add_argument("--n-trajectories", type=int, default=None, help="patients in the cohort (default 10000)")
    parser.add_argument("--data-seed", type=int, default=0, help="seeds the cohort's rollouts (shared by all seeds)")
    parser.add_argument("--jitter", type=float, default=0.0, help="std of Gaussian noise on the centroid features")
    parser.add_argument("--drop-leaky", action="store_true", help="drop max_dose_vaso and input_4hourly")
    parser.add_argument("--methods", nargs="+", choices=METHOD_NAMES, default=list(METHOD_NAMES))
    parser.add_argument(
        "--set",
        nargs="*",
        default=[],
        metavar="KEY:VALUE",
        help="BatchIRL overrides (dotted keys nest); METHOD.key:value reaches one method",
    )
    parser.add_argument("--workers", type=int, default=1, help="parallel (method, seed) runs")
    parser.add_argument("--reward-bins", type=int, default=10, help="quantile bins of the Fig. 4 curves")
    parser.add_argument("--quick", action="store_true", help="smoke run: 200 patients, seed 0, tiny budgets")
    parser.add_argument(
        "--out",
        default=None,
        help="output folder (default benchmarks/results/clinical; --quick: ..._quick)",
    )
    return parser


def _settings(args: argparse.Namespace) -> dict[str, Any]:
    from sb3_batchirl.cli.zoo import deep_merge, parse_overrides

    overrides = deep_merge(QUICK_OVERRIDES if args.quick else {}, parse_overrides(args.set))
    if overrides.get("validation_fraction", INNER_VALIDATION) != INNER_VALIDATION:
        raise SystemExit("error: the split is fixed at 60/20/20; validation_fraction cannot be overridden")
    if args.workers < 1 or args.reward_bins < 2:
        raise SystemExit("error: --workers must be >= 1 and --reward-bins >= 2")
    n = args.n_trajectories or (QUICK["n_trajectories"] if args.quick else 10_000)
    return {
        "seeds": args.seeds if args.seeds is not None else (QUICK["seeds"] if args.quick else [0, 1, 2]),
        "methods": args.methods,
        "overrides": {**overrides, "validation_fraction": INNER_VALIDATION},
        "data": {
            "n_trajectories": n,
            "data_seed": args.data_seed,
            "jitter": args.jitter,
            "drop_leaky": args.drop_leaky,
        },
        "split": list(SPLIT),
        "baseline_features": BASELINE_FEATURES,
        "quick": args.quick,
        "reward_bins": args.reward_bins,
        "workers": args.workers,
    }


def execute(jobs: Sequence[ClinicalJob], workers: int) -> list[dict[str, Any]]:
    """Run the jobs in this process (``workers == 1``) or a spawned process pool; print a line per finished run."""

    def report(row: dict[str, Any]) -> dict[str, Any]:
        result = (
            f"top-1 {row['top1']:.3f}, top-3 {row['top3']:.3f}, survival {row['survival']:.3f}"
            if row["status"] == "ok"
            else f"FAILED {row['error']}"
        )
        print(f"{row['method']} seed {row['seed']}: {result}, {row['seconds']:.1f}s", flush=True)
        return row

    if workers <= 1:
        return [report(run_job(job)) for job in jobs]
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor, as_completed

    # spawn, not fork: a forked child of a process that already ran torch/OpenMP threads can deadlock.
    with ProcessPoolExecutor(max_workers=workers, mp_context=multiprocessing.get_context("spawn")) as pool:
        return [report(f.result()) for f in as_completed([pool.submit(run_job, job) for job in jobs])]


def main(argv: list[str] | None = None) -> None:
    """Run every (method, seed), then write ``clinical.json``, ``table.md`` and ``reward_fig4.png`` into ``--out``.

    :param argv: command-line arguments (None: ``sys.argv``)
    """
    args = build_parser().parse_args(argv)
    th.set_num_threads(1)
    settings = _settings(args)
    out = Path(args.out or ("benchmarks/results/clinical_quick" if args.quick else "benchmarks/results/clinical"))
    jobs = [
        ClinicalJob(
            m, s, method_config(m, settings["overrides"], BASELINE_FEATURES), settings["data"], args.reward_bins
        )
        for m in settings["methods"]
        for s in settings["seeds"]
    ]
    rows = sorted(execute(jobs, args.workers), key=lambda r: (settings["methods"].index(r["method"]), r["seed"]))
    refs = references(cohort(**settings["data"]), settings["seeds"])
    summary = summarise(rows, settings["methods"])
    curves = [r["reward_curves"] for r in rows if "reward_curves" in r]
    sentence, table = reward_sentence(curves), markdown_table(summary, refs)
    out.mkdir(parents=True, exist_ok=True)
    (out / "table.md").write_text(table + "\n" + sentence + "\n")
    payload = {
        "settings": settings,
        "summary": summary,
        "references": refs,
        "reward_sentence": sentence,
        "runs": rows,
        "versions": versions(),
    }
    (out / "clinical.json").write_text(json.dumps(payload, indent=1) + "\n")
    written = [out / "clinical.json", out / "table.md"]
    try:
        if curves:
            written.append(plot_reward_curves(curves, out / "reward_fig4.png"))
    except ImportError:  # matplotlib is an optional extra; the table and JSON still stand
        print("matplotlib is missing: no reward_fig4.png (pip install matplotlib)")
    print(table + "\n" + sentence)
    print("wrote " + ", ".join(map(str, written)))
    if any(r["status"] != "ok" for r in rows):
        raise SystemExit(f"error: {sum(r['status'] != 'ok' for r in rows)} run(s) failed; see {out / 'clinical.json'}")


if __name__ == "__main__":
    main()
