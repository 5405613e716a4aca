"""AI-Clinician CSV loader on small synthetic tables: binning, ordering, normalisation, reuse and bad input."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import pytest

from sb3_batchirl.data import DemonstrationBuffer
from sb3_batchirl.data.mimic import (
    DEFAULT_OBSERVATION_COLUMNS,
    MimicPreprocessing,
    load_mimic_csv,
    load_mimic_splits,
)

# The full AI-Clinician column list (REFERENCE section 7).
COLUMNS = (
    "bloc",
    "icustayid",
    "charttime",
    "gender",
    "age",
    "elixhauser",
    "re_admission",
    "died_in_hosp",
    "died_within_48h_of_out_time",
    "mortality_90d",
    "delay_end_of_record_and_discharge_or_death",
    "Weight_kg",
    "GCS",
    "HR",
    "SysBP",
    "MeanBP",
    "DiaBP",
    "RR",
    "SpO2",
    "Temp_C",
    "FiO2_1",
    "Potassium",
    "Sodium",
    "Chloride",
    "Glucose",
    "BUN",
    "Creatinine",
    "Magnesium",
    "Calcium",
    "Ionised_Ca",
    "CO2_mEqL",
    "SGOT",
    "SGPT",
    "Total_bili",
    "Albumin",
    "Hb",
    "WBC_count",
    "Platelets_count",
    "PTT",
    "PT",
    "INR",
    "Arterial_pH",
    "paO2",
    "paCO2",
    "Arterial_BE",
    "HCO3",
    "Arterial_lactate",
    "mechvent",
    "Shock_Index",
    "PaO2_FiO2",
    "median_dose_vaso",
    "max_dose_vaso",
    "input_total",
    "input_4hourly",
    "output_total",
    "output_4hourly",
    "cumulated_balance",
    "SOFA",
    "SIRS",
)
STAYS = {10: 3, 20: 4, 30: 5, 40: 3}  # icustayid -> number of blocs (15 rows)
DIED = {10: 0, 20: 1, 30: 0, 40: 1}
# 8 nonzero doses 1..8 among 15 rows: quartile edges 2.75, 4.5, 6.25
DOSES = [0, 1, 2, 0, 3, 4, 0, 5, 6, 0, 7, 8, 0, 0, 0]


def make_rows(seed: int = 0) -> list[dict[str, object]]:
    rng = np.random.default_rng(seed)
    rows, k = [], 0
    for stay, n in STAYS.items():
        for bloc in range(1, n + 1):
            row: dict[str, object] = {c: round(float(rng.uniform(1, 50)), 3) for c in COLUMNS}
            row.update(bloc=bloc, icustayid=stay, charttime=7_000_000 + 14_400 * bloc, died_in_hosp=DIED[stay])
            row.update(gender=stay % 20 // 10, mechvent=bloc % 2, re_admission=0, max_dose_vaso=DOSES[k])
            rows.append(row)
            k += 1
    return rows


def write_csv(path: Path, rows: list[dict[str, object]], columns: list[str] | None = None) -> Path:
    cols = list(columns or rows[0].keys())
    with open(path, "w", newline="") as fh:
        writer = csv.writer(fh)
        writer.writerow(cols)
        writer.writerows([[row.get(c, "") for c in cols] for row in rows])
    return path


@pytest.fixture
def table(tmp_path: Path) -> Path:
    return write_csv(tmp_path / "mimic.csv", make_rows())


def test_structure_and_outcomes(table: Path) -> None:
    buf, prep = load_mimic_csv(table)
    assert isinstance(buf, DemonstrationBuffer) and buf.observation_space.shape == (46,)
    assert prep.columns == DEFAULT_OBSERVATION_COLUMNS and "max_dose_vaso" not in prep.columns
    np.testing.assert_array_equal(buf.trajectory_ids, [10, 20, 30, 40])
    np.testing.assert_array_equal(buf.trajectory_lengths(), [3, 4, 5, 3])
    assert buf.traj_terminated.all() and not buf.flat()["truncations"].any()
    np.testing.assert_array_equal(buf.trajectory_returns(), [1, -1, 1, -1])  # +1 discharged, -1 died in hospital
    flat = buf.flat()
    ends = buf.traj_ends - 1
    np.testing.assert_array_equal(flat["next_observations"][ends], flat["observations"][ends])
    assert MimicPreprocessing.from_dict(json.loads(json.dumps(buf.metadata["preprocessing"]))) == prep


def test_vasopressor_bins(table: Path, tmp_path: Path) -> None:
    buf, prep = load_mimic_csv(table)
    np.testing.assert_allclose(prep.vaso_edges, [2.75, 4.5, 6.25])
    np.testing.assert_array_equal(buf.flat()["actions"], [0, 1, 1, 0, 2, 2, 0, 3, 3, 0, 4, 4, 0, 0, 0])
    _, fixed = load_mimic_csv(table, bins=(1.0, 2.0, 3.0))
    np.testing.assert_array_equal(
        fixed.vaso_bins(np.array([0, 0.5, 1, 1.5, 2, 3, 3.01, 100])), [0, 1, 1, 2, 2, 3, 4, 4]
    )
    # learned on two stays only: their nonzero doses are 1, 2, 3, 4
    _, part = load_mimic_csv(table, train_ids=[10, 20])
    np.testing.assert_allclose(part.vaso_edges, np.quantile([1, 2, 3, 4], [0.25, 0.5, 0.75]))
    with pytest.raises(ValueError, match="unknown"):
        load_mimic_csv(table, train_ids=[99])


def test_shuffled_rows_give_the_same_buffer(table: Path, tmp_path: Path) -> None:
    rows = make_rows()
    shuffled = [rows[i] for i in np.random.default_rng(3).permutation(len(rows))]
    a, _ = load_mimic_csv(table)
    b, _ = load_mimic_csv(write_csv(tmp_path / "shuffled.csv", shuffled))
    for key, value in a.flat().items():
        np.testing.assert_array_equal(value, b.flat()[key])


def test_normalisation(table: Path) -> None:
    buf, prep = load_mimic_csv(table)
    obs, rows = buf.flat()["observations"], make_rows()
    col = prep.columns.index
    raw_bun = np.log(0.1 + np.array([r["BUN"] for r in rows]))
    np.testing.assert_allclose(obs[:, col("BUN")], (raw_bun - raw_bun.mean()) / raw_bun.std(), rtol=1e-5)
    raw_hr = np.array([r["HR"] for r in rows])
    np.testing.assert_allclose(obs[:, col("HR")], (raw_hr - raw_hr.mean()) / raw_hr.std(), rtol=1e-5)
    np.testing.assert_allclose(
        obs[:, col("gender")], np.array([r["gender"] for r in rows], dtype=float) - 0.5
    )  # binary: minus 0.5
    np.testing.assert_allclose(obs[:, col("re_admission")], -0.5)  # constant binary column stays -0.5
    assert prep.kinds[col("input_4hourly")] == "log" and prep.kinds[col("gender")] == "binary"


def test_preprocessing_reused_on_a_second_file(table: Path, tmp_path: Path) -> None:
    _, prep = load_mimic_csv(table)
    other_rows = make_rows(seed=7)
    other = write_csv(tmp_path / "test.csv", other_rows)
    buf, same = load_mimic_csv(other, preprocessing=prep)
    assert same is prep
    raw = np.array([r["SysBP"] for r in other_rows])
    k = prep.columns.index("SysBP")
    np.testing.assert_allclose(buf.flat()["observations"][:, k], (raw - prep.means[k]) / prep.stds[k], rtol=1e-5)
    np.testing.assert_array_equal(buf.flat()["actions"], prep.vaso_bins(np.array(DOSES)))
    with pytest.raises(ValueError, match="preprocessing"):
        load_mimic_csv(other, preprocessing=prep, bins=(1, 2, 3))


def test_missing_columns_are_all_listed(tmp_path: Path) -> None:
    cols = [c for c in COLUMNS if c not in ("HR", "SOFA", "died_in_hosp")]
    path = write_csv(tmp_path / "missing.csv", make_rows(), cols)
    with pytest.raises(ValueError, match="missing") as err:
        load_mimic_csv(path)
    assert all(name in str(err.value) for name in ("HR", "SOFA", "died_in_hosp"))


def test_bad_cells_name_column_and_row(tmp_path: Path) -> None:
    rows = make_rows()
    rows[4]["GCS"] = ""  # stay 20, bloc 2
    with pytest.raises(ValueError, match=r"'GCS'.*icustayid=20, bloc=2"):
        load_mimic_csv(write_csv(tmp_path / "nan.csv", rows))
    rows = make_rows()
    rows[6]["Platelets_count"] = "nan"
    with pytest.raises(ValueError, match=r"'Platelets_count'.*icustayid=20, bloc=4"):
        load_mimic_csv(write_csv(tmp_path / "nan2.csv", rows))
    rows = make_rows()
    rows[5]["icustayid"] = ""
    with pytest.raises(ValueError, match=r"'icustayid'.*line 7"):  # header is line 1
        load_mimic_csv(write_csv(tmp_path / "noid.csv", rows))
    rows = make_rows()
    rows[0]["Albumin"] = ""  # not an observation column: ignored
    load_mimic_csv(write_csv(tmp_path / "unused.csv", rows))
    rows[1]["HR"] = "high"
    with pytest.raises(ValueError, match=r"'HR'.*non-numeric.*'high'.*icustayid=10, bloc=2"):
        load_mimic_csv(write_csv(tmp_path / "text.csv", rows))


def test_duplicates_and_domain_errors(tmp_path: Path) -> None:
    rows = make_rows()
    rows[2]["bloc"] = 2  # stay 10 now has bloc 2 twice
    with pytest.raises(ValueError, match=r"duplicated.*icustayid=10, bloc=2"):
        load_mimic_csv(write_csv(tmp_path / "dup.csv", rows))
    rows = make_rows()
    rows[3]["max_dose_vaso"] = -1
    with pytest.raises(ValueError, match="max_dose_vaso"):
        load_mimic_csv(write_csv(tmp_path / "neg.csv", rows))
    rows = make_rows()
    rows[3]["died_in_hosp"] = 2
    with pytest.raises(ValueError, match="died_in_hosp"):
        load_mimic_csv(write_csv(tmp_path / "died.csv", rows))


def test_aliases_and_case(table: Path, tmp_path: Path) -> None:
    rename = {"input_total": "input_total_tev", "input_4hourly": "Input_4hourly_TEV", "HR": "hr", "bloc": "BLOC"}
    rows = [{rename.get(k, k): v for k, v in row.items()} for row in make_rows()]
    a, _ = load_mimic_csv(table)
    b, _ = load_mimic_csv(write_csv(tmp_path / "tev.csv", rows))
    np.testing.assert_array_equal(a.flat()["observations"], b.flat()["observations"])


def test_columns_drop_leaky_and_splits(table: Path, tmp_path: Path) -> None:
    lean, prep = load_mimic_csv(table, drop_leaky=True)
    assert lean.observation_space.shape == (45,) and "input_4hourly" not in prep.columns
    few, prep = load_mimic_csv(table, observation_columns=["HR", "max_dose_vaso", "bun"], drop_leaky=True)
    assert prep.columns == ("HR", "BUN") and prep.kinds == ("z", "log") and few.observation_space.shape == (2,)
    (train, val, test), prep = load_mimic_splits(table, fractions=(0.5, 0.25, 0.25), seed=0)
    ids = np.concatenate([train.trajectory_ids, val.trajectory_ids, test.trajectory_ids])
    assert sorted(ids.tolist()) == [10, 20, 30, 40] and train.n_trajectories == 2
    _, direct = load_mimic_csv(table, train_ids=train.trajectory_ids)
    assert direct == prep  # the split learns its preprocessing on the training stays only
    lean.save(tmp_path / "lean.npz")
    assert DemonstrationBuffer.load(tmp_path / "lean.npz").metadata == lean.metadata  # JSON-able metadata
