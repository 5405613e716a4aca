"""ICU-Sepsis demonstrations: shapes, episode ends, seeding, speed, and the exact survival / ceiling figures."""

from __future__ import annotations

import importlib.util
import time

import numpy as np
import pytest
from gymnasium import spaces

from sb3_batchirl.envs import sepsis
from sb3_batchirl.envs.sepsis import (
    DEATH,
    SEPSIS_FEATURES,
    SURVIVAL,
    SepsisModel,
    clinician_action_matching_ceiling,
    empirical_action_matching_ceiling,
    generate_sepsis_demonstrations,
    load_sepsis_model,
    sepsis_feature_names,
    sepsis_states,
    survival_rate,
)

pytestmark = pytest.mark.skipif(importlib.util.find_spec("icu_sepsis") is None, reason="icu-sepsis not installed")


@pytest.fixture(scope="module")
def model() -> SepsisModel:
    m = load_sepsis_model()
    m.samplers  # noqa: B018  (build the cached sampling tables once, outside the timed test)
    return m


@pytest.fixture(scope="module")
def big(model: SepsisModel):
    return generate_sepsis_demonstrations(10_000, seed=1, model=model)


def test_loader_is_cached_and_read_only(model: SepsisModel) -> None:
    assert load_sepsis_model() is model
    assert model.feature_names == SEPSIS_FEATURES and len(SEPSIS_FEATURES) == 47
    with pytest.raises(ValueError):
        model.tx_mat[0, 0, 0] = 1.0
    # the column order claimed in the module docstring: SOFA is column 31
    assert (
        np.corrcoef(model.state_cluster_centers[:DEATH, SEPSIS_FEATURES.index("SOFA")], model.sofa_scores[:DEATH])[0, 1]
        > 0.99
    )


def test_missing_package_names_the_install_command(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(sepsis.importlib.util, "find_spec", lambda name: None)
    with pytest.raises(ImportError, match=r'pip install --no-deps "icu-sepsis==2.0.1"'):  # never its legacy gym
        load_sepsis_model()


def test_shapes_and_spaces(model: SepsisModel) -> None:
    buf = generate_sepsis_demonstrations(300, seed=0, model=model)
    assert buf.observation_space == spaces.Box(-np.inf, np.inf, shape=(48,), dtype=np.float32)
    assert buf.action_space == spaces.Discrete(5) and buf.n_trajectories == 300
    assert buf.metadata["feature_names"] == list(sepsis_feature_names())
    flat, ro = buf.flat(), sepsis_states(buf, model)
    np.testing.assert_array_equal(flat["actions"], ro.vaso_bins)
    np.testing.assert_array_equal(flat["observations"][:, -1], ro.fluid_bins)  # fluid of this step, as 0..4
    np.testing.assert_allclose(flat["observations"][:, :-1], model.state_cluster_centers[ro.state_ids], atol=1e-6)
    assert set(np.unique(ro.fluid_bins)) <= set(range(5)) and ro.state_ids.max() < DEATH
    assert np.all(model.expert_policy[ro.state_ids, 5 * ro.fluid_bins + ro.vaso_bins] > 0)


def test_terminations_and_truncations(model: SepsisModel) -> None:
    buf = generate_sepsis_demonstrations(2000, seed=0, max_steps=3, model=model)
    flat, ro = buf.flat(), sepsis_states(buf, model)
    lengths = buf.trajectory_lengths()
    assert lengths.max() == 3 and lengths.min() >= 1
    np.testing.assert_array_equal(flat["terminations"], np.isin(ro.next_state_ids, [DEATH, SURVIVAL]))
    trunc = flat["truncations"]
    assert trunc.sum() > 0 and np.all(lengths[~buf.traj_terminated] == 3)
    assert np.all(ro.next_state_ids[trunc] < DEATH)  # cut while still in care: not terminal
    term = flat["terminations"]
    np.testing.assert_array_equal(flat["next_observations"][term], flat["observations"][term])
    np.testing.assert_array_equal(flat["rewards"], (ro.next_state_ids == SURVIVAL).astype(np.float32))
    # the truncated s' is the real next state, with the fluid the clinicians give there
    centers = model.state_cluster_centers[ro.next_state_ids[trunc]]
    np.testing.assert_allclose(flat["next_observations"][trunc, :-1], centers, atol=1e-6)
    np.testing.assert_array_equal(flat["next_observations"][trunc, -1], ro.next_fluid_bins[trunc])


def test_seeding(model: SepsisModel) -> None:
    a = generate_sepsis_demonstrations(200, seed=5, jitter=0.1, model=model).flat()
    b = generate_sepsis_demonstrations(200, seed=5, jitter=0.1, model=model).flat()
    c = generate_sepsis_demonstrations(200, seed=6, jitter=0.1, model=model).flat()
    clean = generate_sepsis_demonstrations(200, seed=5, model=model).flat()
    for key in ("observations", "actions", "next_observations", "terminations", "truncations"):
        np.testing.assert_array_equal(a[key], b[key])
    assert len(a["actions"]) != len(c["actions"]) or not np.array_equal(a["observations"], c["observations"])
    np.testing.assert_array_equal(a["actions"], clean["actions"])  # jitter has its own random stream
    noise = a["observations"] - clean["observations"]
    assert 0.08 < noise[:, :-1].std() < 0.12 and np.all(noise[:, -1] == 0)


def test_drop_leaky(model: SepsisModel) -> None:
    full = generate_sepsis_demonstrations(50, seed=0, model=model).flat()["observations"]
    lean = generate_sepsis_demonstrations(50, seed=0, drop_leaky=True, model=model)
    assert lean.observation_space.shape == (46,)
    names = sepsis_feature_names(drop_leaky=True)
    assert "max_dose_vaso" not in names and "input_4hourly" not in names and len(names) == 46
    keep = [i for i, n in enumerate(sepsis_feature_names()) if n in names]
    np.testing.assert_array_equal(lean.flat()["observations"], full[:, keep])


def test_ten_thousand_patients_fast(model: SepsisModel) -> None:
    start = time.perf_counter()
    buf = generate_sepsis_demonstrations(10_000, seed=0, model=model)
    assert time.perf_counter() - start < 5.0
    assert buf.n_trajectories == 10_000 and 60_000 < buf.n_transitions < 100_000


def test_survival_rate_matches_published_figures(model: SepsisModel) -> None:
    clin = model.clinician_vaso()
    # Measured: 0.7818 without a horizon (ICU-Sepsis publishes 0.78 for the clinicians), 0.6920 within 20 steps.
    assert survival_rate(model, clin) == pytest.approx(0.7818, abs=5e-4)
    assert survival_rate(model, clin, horizon=20) == pytest.approx(0.6920, abs=5e-4)
    uniform = survival_rate(model, np.full((716 * 5, 5), 0.2))
    assert 0.76 < uniform < 0.80  # vasopressors move survival little in this model
    with pytest.raises(ValueError, match="probability"):
        survival_rate(model, np.full((716, 5, 5), 0.3))


def test_survival_rate_of_callables(model: SepsisModel) -> None:
    none = survival_rate(model, np.zeros((716, 5), dtype=np.int64))
    assert survival_rate(model, lambda obs: np.zeros(len(obs), dtype=np.int64)) == pytest.approx(none, abs=1e-12)
    # A callable that recognises the state from its centroid must reproduce the clinicians' table exactly.
    lookup = {model.state_cluster_centers[s].astype(np.float32).tobytes(): s for s in range(DEATH)}
    clin = model.clinician_vaso()

    def clinician(obs: np.ndarray) -> np.ndarray:
        states = [lookup[np.ascontiguousarray(o[:-1]).tobytes()] for o in obs]
        return clin[states, obs[:, -1].astype(np.int64)]

    assert survival_rate(model, clinician) == pytest.approx(survival_rate(model, clin), abs=1e-9)


def test_expert_return_and_empirical_survival(big) -> None:
    assert big.expert_return == pytest.approx(0.6920, abs=5e-4)
    assert big.trajectory_returns().mean() == pytest.approx(big.expert_return, abs=0.02)  # 4 sigma of 10k patients


def test_action_matching_ceiling(model: SepsisModel, big) -> None:
    exact = clinician_action_matching_ceiling(model)
    # Measured: top-1 0.864, top-3 0.962; always "no vasopressor" scores 0.859.
    assert 0.2 <= exact["top1"] <= exact["top3"] <= 1.0
    assert exact["top1"] == pytest.approx(0.864, abs=2e-3) and exact["top3"] == pytest.approx(0.962, abs=2e-3)
    assert exact["always_none_top1"] <= exact["top1"]
    emp = empirical_action_matching_ceiling(big, model)
    assert emp["top1"] == pytest.approx(exact["top1"], abs=0.01)
    assert emp["top3"] == pytest.approx(exact["top3"], abs=0.01)
    assert emp["top1_hits"] == pytest.approx(exact["top1"], abs=0.02)


def test_states_survive_a_split(model: SepsisModel) -> None:
    buf = generate_sepsis_demonstrations(100, seed=2, model=model)
    _, _, test = buf.split((0.6, 0.2, 0.2), seed=0)
    ro = sepsis_states(test, model)
    np.testing.assert_array_equal(ro.patient_ids, test.trajectory_ids)
    centers = model.state_cluster_centers[ro.state_ids]
    np.testing.assert_allclose(test.flat()["observations"][:, :-1], centers, atol=1e-6)
