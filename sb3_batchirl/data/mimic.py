"""Load an AI-Clinician MIMIC-III sepsis table (CSV) as clinician demonstrations, without pandas.

One trajectory per ``icustayid``, one transition per 4-hour ``bloc`` (rows are sorted by ``(icustayid,
bloc)``, so shuffled files load identically; ``charttime`` is not read since that pair is unique). The action
is the vasopressor bin of ``max_dose_vaso``: 0 for no dose, 1-4 for the quartiles of the nonzero doses of the
training stays (a dose equal to an edge falls in the lower bin). The observation is the paper's 46 features:
AI-Clinician's 47 state columns without ``max_dose_vaso`` (:data:`DEFAULT_OBSERVATION_COLUMNS`), normalised
as AI-Clinician does: binary columns minus 0.5, :data:`LOG_COLUMNS` z-scored after ``log(0.1 + x)``, the
rest z-scored (population std; a constant column keeps std 1), statistics learned on the training stays.

Every stay ends terminal (discharge or in-hospital death are absorbing); its last transition's ``s'``
repeats the last observation (never acted in: the terminal flag stops bootstrapping) and carries the
outcome as reward, +1 discharged alive and -1 ``died_in_hosp == 1`` (evaluation only). Missing blocs are not
filled in: consecutive rows are consecutive steps. :func:`load_mimic_splits` reads once and splits by stay.
"""

from __future__ import annotations

import csv
import math
import operator
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
from gymnasium import spaces

from sb3_batchirl.data.buffer import DemonstrationBuffer

BINARY_COLUMNS: tuple[str, ...] = ("gender", "mechvent", "re_admission")
LOG_COLUMNS: tuple[str, ...] = (
    "SpO2",
    "BUN",
    "Creatinine",
    "SGOT",
    "SGPT",
    "Total_bili",
    "INR",
    "input_total",
    "input_4hourly",
    "output_total",
    "output_4hourly",
)
AI_CLINICIAN_FEATURES: tuple[str, ...] = (
    "gender",
    "mechvent",
    "max_dose_vaso",
    "re_admission",
    "age",
    "Weight_kg",
    "GCS",
    "HR",
    "SysBP",
    "MeanBP",
    "DiaBP",
    "RR",
    "Temp_C",
    "FiO2_1",
    "Potassium",
    "Sodium",
    "Chloride",
    "Glucose",
    "Magnesium",
    "Calcium",
    "Hb",
    "WBC_count",
    "Platelets_count",
    "PTT",
    "PT",
    "Arterial_pH",
    "paO2",
    "paCO2",
    "Arterial_BE",
    "HCO3",
    "Arterial_lactate",
    "SOFA",
    "SIRS",
    "Shock_Index",
    "PaO2_FiO2",
    "cumulated_balance",
    *LOG_COLUMNS,
)
"""AI-Clinician's 47 state columns (``colbin + colnorm + collog``), also ICU-Sepsis's centroid order."""
DEFAULT_OBSERVATION_COLUMNS: tuple[str, ...] = tuple(c for c in AI_CLINICIAN_FEATURES if c != "max_dose_vaso")
"""The paper's 46 features: the state columns without the action's own dose."""
LEAKY_COLUMNS: tuple[str, ...] = ("max_dose_vaso", "median_dose_vaso", "input_4hourly")
"""Columns describing the same block's treatment; ``drop_leaky=True`` removes them from the observation."""
ALIASES: dict[str, tuple[str, ...]] = {"input_total": ("input_total_tev",), "input_4hourly": ("input_4hourly_tev",)}
"""Older extracts name the fluid columns with a ``_tev`` suffix."""
_KEYS = ("icustayid", "bloc", "died_in_hosp", "max_dose_vaso")


@dataclass(frozen=True)
class MimicPreprocessing:
    """Normalisation and vasopressor bins learned on training stays; JSON-able, reusable on other files.

    Column ``k`` becomes ``(g(x) - means[k]) / stds[k]`` with ``g(x) = log(0.1 + x)`` for kind ``"log"`` and
    ``g(x) = x`` otherwise (binary columns: mean 0.5, std 1).
    """

    columns: tuple[str, ...]
    kinds: tuple[str, ...]
    means: tuple[float, ...]
    stds: tuple[float, ...]
    vaso_edges: tuple[float, float, float]

    def __post_init__(self) -> None:
        k = len(self.columns)
        if not (len(self.kinds) == len(self.means) == len(self.stds) == k) or k == 0:
            raise ValueError("MimicPreprocessing needs one kind, mean and std per column")
        if set(self.kinds) - {"binary", "log", "z"}:
            raise ValueError(f"kinds must be 'binary', 'log' or 'z', got {sorted(set(self.kinds))}")
        edges = np.asarray(self.vaso_edges, dtype=np.float64)
        if edges.shape != (3,) or np.any(edges <= 0) or np.any(np.diff(edges) < 0):
            raise ValueError(f"vaso_edges must be 3 positive non-decreasing quartile edges, got {self.vaso_edges}")

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON data; :meth:`from_dict` rebuilds an equal object."""
        return {key: list(value) for key, value in asdict(self).items()}

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> MimicPreprocessing:
        """Rebuild from :meth:`to_dict` output (for instance ``buffer.metadata["preprocessing"]``)."""
        fields = ("columns", "kinds", "means", "stds", "vaso_edges")
        if not isinstance(data, dict) or set(data) != set(fields):
            raise ValueError(f"expected a dict with keys {list(fields)}")
        return cls(
            columns=tuple(str(c) for c in data["columns"]),
            kinds=tuple(str(k) for k in data["kinds"]),
            means=tuple(float(m) for m in data["means"]),
            stds=tuple(float(s) for s in data["stds"]),
            vaso_edges=tuple(float(e) for e in data["vaso_edges"]),  # type: ignore[arg-type]
        )

    def transform(self, raw: np.ndarray) -> np.ndarray:
        """(N, len(columns)) raw values -> float32 normalised observations."""
        raw = np.asarray(raw, dtype=np.float64)
        if raw.ndim != 2 or raw.shape[1] != len(self.columns):
            raise ValueError(f"expected raw values of shape (N, {len(self.columns)}), got {raw.shape}")
        return ((_warp(raw, self.kinds) - np.asarray(self.means)) / np.asarray(self.stds)).astype(np.float32)

    def vaso_bins(self, doses: np.ndarray) -> np.ndarray:
        """``max_dose_vaso`` -> bin: 0 for no dose, else 1 + the number of edges below the dose."""
        doses = np.asarray(doses, dtype=np.float64)
        return np.where(doses > 0, 1 + np.searchsorted(self.vaso_edges, doses, side="left"), 0).astype(np.int64)


def _warp(raw: np.ndarray, kinds: Sequence[str]) -> np.ndarray:
    logged = np.array([k == "log" for k in kinds], dtype=bool)
    out = np.array(raw, dtype=np.float64)
    out[:, logged] = np.log(0.1 + out[:, logged])
    return out


def _fit(
    raw: np.ndarray, doses: np.ndarray, columns: Sequence[str], bins: Sequence[float] | None
) -> MimicPreprocessing:
    kinds = tuple("binary" if c in BINARY_COLUMNS else "log" if c in LOG_COLUMNS else "z" for c in columns)
    warped = _warp(raw, kinds)
    binary = np.array([k == "binary" for k in kinds])
    with np.errstate(over="ignore", invalid="ignore"):  # overflow is detected below, per column
        mean = warped.mean(axis=0)
        std = warped.std(axis=0)
    # A finite value whose square overflows (e.g. 1e200) gives an inf std that would flatten the column to 0.
    broken = [c for c, m, s, b in zip(columns, mean, std, binary) if not b and not (np.isfinite(m) and np.isfinite(s))]
    if broken:
        raise ValueError(
            f"columns {broken} hold values too large to normalise (their mean or std overflows float64); "
            "check these columns for corrupt or wrongly-scaled values"
        )
    std = np.where(binary | ~(std > 0), 1.0, std)  # a constant column stays finite instead of dividing by 0
    mean = np.where(binary, 0.5, mean)
    if bins is None:
        nonzero = doses[doses > 0]
        if nonzero.size == 0:
            raise ValueError("no nonzero max_dose_vaso among the training stays: pass bins=(q25, q50, q75)")
        bins = np.quantile(nonzero, [0.25, 0.5, 0.75])
    return MimicPreprocessing(
        tuple(columns),
        kinds,
        tuple(map(float, mean)),
        tuple(map(float, std)),
        tuple(map(float, bins)),  # type: ignore[arg-type]
    )


@dataclass(frozen=True)
class _Table:
    """The needed columns of a CSV, sorted by (icustayid, bloc)."""

    stay: np.ndarray
    bloc: np.ndarray
    died: np.ndarray
    dose: np.ndarray
    features: np.ndarray


def _match_columns(header: list[str], wanted: Sequence[str]) -> list[int]:
    """Index of each wanted column in ``header``: case-insensitive, quotes stripped, ``_tev`` aliases accepted."""
    positions: dict[str, list[int]] = {}
    for i, name in enumerate(header):
        positions.setdefault(name.strip().strip("'\"").strip().lower(), []).append(i)
    found, missing = [], []
    for name in wanted:
        hits = [positions[c.lower()] for c in (name, *ALIASES.get(name, ())) if c.lower() in positions]
        if not hits:
            missing.append(name)
        elif len(hits[0]) > 1:
            raise ValueError(f"column {name!r} appears {len(hits[0])} times in the header")
        else:
            found.append(hits[0][0])
    if missing:
        raise ValueError(f"missing required column(s): {', '.join(missing)}")
    return found


def _read_table(path: str | Path, columns: Sequence[str]) -> _Table:
    wanted = list(dict.fromkeys([*_KEYS, *columns]))
    chunks: list[np.ndarray] = []
    with open(path, newline="") as fh:
        reader = csv.reader(fh)
        header = next(reader, None)
        if header is None:
            raise ValueError(f"{path} is empty: expected a header row")
        idx = _match_columns(header, wanted)
        pick = operator.itemgetter(*idx)
        rows: list[list[float]] = []
        lines: list[int] = []  # file line of each row, for error messages
        for line, row in enumerate(reader, start=2):
            if not row:
                continue
            lines.append(line)
            try:
                rows.append(list(map(float, pick(row))))
            except (ValueError, IndexError):  # slow path only for odd rows: empty cells become NaN
                rows.append(_parse_slowly(row, idx, wanted, line))
            if len(rows) == 8192:  # bounded Python lists: a full MIMIC table is ~250k rows
                chunks.append(np.asarray(rows))
                rows = []
        chunks.append(np.asarray(rows, dtype=np.float64).reshape(-1, len(wanted)))
    data = np.concatenate(chunks)
    if len(data) == 0:
        raise ValueError(f"{path} has a header but no rows")
    _check_cells(data, wanted, np.asarray(lines))
    order = np.lexsort((data[:, 1], data[:, 0]))
    data = data[order]
    same = (np.diff(data[:, 0]) == 0) & (np.diff(data[:, 1]) == 0)
    if same.any():
        k = int(np.flatnonzero(same)[0])
        raise ValueError(f"duplicated row: icustayid={data[k, 0]:g}, bloc={data[k, 1]:g} appears more than once")
    pos = [wanted.index(c) for c in columns]
    return _Table(data[:, 0].astype(np.int64), data[:, 1], data[:, 2], data[:, 3], data[:, pos])


def _parse_slowly(row: list[str], idx: list[int], names: list[str], line: int) -> list[float]:
    if max(idx) >= len(row):
        raise ValueError(f"line {line} has {len(row)} fields, fewer than the header")
    values = []
    for i, name in zip(idx, names):
        try:
            values.append(float(row[i]) if row[i].strip() else math.nan)
        except ValueError:
            where = f"icustayid={row[idx[0]].strip()}, bloc={row[idx[1]].strip()} (line {line})"
            raise ValueError(f"column {name!r} holds the non-numeric value {row[i]!r} at {where}") from None
    return values


def _check_cells(data: np.ndarray, names: list[str], lines: np.ndarray) -> None:
    bad = ~np.isfinite(data)
    for j in range(2):  # the row keys themselves: report by file line
        if bad[:, j].any():
            raise ValueError(f"column {names[j]!r} is empty, NaN or inf on line {lines[np.flatnonzero(bad[:, j])[0]]}")
    if bad.any():
        r, j = (int(v) for v in np.argwhere(bad)[0])
        raise ValueError(
            f"column {names[j]!r} is empty, NaN or inf at icustayid={data[r, 0]:g}, bloc={data[r, 1]:g}: "
            "impute it (AI-Clinician tables are imputed) or drop the row"
        )
    if np.any(data[:, :2] != np.round(data[:, :2])):
        raise ValueError("icustayid and bloc must be whole numbers")
    checks = ((2, "must be 0 or 1", ~np.isin(data[:, 2], (0.0, 1.0))), (3, "must be >= 0", data[:, 3] < 0))
    for j, what, wrong in checks:
        if wrong.any():
            r = int(np.flatnonzero(wrong)[0])
            raise ValueError(f"column {names[j]!r} {what}; got {data[r, j]:g} at icustayid={data[r, 0]:g}")


def _observation_columns(columns: Sequence[str] | None, drop_leaky: bool) -> tuple[str, ...]:
    # Known names in their canonical spelling, so that "bun" or "input_total_tev" get BUN's / input_total's kind.
    known = {c.lower(): c for c in (*AI_CLINICIAN_FEATURES, *LEAKY_COLUMNS)}
    known.update({alias.lower(): c for c, aliases in ALIASES.items() for alias in aliases})
    chosen = tuple(known.get(c.lower(), c) for c in (DEFAULT_OBSERVATION_COLUMNS if columns is None else columns))
    if len(set(chosen)) != len(chosen) or not chosen:
        raise ValueError("observation_columns must be a non-empty list of distinct names")
    return tuple(c for c in chosen if not (drop_leaky and c in LEAKY_COLUMNS))


def _check_log_domain(table: _Table, columns: Sequence[str]) -> None:
    for j, name in enumerate(columns):
        wrong = np.flatnonzero(table.features[:, j] <= -0.1)
        if name in LOG_COLUMNS and len(wrong):
            r = int(wrong[0])
            raise ValueError(
                f"column {name!r} must be > -0.1 for log(0.1 + x); got {table.features[r, j]:g} at "
                f"icustayid={table.stay[r]}, bloc={table.bloc[r]:g}"
            )


def _to_buffer(table: _Table, rows: np.ndarray, prep: MimicPreprocessing, source: str) -> DemonstrationBuffer:
    stay = table.stay[rows]
    obs = prep.transform(table.features[rows])
    ends = np.append(stay[1:] != stay[:-1], True)
    next_obs = np.empty_like(obs)
    next_obs[:-1] = obs[1:]
    next_obs[ends] = obs[ends]  # discharge / death: the last observation stands for the absorbing state
    rewards = np.where(ends, 1.0 - 2.0 * table.died[rows], 0.0).astype(np.float32)
    return DemonstrationBuffer(
        spaces.Box(-np.inf, np.inf, shape=(len(prep.columns),), dtype=np.float32),
        spaces.Discrete(5),
        observations=obs,
        actions=prep.vaso_bins(table.dose[rows]),
        next_observations=next_obs,
        terminations=ends,
        truncations=np.zeros_like(ends),
        rewards=rewards,
        trajectory_ids=stay[ends],
        expert_return=float(rewards[ends].mean()),
        metadata={"dataset": "MIMIC-III (AI-Clinician table)", "source": source, "preprocessing": prep.to_dict()},
    )


def _prepare(
    path: str | Path,
    bins: Sequence[float] | None,
    train_ids: Sequence[int] | np.ndarray | None,
    drop_leaky: bool,
    observation_columns: Sequence[str] | None,
    preprocessing: MimicPreprocessing | None,
) -> tuple[_Table, tuple[str, ...]]:
    """Check the arguments, pick the columns and read the table."""
    if preprocessing is not None:
        if bins is not None or train_ids is not None or observation_columns is not None:
            raise ValueError(
                "with preprocessing= the bins, columns and statistics are given: drop bins, train_ids and "
                "observation_columns"
            )
        if drop_leaky and set(preprocessing.columns) & set(LEAKY_COLUMNS):
            raise ValueError("drop_leaky=True but the given preprocessing uses leaky columns")
        columns = preprocessing.columns
    else:
        columns = _observation_columns(observation_columns, drop_leaky)
    table = _read_table(path, columns)
    _check_log_domain(table, columns)
    return table, columns


def load_mimic_csv(
    path: str | Path,
    bins: Sequence[float] | None = None,
    train_ids: Sequence[int] | np.ndarray | None = None,
    drop_leaky: bool = False,
    observation_columns: Sequence[str] | None = None,
    preprocessing: MimicPreprocessing | None = None,
) -> tuple[DemonstrationBuffer, MimicPreprocessing]:
    """Read an AI-Clinician table into a buffer (trajectory ids = ``icustayid``) and its preprocessing.

    :param path: the CSV file (header row; columns matched by name, case-insensitively)
    :param bins: the three vasopressor quartile edges to use instead of learning them
    :param train_ids: the stays whose rows learn the bins and statistics (default: every stay in the file)
    :param drop_leaky: drop columns describing the same block's treatment (:data:`LEAKY_COLUMNS`)
    :param observation_columns: the raw columns of the observation (default: the paper's 46 features)
    :param preprocessing: a previous call's result, to load test data with the training bins and statistics
    :raises ValueError: missing columns (all listed), empty/NaN/non-numeric cells (column and row named),
        duplicated ``(icustayid, bloc)`` rows, out-of-domain values
    """
    table, columns = _prepare(path, bins, train_ids, drop_leaky, observation_columns, preprocessing)
    if preprocessing is None:
        train = np.ones(len(table.stay), dtype=bool)
        if train_ids is not None:
            ids = np.asarray(train_ids, dtype=np.int64)
            unknown = np.setdiff1d(ids, table.stay)
            if unknown.size or ids.size == 0:
                raise ValueError(f"train_ids must be stays of this file; unknown: {unknown[:5].tolist()}")
            train = np.isin(table.stay, ids)
        preprocessing = _fit(table.features[train], table.dose[train], columns, bins)
    return _to_buffer(table, np.arange(len(table.stay)), preprocessing, Path(path).name), preprocessing


def load_mimic_splits(
    path: str | Path,
    fractions: Sequence[float] = (0.6, 0.2, 0.2),
    seed: int = 0,
    bins: Sequence[float] | None = None,
    drop_leaky: bool = False,
    observation_columns: Sequence[str] | None = None,
) -> tuple[tuple[DemonstrationBuffer, ...], MimicPreprocessing]:
    """Read the file once, split the stays at random (the paper's 60/20/20), learn preprocessing on the first part.

    :param fractions: positive parts summing to 1; the first is the training part
    :param seed: seeds the assignment of stays to parts
    :return: one buffer per part (stays in id order) and the preprocessing learned on the first
    """
    fr = np.asarray(fractions, dtype=np.float64)
    if fr.ndim != 1 or len(fr) < 2 or np.any(fr <= 0) or not np.isclose(fr.sum(), 1.0):
        raise ValueError(f"fractions must be >= 2 positive numbers summing to 1, got {list(fractions)}")
    table, columns = _prepare(path, bins, None, drop_leaky, observation_columns, None)
    stays = np.unique(table.stay)
    cuts = np.round(np.cumsum(fr)[:-1] * len(stays)).astype(np.int64)
    parts = np.split(np.random.default_rng(seed).permutation(stays), cuts)
    if any(len(p) == 0 for p in parts):
        raise ValueError(f"{len(stays)} stays cannot fill {len(fr)} non-empty parts")
    rows = [np.flatnonzero(np.isin(table.stay, p)) for p in parts]
    prep = _fit(table.features[rows[0]], table.dose[rows[0]], columns, bins)
    return tuple(_to_buffer(table, r, prep, Path(path).name) for r in rows), prep
