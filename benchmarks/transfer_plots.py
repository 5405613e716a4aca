"""Bookkeeping of the reward-transfer benchmark (:mod:`benchmarks.transfer`): CSV, runs, reports.

The CSV has one row per run, appended as runs finish; a run whose identity (env, target, |D_e|, seed, agent,
condition, reward mode, config hash) is already there is skipped, so an interrupted benchmark resumes. The reports
are a markdown table (mean ± standard error over seeds of the normalised true return) and a figure per target env:
bars for the agents trained on the learned reward, dashed lines for the agents trained on the true reward, and
markers for the copied policies (TRIL's ``pi_0``, BatchIRL's own).
"""

from __future__ import annotations

import csv
import json
import math
import multiprocessing
from collections.abc import Callable, Iterable, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from pathlib import Path
from typing import Any

import numpy as np

from benchmarks import grid
from benchmarks.plots import provenance

FIELDS = (
    "env",
    "target",
    "n_demos",
    "seed",
    "agent",
    "condition",
    "reward_mode",
    "config_hash",
    "status",
    "return_mean",
    "return_std",
    "episodes",
    "score",
    "expert_return",
    "random_return",
    "timesteps",
    "seconds",
    "irl_seconds",
    "reward_demo",
    "reward_random",
    "error",
    "config",
    "finished_at",
)
RowKey = tuple[str, str, int, int, str, str, str, str]
_GROUP = ("target", "condition", "agent", "reward_mode", "n_demos")


def row_key(row: dict[str, Any]) -> RowKey:
    """A CSV row's identity, comparable with :attr:`~benchmarks.transfer.Job.key`."""
    return (
        row["env"],
        row["target"],
        int(row["n_demos"]),
        int(row["seed"]),
        row["agent"],
        row["condition"],
        row["reward_mode"],
        row["config_hash"],
    )


def read_rows(path: str | Path) -> list[dict[str, str]]:
    """The rows of a results CSV (empty when it does not exist)."""
    path = Path(path)
    if not path.is_file():
        return []
    with path.open(newline="") as fh:
        return list(csv.DictReader(fh))


def finished_keys(rows: Iterable[dict[str, Any]], retry_failed: bool = False) -> set[RowKey]:
    """Identities of the runs already done (failed runs count, unless ``retry_failed``: errors are deterministic)."""
    return {row_key(r) for r in rows if not retry_failed or r.get("status") == "ok"}


def pending_jobs(jobs: Iterable[Any], rows: Iterable[dict[str, Any]], retry_failed: bool = False) -> list[Any]:
    """The jobs (anything with a ``key`` like :func:`row_key`'s) without a row in the CSV."""
    done = finished_keys(rows, retry_failed)
    return [job for job in jobs if job.key not in done]


def execute(
    fn: Callable[[Any], Any], items: Sequence[Any], workers: int, on_result: Callable[[Any, Any], None]
) -> None:
    """``on_result(item, fn(item))`` for every item, in this process as each finishes (one CSV writer)."""
    if workers <= 1:  # in-process: no start-up cost, easy to debug
        for item in items:
            on_result(item, fn(item))
        return
    # spawn, not fork: a forked child of a process that already ran torch/OpenMP threads can deadlock.
    with ProcessPoolExecutor(max_workers=workers, mp_context=multiprocessing.get_context("spawn")) as pool:
        futures = {pool.submit(fn, item): item for item in items}
        for future in as_completed(futures):
            on_result(futures[future], future.result())


def append_row(path: str | Path, row: dict[str, Any]) -> None:
    """Append one run's row to the CSV, writing the header first into a new file."""
    grid.append_row(path, row, FIELDS)


def progress_line(row: dict[str, Any]) -> str:
    """One finished run, for the log."""
    result = (
        f"return {row['return_mean']:.1f} (score {row['score']:.2f})"
        if row["status"] == "ok"
        else f"FAILED {row['error']}"
    )
    return (
        f"{row['target']} {row['condition']} {row['agent']} {row['reward_mode']} |D_e|={row['n_demos']} "
        f"seed {row['seed']}: {result}, {row['seconds']:.1f}s"
    )


def _mean_se(values: Sequence[float]) -> tuple[float, float]:
    arr = np.asarray(values, dtype=np.float64)
    return float(arr.mean()), float(arr.std(ddof=1) / math.sqrt(len(arr))) if len(arr) > 1 else 0.0


def _ranking(group: Sequence[dict[str, Any]]) -> dict[str, Any]:
    # The learned reward's mean on the demonstrations and on a random policy's steps: when the random policy, where
    # online training starts, gets more, R_w points the agent the wrong way from the outset.
    present = [r for r in group if all(str(r.get(k, "")) not in ("", "None") for k in ("reward_demo", "reward_random"))]
    pairs = [(float(r["reward_demo"]), float(r["reward_random"])) for r in present]
    if not pairs:
        return {}
    demo, rand = np.asarray(pairs).mean(axis=0)
    return {
        "reward_demo": float(demo),
        "reward_random": float(rand),
        "ranked_wrong": sum(r > d for d, r in pairs),
        "ranked": len(pairs),
    }


def summarise(rows: Iterable[dict[str, Any]]) -> list[dict[str, Any]]:
    """Mean ± s.e. over seeds of the score and the return, per (target, condition, agent, mode, |D_e|)."""
    groups: dict[tuple[Any, ...], list[dict[str, Any]]] = {}
    for row in rows:
        if row.get("status") == "ok":
            groups.setdefault(tuple(str(row[k]) for k in _GROUP), []).append(row)
    out = []
    for key, group in sorted(groups.items(), key=lambda kv: (kv[0][:4], int(kv[0][4]))):
        entry: dict[str, Any] = dict(zip(_GROUP, key), n_demos=int(key[4]), seeds=len(group))
        entry["score"], entry["score_se"] = _mean_se([float(r["score"]) for r in group])
        entry["return"], entry["return_se"] = _mean_se([float(r["return_mean"]) for r in group])
        entry["seconds"] = float(np.mean([float(r["seconds"]) for r in group]))
        entry.update(_ranking(group))
        out.append(entry)
    return out


def _table_lines(summary: Sequence[dict[str, Any]]) -> list[str]:
    lines = [
        "| target env | condition | agent | reward mode | demos | seeds | score | return | R_w demo / random "
        "| seconds |",
        "|---|---|---|---|---:|---:|---:|---:|---:|---:|",
    ]
    for e in summary:
        demos = "-" if e["condition"] == "true" else str(e["n_demos"])
        ranking = (
            f"{e['reward_demo']:.2f} / {e['reward_random']:.2f} ({e['ranked_wrong']}/{e['ranked']})"
            if "ranked" in e
            else ""
        )
        lines.append(
            f"| {e['target']} | {e['condition']} | {e['agent']} | {e['reward_mode']} | {demos} | {e['seeds']} "
            f"| {e['score']:.3f} ± {e['score_se']:.3f} | {e['return']:.1f} ± {e['return_se']:.1f} "
            f"| {ranking} | {e['seconds']:.0f} |"
        )
    return lines


def markdown_table(summary: Sequence[dict[str, Any]]) -> str:
    """One line per (target, condition, agent, mode, |D_e|): fixed-horizon targets first, original tasks second."""
    from sb3_batchirl.envs.fixed_horizon import TASK_OF

    lines = [
        "Normalised TRUE return (R - R_random) / (R_expert - R_random), references of the original task's "
        "bundled data (variants too); mean ± s.e. over seeds. Conditions: the reward the agent trained on "
        "(learned = BatchIRL; true = the target's own reward), or copied (the policy learned from the "
        "demonstrations, run as is).",
        "",
        "R_w demo / random: the learned reward's mean on the demonstrations and on a random policy's steps "
        "(in brackets, the seeds where the random policy gets more).",
    ]
    fixed = [e for e in summary if e["target"] in TASK_OF]
    original = [e for e in summary if e["target"] not in TASK_OF]
    if fixed:
        lines += [
            "",
            "### Fixed horizon: trained without early ends, scored by the original task's true return "
            "(in the env it was made from)",
            "",
            *_table_lines(fixed),
        ]
    if original:
        lines += ["", "### Original tasks (and changed-dynamics variants), with their early ends", ""]
        lines += _table_lines(original)
    return "\n".join(lines) + "\n"


def _panel(ax: Any, entries: list[dict[str, Any]], colours: dict[str, Any], modes: list[tuple[str, str]]) -> None:
    learned = [e for e in entries if e["condition"] not in ("true", "copied")]
    sizes = sorted({e["n_demos"] for e in entries if e["condition"] != "true"})
    bars = sorted({(e["agent"], e["condition"], e["reward_mode"]) for e in learned})
    width = 0.8 / max(len(bars), 1)
    for j, bar in enumerate(bars):
        points = {e["n_demos"]: e for e in learned if (e["agent"], e["condition"], e["reward_mode"]) == bar}
        x = [i + (j - (len(bars) - 1) / 2) * width for i, n in enumerate(sizes) if n in points]
        ys = [points[n] for n in sizes if n in points]
        ax.bar(
            x,
            [e["score"] for e in ys],
            width,
            yerr=[e["score_se"] for e in ys],
            capsize=2,
            color=colours[bar[0]],
            alpha=0.3 + 0.7 * (modes.index(bar[1:]) + 1) / len(modes),
            label=f"{bar[0]}, {bar[1]} {bar[2]}",
        )
    for e in (e for e in entries if e["condition"] == "true"):
        ax.axhline(e["score"], linestyle="--", color=colours[e["agent"]], label=f"{e['agent']} on the true reward")
    for marker, policy in (("x", "tril"), ("o", "batchirl")):
        copied = [e for e in entries if e["condition"] == "copied" and e["agent"] == policy]
        ax.scatter(
            [sizes.index(e["n_demos"]) for e in copied],
            [e["score"] for e in copied],
            marker=marker,
            color="black",
            zorder=3,
            label=f"{policy} policy copied",
        )
    ax.set_xticks(range(len(sizes)), [str(n) for n in sizes])
    low, high = ax.get_ylim()
    ax.set_ylim(min(low, -0.05), max(high, 1.05))  # random (0) and expert (1) always in view
    ax.set_xlabel("|D_e| (expert trajectories of the original task)")
    ax.set_ylabel("normalised true return")


def plot(summary: Sequence[dict[str, Any]], path: str | Path) -> Path:
    """A panel per target env (a bare ``Figure``: the caller's matplotlib state is untouched)."""
    from matplotlib import colormaps
    from matplotlib.figure import Figure

    targets = sorted({e["target"] for e in summary})
    agents = sorted({e["agent"] for e in summary if e["condition"] != "copied"})
    colours = {a: colormaps["tab10"](i) for i, a in enumerate(agents)}
    # A shade per (reward source, mode), the same in every panel.
    modes = sorted({(e["condition"], e["reward_mode"]) for e in summary if e["condition"] not in ("true", "copied")})
    cols = min(max(len(targets), 1), 3)  # originals sort before the sb3_batchirl/ variants: one row each
    rows = math.ceil(max(len(targets), 1) / cols)
    fig = Figure(figsize=(5.2 * cols, 4.2 * rows), layout="constrained")
    axes = fig.subplots(rows, cols, squeeze=False).ravel()
    for ax, target in zip(axes, targets):
        _panel(ax, [e for e in summary if e["target"] == target], colours, modes)
        ax.set_title(target)
    for ax in axes[len(targets) :]:
        ax.set_visible(False)
    legend: dict[str, Any] = {}  # panels differ in their bars (modes run on one task only): one legend for all
    for ax in axes[: len(targets)]:
        for handle, label in zip(*ax.get_legend_handles_labels()):
            legend.setdefault(label, handle)
    if legend:
        fig.legend(list(legend.values()), list(legend), loc="outside right upper", fontsize="x-small")
    fig.text(0.005, 0.005, provenance(), fontsize=6, color="grey")  # the hardware and versions, on the figure
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    return path


def write_reports(out: str | Path, rows: Sequence[dict[str, Any]], settings: dict[str, Any]) -> str:
    """Write ``table.md``, ``summary.json`` and ``transfer.png`` into ``out``; returns the table."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    summary = summarise(rows)
    table = markdown_table(summary)
    (out / "table.md").write_text(table)
    (out / "summary.json").write_text(json.dumps({"settings": settings, "summary": summary}, indent=1) + "\n")
    try:
        plot(summary, out / "transfer.png")
    except ImportError:  # matplotlib is an optional extra; the table stands without it
        print("matplotlib is missing: no transfer.png (pip install matplotlib)")
    return table
