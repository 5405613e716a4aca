"""Write the docs' results pages (``docs/results/*.md``) from the benchmarks' result files.

Every number and figure on a results page comes from ``benchmarks/results/`` (tables ``.md``, raw ``.json`` and
``.csv``, figures ``.png``); the prose around them lives in ``docs/results_text/<page>.md``, where a line
``<!-- gen: NAME -->`` marks where the block ``NAME`` that this script builds goes. A marker with no block, or a block
with no marker, is an error, so a page cannot silently lose a table.

The docs build runs this (``conf.py`` calls :func:`write_pages`). The pages are committed too, so they read on a
code host without a docs build; ``python docs/gen_results.py --check`` fails when a committed page is stale.

    python docs/gen_results.py            # rewrite docs/results/*.md
    python docs/gen_results.py --check    # exit 1 if any page differs from what the result files give
"""

from __future__ import annotations

import argparse
import csv
import json
import re
import statistics
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

DOCS = Path(__file__).resolve().parent
ROOT = DOCS.parent
RESULTS = ROOT / "benchmarks" / "results"
TEXT = DOCS / "results_text"
OUT = DOCS / "results"
# From a page in docs/results/ to a file in benchmarks/results/ (works in Sphinx and on a code host alike).
REL = "../../benchmarks/results"
# Every committed result was measured on the project's machine; speed.json records it, the others do not.
HARDWARE = "a 2-core x86_64 CPU, no GPU, one torch thread per process"
MARKER = re.compile(r"^<!-- gen: ([a-z0-9_]+) -->$")

Blocks = dict[str, str]


def _load(path: str) -> Any:
    """Parse ``benchmarks/results/<path>`` as JSON."""
    return json.loads((RESULTS / path).read_text())


def _rows(path: str) -> list[dict[str, str]]:
    """Read ``benchmarks/results/<path>`` as CSV rows."""
    with (RESULTS / path).open(newline="") as f:
        return list(csv.DictReader(f))


def _md_table(path: str) -> str:
    """The markdown table of a results ``.md`` file, and any text around it, as the benchmark wrote it."""
    return (RESULTS / path).read_text().strip()


def _table(header: list[str], rows: list[list[Any]]) -> str:
    """A GitHub-flavoured markdown table (MyST reads the same syntax)."""
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(str(c).replace("|", "\\|") for c in row) + " |" for row in rows]
    return "\n".join(lines)


def _figure(path: str, alt: str) -> str:
    """An image of ``benchmarks/results/<path>``."""
    return f"![{alt}]({REL}/{path})"


def _files(*paths: str) -> str:
    """The raw result files a page is built from, as links."""
    return "Built from " + ", ".join(f"[`benchmarks/results/{p}`]({REL}/{p})" for p in paths) + "."


def _versions(versions: dict[str, str] | None) -> str:
    """One line with the hardware and, where the file records them, the library versions."""
    if not versions:
        return f"Hardware: {HARDWARE}. The result files record no library versions."
    listed = ", ".join(f"{k} {v}" for k, v in versions.items())
    return f"Hardware: {HARDWARE}. Versions: {listed}."


def _pm(mean: float, se: float | None, digits: int = 3) -> str:
    """``mean ± se``, or the mean alone where the standard error is undefined."""
    return f"{mean:.{digits}f}" if se is None else f"{mean:.{digits}f} ± {se:.{digits}f}"


def _pct(x: float) -> str:
    """A relative error as a percentage, two significant figures."""
    return f"{100 * x:.2g}%" if x < 0.1 else f"{100 * x:.0f}%"


def quality() -> Blocks:
    """BatchIRL and TRIL scores over seeds, and, where the runs checked it, DSFN's error against Monte Carlo."""
    data = _load("quality.json")
    checked = all("dsfn_expert_max" in s for s in data["summary"])
    header = ["env", "trajectories", "BatchIRL", "TRIL", "BatchIRL - TRIL", "seconds per run"]
    if checked:
        header += ["DSFN error, expert", "DSFN error, worst of pi_0 and iterates"]
    rows = []
    for s in sorted(data["summary"], key=lambda s: (s["env"], -s["n_trajectories"])):
        row = [
            s["env"],
            s["n_trajectories"],
            _pm(s["score_batchirl"], s["score_batchirl_se"]),
            _pm(s["score_tril"], s["score_tril_se"]),
            f"{s['score_batchirl'] - s['score_tril']:+.3f}",
            f"{s['seconds']:.0f}",
        ]
        if checked:
            row += [_pct(s["dsfn_expert_max"]), _pct(s["dsfn_policies_max"])]
        rows.append(row)
    seeds = sorted({r["seed"] for r in data["runs"]})
    worst = min(s["score_batchirl"] - s["score_tril"] for s in data["summary"])
    return {
        "table": _table(header, rows),
        "within": _quality_dsfn_within(data["runs"]) if checked else _QUALITY_UNCHECKED,
        "settings": (
            f"Seeds {', '.join(map(str, seeds))}; {len(data['runs'])} runs, default config. The smallest "
            f"BatchIRL - TRIL over the cells is {worst:+.3f} (bar: >= -0.02)."
        ),
        "files": _files("quality.json"),
        "versions": _versions(None),
    }


_QUALITY_UNCHECKED = (
    "These runs were made with `--no-dsfn-check`, so this page has no DSFN errors. DSFN against Monte Carlo at the "
    "default configuration (the expert, `pi_0`, every iterate, the expert with random actions and uniform random, "
    "for 30 models) is on [the DSFN intervals page](dsfn_intervals.md)."
)


def _quality_dsfn_within(runs: list[dict[str, Any]]) -> str:
    """Per env, how many of pi_0 and the iterates DSFN estimates within 10 % (10 trajectories)."""
    within = []
    for env in sorted({r["env"] for r in runs}):
        errs = [
            e
            for r in runs
            if r["env"] == env and r["n_trajectories"] == 10
            for k, e in r["dsfn_rel_error"].items()
            if k != "expert"
        ]
        if errs:
            share = sum(e <= 0.1 for e in errs) / len(errs)
            within.append([env, len(errs), f"{100 * share:.0f}%", _pct(statistics.median(errs)), _pct(max(errs))])
    return _table(["env", "policies", "within 10%", "median error", "worst error"], within)


def speed() -> Blocks:
    """Update throughput against SB3 and a bare loop, and BatchIRL end to end at growing data sizes."""
    d = _load("speed.json")
    t = d["throughput"]
    names = [
        ("SB3 `DQN.train` (its replay buffer holding our data)", "sb3_dqn_train", None),
        ('OfflineDDQN, `behaviour="none"`', "offline_ddqn_none", "bare_ddqn_none"),
        ('OfflineDDQN, `behaviour="bcq"` (default)', "offline_ddqn_bcq", "bare_ddqn_bcq"),
        ('DSFN, `mode="plain"` (the paper\'s Eqn. 2)', "dsfn_plain", "bare_dsfn_plain"),
        ('DSFN, `mode="robust"` (default)', "dsfn_robust", "bare_dsfn_robust"),
    ]
    rows = []
    for label, key, bare in names:
        vs_bare = "" if bare is None else f"{t[key] / t[bare]:.2f} (bare: {t[bare]:.0f})"
        rows.append([label, f"{t[key]:.0f}", f"{t[key] / t['sb3_dqn_train']:.2f}", vs_bare])
    e2e = [
        [
            f"{r['n_trajectories']}",
            f"{r['transitions']:,}",
            f"{r['seconds']:.0f} s",
            f"{r['tril_seconds']:.0f} s",
            r["iterations"],
            f"{r['seconds_per_iteration']:.1f}",
            f"{r['score']:.3f}",
            f"{r['peak_rss_mb']:,.0f} MB",
        ]
        for r in d["end_to_end"]
    ]
    env = d["environment"]
    hardware = (
        f"Hardware: {env['machine']} CPU, {env['cpu_count']} cores, no GPU, {env['torch_threads']} torch thread. "
        f"Versions: torch {env['torch']}, stable-baselines3 {env['stable_baselines3']}, Python {env['python']}."
    )
    fit = d["bcq_behaviour_fit_seconds"]
    e2e_header = ["trajectories", "transitions", "wall time", "TRIL", "IRL iterations", "seconds per iteration"]
    return {
        "throughput": _table(["update", "updates/s", "vs SB3 `DQN.train`", "vs a bare PyTorch loop"], rows),
        "behaviour_fit": f"The one-off behaviour fit before BCQ's Q-learning took {fit:.1f} s.",
        "end_to_end": _table([*e2e_header, "score", "peak RSS"], e2e),
        "files": _files("speed.json"),
        "versions": hardware,
    }


def grid() -> Blocks:
    """The Fig. 3 grid: its table and figure, and the claims checked cell by cell."""
    d = _load("grid/summary.json")
    score = {(s["env"], s["n_trajectories"], s["method"]): s for s in d["summary"]}
    cells = sorted({(env, n) for env, n, _ in score})
    loss = {c: score[(*c, "batchirl")]["score_mean"] - score[(*c, "tril")]["score_mean"] for c in cells}
    near_tril = [c for c in cells if c[1] >= 10]
    held = [c for c in near_tril if abs(loss[c]) <= 0.05]
    gap = max(abs(loss[c]) for c in near_tril)
    # The policy side must not get worse than the warm start it begins from (BatchIRL >= TRIL - 0.02, every cell)
    kept = [c for c in cells if loss[c] >= -0.02]
    worst = min(loss, key=lambda c: loss[c])
    above = [
        c
        for c in cells
        if all(score[(*c, "batchirl")]["score_mean"] >= score[(*c, m)]["score_mean"] for m in ("lstd_mu", "scirl"))
    ]
    runs = _rows("grid/runs.csv")
    hours = sum(float(r["seconds"] or 0) for r in runs if r["status"] == "ok") / 3600
    s = d["settings"]
    checks = (
        f"- BatchIRL within 0.05 of TRIL at |D_e| >= 10: holds in {len(held)} of {len(near_tril)} cells "
        f"(largest gap {gap:.2f}).\n"
        f"- BatchIRL >= TRIL - 0.02 (no loss on the policy side): holds in {len(kept)} of {len(cells)} cells "
        f"(least BatchIRL - TRIL {loss[worst]:+.3f}, {worst[0]} at {worst[1]}).\n"
        f"- BatchIRL at or above both LSTD-mu and SCIRL: holds in {len(above)} of {len(cells)} cells"
        + (f" ({', '.join(f'{e} at {n}' for e, n in above)})." if above else ".")
    )
    settings = (
        f"Envs {', '.join(s['envs'])}; |D_e| in {{{', '.join(map(str, s['sizes']))}}}; methods "
        f"{', '.join(s['methods'])}; seeds {', '.join(map(str, s['seeds']))}; {s['episodes']} scoring episodes "
        "per run; "
        f"baselines on `{s['baseline_features']}` features. {len(runs)} runs in `runs.csv`, "
        f"{hours:.1f} hours of training and scoring in all (the runs' wall times)."
    )
    return {
        "settings": settings,
        "table": _md_table("grid/table.md"),
        "figure": _figure("grid/fig3.png", "Fig. 3: normalised score against the number of trajectories"),
        "checks": checks,
        "files": _files("grid/summary.json", "grid/runs.csv"),
        "versions": _versions(d.get("versions")),
    }


def clinical() -> Blocks:
    """ICU-Sepsis Table 1 and Fig. 4."""
    d = _load("clinical/clinical.json")
    s = d["settings"]
    data = s["data"]
    settings = (
        f"One cohort of {data['n_trajectories']:,} simulated patients (data seed {data['data_seed']}"
        + (", leaky features dropped" if data["drop_leaky"] else "")
        + f"); seeds {', '.join(map(str, s['seeds']))}, each splitting it "
        + "/".join(f"{round(100 * x)}" for x in s["split"])
        + f" by patient; baselines on `{s['baseline_features']}` features."
    )
    return {
        "settings": settings,
        "table": _md_table("clinical/table.md"),
        "figure": _figure("clinical/reward_fig4.png", "Fig. 4: the learned reward against vital signs"),
        "files": _files("clinical/clinical.json"),
        "versions": _versions(d.get("versions")),
    }


def _transfer_cell(summary: list[dict[str, Any]], target: str, condition: str, agent: str, n: int | None) -> str:
    """The score ± s.e. of one (target, condition, agent, |D_e|) cell of ``summary_all.json``, or "not run"."""
    for s in summary:
        mode_ok = s["reward_mode"] in ("-", "true", "state_action+signed")
        n_ok = n is None or s["n_demos"] == n
        if s["target"] == target and s["condition"] == condition and s["agent"] == agent and mode_ok and n_ok:
            return f"{s['score']:.2f}" if condition == "copied" else _pm(s["score"], s["score_se"], 2)
    return "not run"


def _default_in_original_tasks() -> str:
    """Per task and agent: the default ``learned_reward`` (100 demonstrations, as users get it) against the true
    reward, in the original tasks."""
    summary = _load("transfer_original/summary.json")["summary"]
    lines = []
    for t in ("CartPole-v1", "MountainCar-v0", "Acrobot-v1"):
        for agent in ("ppo", "dqn"):
            got = {s["condition"]: s for s in summary if s["target"] == t and s["agent"] == agent}
            if "learned" in got and "true" in got:
                learned, true = got["learned"]["score"], got["true"]["score"]
                lines.append(f"- {t}, {agent.upper()}: learned {learned:.3f}, true reward {true:.3f}.")
    return "\n".join(lines)


def transfer() -> Blocks:
    """Fresh agents trained on the learned reward, on the original tasks and on changed dynamics."""
    summary = _load("transfer/summary_all.json")["summary"]
    runs = _rows("transfer/runs.csv")
    family = ("CartPole", "MountainCar", "Acrobot")
    # Original tasks first, then the variants, each in the paper's order of the three tasks.
    targets = sorted(
        {r["target"] for r in runs},
        key=lambda t: ("/" in t, next((i for i, f in enumerate(family) if f in t), len(family)), t),
    )
    rows = []
    for t in targets:
        cells = [
            " / ".join(_transfer_cell(summary, t, "copied", "tril", n) for n in (10, 100)),
            " / ".join(_transfer_cell(summary, t, "learned", "ppo", n) for n in (10, 100)),
            " / ".join(_transfer_cell(summary, t, "learned", "dqn", n) for n in (10, 100)),
            " / ".join(_transfer_cell(summary, t, "true", a, None) for a in ("ppo", "dqn")),
        ]
        rows.append([t, *cells])
    header = ["target env", "copied TRIL, 10 / 100 demos", "PPO on `R_w`, 10 / 100", "DQN on `R_w`, 10 / 100"]
    header.append("PPO / DQN on the true reward")
    # The bar: an agent on R_w from 100 demonstrations reaching 0.9 of the expert on the original task.
    bar = []
    for t in (t for t in targets if "/" not in t):
        got = [
            (s["agent"], s["score"])
            for s in summary
            if s["target"] == t
            and s["condition"] == "learned"
            and s["n_demos"] == 100
            and s["reward_mode"] == "state_action+signed"
        ]
        best = max((sc for _, sc in got), default=float("nan"))
        listed = ", ".join(f"{a.upper()} {sc:.2f}" for a, sc in got)
        bar.append(f"- {t}: {listed}: {'holds' if best >= 0.9 else 'fails'}.")
    # One BatchIRL model per (task, |D_e|, seed): does its R_w rank the demonstrations above a random policy?
    models = {
        (r["env"], r["n_demos"], r["seed"]): (float(r["reward_demo"]), float(r["reward_random"]))
        for r in runs
        if r["condition"] == "learned"
        and r["target"] == r["env"]
        and r["reward_mode"] == "state_action+signed"
        and r["reward_demo"]
    }
    wrong = sum(demo < rand for demo, rand in models.values())
    ranking = (
        f"In {wrong} of the {len(models)} BatchIRL models behind this table (task x |D_e| x seed), a random policy "
        "gets more learned reward per step than the demonstrations do."
    )
    return {
        "table": _table(header, rows),
        "bar": "\n".join(bar),
        "ranking": ranking,
        "default": _default_in_original_tasks(),
        "default_table": _md_table("transfer_original/table.md"),
        "figure": _figure("transfer/transfer_all.png", "reward transfer on every task"),
        "modes": _md_table("transfer/table_modes_cartpole.md"),
        "modes_figure": _figure("transfer/transfer_modes_cartpole.png", "reward modes on CartPole-v1"),
        "all": _md_table("transfer/table_all.md"),
        "files": _files(
            "transfer/summary_all.json",
            "transfer/runs.csv",
            "transfer_original/summary.json",
            "transfer_original/runs.csv",
        ),
        "versions": _versions(None),
    }


PAGES: dict[str, Callable[[], Blocks]] = {
    "quality": quality,
    "grid": grid,
    "transfer": transfer,
    "clinical": clinical,
    "speed": speed,
}
# The other benchmarks' pages live beside this script (it is not a package, so its folder goes on the path).
sys.path.insert(0, str(DOCS))
PAGES.update(__import__("gen_results_more").pages(sys.modules[__name__]))

HEADER = "<!-- Generated by docs/gen_results.py: edit docs/results_text/{name}.md, not this file -->\n"


def render(name: str) -> str:
    """The page ``name``: its prose with every marker replaced by its generated block."""
    blocks = PAGES[name]()
    used: set[str] = set()
    out = []
    for line in (TEXT / f"{name}.md").read_text().splitlines():
        m = MARKER.match(line.strip())
        if m is None:
            out.append(line)
            continue
        if m.group(1) not in blocks:
            raise KeyError(f"docs/results_text/{name}.md: no block {m.group(1)!r}; known: {sorted(blocks)}")
        used.add(m.group(1))
        indent = line[: len(line) - len(line.lstrip())]  # a block inside a list item keeps the item's indent
        out.append("\n".join(indent + b if b else b for b in blocks[m.group(1)].splitlines()))
    if unused := sorted(set(blocks) - used):
        raise KeyError(f"docs/results_text/{name}.md does not place the blocks {unused}: add <!-- gen: NAME --> lines")
    return HEADER.format(name=name) + "\n".join(out).rstrip() + "\n"


def write_pages(check: bool = False) -> list[str]:
    """Write (or, with ``check``, compare) every results page; return the names of pages that differ."""
    OUT.mkdir(exist_ok=True)
    stale = []
    for name in PAGES:
        page, text = OUT / f"{name}.md", render(name)
        if not page.exists() or page.read_text() != text:
            stale.append(name)
            if not check:
                page.write_text(text)
    return stale


def main(argv: list[str] | None = None) -> int:
    """Command-line entry: rewrite the pages, or check that the committed ones are current."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--check", action="store_true", help="write nothing; exit 1 if a page is stale")
    args = parser.parse_args(argv)
    stale = write_pages(check=args.check)
    if args.check and stale:
        print(f"stale results pages: {', '.join(stale)}; run `python docs/gen_results.py` and commit docs/results/")
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
