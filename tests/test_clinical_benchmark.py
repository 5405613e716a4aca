"""The ICU-Sepsis Table 1 runner: the top-k metric, the 60/20/20 split, the scores' ranking, the quick run, seeding."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import numpy as np
import pytest
import torch as th

from benchmarks import clinical
from benchmarks.clinical_plots import reward_sentence
from benchmarks.methods import METHOD_NAMES, RandomPolicy, RunSpec, method_config

needs_sepsis = pytest.mark.skipif(importlib.util.find_spec("icu_sepsis") is None, reason="icu-sepsis not installed")
TINY_IL = {"tril_kwargs": {"max_steps": 100, "eval_interval": 50}, "validation_fraction": clinical.INNER_VALIDATION}


@pytest.fixture(autouse=True)
def _one_thread():
    before = th.get_num_threads()
    th.set_num_threads(1)
    yield
    th.set_num_threads(before)


@pytest.fixture(scope="module")
def small():
    return clinical.cohort(200, 0, 0.0, False)


def test_top_k_on_a_hand_made_example() -> None:
    scores = np.array(
        [
            [0.1, 0.5, 0.2, 0.9, 0.0],  # order 3, 1, 2, 0, 4
            [0.3, 0.3, 0.3, 0.0, 0.0],  # ties: 0, 1, 2 (lower action first, as argmax)
            [0.0, 0.1, 0.2, 0.3, 0.4],  # order 4, 3, 2, 1, 0
            [1.0, 0.0, 0.0, 0.0, 0.5],  # order 0, 4, 1, 2, 3
        ]
    )
    actions = np.array([3, 1, 2, 2])
    assert clinical.top_k_accuracy(scores, actions, 1) == pytest.approx(1 / 4)  # row 0 only
    assert clinical.top_k_accuracy(scores, actions, 3) == pytest.approx(3 / 4)  # rows 0, 1, 2; in row 3 action 2 is 4th
    assert clinical.top_k_accuracy(scores, actions, 5) == 1.0
    assert clinical.top_k_accuracy(scores, scores.argmax(axis=1), 1) == 1.0  # top-1 is the argmax, ties included


def test_random_scores_give_the_expected_top_k() -> None:
    from gymnasium import spaces

    policy = RandomPolicy(spaces.Box(-1, 1, (2,)), spaces.Discrete(5))
    scores = clinical.action_scores(policy, np.zeros((20_000, 2), dtype=np.float32), 5, seed=3)
    actions = np.zeros(20_000, dtype=np.int64)
    assert clinical.top_k_accuracy(scores, actions, 1) == pytest.approx(0.2, abs=0.015)
    assert clinical.top_k_accuracy(scores, actions, 3) == pytest.approx(0.6, abs=0.015)


def test_reward_sentence_follows_the_numbers() -> None:
    centre = [-1.0, -0.5, 0.0, 0.5, 1.0]
    base = [0.0, 0.1, 0.2, 0.3, 0.4]  # reward rises with the feature: falls as it falls
    additive = {
        "MeanBP": {
            "bin": [0, 1, 2, 3, 4],
            "centre": centre,
            "count": [1] * 5,
            "none": base,
            "high": [b - 0.05 for b in base],
        }
    }
    text = reward_sentence([additive])
    assert "mean blood pressure falls, the reward of a high dose falls" in text
    assert "same in every bin (-0.0500)" in text and "prefers no vasopressor" in text
    interacting = {"MeanBP": {**additive["MeanBP"], "high": [0.5, 0.4, 0.3, 0.2, 0.1]}}
    text = reward_sentence([interacting, interacting])
    assert "high dose rises" in text and "margin over no vasopressor rises" in text and "2/2 seeds" in text
    assert "lowest bin a high dose scores above" in text and "same in every bin" not in text


@needs_sepsis
def test_split_is_60_20_20_by_trajectory_and_disjoint(small) -> None:
    train, val, test = clinical.clinical_split(small, seed=1)
    assert (train.n_trajectories, val.n_trajectories, test.n_trajectories) == (120, 40, 40)
    ids = [set(part.trajectory_ids.tolist()) for part in (train, val, test)]
    assert not (ids[0] & ids[1]) and not (ids[0] & ids[2]) and not (ids[1] & ids[2])
    assert set().union(*ids) == set(small.trajectory_ids.tolist())
    # The runners' own 75/25 split of the 80 % they get is exactly this train / validation split.
    from benchmarks.methods import _split

    dev, test_again = clinical.dev_test_split(small, seed=1)
    np.testing.assert_array_equal(test_again.trajectory_ids, test.trajectory_ids)
    inner = _split(RunSpec(clinical.ENV_ID, dev, 1, {}), clinical.INNER_VALIDATION)
    for mine, theirs in zip((train, val), inner):
        np.testing.assert_array_equal(mine.trajectory_ids, theirs.trajectory_ids)
    other = clinical.clinical_split(small, seed=2)[2]
    assert set(other.trajectory_ids.tolist()) != ids[2]  # the seed picks the split


def test_every_method_gets_the_inner_validation_fraction() -> None:
    settings = clinical._settings(clinical.build_parser().parse_args(["--quick"]))
    for method in METHOD_NAMES:
        cfg = method_config(method, settings["overrides"], clinical.BASELINE_FEATURES)
        fraction = (
            cfg["batchirl_kwargs"]["validation_fraction"]
            if "batchirl_kwargs" in cfg
            else cfg.get("validation_fraction", clinical.INNER_VALIDATION)
        )
        assert fraction == clinical.INNER_VALIDATION, method
    with pytest.raises(SystemExit, match="60/20/20"):
        clinical._settings(clinical.build_parser().parse_args(["--set", "validation_fraction:0.3"]))


@needs_sepsis
def test_q_scores_rank_the_greedy_action_first(small) -> None:
    from sb3_batchirl import BatchIRL

    model = BatchIRL("MlpPolicy", small, seed=0, device="cpu")  # untrained: its BCQ mask is arbitrary, still a mask
    obs = small.flat()["observations"]
    scores = clinical.action_scores(model, obs, 5)
    np.testing.assert_array_equal(scores.argmax(axis=1), model.predict(obs)[0])
    mask = model.policy.allowed_actions(th.as_tensor(obs)).numpy()
    worst_allowed = np.where(mask, scores, np.inf).min(axis=1)
    best_masked = np.where(mask, -np.inf, scores).max(axis=1)
    assert np.all(worst_allowed > best_masked)  # allowed actions first


@needs_sepsis
def test_a_cheap_method_is_deterministic_given_its_seed() -> None:
    data = {"n_trajectories": 200, "data_seed": 0, "jitter": 0.0, "drop_leaky": False}
    rows = [clinical.run_job(clinical.ClinicalJob("il", seed, TINY_IL, data)) for seed in (4, 4, 5)]
    assert all(r["status"] == "ok" for r in rows), rows
    keys = ("top1", "top3", "survival")
    assert [rows[0][k] for k in keys] == [rows[1][k] for k in keys]
    assert [rows[0][k] for k in keys] != [rows[2][k] for k in keys]  # another split and initialisation


@needs_sepsis
@pytest.mark.slow
def test_quick_main_writes_table_json_and_figure(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    clinical.main(["--quick", "--out", str(tmp_path)])
    printed = capsys.readouterr().out
    payload = json.loads((tmp_path / "clinical.json").read_text())
    table = (tmp_path / "table.md").read_text()
    assert (tmp_path / "reward_fig4.png").stat().st_size > 10_000
    assert all(r["status"] == "ok" for r in payload["runs"]) and len(payload["runs"]) == len(METHOD_NAMES)
    for method in METHOD_NAMES:
        entry = payload["summary"][method]
        assert entry["runs"] == 1 and 0.0 <= entry["top1"] <= entry["top3"] <= 1.0, method
        assert 0.0 <= entry["survival"] <= 1.0 and entry["train_seconds"] >= 0.0
        assert clinical.LABELS[method] in table and clinical.LABELS[method] in printed
    refs = payload["references"]
    assert refs["clinician_survival"] == pytest.approx(0.7818, abs=5e-4)  # ICU-Sepsis publishes 0.78
    assert payload["summary"]["random"]["survival"] == pytest.approx(refs["uniform_vaso_survival"], abs=1e-12)
    assert refs["per_seed"][0]["test_trajectories"] == 40
    assert payload["reward_sentence"] in table and "mean blood pressure" in payload["reward_sentence"]
    assert "reward_curves" in payload["runs"][0] and payload["runs"][0]["method"] == "batchirl"
