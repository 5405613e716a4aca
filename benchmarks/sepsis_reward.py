"""ICU-Sepsis, exactly: what the reward learned from clinician demonstrations makes a planner do.

Per seed, a clinician cohort of ``--n-trajectories`` patients is drawn from the ICU-Sepsis model (data seed = the
seed) and a reward ``R`` is learned from it by a reward source (``--rewards``: ``learned`` is BatchIRL at the
``--set`` settings, ``paper_loop`` BatchIRL with ``contrast=None``; ``red``, ``bc`` and ``sign`` are the baselines of
:mod:`benchmarks.transfer_rewards`). BatchIRL's reward is used in ``--reward-mode``; its default ``auto`` is
``model.learned_reward`` as users get it where the model carries a reward transform (the sign rule from how the
demonstrations end), else ``state_action+signed`` (that rule applied here). The baselines are used in
``--baseline-mode`` (default ``state_action+signed``), the ``sign`` constant as is. Then, on the known tabular model
(:mod:`sb3_batchirl.envs.sepsis_planning`):

- the ``R``-optimal policy (policy iteration, discount ``--gamma``) and its exact survival without a horizon;
- the exact expected ``R`` (discounted return from ``d_0`` and mean per step) of the clinicians, of random and of
  that policy: a reward that knows what the clinicians wanted ranks them above random;
- the copied policies, exactly: BatchIRL's own and its TRIL ``pi_0`` (BatchIRL sources), and BC (TRIL with
  ``transition_weight=0``, the same 70/30 split).

Two controls (``--controls``): ``joint``, all 25 actions (5 fluid x 5 vasopressor bins; the observation is the
state's centroid), and ``vaso``, the paper's 5 (the clinicians' fluids in the observation, vasopressors chosen).
References: published survival (clinicians 0.78, random 0.78, optimal 0.88, Choudhary et al. 2024) and the same
three computed exactly here (optimal: planning on ``R = P(survive next)``, gamma 0.9999). Writes
``OUT/sepsis_reward.json`` and ``OUT/table.md`` (and each run, as it finishes, to ``OUT/runs.jsonl``).

    python -m benchmarks.sepsis_reward --seeds 0 1 2 3 4 --out benchmarks/results/sepsis_reward
    python -m benchmarks.sepsis_reward --rewards paper_loop --set contrast:None ...   # the paper's loop
    python -m benchmarks.sepsis_reward --set reward_sign:centred --label centred ...   # rows "learned:centred"
    python -m benchmarks.sepsis_reward --report-only --out benchmarks/results/sepsis_reward   # table of every run
    python -m benchmarks.sepsis_reward --quick --out /tmp/sepsis_quick
"""

from __future__ import annotations

import argparse
import json
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch as th

from benchmarks.clinical import QUICK_OVERRIDES
from benchmarks.methods import versions
from benchmarks.plots import mean_se
from benchmarks.transfer_rewards import BATCHIRL_SOURCES, TableReward, baseline_reward, make_reward, source_config
from sb3_batchirl.cli.zoo import deep_merge, parse_overrides
from sb3_batchirl.data.buffer import DemonstrationBuffer
from sb3_batchirl.envs import sepsis
from sb3_batchirl.envs import sepsis_planning as plan

REWARDS = ("learned", "paper_loop", "red", "bc", "sign")
PUBLISHED = {"clinicians": 0.78, "random": 0.78, "optimal": 0.88}
N_ACTIONS = {"joint": 25, "vaso": 5}


def cohort(n_trajectories: int, seed: int, drop_leaky: bool, control: str) -> DemonstrationBuffer:
    """The clinician demonstrations of one seed, with 25 (``joint``) or 5 (``vaso``) actions."""
    buffer = sepsis.generate_sepsis_demonstrations(n_trajectories, seed=seed, drop_leaky=drop_leaky)
    return plan.joint_action_demonstrations(buffer) if control == "joint" else buffer


def learn_reward(source: str, buffer: DemonstrationBuffer, seed: int, overrides: dict[str, Any]) -> tuple[Any, Any]:
    """``(reward, BatchIRL model or None)`` of a source trained on ``buffer``."""
    config = source_config(source, overrides)
    if source in BATCHIRL_SOURCES:
        from sb3_batchirl.irl.batch_irl import BatchIRL

        model = BatchIRL("MlpPolicy", buffer, seed=seed, device="cpu", **config).learn()
        return model.learned_reward, model
    return baseline_reward(source, "ICU-Sepsis", buffer, seed, config), None


def reward_table(
    reward: TableReward, mode: str, buffer: DemonstrationBuffer, model: sepsis.SepsisModel, control: str, drop: bool
) -> np.ndarray:
    """(713, 25) ``R(s, 5 f + v)`` of the reward in ``mode`` (statistics from the demonstrations); a reward that
    pays a step for where it leads (BatchIRL's default) is taken in expectation over the known next states."""
    moded, shaped = make_reward(reward, mode, buffer)
    if shaped:
        raise ValueError("a shaped reward needs an online env; choose a mode without 'shaped'")
    obs, n = plan.reward_observations(model, control, drop), N_ACTIONS[control]
    values = moded(np.repeat(obs, n, axis=0), np.tile(np.arange(n), len(obs)))  # each observation as s itself
    table = values.astype(np.float64).reshape(sepsis.N_PATIENT_STATES, 25)
    return plan.expected_next_state_reward(model, table, control) if moded.next_state else table


def greedy_survival(policy: Any, model: sepsis.SepsisModel, control: str, drop: bool) -> float:
    """Exact survival of a policy's greedy actions on the observations the demonstrations have."""
    actions, _ = policy.predict(plan.reward_observations(model, control, drop), deterministic=True)
    return plan.survival(model, plan.policy_from_actions(model, np.asarray(actions), control))["survival"]


def bc_survival(buffer: DemonstrationBuffer, seed: int, model: sepsis.SepsisModel, control: str, st: dict) -> float:
    """BC (TRIL with ``transition_weight=0``) trained on the demonstrations' 70/30 split, copied, scored exactly."""
    from sb3_batchirl.tril.tril import TRIL

    cfg = source_config("bc", st["overrides"])
    fraction = cfg["validation_fraction"]
    train, val = buffer.split((1.0 - fraction, fraction), seed=seed)
    bc = TRIL(train, val, seed=seed, device="cpu", **cfg["tril_kwargs"]).learn()
    return greedy_survival(bc, model, control, st["drop_leaky"])


def _mode(source: str, irl: Any, st: dict[str, Any]) -> str:
    """The reward mode a source is used in (see the module docstring)."""
    if source == "sign":
        return "-"  # the constant is used as is
    if irl is None:
        return str(st["baseline_mode"])
    if st["reward_mode"] != "auto":
        return str(st["reward_mode"])
    return "state_action" if getattr(irl, "reward_transform", None) is not None else "state_action+signed"


def run(control: str, source: str, seed: int, st: dict[str, Any]) -> dict[str, Any]:
    """One (control, source, seed): learn R, plan, score everything exactly."""
    model = sepsis.load_sepsis_model()
    drop = st["drop_leaky"]
    gamma = st["gamma"]
    buffer = cohort(st["n_trajectories"], seed, drop, control)
    began = time.perf_counter()
    reward, irl = learn_reward(source, buffer, seed, st["overrides"])
    mode = _mode(source, irl, st)
    label = f"{source}:{st['label']}" if st["label"] and irl is not None else source
    row: dict[str, Any] = {"control": control, "source": label, "mode": mode, "seed": seed}
    if irl is not None:
        row["overrides"], row["reward_tail"] = st["overrides"], irl.reward_tail
        if irl.reward_transform is not None:  # what the settings chose ("auto" reads the data's cues)
            row["reward_sign"] = irl.reward_transform["sign"]
            row["reward_basis"] = getattr(irl.reward_features.state_features, "kind", "phi")
    row["train_seconds"] = time.perf_counter() - began
    table = reward_table(reward, "state_action" if source == "sign" else mode, buffer, model, control, drop)
    best, _ = plan.optimal_policy(model, table, gamma, control)
    row.update({f"optimal_{k}": v for k, v in plan.survival(model, best).items()})
    policies = {
        "clinicians": model.expert_policy[: sepsis.N_PATIENT_STATES],
        "random": plan.uniform_policy(model, control),
        "optimal": best,
    }
    for name, policy in policies.items():
        worth = plan.evaluate_reward(model, policy, table, gamma)
        row[f"R_{name}"], row[f"R_per_step_{name}"] = worth["return"], worth["per_step"]
    if irl is not None:
        row["batchirl_survival"] = greedy_survival(irl, model, control, drop)
        row["tril_survival"] = greedy_survival(irl.tril, model, control, drop)
        row["irl_info"] = {"iterations": len(irl.history) - 1, "best_iteration": irl.best_iteration}
    return row


def references(controls: Sequence[str], seeds: Sequence[int], st: dict[str, Any]) -> dict[str, Any]:
    """Exact survival of the clinicians, random and the optimum per control; BC's per seed."""
    model = sepsis.load_sepsis_model()
    clin = plan.survival(model, model.expert_policy[: sepsis.N_PATIENT_STATES])
    out: dict[str, Any] = {"published": PUBLISHED, "clinicians": clin}
    survive_next = model.tx_mat[: sepsis.N_PATIENT_STATES, :, sepsis.SURVIVAL]
    for control in controls:
        optimum, _ = plan.optimal_policy(model, survive_next, 0.9999, control)
        bc = [
            bc_survival(cohort(st["n_trajectories"], s, st["drop_leaky"], control), s, model, control, st)
            for s in seeds
        ]
        out[control] = {
            "random": plan.survival(model, plan.uniform_policy(model, control)),
            "optimal": plan.survival(model, optimum),
            "bc_survival": dict(zip(map(str, seeds), bc)),
        }
    return out


def _cell(values: Sequence[float], digits: int = 3) -> str:
    mean, se = mean_se(list(values))
    return f"{mean:.{digits}f} ± {se:.{digits}f}" if len(values) > 1 else f"{mean:.{digits}f}"


def _above(a: float, b: float) -> bool:
    return a - b > 1e-9 * max(1.0, abs(b))  # a constant reward ties up to rounding: that is no ranking


def reward_tail(row: dict[str, Any]) -> str:
    """A BatchIRL row's reward tail (recorded; the clip for rows made before it was, under that default), else "-"."""
    return str(row.get("reward_tail", "clip")) if "overrides" in row else "-"


def choices(row: dict[str, Any]) -> str:
    """A BatchIRL row's reward sign and basis as ``"sign / basis"`` (else "-"). Rows made before they were recorded
    are from before "auto" read the data's cues, when it chose a cost on the quadratic basis here: their overrides,
    else those."""
    if "overrides" not in row:
        return "-"
    if "reward_sign" in row:  # the basis by its setting's name: phi is whatever feature map the IRL ran on
        return f"{row['reward_sign']} / {'quadratic' if row['reward_basis'] == 'quadratic' else 'phi'}"
    overrides = row["overrides"]
    basis = overrides.get("contrast_kwargs", {}).get("discriminator_features", "quadratic")
    return f"{overrides.get('reward_sign', 'cost')} / {basis}"


def markdown_table(rows: Sequence[dict[str, Any]], refs: dict[str, Any]) -> str:
    """One line per (control, source): survival of the R-optimal and copied policies, and the expected R ranking."""
    lines = [
        f"ICU-Sepsis, exact. Published survival: clinicians {PUBLISHED['clinicians']}, random {PUBLISHED['random']}, "
        f"optimal {PUBLISHED['optimal']}; exact here: clinicians {refs['clinicians']['survival']:.3f} "
        f"({refs['clinicians']['expected_steps']:.1f} steps). Optimal: planning on P(survive next), gamma 0.9999.",
        "",
        "| control | reward | mode | sign / basis | tail | seeds | R-optimal survival | its steps | BatchIRL policy "
        "| TRIL pi_0 | BC | random / optimal (exact) | R clinicians / random / R-optimal (per step) "
        "| clinicians > random |",
        "|---|---|---|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]

    def key(row: dict[str, Any]) -> tuple[str, str, str, str]:
        return row["control"], row["source"], row["mode"], choices(row)

    for control, source, mode, chosen in sorted({key(r) for r in rows}):
        group = [r for r in rows if key(r) == (control, source, mode, chosen)]
        ref = refs[control]
        copied = [_cell([r[k] for r in group]) if k in group[0] else "" for k in ("batchirl_survival", "tril_survival")]
        per_step = " / ".join(_cell([r[f"R_per_step_{p}"] for r in group]) for p in ("clinicians", "random", "optimal"))
        ranked = sum(_above(r["R_per_step_clinicians"], r["R_per_step_random"]) for r in group)
        survival, steps = (
            _cell([r["optimal_survival"] for r in group]),
            _cell([r["optimal_expected_steps"] for r in group], 1),
        )
        lines.append(
            f"| {control} ({N_ACTIONS[control]}) | {source} | {mode} | {chosen} | {reward_tail(group[0])} "
            f"| {len(group)} | {survival} | {steps} "
            f"| {copied[0]} | {copied[1]} | {_cell(list(ref['bc_survival'].values()))} "
            f"| {ref['random']['survival']:.3f} / {ref['optimal']['survival']:.3f} | {per_step} "
            f"| {ranked}/{len(group)} |"
        )
    return "\n".join(lines) + "\n"


def build_parser() -> argparse.ArgumentParser:
    """The benchmark's command line."""
    parser = argparse.ArgumentParser(
        prog="python -m benchmarks.sepsis_reward",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    add = parser.add_argument
    add("--controls", nargs="+", choices=plan.CONTROLS, default=list(plan.CONTROLS))
    add("--rewards", nargs="+", choices=REWARDS, default=["learned"], help="reward sources")
    add("--reward-mode", default="auto", help="mode of BatchIRL's reward (see benchmarks.transfer; auto: see above)")
    add("--baseline-mode", default="state_action+signed", help="mode of the baselines' rewards")
    add("--seeds", type=int, nargs="+", default=[0])
    add("--n-trajectories", type=int, default=10_000, help="clinician patients per cohort")
    add("--gamma", type=float, default=0.99, help="discount of the planner (BatchIRL's default gamma)")
    add("--keep-leaky", action="store_true", help="keep max_dose_vaso and input_4hourly (they leak the action)")
    add("--set", nargs="*", default=[], metavar="KEY:VALUE", help="BatchIRL overrides (source.key: one source's)")
    add("--label", default="", help="BatchIRL rows are 'SOURCE:LABEL' (give one to runs with their own --set)")
    add("--quick", action="store_true", help="smoke run: 300 patients, tiny budgets")
    add("--report-only", action="store_true", help="run nothing: tabulate every run in OUT/runs.jsonl")
    add("--out", default="benchmarks/results/sepsis_reward")
    return parser


def main(argv: list[str] | None = None) -> None:
    """Run every (control, source, seed) and write the reports."""
    args = build_parser().parse_args(argv)
    quick = {**QUICK_OVERRIDES, "red": {"n_steps": 100}} if args.quick else {}
    st: dict[str, Any] = {
        "n_trajectories": 300 if args.quick else args.n_trajectories,
        "reward_mode": args.reward_mode,
        "baseline_mode": args.baseline_mode,
        "gamma": args.gamma,
        "drop_leaky": not args.keep_leaky,
        "overrides": deep_merge(quick, parse_overrides(args.set)),
        "label": args.label,
        "controls": args.controls,
        "rewards": args.rewards,
        "seeds": args.seeds,
    }
    th.set_num_threads(1)  # the machine's cores are shared
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    rows = []
    if args.report_only:  # every run in OUT/runs.jsonl, the last of each (control, source, mode, seed)
        lines = (out / "runs.jsonl").read_text().splitlines() if (out / "runs.jsonl").is_file() else []
        latest = {(r["control"], r["source"], r["mode"], r["seed"]): r for r in map(json.loads, lines)}
        rows = [{**r, "reward_tail": reward_tail(r)} if "overrides" in r else r for r in latest.values()]
        st.update(controls=sorted({r["control"] for r in rows}), seeds=sorted({r["seed"] for r in rows}))
    else:
        with (out / "runs.jsonl").open("a") as log:  # each run as it finishes: a killed benchmark keeps its rows
            for control in args.controls:
                for source in args.rewards:
                    for seed in args.seeds:
                        rows.append(run(control, source, seed, st))
                        print(json.dumps(rows[-1]), file=log, flush=True)
                        print(json.dumps(rows[-1]), flush=True)
    refs = references(st["controls"], st["seeds"], st)
    table = markdown_table(rows, refs)
    (out / "table.md").write_text(table)
    record = {"settings": st, "references": refs, "runs": rows, "versions": versions()}
    (out / "sepsis_reward.json").write_text(json.dumps(record, indent=1) + "\n")
    print(table)
    print(f"wrote {out / 'table.md'} and {out / 'sepsis_reward.json'}")


if __name__ == "__main__":
    main()
