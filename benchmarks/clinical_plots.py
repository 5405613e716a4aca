"""Fig. 4 of the paper on ICU-Sepsis: BatchIRL's learned reward against vital signs, for no vasopressor vs a high dose.

Real held-out observations are binned by one standardised feature at a time (quantile bins fixed on the whole
cohort, so every seed shares them) and the learned reward ``R_w(s, a)`` of vasopressor bin 0 and bin 4 is averaged
per bin. Binning real patients, rather than moving one feature of an average patient along a grid, keeps every
point on the data: ICU-Sepsis observations are 713 cluster centroids, so an "average patient" with one feature
moved is a state the reward network never saw, and the features that move together in sick patients (low blood
pressure with high SOFA and lactate) move together here too. The curves therefore read "what the reward says
about real patients with low blood pressure", not a partial derivative.

BatchIRL's ``phi(s, a) = [phi(s), onehot(a)]`` makes ``R_w`` additive: ``R_w(s, 4) - R_w(s, 0)`` is one number for
every state, so the two curves are parallel. :func:`reward_sentence` detects that and says so rather than reading a
trend into float rounding.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np

__all__ = ["HIGH_DOSE", "NO_VASOPRESSOR", "REWARD_FEATURES", "plot_reward_curves", "reward_curves", "reward_sentence"]

#: Fig. 4's features (platelets, blood pressure, heart rate), by their ``SEPSIS_FEATURES`` names.
REWARD_FEATURES = {
    "Platelets_count": "platelet count",
    "MeanBP": "mean blood pressure",
    "SysBP": "systolic blood pressure",
    "HR": "heart rate",
}
NO_VASOPRESSOR, HIGH_DOSE = 0, 4  # vasopressor bins: none and the top quartile of nonzero doses
_TREND = 0.3  # |correlation| below this across bins is reported as no clear trend
_CONSTANT = 1e-3  # a margin varying less than this share of the rewards' range across bins counts as constant


def _bins(values: np.ndarray, edges: np.ndarray) -> np.ndarray:
    return np.clip(np.searchsorted(edges, values, side="right") - 1, 0, len(edges) - 2)


def reward_curves(
    reward: Callable[[np.ndarray, np.ndarray], np.ndarray],
    observations: np.ndarray,
    reference: np.ndarray,
    feature_names: Sequence[str],
    n_bins: int = 10,
) -> dict[str, dict[str, list[float]]]:
    """Mean learned reward of no vasopressor and of a high dose per quantile bin of each Fig. 4 feature.

    :param reward: batched ``(obs, actions) -> rewards``
    :param observations: (N, obs_dim) the observations to average over (the test split)
    :param reference: (M, obs_dim) observations whose quantiles fix the bins (the whole cohort)
    :param feature_names: the observation columns' names
    :param n_bins: quantile bins per feature (fewer where the data have few distinct values)
    :return: ``feature -> {"bin", "centre", "count", "none", "high"}``, one entry per non-empty bin
    """
    obs = np.asarray(observations, dtype=np.float32)
    r_none = np.asarray(reward(obs, np.full(len(obs), NO_VASOPRESSOR)), dtype=np.float64)
    r_high = np.asarray(reward(obs, np.full(len(obs), HIGH_DOSE)), dtype=np.float64)
    curves = {}
    for name in REWARD_FEATURES:
        if name not in feature_names:
            continue
        k = list(feature_names).index(name)
        edges = np.unique(np.quantile(reference[:, k], np.linspace(0.0, 1.0, n_bins + 1)))
        if len(edges) < 2:
            continue  # a constant feature has nothing to plot against
        which = _bins(obs[:, k], edges)
        present = [b for b in range(len(edges) - 1) if np.any(which == b)]
        curves[name] = {
            "bin": [float(b) for b in present],
            "centre": [float(obs[which == b, k].mean()) for b in present],
            "count": [float(np.sum(which == b)) for b in present],
            "none": [float(r_none[which == b].mean()) for b in present],
            "high": [float(r_high[which == b].mean()) for b in present],
        }
    return curves


def _correlation(x: Sequence[float] | np.ndarray, y: Sequence[float] | np.ndarray) -> float:
    xa, ya = np.asarray(x, dtype=np.float64), np.asarray(y, dtype=np.float64)
    if len(xa) < 3 or xa.std() == 0 or ya.std() == 0:
        return math.nan
    return float(np.corrcoef(xa, ya)[0, 1])


def _mean_curve(runs: Sequence[dict[str, dict[str, list[float]]]], name: str) -> dict[str, np.ndarray]:
    """The seeds' curves of one feature averaged bin by bin (bins every seed has; the bins are shared)."""
    common = sorted(set.intersection(*(set(run[name]["bin"]) for run in runs)))
    out: dict[str, np.ndarray] = {"bin": np.array(common)}
    for key in ("centre", "none", "high"):
        per_seed = [[dict(zip(run[name]["bin"], run[name][key]))[b] for b in common] for run in runs]
        out[key] = np.mean(per_seed, axis=0) if common else np.array([])
    return out


def _trend(corr: float) -> str:
    """How a quantity moves as the feature falls, from its correlation with the feature across bins."""
    if not np.isfinite(corr) or abs(corr) < _TREND:
        return f"shows no clear trend ({corr:+.2f})"
    return f"{'rises' if corr < 0 else 'falls'} ({corr:+.2f})"


def _margin_clause(runs: Sequence[dict[str, dict[str, list[float]]]], name: str, mean: dict[str, np.ndarray]) -> str:
    """How the high dose's margin over no vasopressor moves with the feature, and whether the seeds agree."""
    gap = mean["high"] - mean["none"]
    corr = _correlation(mean["centre"], gap)
    signs = [np.sign(_correlation(r[name]["centre"], np.subtract(r[name]["high"], r[name]["none"]))) for r in runs]
    agree = sum(s == np.sign(corr) for s in signs) if np.isfinite(corr) else 0
    return (
        f" and its margin over no vasopressor {_trend(corr)}, {agree}/{len(runs)} seeds with that sign; in the "
        f"lowest bin a high dose scores {'above' if gap[0] > 0 else 'below'} no vasopressor"
    )


def reward_sentence(runs: Sequence[dict[str, dict[str, list[float]]]]) -> str:
    """A description of the curves, generated from their numbers: trends across bins and agreement of the seeds.

    :param runs: one :func:`reward_curves` result per seed
    """
    runs = [run for run in runs if run]
    if not runs:
        return "No BatchIRL reward to interpret (BatchIRL was not run, or failed): no reward figure."
    parts, constant_gaps = [], []
    for name, label in REWARD_FEATURES.items():
        if not all(name in run for run in runs):
            continue
        mean = _mean_curve(runs, name)
        if len(mean["bin"]) == 0:
            continue
        gap = mean["high"] - mean["none"]
        text = f"as {label} falls, the reward of a high dose {_trend(_correlation(mean['centre'], mean['high']))}"
        spread = float(np.ptp(np.concatenate([mean["high"], mean["none"]])))
        if np.ptp(gap) <= _CONSTANT * max(spread, 1e-12):  # float32 rounding, not a trend: do not read one into it
            constant_gaps.append(float(gap.mean()))
        else:
            text += _margin_clause(runs, name, mean)
        parts.append(text)
    out = (
        "Learned BatchIRL reward averaged over binned test patients (in brackets: correlation with the feature "
        "across bins): " + "; ".join(parts) + "."
    )
    if constant_gaps:
        g = float(np.mean(constant_gaps))
        out += (
            f" The high-dose reward minus the no-vasopressor reward is the same in every bin ({g:+.4f}): "
            "phi(s, a) = [phi(s), onehot(a)] makes the reward additive in state and action, so it prefers "
            f"{'a high dose' if g > 0 else 'no vasopressor'} by one margin for every patient and cannot say "
            "for whom a high dose is better."
        )
    return out


def plot_reward_curves(runs: Sequence[dict[str, dict[str, list[float]]]], path: str | Path) -> Path:
    """Fig. 4: a panel per feature, reward of bin 0 (solid) and bin 4 (dashed); thin lines per seed, thick mean.

    Built on a bare ``Figure`` (no pyplot), which renders with Agg and leaves the caller's backend untouched.

    :param runs: one :func:`reward_curves` result per seed
    :param path: the PNG to write
    """
    from matplotlib.figure import Figure

    from benchmarks.plots import provenance

    names = [n for n in REWARD_FEATURES if runs and all(n in run for run in runs)]
    fig = Figure(figsize=(3.6 * max(len(names), 1), 3.4), layout="constrained")
    axes = fig.subplots(1, max(len(names), 1), squeeze=False, sharey=True)[0]
    for ax, name in zip(axes, names):
        for key, action, colour, style in (
            ("none", NO_VASOPRESSOR, "tab:blue", "-"),
            ("high", HIGH_DOSE, "tab:red", "--"),
        ):
            for run in runs if len(runs) > 1 else []:
                ax.plot(run[name]["centre"], run[name][key], style, color=colour, alpha=0.3, linewidth=0.8)
            mean = _mean_curve(runs, name)
            ax.plot(
                mean["centre"],
                mean[key],
                style,
                color=colour,
                marker="o",
                markersize=3,
                linewidth=2,
                label=f"vasopressor bin {action}",
            )
        ax.set_title(REWARD_FEATURES[name])
        ax.set_xlabel(f"{name} (standardised, bin mean)")
    axes[0].set_ylabel("learned reward $R_w(s, a)$")
    if names:
        axes[0].legend(fontsize="small")
    fig.supxlabel(provenance(), fontsize=6, color="grey", x=0.005, ha="left")  # the hardware and versions
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    return path
