"""The results pages of the smaller and later benchmarks, imported by ``gen_results.py``.

Each page function takes the ``gen_results`` module (its loaders and table helpers, bound to its paths) and returns
the page's blocks; :func:`pages` binds them. ``gen_results.py`` documents the marker format and the commands.
"""

from __future__ import annotations

import json
import statistics
from collections.abc import Callable
from functools import partial
from types import ModuleType
from typing import Any

Blocks = dict[str, str]

# Which reward each configuration of benchmarks.reward_ranking reads.
RANKING_CONFIGS = {
    "default": 'the new default (`weight_method="discriminator"`, default contrast)',
    "paper": "the paper's loop (`contrast=None`, max-margin)",
    "max_margin_contrast": "max-margin weights with the default contrast",
}


def _env_versions(env: dict[str, Any]) -> str:
    """The hardware and versions a result file's ``environment`` records."""
    hardware = f"{env['machine']} CPU, {env['cpu_count']} cores, no GPU, one torch thread"
    return f"Hardware: {hardware}. Versions: torch {env['torch']}; the file records no other versions."


def bcq_support(g: ModuleType) -> Blocks:
    """The share of held-out states where BCQ's mask keeps exactly one action."""
    data = g._load("bcq_support.json")
    groups: dict[tuple[str, int, float], list[dict[str, Any]]] = {}
    for r in data["rows"]:
        groups.setdefault((r["env"], r["n_trajectories"], r["threshold"]), []).append(r)
    rows = []
    for (env, n, thr), rs in sorted(groups.items()):
        one = statistics.mean(r["one_action"] for r in rs)
        kept = statistics.mean(r["mean_kept"] for r in rs)
        rows.append([env, n, thr, len(rs), f"{100 * one:.0f}%", f"{kept:.2f} of {rs[0]['n_actions']}"])
    header = ["env", "trajectories", "threshold", "seeds", "states with one action kept", "actions kept, mean"]
    return {"table": g._table(header, rows), "files": g._files("bcq_support.json"), "versions": g._versions(None)}


def dsfn_iterates(g: ModuleType) -> Blocks:
    """DSFN's error on one run's iterates with data rows, TRIL's model rows and the simulator's rows."""
    blocks: Blocks = {}
    files = sorted(p.name for p in (g.RESULTS / "dsfn_iterates").glob("*.json"))
    parts = []
    for name in files:
        d = g._load(f"dsfn_iterates/{name}")
        policies = list(next(iter(d["errors"].values())))
        rows = [[variant] + [g._pct(errs[p]) for p in policies] for variant, errs in d["errors"].items()]
        per_start = [
            [i, g._pct(err), sim, "yes" if term else "no", logged]
            for i, (err, sim, term, logged) in enumerate(
                zip(d["worst_per_start"], d["worst_sim_lengths"], d["worst_sim_terminated"], d["data_lengths"])
            )
        ]
        parts.append(
            f"## {d['env']}, seed {d['seed']}, {d['n_trajectories']} trajectories\n\n"
            + g._table(["DSFN variant", *policies], rows)
            + f"\n\nThe worst policy, `{d['worst']}`, start state by start state (`data` variant):\n\n"
            + g._table(["start", "error", "simulated steps", "simulated episode terminated", "logged steps"], per_start)
        )
    blocks["runs"] = "\n\n".join(parts)
    blocks["files"] = g._files(*(f"dsfn_iterates/{n}" for n in files))
    blocks["versions"] = g._versions(None)
    return blocks


def _gap(row: dict[str, str], name: str) -> str:
    """A ranking gap with its bootstrap standard error, or a dash for rows that record none."""
    if not row.get(f"gap_{name}"):
        return "-"
    return f"{float(row[f'gap_{name}']):+.4f} ({float(row[f'gap_{name}_se']):.4f})"


def _gap_spread(rows: list[dict[str, str]]) -> str:
    """How many standard errors the expert - 30%-random gap spans, least and most, over rows that record one."""
    rows = [r for r in rows if r.get("gap_expert_eps_se")]
    if not rows:
        return ""
    z = sorted((float(r["gap_expert_eps"]) / float(r["gap_expert_eps_se"]), r) for r in rows)
    low, high = z[0], z[-1]
    least = f"{low[1]['env']}, {low[1]['n_trajectories']} demonstrations, seed {low[1]['seed']}"
    return (
        f" The expert - 30%-random gap is {low[0]:.1f} ({least}) to {high[0]:.1f} standard errors, over "
        f"{low[1]['episodes']} episodes per policy."
    )


def reward_ranking(g: ModuleType) -> Blocks:
    """Mean learned reward per step of the expert, the expert with 30% random actions and a uniform random policy."""
    runs = g._rows("reward_ranking/runs.csv")
    rows = [
        [
            r["env"],
            r["n_trajectories"],
            r["seed"],
            f"`{r['config']}`",
            f"{float(r['reward_expert']):.3f}",
            f"{float(r['reward_expert_eps0.3']):.3f}",
            f"{float(r['reward_random']):.3f}",
            _gap(r, "expert_eps"),
            _gap(r, "eps_random"),
            r.get("episodes") or "10",
            "yes" if r["ranked"] == "True" else "no",
            "run" if r["source"] == "run" else "derived from the `paper` run",
        ]
        for r in sorted(runs, key=lambda r: (r["config"], r["env"], int(r["n_trajectories"]), int(r["seed"])))
    ]
    header = [
        "env",
        "demos",
        "seed",
        "config",
        "expert",
        "expert, 30% random",
        "uniform random",
        "expert - 30% (s.e.)",
        "30% - random (s.e.)",
        "episodes",
        "ranked",
        "source",
    ]
    summary = g._load("reward_ranking/summary.json")
    bar = []
    for config, s in summary.items():
        envs = sorted({r["env"] for r in runs if r["config"] == config})
        bar.append(
            f"- `{config}`, {RANKING_CONFIGS.get(config, config)}: expert > 30%-random > random in {s['ranked']} of "
            f"{s['models']} models ({', '.join(envs)}); expert > random in {s['expert_gt_random']} of {s['models']}."
            + _gap_spread([r for r in runs if r["config"] == config])
        )
    cost = g._load("reward_ranking/cost.json")
    paper_s, default_s = statistics.mean(cost["seconds"]["paper"]), statistics.mean(cost["seconds"]["default"])
    cost_line = (
        f"A default CartPole-v1 10-demonstration run took {default_s:.0f} s against {paper_s:.0f} s for "
        f"`contrast=None` ({cost['ratio_default_over_paper']:.2f}x; the bar is at most {cost['bar']}x), and the "
        f"reward derived from the `contrast=None` run differs from the default run's by at most "
        f"{cost['derived_max_abs_diff']:g}."
    )
    return {
        "table": g._table(header, rows),
        "bar": "\n".join(bar),
        "cost": cost_line,
        "files": g._files("reward_ranking/runs.csv", "reward_ranking/summary.json", "reward_ranking/cost.json"),
        "versions": g._versions(None),
    }


def dsfn_intervals(g: ModuleType) -> Blocks:
    """DSFN's nominal-90% intervals and support score against Monte Carlo."""
    s = g._load("dsfn_intervals/summary.json")
    classes = [
        [k, f"{100 * v:.0f}%", f"{100 * s['warned_by_class'][k]:.0f}%"] for k, v in s["coverage_by_class"].items()
    ]
    network = s.get("kendall_tau_network_only", {})
    taus = [
        [
            key,
            len(v),
            ", ".join(f"{t:.2f}" for t in v),
            "holds" if min(v) >= 0.8 else "fails",
            ", ".join(f"{t:.2f}" for t in network.get(key, [])),
        ]
        for key, v in sorted(s["kendall_tau"].items())
    ]
    cases = []
    for name in s["cases"]:
        env, n, seed = name.split("/")
        d = g._load(f"dsfn_intervals/{env}_n{n}_{seed}.json")
        support = [r["support"] for r in d["rows"]]
        cases.append([env, n, seed.removeprefix("seed"), len(d["rows"]), f"{min(support):.3f}", f"{max(support):.3f}"])
    pooled = s["coverage_pooled"]
    at100 = [t for key, v in s["kendall_tau"].items() if key.endswith("/100") for t in v]
    per_task = ", ".join(
        f"{key.removesuffix('/100')} {sum(v) / len(v):.2f}"
        for key, v in sorted(s["kendall_tau"].items())
        if key.endswith("/100")
    )
    bar = (
        f"- Coverage >= 85% pooled: {100 * pooled:.0f}% over {len(s['cases'])} cases: "
        f"{'holds' if pooled >= 0.85 else 'fails'}.\n"
        f"- Kendall tau >= 0.8 at 100 demonstrations, in every case: {', '.join(f'{t:.2f}' for t in at100)}: "
        f"{'holds' if at100 and min(at100) >= 0.8 else 'fails'}. Per task, the mean over its seeds: {per_task}."
    )
    accuracy = (
        f"DSFN's largest relative error on the expert is {g._pct(s['expert_rel_err_max'])}; on the "
        f"{s['tight_rows']} rows whose interval is tight it is {g._pct(s['tight_rel_err_max'])} at most "
        f"({100 * s['tight_within_10pct']:.0f}% within 10%). Interval width and support fall monotonically with the "
        f"share of random actions in {100 * s['monotone_width']:.0f}% / {100 * s['monotone_support']:.0f}% of "
        f"cases. The interval and the model walks together cost {s['cost_ratio_median']:.3f}x the time of "
        f"`evaluate` without them (median; worst {s['cost_ratio_max']:.3f}x)."
    )
    costs = sorted(p.name for p in (g.RESULTS / "dsfn_intervals").glob("cost_*.json"))
    for name in costs:
        c = g._load(f"dsfn_intervals/{name}")
        accuracy += (
            f"\n\nSide by side in one process (`benchmarks.dsfn_cost`, {c['env']}, {c['n_trajectories']} "
            f"demonstrations, seed {c['seed']}): the policy set costs {c['plain_seconds']:.1f} s of `evaluate` "
            f"without the walks and {c['walking_seconds']:.1f} s with them, the ensemble's fit "
            f"({c['dynamics_fit_seconds']:.1f} s) included: {c['ratio']:.2f}x."
        )
    files = [f"dsfn_intervals/{c[0]}_n{c[1]}_seed{c[2]}.json" for c in cases] + [f"dsfn_intervals/{n}" for n in costs]
    return {
        "bar": bar,
        "classes": g._table(["policy class", "coverage", "LowSupportWarning fired"], classes),
        "tau": g._table(["env / demos", "seeds", "Kendall tau", "tau >= 0.8", "network's estimate alone"], taus),
        "accuracy": accuracy,
        "cases": g._table(["env", "demos", "seed", "policies", "support, lowest", "support, highest"], cases),
        "files": g._files("dsfn_intervals/summary.json", *files),
        "versions": g._versions(None),
    }


def scale(g: ModuleType) -> Blocks:
    """BatchIRL's time, memory and score on CartPole data tiled to 2e5-1e7 transitions, against the issue's bars."""
    d, big = g._load("scale/scale.json"), g._load("scale/scale_1e7.json")
    rows = [*d["rows"], *big["rows"]]

    def cells(r: dict[str, Any]) -> list[Any]:
        return [
            f"{r['transitions']:,}",
            r["trajectories"],
            f"{r['learn_seconds']:.1f} s",
            f"{r['learn_cpu_seconds']:.1f} s",
            f"{r['end_to_end_seconds']:.1f} s",
            r["iterations"],
            f"{r['peak_rss_mb']:,.0f} MB",
            f"{r['score']:.3f}",
            f"{max(r['load_average']):.1f}",
        ]

    def row(n: int) -> dict[str, Any]:
        return next(r for r in rows if r["transitions"] == n)

    small, large, reference = row(1_000_000), row(10_000_000), row(50_000)
    same = all(r["score"] == reference["score"] for r in rows)
    ok_small = small["learn_seconds"] <= 240 and small["peak_rss_mb"] <= 2000 and small["score"] >= 1.0
    ok_large = large["end_to_end_seconds"] <= 45 * 60 and large["peak_rss_mb"] <= 12_000 and large["score"] >= 1.0
    bar = (
        f"- 1e6 transitions: `learn()` in <= 240 s, peak RSS <= 2 GB, score 1.000: {small['learn_seconds']:.1f} s, "
        f"{small['peak_rss_mb']:,.0f} MB, {small['score']:.3f}: {'holds' if ok_small else 'fails'}.\n"
        f"- 1e7 transitions: end to end (data, `learn()`, scoring) in <= 45 min, peak RSS <= 12 GB, score 1.000: "
        f"{large['end_to_end_seconds'] / 60:.1f} min, {large['peak_rss_mb']:,.0f} MB, {large['score']:.3f}: "
        f"{'holds' if ok_large else 'fails'}.\n"
        f"- the score against the {reference['trajectories']} trajectories untiled ({reference['score']:.3f}): "
        f"{'the same at every size' if same else 'it moves with the size'}."
    )
    header = ["transitions", "trajectories", "`learn()` wall", "`learn()` CPU", "end to end", "iterations"]
    return {
        "table": g._table([*header, "peak RSS", "score", "load average"], [cells(r) for r in rows]),
        "bar": bar,
        "files": g._files("scale/scale.json", "scale/scale_1e7.json"),
        "versions": _env_versions(d["environment"]),
    }


def sepsis_reward(g: ModuleType) -> Blocks:
    """Exact ICU-Sepsis survival of the policy that is optimal for the learned reward."""
    d = g._load("sepsis_reward/sepsis_reward.json")
    s, ref = d["settings"], d["references"]
    learned: dict[tuple[str, str], list[dict[str, Any]]] = {}
    for r in d["runs"]:
        if r["source"].split(":")[0] == "learned":
            learned.setdefault((r["control"], r["source"]), []).append(r)
    clin = ref["clinicians"]["survival"]

    def name(r: dict[str, Any]) -> str:
        over = r.get("overrides") or {}
        tail = f", the {r['reward_tail']} tail"
        return f"`{r['source']}` ({json.dumps(over)}{tail})" if over else f"`{r['source']}` (the defaults{tail})"

    def line(c: str, rows: list[dict[str, Any]]) -> str:
        rows = sorted(rows, key=lambda r: r["seed"])
        survival = [r["optimal_survival"] for r in rows]
        mean = statistics.fmean(survival)
        seeds = ", ".join(f"{v:.3f}" for v in survival)
        per_step = [(r["R_per_step_clinicians"], r["R_per_step_random"]) for r in rows]
        return (
            f"- {c} ({'all 25 actions' if c == 'joint' else 'the paper 5'}), {name(rows[0])}: the `R_w`-optimal "
            f"policy survives {mean:.3f} over {len(rows)} seed(s) ({seeds}; "
            f"{'every seed at or above' if min(survival) >= clin else 'not every seed at or above'} the clinicians' "
            f"{clin:.3f}; random {ref[c]['random']['survival']:.3f}); `R_w` per step, clinicians / random: "
            + ", ".join(f"{a:.4f} / {b:.4f}" for a, b in per_step)
            + f"; trained in {statistics.fmean(r['train_seconds'] for r in rows):.0f} s on average."
        )

    facts = "\n".join(line(c, rows) for (c, _), rows in sorted(learned.items()))
    settings = (
        f"Cohort of {s['n_trajectories']:,} patients, seed {', '.join(map(str, s['seeds']))}, discount {s['gamma']}"
        + (", leaky features dropped" if s["drop_leaky"] else "")
        + "."
    )
    return {
        "settings": settings,
        "facts": facts,
        "cues": _data_cues(g),
        "table": g._md_table("sepsis_reward/table.md"),
        "files": g._files("sepsis_reward/sepsis_reward.json", "data_cues.json"),
        "versions": g._versions(d.get("versions")),
    }


def _data_cues(g: ModuleType) -> str:
    """The two cues "auto" reads, per task: their ranges over the datasets and the choices they make."""
    d = g._load("data_cues.json")
    tasks: dict[str, list[dict[str, Any]]] = {}
    for r in d["rows"]:
        tasks.setdefault(r["task"], []).append(r)

    def span(values: list[float], digits: int) -> str:
        return f"{min(values):.{digits}f}-{max(values):.{digits}f}" if values else "- (nothing ends)"

    def chosen(rows: list[dict[str, Any]], key: str) -> str:
        now, before = sorted({r[key] for r in rows}), sorted({r[f"{key}_before"] for r in rows})
        return ", ".join(now) + ("" if now == before else f" (the first rules: {', '.join(before)})")

    rows = [
        [
            task,
            f"{len(rs)} ({', '.join(str(n) for n in sorted({r['demos'] for r in rs}))} demos)",
            span([r["ending_auc"] for r in rs if r["ending_auc"] is not None], 3),
            chosen(rs, "sign"),
            span([r["action_effect_ratio"] for r in rs], 2),
            chosen(rs, "basis"),
        ]
        for task, rs in tasks.items()
    ]
    t = d["thresholds"]
    return (
        f"Thresholds: an ending is a goal at a held-out AUC of at least {t['goal_auc']}, actions steer at an "
        f"effect ratio of at least {t['steer_ratio']}.\n\n"
        + g._table(["data", "datasets", "ending AUC", "sign", "action effect ratio", "discriminator basis"], rows)
    )


_BASELINES = ("paper_loop", "lstd_mu", "scirl", "red", "bc")


def _fixed_horizon_line(target: str, agent: str, rows: dict[str, dict[str, Any]]) -> str:
    """One bar line for one target and agent at 100 demonstrations: the learned reward against the true reward
    (within 0.05, and >= 0.9 on CartPole and Acrobot; on a changed-dynamics variant within 0.1 and above the copied
    TRIL policy), the sign-only control (<= 0.2), the opposite constant where it was run, and every baseline reward
    that was run."""
    task = target.removeprefix("sb3_batchirl/FixedHorizon")
    variant = task not in ("CartPole-v1", "MountainCar-v0", "Acrobot-v1")
    true, sign, learned, copied = (rows.get(k) for k in ("true", "sign", "learned", "copied"))
    parts = [f"- {task}, {agent.upper()}:"]
    if learned is not None:
        demo, rand = learned["reward_demo"], learned["reward_random"]
        parts.append(
            f"learned {learned['score']:.3f} over {learned['seeds']} seed(s) ({learned['n_demos']} demonstrations; "
            f"per step it pays the demonstrations {demo:.2f}, a random policy {rand:.2f})"
        )
    if true is not None:
        parts.append(f"true reward {true['score']:.3f} over {true['seeds']}")
        if learned is not None:
            gap, tol = true["score"] - learned["score"], 0.1 if variant else 0.05
            parts.append(f"gap {gap:+.3f}: {'holds' if gap <= tol else 'fails'} (bar: within {tol})")
    if learned is not None and copied is not None:
        above = learned["score"] > copied["score"]
        parts.append(f"copied TRIL policy {copied['score']:.3f}: {'above' if above else 'not above'} it")
    if learned is not None and not variant and task.startswith(("CartPole", "Acrobot")):
        parts.append(f">= 0.9: {'holds' if learned['score'] >= 0.9 else 'fails'}")
    if sign is not None:
        within = "<=" if sign["score"] <= 0.2 else ">"
        parts.append(f"sign-only control {sign['score']:.3f} over {sign['seeds']} ({within} 0.2)")
    if "antisign" in rows:
        parts.append(f"the opposite constant {rows['antisign']['score']:.3f} over {rows['antisign']['seeds']}")
    ran = [b for b in _BASELINES if b in rows]
    if ran and learned is not None:
        beaten = [b for b in ran if learned["score"] > rows[b]["score"]]
        scores = ", ".join(f"{b} {rows[b]['score']:.3f}" for b in ran)
        parts.append(f"baselines {scores}: above {len(beaten)} of {len(ran)}")
    return parts[0] + " " + "; ".join(parts[1:]) + "."


def transfer_fixed_horizon(g: ModuleType) -> Blocks:
    """Agents trained without early ends, scored by the original task's true return: each target and agent's learned
    reward (the default's ``learned_reward``, mode ``state_action``, 100 demonstrations) against its true reward, its
    sign control, the copied TRIL policy and the baseline rewards."""
    summary = g._load("transfer_fixed_horizon/summary.json")["summary"]
    groups: dict[tuple[str, str], dict[str, dict[str, Any]]] = {}
    copied: dict[str, dict[str, dict[str, Any]]] = {}
    for row in summary:
        if row["condition"] == "learned" and row["reward_mode"] != "state_action":
            continue  # other modes of the learned reward stay in the table only
        if row["condition"] != "true" and row["n_demos"] != 100:
            continue  # the bar is at 100 demonstrations; 10 stay in the table
        if row["condition"] == "copied":  # the copied policy needs no agent: every agent's line compares with it
            copied.setdefault(row["target"], {}).update({row["agent"]: row})
            continue
        groups.setdefault((row["target"], row["agent"]), {})[row["condition"]] = row
    for (target, _), rows in groups.items():
        if "tril" in copied.get(target, {}):
            rows["copied"] = copied[target]["tril"]
    bar = "\n".join(_fixed_horizon_line(t, a, rows) for (t, a), rows in sorted(groups.items()) if "learned" in rows)
    return {
        "bar": bar,
        "table": g._md_table("transfer_fixed_horizon/table.md"),
        "tail": g._md_table("transfer_reward_tail/table.md"),
        "figure": g._figure("transfer_fixed_horizon/transfer.png", "fixed-horizon transfer"),
        "files": g._files(
            "transfer_fixed_horizon/summary.json",
            "transfer_fixed_horizon/runs.csv",
            "transfer_reward_tail/summary.json",
            "transfer_reward_tail/runs.csv",
        ),
        "versions": g._versions(None),
    }


def _span(values: list[float]) -> str:
    low, high = min(values), max(values)
    return f"{low:.2f}" if f"{low:.2f}" == f"{high:.2f}" else f"{low:.2f} to {high:.2f}"


def contrast_diagnostics(g: ModuleType) -> Blocks:
    """The default reward on the model's contrast roll-outs, on simulator roll-outs, and the model's terminations."""
    d = g._load("contrast_diagnostics/summary.json")
    facts = []

    def group(r: dict[str, Any]) -> tuple[str, str, str, int]:
        others = {k: v for k, v in r["overrides"].items() if k != "reward_tail"}  # the tail is its own field
        return r["env"], json.dumps(others, sort_keys=True), r["reward_tail"], r.get("episodes") or 0

    default_tail = d["settings"]["default_reward_tail"]
    for env, over, tail, episodes in sorted(
        {group(r) for r in d["rows"]}, key=lambda k: (k[0], k[1] != "{}", k[2] != default_tail, k)
    ):
        rows = [r for r in d["rows"] if group(r) == (env, over, tail, episodes)]
        seeds = ", ".join(sorted({f"{r['n_demos']}/{r['seed']}" for r in rows}))
        what = (
            "the defaults"
            if over == "{}" and tail == default_tail
            else ", ".join([f"`{over}`"] * (over != "{}") + [f"the {tail} tail"] * (tail != default_tail))
        )
        line = (
            f"- {env}, {what}, {len(rows)} model(s) (demonstrations/seed "
            f"{seeds}): ordered on the model's roll-outs in {sum(r['model_ordered'] for r in rows)}"
        )
        if "sim_expert" in rows[0]:
            line += f", on the simulator ({episodes} episodes per policy) in {sum(r['sim_ordered'] for r in rows)}"
        if "fh_expert" in rows[0]:
            line += f", at a fixed horizon in {sum(r['fh_ordered'] for r in rows)}"
        aucs = [r["auc_random"] for r in rows]
        t = [r["terminations"] for r in rows]
        line += (
            f"; AUC of the demonstrations' steps against random's {_span(aucs)}; the model calls "
            f"{statistics.fmean(x['held_out_predicted'] for x in t):.3f} of held-out transitions terminal, against "
            f"{statistics.fmean(x['held_out_true'] for x in t):.3f} in truth."
        )
        facts.append(line)
    return {
        "facts": "\n".join(facts),
        "table": g._md_table("contrast_diagnostics/table.md"),
        "transfer": g._md_table("transfer_initial_share/table.md"),
        "files": g._files(
            "contrast_diagnostics/summary.json",
            "contrast_diagnostics/runs.jsonl",
            "transfer_initial_share/summary.json",
            "transfer_initial_share/runs.csv",
        ),
        "versions": g._versions(d.get("versions")),
    }


def pages(g: ModuleType) -> dict[str, Callable[[], Blocks]]:
    """The page functions of this module, bound to ``gen_results`` (``g``)."""
    fns = (
        bcq_support,
        dsfn_iterates,
        reward_ranking,
        transfer_fixed_horizon,
        sepsis_reward,
        dsfn_intervals,
        scale,
        contrast_diagnostics,
    )
    return {fn.__name__: partial(fn, g) for fn in fns}
