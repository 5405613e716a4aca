"""Property-based hostile input for the data constructors, the MIMIC CSV loader and the config loader.

Each test builds mostly-valid input, applies a few drawn corruptions (NaN/inf, huge values, wrong shapes, dtypes
and spaces, empty trajectories, duplicated ids, unsorted time, ...) and requires one of two outcomes: it works and
the result is right (counts, trajectory ends, values, a save/load round trip), or it raises a documented error
(``ValueError`` or a subclass such as ``ConfigError``/``KwargsError``/``DemonstrationFileError``; ``TypeError``
for wrong Python types) with a message. Corruptions that can never be valid must be refused.

``HOSTILE_EXAMPLES`` scales every test's ``max_examples``; ``HOSTILE_REPORT=path`` writes the tally of outcomes
(per target, corruption and error) as JSON.
"""

from __future__ import annotations

import inspect
import json
import math
import os
import re
from collections import Counter
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml
from gymnasium import spaces
from hypothesis import given, settings
from hypothesis import strategies as st
from torch import nn

from sb3_batchirl import BatchIRL
from sb3_batchirl.cli.zoo import deep_merge, env_hyperparams, parse_overrides, read_yaml
from sb3_batchirl.common.kwargs_check import allowed_keys, check_kwargs
from sb3_batchirl.data import DemonstrationBuffer, Trajectory
from sb3_batchirl.data.mimic import load_mimic_csv

SCALE = float(os.environ.get("HOSTILE_EXAMPLES", "1"))
DOCUMENTED = (ValueError, TypeError)
TALLY: Counter[str] = Counter()


def hostile(examples: int) -> Any:
    return settings(max_examples=max(1, int(examples * SCALE)), deadline=None)


@pytest.fixture(scope="module", autouse=True)
def report() -> Iterator[None]:
    yield
    if os.environ.get("HOSTILE_REPORT"):
        Path(os.environ["HOSTILE_REPORT"]).write_text(json.dumps(dict(sorted(TALLY.items())), indent=1))


@pytest.fixture(scope="module")
def scratch(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return tmp_path_factory.mktemp("hostile")


def refused(target: str, label: str, err: Exception) -> None:
    """Check a documented error and count it (numbers are stripped from the message gist)."""
    assert isinstance(err, DOCUMENTED) and str(err), f"{type(err).__name__} without a message"
    gist = re.sub(r"-?\d[\d.e+-]*|'[^']*'|\[[^\]]*\]", "#", str(err))[:70]
    TALLY[f"{target} | {label} | {type(err).__name__}: {gist}"] += 1


def accepted(target: str, label: str) -> None:
    TALLY[f"{target} | {label} | accepted"] += 1


def assert_round_trip(buf: DemonstrationBuffer, path: Path) -> None:
    buf.save(path)
    back = DemonstrationBuffer.load(path)
    for key, value in buf.flat().items():
        np.testing.assert_array_equal(back.flat()[key], value)
    np.testing.assert_array_equal(back.trajectory_ids, buf.trajectory_ids)
    np.testing.assert_array_equal(back.traj_ends, buf.traj_ends)


# ----- DemonstrationBuffer(...) from flat arrays -----------------------------------------------------------
# Corruption -> True: never valid, must be refused; False: valid, must load; None: depends on the space.
FLAT_CORRUPTIONS = {
    "nan_obs": True,
    "inf_next_obs": True,
    "huge_obs": None,
    "obs_wrong_shape": True,
    "obs_strings": True,
    "obs_object_dtype": True,
    "obs_int_dtype": False,
    "actions_out_of_range": True,
    "actions_float": True,
    "actions_column": False,
    "actions_wide": True,
    "flags_float01": False,
    "flags_half": True,
    "flags_wrong_length": True,
    "no_last_end": True,
    "extra_end": False,
    "both_flags": False,
    "broken_continuity": True,
    "rewards_nan": True,
    "rewards_huge": True,
    "rewards_wrong_length": True,
    "ids_duplicate": True,
    "ids_float": True,
    "ids_wrong_length": True,
    "box_action_space": True,
    "multibinary_obs_space": True,
    "space_not_a_space": True,
    "empty": True,
}


def _corrupt_observations(name: str, kw: dict[str, Any], k: int, inner: np.ndarray) -> bool:
    obs, nxt = kw["observations"], kw["next_observations"]
    if name in ("nan_obs", "huge_obs", "inf_next_obs"):
        kw["observations"], kw["next_observations"] = obs, nxt = obs.astype(np.float64), nxt.astype(np.float64)
        (nxt if name == "inf_next_obs" else obs)[k] = {"nan_obs": np.nan, "huge_obs": 1e300}.get(name, np.inf)
        # Keep the trajectory continuous (only the size of the value is hostile). After obs_wrong_shape the rows
        # no longer match the next observations' shape, and the case is refused for that already.
        if name == "huge_obs" and k - 1 in inner and obs.shape == nxt.shape:
            nxt[k - 1] = obs[k]
    elif name == "obs_wrong_shape":
        kw["observations"] = obs.reshape(len(obs), -1)[:, :1].repeat(3, axis=1)[:, None]
    elif name in ("obs_strings", "obs_object_dtype"):
        kw["observations"] = obs.astype(str) if name == "obs_strings" else obs.astype(object)
    elif name == "obs_int_dtype" and obs.dtype.kind in "biuf" and np.isfinite(np.r_[obs.ravel(), nxt.ravel()]).all():
        kw["observations"], kw["next_observations"] = np.rint(obs).astype(np.int64), np.rint(nxt).astype(np.int64)
    elif name == "broken_continuity" and len(inner):
        nxt[inner[k % len(inner)]] += 1  # next_observations[i] no longer equals observations[i + 1]
    else:
        return False
    return True


def _corrupt_actions_and_flags(name: str, kw: dict[str, Any], k: int, inner: np.ndarray) -> bool:
    acts, term, trunc = kw["actions"], kw["terminations"], kw["truncations"]
    if name == "actions_out_of_range" and isinstance(kw["action_space"], spaces.Discrete):
        acts[k] = kw["action_space"].start + kw["action_space"].n + k * 2**31
    elif name in ("actions_float", "actions_column", "actions_wide"):
        kw["actions"] = {"actions_float": acts + 0.0, "actions_column": acts[:, None]}.get(name, np.c_[acts, acts])
    elif name in ("flags_float01", "flags_half") and term.shape == trunc.shape:
        kw["terminations"] = term = term.astype(np.float64)
        term[k] = 0.5 if name == "flags_half" else term[k]
    elif name == "flags_wrong_length" and len(term) > 1:
        kw["terminations"] = term[:-1]
    elif name == "no_last_end":
        term[-1] = trunc[-1] = False
    elif name == "extra_end" and len(inner):  # a new end where the data continue (not across a broken row)
        intact = [i for i in inner if np.array_equal(kw["next_observations"][i], kw["observations"][i + 1])]
        trunc[intact[k % len(intact)] if intact else inner[0]] = bool(intact)
        return bool(intact)
    elif name == "both_flags" and term.shape == trunc.shape:
        kw["truncations"] = trunc | (term != 0)
    else:
        return False
    return True


def _corrupt_rest(name: str, kw: dict[str, Any], k: int, n_traj: int) -> bool:
    n = len(kw["terminations"])
    if name in ("rewards_nan", "rewards_huge", "rewards_wrong_length"):
        rewards = np.linspace(-1, 1, n)
        rewards[k % n] = np.nan if name == "rewards_nan" else 1e39  # 1e39 overflows float32
        kw["rewards"] = rewards[:-1] if name == "rewards_wrong_length" else rewards
    elif name == "ids_duplicate" and n_traj > 1:
        kw["trajectory_ids"] = np.zeros(n_traj, dtype=np.int64)
    elif name in ("ids_float", "ids_wrong_length"):
        kw["trajectory_ids"] = np.arange(n_traj) + 0.5 if name == "ids_float" else np.arange(n_traj + 1)
    elif name == "box_action_space":
        kw["action_space"] = spaces.Box(-1, 1, (1,))
    elif name == "multibinary_obs_space":
        kw["observation_space"] = spaces.MultiBinary(3)
    elif name == "space_not_a_space":
        kw["observation_space" if k % 2 else "action_space"] = "Discrete(3)"
    elif name == "empty":
        for key in ("observations", "actions", "next_observations", "terminations", "truncations"):
            kw[key] = kw[key][:0]
    else:
        return False
    return True


def _corrupt(name: str, kw: dict[str, Any], k: int, ends: np.ndarray) -> bool:
    """Apply one corruption to the constructor keywords in place; False where it does not apply."""
    if len(kw["actions"]) == 0:
        return False  # emptied already
    term, trunc = np.asarray(kw["terminations"]) != 0, np.asarray(kw["truncations"]) != 0
    now = np.flatnonzero(term | trunc) if term.shape == trunc.shape else ends  # ends as the flags stand now
    inner = np.setdiff1d(np.arange(len(kw["actions"]) - 1), now)  # rows whose trajectory continues
    k %= len(kw["actions"])
    return (
        _corrupt_observations(name, kw, k, inner)
        or _corrupt_actions_and_flags(name, kw, k, inner)
        or _corrupt_rest(name, kw, k, len(now))
    )


@st.composite
def flat_cases(draw: Any) -> tuple[dict[str, Any], list[str]]:
    """Valid constructor keywords for a random buffer, then 0-3 applied corruptions (their names)."""
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    kind = draw(st.sampled_from(["float32", "float64", "unbounded", "int_box", "discrete"]))
    shape = draw(st.sampled_from([(1,), (3,), (2, 2)]))
    obs_space: spaces.Space
    if kind == "discrete":
        obs_space = spaces.Discrete(draw(st.integers(1, 6)), start=draw(st.integers(-3, 3)))
    else:
        dtype = {"int_box": np.int64, "float64": np.float64}.get(kind, np.float32)
        bound = np.inf if kind == "unbounded" else 5
        obs_space = spaces.Box(-bound, bound, shape, dtype)
    lengths = draw(st.lists(st.integers(1, 4), min_size=1, max_size=4))
    states = []
    for t in lengths:
        if isinstance(obs_space, spaces.Discrete):
            states.append(rng.integers(obs_space.start, obs_space.start + obs_space.n, size=t + 1))
        else:
            raw = rng.uniform(-5, 5, size=(t + 1, *shape))
            states.append(np.rint(raw).astype(np.int64) if kind == "int_box" else raw.astype(obs_space.dtype))
    action_space = spaces.Discrete(draw(st.integers(1, 4)), start=draw(st.integers(-2, 2)))
    ends = np.cumsum(lengths) - 1
    term = np.zeros(sum(lengths), dtype=bool)
    term[ends] = rng.random(len(lengths)) < 0.5
    trunc = np.zeros_like(term)
    trunc[ends] = ~term[ends]
    kw: dict[str, Any] = {
        "observation_space": obs_space,
        "action_space": action_space,
        "observations": np.concatenate([s[:-1] for s in states]),
        "next_observations": np.concatenate([s[1:] for s in states]),
        "actions": rng.integers(action_space.start, action_space.start + action_space.n, size=len(term)),
        "terminations": term,
        "truncations": trunc,
        "rewards": rng.normal(size=len(term)).astype(np.float32) if draw(st.booleans()) else None,
        "trajectory_ids": rng.permutation(100)[: len(lengths)] if draw(st.booleans()) else None,
    }
    names = draw(st.lists(st.sampled_from(sorted(FLAT_CORRUPTIONS)), max_size=3, unique=True))
    names.sort(key=lambda name: name != "extra_end")  # first: later corruptions see the final trajectory count
    return kw, [name for name in names if _corrupt(name, kw, draw(st.integers(0, 100)), ends)]


def _check_flat_buffer(buf: DemonstrationBuffer, kw: dict[str, Any]) -> None:
    term, trunc = (np.asarray(kw[k]).astype(bool) for k in ("terminations", "truncations"))
    n = len(term)
    assert buf.n_transitions == n and buf.n_trajectories == int((term | trunc).sum())
    np.testing.assert_array_equal(buf.traj_ends, np.flatnonzero(term | trunc) + 1)
    np.testing.assert_array_equal(buf.traj_terminated, term[buf.traj_ends - 1])  # both flags set: terminal
    flat = buf.flat()
    dtype = kw["observation_space"].dtype
    assert np.all(np.isfinite(flat["observations"])) and np.all(np.isfinite(flat["next_observations"]))
    for key in ("observations", "next_observations"):
        want = np.asarray(kw[key]).astype(dtype).reshape(n, *kw["observation_space"].shape)
        np.testing.assert_array_equal(flat[key], want)
    np.testing.assert_array_equal(flat["actions"], np.asarray(kw["actions"]).reshape(-1))
    np.testing.assert_array_equal(flat["terminations"], term)
    np.testing.assert_array_equal(flat["truncations"], trunc & ~term)
    if kw["rewards"] is not None:
        np.testing.assert_array_equal(flat["rewards"], np.asarray(kw["rewards"], dtype=np.float32))
    ids = kw["trajectory_ids"]
    np.testing.assert_array_equal(buf.trajectory_ids, np.arange(buf.n_trajectories) if ids is None else ids)


@hostile(200)
@given(case=flat_cases())
def test_flat_array_constructor(case: tuple[dict[str, Any], list[str]], scratch: Path) -> None:
    kw, names = case
    label = "+".join(names) or "valid"
    # Valid input must load: benign changes only, and no id list made too short by an extra trajectory end.
    must_load = all(FLAT_CORRUPTIONS[name] is False for name in names)
    must_load = must_load and not ("extra_end" in names and kw["trajectory_ids"] is not None)
    try:
        buf = DemonstrationBuffer(**kw)
    except DOCUMENTED as err:
        refused("DemonstrationBuffer(arrays)", label, err)
        assert not must_load, f"refused valid input ({label}): {err}"
        return
    accepted("DemonstrationBuffer(arrays)", label)
    assert not any(FLAT_CORRUPTIONS[name] is True for name in names), f"accepted invalid input: {names}"
    _check_flat_buffer(buf, kw)
    assert_round_trip(buf, scratch / "flat.npz")


# ----- DemonstrationBuffer.from_trajectories --------------------------------------------------------------
BOX = spaces.Box(-10.0, 10.0, (2,), np.float32)
TRAJ_MUST_REFUSE = (
    "no_trajectories",
    "empty_trajectory",
    "obs_one_short",
    "duplicate_ids",
    "mixed_rewards",
    "other_obs_width",
    "terminal_not_bool",
    "nan_rewards",
)


@st.composite
def trajectory_cases(draw: Any) -> tuple[list[dict[str, Any]], list[str]]:
    """Trajectory fields for 0-4 trajectories, with drawn corruptions; returns (fields, corruption names)."""
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    count = draw(st.integers(0, 4))
    names = ["no_trajectories"] if count == 0 else []
    with_rewards, ids = draw(st.booleans()), draw(st.sampled_from(["none", "unique", "small"]))
    fields = []
    for j in range(count):
        length = draw(st.integers(0, 4))
        names += ["empty_trajectory"] if length == 0 else []
        fields.append(
            {
                "obs": rng.uniform(-9, 9, size=(length + 1, 2)).astype(np.float32),
                "acts": rng.integers(0, 3, size=length),
                "terminal": bool(rng.random() < 0.5),
                "rewards": rng.normal(size=length).astype(np.float32) if with_rewards else None,
                "traj_id": {"none": None, "unique": 1000 + j, "small": int(rng.integers(0, 3))}[ids],
            }
        )
    if ids == "small" and len({f["traj_id"] for f in fields}) < len(fields):
        names.append("duplicate_ids")
    for name in draw(st.lists(st.sampled_from(TRAJ_MUST_REFUSE[2:]), max_size=2, unique=True)) if fields else []:
        f = fields[int(rng.integers(len(fields)))]
        if name == "obs_one_short" and len(f["acts"]):
            f["obs"] = f["obs"][:-1]
        elif name == "mixed_rewards" and len(fields) > 1:
            f["rewards"] = None if f["rewards"] is not None else np.zeros(len(f["acts"]), np.float32)
        elif name == "other_obs_width" and len(fields) > 1:
            f["obs"] = np.zeros((len(f["obs"]), 3), np.float32)
        elif name == "terminal_not_bool":
            f["terminal"] = "yes"
        elif name == "nan_rewards" and f["rewards"] is not None and len(f["acts"]):
            f["rewards"][0] = np.nan
        else:
            continue
        names.append(name)
    return fields, sorted(set(names))


@hostile(150)
@given(case=trajectory_cases())
def test_from_trajectories(case: tuple[list[dict[str, Any]], list[str]], scratch: Path) -> None:
    fields, names = case
    label = "+".join(names) or "valid"
    try:
        trajs = [Trajectory(**f) for f in fields]
        buf = DemonstrationBuffer.from_trajectories(trajs, BOX, spaces.Discrete(3))
    except DOCUMENTED as err:
        refused("from_trajectories", label, err)
        assert names, f"refused valid trajectories: {err}"
        return
    accepted("from_trajectories", label)
    assert not names, f"accepted invalid trajectories: {names}"
    lengths = [len(t) for t in trajs]
    assert buf.n_trajectories == len(trajs) and buf.n_transitions == sum(lengths)
    np.testing.assert_array_equal(buf.traj_ends, np.cumsum(lengths))
    np.testing.assert_array_equal(buf.traj_terminated, [t.terminal for t in trajs])
    if all(t.traj_id is not None for t in trajs):
        np.testing.assert_array_equal(buf.trajectory_ids, [t.traj_id for t in trajs])
    for got, want in zip(buf.trajectories(), trajs, strict=True):  # the data come back as given
        np.testing.assert_array_equal(got.obs, want.obs)
        np.testing.assert_array_equal(got.acts, want.acts)
    assert_round_trip(buf, scratch / "trajectories.npz")


def test_from_trajectories_refuses_non_trajectories_with_type_error() -> None:
    with pytest.raises(TypeError):
        DemonstrationBuffer.from_trajectories([{"obs": np.zeros((2, 2)), "acts": [0]}], BOX, spaces.Discrete(3))


# ----- load_mimic_csv on generated CSV text -----------------------------------------------------------------
MIMIC_FEATURES = ("HR", "BUN", "gender")  # one z-scored, one log-scaled and one binary column
# Corruption -> True: must be refused; False: valid, must load; None: either (checked if it loads).
MIMIC_CORRUPTIONS = {
    "duplicate_row": True,
    "empty_cell": True,
    "nan_cell": True,
    "inf_cell": True,
    "text_cell": True,
    "overflow_cell": True,
    "negative_dose": True,
    "died_is_2": True,
    "fractional_bloc": True,
    "bun_below_log_domain": True,
    "missing_column": True,
    "duplicated_column": True,
    "short_row": True,
    "header_only": True,
    "empty_file": True,
    "no_nonzero_dose": True,
    "bad_bins": True,
    "odd_header_spelling": False,
    "extra_column": False,
    "blank_lines": False,
    "bins_given": False,
}


@st.composite
def mimic_cases(draw: Any) -> tuple[list[list[str]], list[str], tuple[float, ...] | None]:
    """CSV rows (header first, data shuffled: time unsorted), corruption names and the ``bins`` argument."""
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    header = ["icustayid", "bloc", "died_in_hosp", "max_dose_vaso", *MIMIC_FEATURES]
    rows = []
    for stay in rng.choice(10**6, size=draw(st.integers(1, 4)), replace=False):
        died = int(rng.integers(0, 2))
        for bloc in rng.choice(np.arange(1, 30), size=int(rng.integers(1, 5)), replace=False):
            dose = 0.0 if rng.random() < 0.4 else round(float(rng.uniform(0.01, 2.0)), 3)
            feats = [round(float(rng.uniform(40, 160)), 2), round(float(rng.uniform(1, 100)), 2), int(rng.integers(2))]
            rows.append([str(v) for v in (int(stay), int(bloc), died, dose, *feats)])
    rows = [rows[i] for i in rng.permutation(len(rows))]
    rows[0][3] = "0.5"  # at least one nonzero dose, so the quartile bins can be learned
    names = draw(st.lists(st.sampled_from(sorted(MIMIC_CORRUPTIONS)), max_size=2, unique=True))
    if "bad_bins" in names or "no_nonzero_dose" in names:  # given bins would override or excuse those
        names = [name for name in names if name != "bins_given"]
    bins: tuple[float, ...] | None = None
    r, c = int(rng.integers(len(rows))), 4 + int(rng.integers(len(MIMIC_FEATURES)))
    for name in sorted(names, key=lambda n: n == "short_row"):  # shorten a row after writing its cells
        cell = {"empty_cell": " ", "nan_cell": "nan", "inf_cell": "-inf", "text_cell": "abc", "overflow_cell": "1e400"}
        cell = cell.get(name)
        if cell is not None:
            rows[r][c] = cell
        elif name in ("negative_dose", "died_is_2", "fractional_bloc", "bun_below_log_domain"):
            col, value = {
                "negative_dose": (3, "-1"),
                "died_is_2": (2, "2"),
                "fractional_bloc": (1, "1.5"),
                "bun_below_log_domain": (5, "-0.5"),
            }[name]
            rows[r][col] = value
        elif name == "duplicate_row":
            rows.append(list(rows[r]))
        elif name == "no_nonzero_dose":
            for row in rows:
                row[3] = "0"
        elif name in ("bins_given", "bad_bins"):
            bins = (0.1, 0.5, 1.0) if name == "bins_given" else (1.0, 0.5, 0.1)
        elif name == "short_row":
            rows[r] = rows[r][:3]
    header = _mimic_header(header, names)
    if "extra_column" in names:
        header, rows = [*header, "notes"], [[*row, "x"] for row in rows]
    lines = [header, *rows] if "header_only" not in names else [header]
    lines = [] if "empty_file" in names else lines
    if "blank_lines" in names:
        lines = [line for row in lines for line in (row, [])]
    return lines, names, bins


def _mimic_header(header: list[str], names: list[str]) -> list[str]:
    if "missing_column" in names:
        header = [h if h != "BUN" else "BUN_typo" for h in header]
    if "duplicated_column" in names:
        header = [h if h != "gender" else "HR" for h in header]
    if "odd_header_spelling" in names:  # quotes, spaces and case are not part of a column's name
        header = [f'"{h.upper()}"' if i % 2 else f" {h.lower()} " for i, h in enumerate(header)]
    return header


def _expected_mimic(lines: list[list[str]], names: list[str]) -> dict[str, np.ndarray]:
    """What the loader should produce, computed independently: rows sorted by (stay, bloc)."""
    data = np.array([[float(v) for v in row[:7]] for row in lines[1:] if row], dtype=np.float64)
    data = data[np.lexsort((data[:, 1], data[:, 0]))]
    return {"stay": data[:, 0].astype(np.int64), "died": data[:, 2], "dose": data[:, 3], "raw": data[:, 4:7]}


@hostile(150)
@given(case=mimic_cases())
def test_mimic_csv_loader(case: tuple[list[list[str]], list[str], tuple[float, ...] | None], scratch: Path) -> None:
    lines, names, bins = case
    label = "+".join(sorted(names)) or "valid"
    path = scratch / "mimic.csv"
    path.write_text("".join(",".join(row) + "\n" for row in lines))
    must_load = all(MIMIC_CORRUPTIONS[name] is False for name in names)
    try:
        buf, prep = load_mimic_csv(path, bins=bins, observation_columns=MIMIC_FEATURES)
    except DOCUMENTED as err:
        refused("load_mimic_csv", label, err)
        assert not must_load, f"refused a valid table ({label}): {err}"
        return
    accepted("load_mimic_csv", label)
    assert not any(MIMIC_CORRUPTIONS[name] is True for name in names), f"accepted a bad table: {names}"
    want = _expected_mimic(lines, names)
    stays, counts = np.unique(want["stay"], return_counts=True)
    assert buf.n_transitions == len(want["stay"]) and buf.n_trajectories == len(stays)
    np.testing.assert_array_equal(buf.trajectory_ids, stays)
    np.testing.assert_array_equal(buf.trajectory_lengths(), counts)
    assert buf.traj_terminated.all()  # discharge and death are absorbing
    flat = buf.flat()
    np.testing.assert_array_equal(flat["observations"], prep.transform(want["raw"]))  # sorted by (stay, bloc)
    assert np.all(np.isfinite(flat["observations"])), "non-finite observations"
    assert np.all(np.isfinite(prep.means)) and np.all(np.isfinite(prep.stds)), f"statistics overflowed: {prep}"
    np.testing.assert_array_equal(flat["actions"], prep.vaso_bins(want["dose"]))
    if bins is not None:
        assert prep.vaso_edges == bins
    np.testing.assert_array_equal(flat["rewards"][buf.traj_ends - 1], 1.0 - 2.0 * want["died"][buf.traj_ends - 1])
    assert_round_trip(buf, scratch / "mimic.npz")


def test_mimic_huge_finite_value_is_refused_not_flattened(scratch: Path) -> None:
    rows = [["icustayid", "bloc", "died_in_hosp", "max_dose_vaso", *MIMIC_FEATURES]]
    rows += [["7", str(b), "0", "0.5", "1e200" if b == 1 else str(60 + b), "20", "1"] for b in (1, 2, 3)]
    path = scratch / "huge.csv"
    path.write_text("".join(",".join(row) + "\n" for row in rows))
    with pytest.raises(ValueError, match="HR"):
        _, prep = load_mimic_csv(path, observation_columns=MIMIC_FEATURES)
        assert np.all(np.isfinite(prep.stds)), prep  # if it loads, at least the statistics must be finite


# ----- config loading: zoo.read_yaml + env_hyperparams + parse_overrides + check_kwargs -> BatchIRL ----------
CONFIG_ENV = "CartPole-v1"
_IN_CODE = ("buffer", "env", "device", "policy")  # passed by the caller, never from a config
BATCHIRL_KEYS = sorted(allowed_keys(BatchIRL, exclude=_IN_CODE))
_SCALARS = st.one_of(st.none(), st.booleans(), st.integers(-3, 10**6), st.floats(), st.text(max_size=6))
_NESTED_KEYS = st.sampled_from(["net_arch", "max_steps", "activation_fn", "mode", "bcq_threshold", "x"])
_VALUES = st.one_of(
    _SCALARS,
    st.lists(st.integers(-2, 300), max_size=3),
    st.dictionaries(_NESTED_KEYS, _SCALARS | st.lists(st.integers(-1, 64), max_size=2), max_size=2),
)


def _plausible(name: str) -> st.SearchStrategy[Any]:
    """Values of the keyword's own type (from its default), hostile ones included: NaN/inf, negatives, typos."""
    default = inspect.signature(BatchIRL).parameters[name].default
    if isinstance(default, bool):
        return st.booleans()
    if isinstance(default, int):
        return st.integers(-2, 50)
    if isinstance(default, float):
        return st.floats(-1.5, 2.5) | st.sampled_from([math.nan, math.inf])
    if isinstance(default, str):
        return st.sampled_from([default, "projection", "lstd_mu", "handmade", "bogus"])
    return st.none() | st.integers(0, 10) | st.dictionaries(_NESTED_KEYS, _SCALARS, max_size=2)


_ENTRY = st.lists(st.sampled_from(BATCHIRL_KEYS), max_size=4, unique=True).flatmap(
    lambda keys: st.fixed_dictionaries({key: st.one_of(_plausible(key), _plausible(key), _VALUES) for key in keys})
) | st.dictionaries(st.sampled_from(["n_timesteps", "policy"]) | st.text(max_size=4), _VALUES, max_size=2)
_STRUCTURED = st.fixed_dictionaries({CONFIG_ENV: _ENTRY}, optional={"default": _ENTRY | _SCALARS, "x": _SCALARS})
_CONFIG_TEXT = st.one_of(
    *[_STRUCTURED.map(yaml.safe_dump)] * 6,  # repeated: most examples should get past the YAML stage
    st.text(max_size=40),  # arbitrary text: sometimes YAML, rarely a mapping of mappings
    st.just("!!python/object/apply:os.system ['touch {marker}']"),  # must never run
    st.just("CartPole-v1:\n  gamma: [unclosed\n"),
)
_OVERRIDE_KEYS = st.sampled_from([*BATCHIRL_KEYS, "tril_kwargs.max_steps", "gamma.x", "a.b.c", ""])
_OVERRIDE_VALUES = st.sampled_from(["0.5", "[64, 64]", "true", "null", "{a: 1}", "[", "!!python/name:os.system", "-5"])
_OVERRIDE = st.one_of(*[st.builds("{}:{}".format, _OVERRIDE_KEYS, _OVERRIDE_VALUES)] * 4, st.text(max_size=12))


@pytest.fixture(scope="module")
def small_buffer() -> DemonstrationBuffer:
    rng = np.random.default_rng(0)
    trajs = [
        Trajectory(rng.uniform(-1, 1, (6, 2)).astype(np.float32), rng.integers(0, 2, 5), k % 2 == 0) for k in range(4)
    ]
    return DemonstrationBuffer.from_trajectories(trajs, spaces.Box(-1, 1, (2,), np.float32), spaces.Discrete(2))


def _check_overrides(items: list[str], params: dict[str, Any]) -> None:
    """Each ``key:value`` override sits at its dotted path with its YAML value (when no later one overlaps)."""
    keys = [item.partition(":")[0] for item in items]
    for item, key in zip(items, keys, strict=True):
        overlapping = [k for k in keys if k == key or k.startswith(f"{key}.") or key.startswith(f"{k}.")]
        if len(overlapping) > 1:
            continue
        node: Any = params
        for part in key.split("."):
            node = node[part]
        assert node == yaml.safe_load(item.partition(":")[2]) or node != node  # NaN equals nothing


@hostile(120)
@given(text=_CONFIG_TEXT, overrides=st.lists(_OVERRIDE, max_size=3))
def test_config_loader(text: str, overrides: list[str], scratch: Path, small_buffer: DemonstrationBuffer) -> None:
    marker, path = scratch / "pwned", scratch / "config.yml"
    path.write_text(text.replace("{marker}", str(marker)))
    stage = "read_yaml+env_hyperparams"
    try:
        hp = env_hyperparams(read_yaml(path), CONFIG_ENV, str(path))
        stage = "parse_overrides"
        params = parse_overrides(overrides)
        _check_overrides(overrides, params)
        hp = deep_merge(hp, params)
        hp.pop("n_timesteps", None)
        policy = hp.pop("policy", "MlpPolicy")
        stage = "check_kwargs"
        check_kwargs(BatchIRL, hp, str(path), exclude=_IN_CODE)
        stage = "BatchIRL()"
        model = BatchIRL(policy, buffer=small_buffer, device="cpu", **hp)
    except DOCUMENTED as err:
        refused("config", stage, err)
        assert not marker.exists(), "the YAML ran code"
        return
    accepted("config", "all stages")
    assert not marker.exists(), "the YAML ran code"
    for key, value in hp.items():  # the model holds what the config said (None kwargs mean "no overrides")
        want = {} if value is None and key.endswith("_kwargs") else value
        stored = getattr(model, key, want)
        assert stored == want or want != want, (key, stored, want)  # NaN equals nothing


@pytest.mark.parametrize(
    ("kwargs", "error", "match"),
    [
        ({"estimator": "dsnf"}, ValueError, "estimator must be one of"),  # was accepted, failed after TRIL trained
        ({"features": "hand-made"}, ValueError, "features must be one of"),
        ({"epsilon": math.nan}, ValueError, "epsilon must be >= 0"),  # NaN silently disabled the stopping rule
        ({"delta": "0.1"}, TypeError, "delta must be a number"),  # was a TypeError after the first iteration
        ({"accuracy_change_tol": -0.5}, ValueError, "accuracy_change_tol must be >= 0"),
        ({"policy_kwargs": {"net_arch": [-1]}}, ValueError, "do not build a policy"),  # was torch's RuntimeError
        ({"policy_kwargs": {"activation_fn": "no_such"}}, ValueError, "unknown activation"),
    ],
)
def test_batchirl_refuses_bad_arguments_when_built(
    kwargs: dict[str, Any], error: type[Exception], match: str, small_buffer: DemonstrationBuffer
) -> None:
    with pytest.raises(error, match=match):
        BatchIRL("MlpPolicy", small_buffer, device="cpu", **kwargs)


def test_batchirl_takes_activation_names_as_configs_write_them(small_buffer: DemonstrationBuffer) -> None:
    model = BatchIRL("MlpPolicy", small_buffer, device="cpu", policy_kwargs={"activation_fn": "relu"})
    assert any(isinstance(m, nn.ReLU) for m in model.policy.q_net.modules())


def test_zero_width_layer_is_refused(small_buffer: DemonstrationBuffer) -> None:
    with pytest.raises(ValueError, match="net_arch"):
        BatchIRL("MlpPolicy", small_buffer, device="cpu", policy_kwargs={"net_arch": [0]})
