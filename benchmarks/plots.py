"""Reporting for the Fig. 3 grid: per-cell statistics over seeds, the markdown table, the figure, the JSON summary.

The statistics are the paper's: the mean over seeds of each run's simulator return, with one standard error
(sample standard deviation with ``ddof=1`` over ``sqrt(k)``; undefined, reported as None, for a single seed).
The normalised score is ``(R - R_random) / (R_expert - R_random)``, computed per run and then averaged.
"""

from __future__ import annotations

import json
import math
import os
import platform
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

__all__ = [
    "markdown_table",
    "mean_se",
    "plot_returns",
    "provenance",
    "references",
    "summarise",
    "write_reports",
]

# The paper draws TRIL+DSFN in red; fixed colours keep a method's line the same colour in every panel and run.
_COLOURS = {
    "batchirl": "tab:red",
    "lstd_mu": "tab:blue",
    "scirl": "tab:green",
    "tril": "tab:orange",
    "il": "tab:purple",
    "random": "tab:gray",
}


def mean_se(values: Sequence[float]) -> tuple[float, float | None]:
    """Mean and standard error ``std(ddof=1) / sqrt(k)``; the error is None for fewer than two values.

    :param values: one number per seed
    """
    arr = np.asarray(values, dtype=np.float64)
    if arr.size == 0:
        return math.nan, None
    if arr.size == 1:
        return float(arr[0]), None
    return float(arr.mean()), float(arr.std(ddof=1) / math.sqrt(arr.size))


def _number(value: Any) -> float:
    # CSV cells come back as strings, hand-built rows as numbers; empty cells are missing values.
    return math.nan if value is None or value == "" else float(value)


def summarise(rows: Iterable[dict[str, Any]]) -> list[dict[str, Any]]:
    """One entry per (env, |D_e|, method): mean ± s.e. of the return and the normalised score over seeds.

    :param rows: one dict per run with ``env``, ``n_trajectories``, ``method``, ``status``, ``return_mean``,
        ``score``, ``expert_return``, ``random_return`` and ``seconds`` (the runner's CSV rows)
    """
    groups: dict[tuple[str, int, str], list[dict[str, Any]]] = {}
    for row in rows:
        groups.setdefault((row["env"], int(row["n_trajectories"]), row["method"]), []).append(row)
    out = []
    for (env, n, method), group in sorted(groups.items()):
        ok = [r for r in group if r.get("status", "ok") == "ok"]
        ret, ret_se = mean_se([_number(r["return_mean"]) for r in ok])
        score, score_se = mean_se([_number(r["score"]) for r in ok])
        out.append(
            {
                "env": env,
                "n_trajectories": n,
                "method": method,
                "runs": len(ok),
                "failed": len(group) - len(ok),
                "return_mean": ret,
                "return_se": ret_se,
                "score_mean": score,
                "score_se": score_se,
                "seconds_mean": mean_se([_number(r["seconds"]) for r in ok])[0],
            }
        )
    return out


def references(rows: Iterable[dict[str, Any]]) -> dict[str, dict[str, float]]:
    """The expert's and the random policy's returns per env, as recorded with the runs.

    :param rows: the runner's CSV rows
    """
    out: dict[str, dict[str, float]] = {}
    for row in rows:
        if row["env"] not in out and row.get("expert_return", "") != "":
            out[row["env"]] = {"expert": _number(row["expert_return"]), "random": _number(row["random_return"])}
    return out


def _cell(entry: dict[str, Any] | None) -> str:
    if entry is None:
        return "—"
    if entry["runs"] == 0:
        return f"failed ({entry['failed']})"

    def fmt(mean: float, se: float | None, digits: int) -> str:
        return f"{mean:.{digits}f}" if se is None else f"{mean:.{digits}f} ± {se:.{digits}f}"

    text = f"{fmt(entry['return_mean'], entry['return_se'], 1)} ({fmt(entry['score_mean'], entry['score_se'], 2)})"
    return text + (f" [{entry['failed']} failed]" if entry["failed"] else "")


def markdown_table(
    summary: list[dict[str, Any]], methods: Sequence[str], refs: dict[str, dict[str, float]] | None = None
) -> str:
    """Rows env x |D_e|, one column per method: ``return mean ± s.e. (normalised score mean ± s.e.)``.

    :param summary: from :func:`summarise`
    :param methods: column order
    :param refs: from :func:`references`; adds expert and random columns
    """
    refs = refs or {}
    index = {(e["env"], e["n_trajectories"], e["method"]): e for e in summary}
    header = ["env", "\\|D_e\\|", *methods] + (["expert ref.", "random ref."] if refs else [])
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for env, n in sorted({(e["env"], e["n_trajectories"]) for e in summary}):
        cells = [env, str(n), *(_cell(index.get((env, n, m))) for m in methods)]
        if refs:
            ref = refs.get(env, {})
            cells += [f"{ref.get('expert', math.nan):.1f}", f"{ref.get('random', math.nan):.1f}"]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def provenance() -> str:
    """The hardware and library versions a figure was made with, for a line on the figure itself."""
    from benchmarks.methods import versions

    made_with = ", ".join(f"{k} {v}" for k, v in versions().items())
    return f"{platform.machine()}, {os.cpu_count()} CPUs; {made_with}"


def plot_returns(
    summary: list[dict[str, Any]],
    path: str | Path,
    methods: Sequence[str],
    refs: dict[str, dict[str, float]] | None = None,
) -> Path:
    """Fig. 3: mean return ± s.e. against |D_e| (log x axis), a panel per env, expert and random dashed.

    Built on a bare ``Figure`` (no pyplot) so the caller's matplotlib backend and open figures are untouched.

    :param summary: from :func:`summarise`
    :param path: the PNG to write
    :param methods: the lines to draw, in legend order
    :param refs: from :func:`references`
    """
    from matplotlib.figure import Figure

    refs = refs or {}
    envs = sorted({e["env"] for e in summary})
    fig = Figure(figsize=(4.6 * max(len(envs), 1), 3.8), layout="constrained")
    axes = fig.subplots(1, max(len(envs), 1), squeeze=False)[0]
    for ax, env in zip(axes, envs):
        for method in methods:
            points = sorted(
                (e for e in summary if e["env"] == env and e["method"] == method and e["runs"]),
                key=lambda e: e["n_trajectories"],
            )
            if not points:
                continue
            x = [e["n_trajectories"] for e in points]
            y = [e["return_mean"] for e in points]
            err = [e["return_se"] or 0.0 for e in points]
            ax.errorbar(x, y, yerr=err, marker="o", capsize=3, label=method, color=_COLOURS.get(method))
        if env in refs:
            ax.axhline(refs[env]["expert"], linestyle="--", color="black", linewidth=1, label="expert")
            ax.axhline(refs[env]["random"], linestyle="--", color="gray", linewidth=1, label="random policy")
        ax.set_xscale("log")
        sizes = sorted({e["n_trajectories"] for e in summary if e["env"] == env})
        ax.set_xticks(sizes, [str(s) for s in sizes])
        ax.set_title(env)
        ax.set_xlabel("|D_e| (expert trajectories)")
        ax.set_ylabel("return on the simulator")
    if envs:
        axes[0].legend(fontsize="small")
    fig.text(0.005, 0.005, provenance(), fontsize=6, color="grey")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    return path


def write_reports(out: str | Path, rows: list[dict[str, Any]], methods: Sequence[str], settings: dict[str, Any]) -> str:
    """Write ``table.md``, ``summary.json`` and ``fig3.png`` into ``out``; returns the table.

    :param out: output folder
    :param rows: one row per run of the grid (the runner leaves out rows of other configs)
    :param methods: column and line order
    :param settings: the grid's settings, recorded in the summary
    """
    from benchmarks.methods import versions

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    summary, refs = summarise(rows), references(rows)
    table = markdown_table(summary, methods, refs)
    (out / "table.md").write_text(table)
    payload = {"settings": settings, "references": refs, "summary": summary, "versions": versions()}
    (out / "summary.json").write_text(json.dumps(payload, indent=1) + "\n")
    try:
        plot_returns(summary, out / "fig3.png", methods, refs)
    except ImportError:  # matplotlib is an optional extra; the table and summary still stand
        print("matplotlib is missing: no fig3.png (pip install matplotlib)")
    return table
