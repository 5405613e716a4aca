"""The Fig. 3 grid runner: resuming, the summary statistics, the method registry, an end-to-end run, Ray."""

from __future__ import annotations

import json
import math
import sys
from pathlib import Path
from typing import Any

import pytest
import torch as th

from benchmarks import grid
from benchmarks.methods import RandomPolicy, RunSpec, method_config, run_method, score_policy
from benchmarks.plots import markdown_table, provenance, summarise
from sb3_batchirl.data.bundled import load_demonstrations

ENV = "MountainCar-v0"  # the smallest bundled data: 100 trajectories of at most 200 steps
TINY_TRIL = {"tril_kwargs": {"max_steps": 200, "eval_interval": 100}}


def _jobs(overrides: dict | None = None, methods: tuple[str, ...] = ("random", "il")) -> list[grid.Job]:
    return grid.build_jobs([ENV], [1], methods, [0, 1], overrides or TINY_TRIL, "handmade", 20, "unused")


def _row(job: grid.Job, status: str = "ok") -> dict:
    return {
        "env": job.env_id,
        "n_trajectories": job.n_trajectories,
        "method": job.method,
        "seed": job.seed,
        "config_hash": grid.config_hash(job.config),
        "status": status,
        "return_mean": -150.0,
        "score": 0.5,
        "seconds": 1.0,
        "config": job.config,
    }


def test_resume_skips_finished_runs(tmp_path: Path) -> None:
    csv_path = tmp_path / "runs.csv"
    jobs = _jobs()
    finished = next(j for j in jobs if j.method == "il" and j.seed == 0)
    grid.append_row(csv_path, _row(finished))
    rows = grid.read_rows(csv_path)  # a CSV round trip: every cell comes back as a string
    todo = grid.pending_jobs(jobs, rows)
    assert finished not in todo and len(todo) == len(jobs) - 1
    # A changed TRIL budget changes IL's config hash (so IL is redone) but not the random policy's.
    changed = _jobs({"tril_kwargs": {"max_steps": 300, "eval_interval": 100}})
    redo = grid.pending_jobs(changed, rows)
    assert len(redo) == len(changed)
    assert grid.grid_rows(changed, rows) == [] and len(grid.grid_rows(jobs, rows)) == 1
    random0 = next(j for j in jobs if j.method == "random" and j.seed == 0)
    assert random0.key == next(j for j in changed if j.method == "random" and j.seed == 0).key


def test_failed_runs_count_as_finished_unless_retried(tmp_path: Path) -> None:
    jobs = _jobs()
    grid.append_row(tmp_path / "runs.csv", _row(jobs[0], status="error"))
    rows = grid.read_rows(tmp_path / "runs.csv")
    assert jobs[0] not in grid.pending_jobs(jobs, rows)
    assert jobs[0] in grid.pending_jobs(jobs, rows, retry_failed=True)


def test_summary_mean_and_standard_error_are_exact(tmp_path: Path) -> None:
    csv_path = tmp_path / "runs.csv"
    base = {
        "env": "E-v0",
        "n_trajectories": 10,
        "method": "m",
        "config_hash": "h",
        "status": "ok",
        "expert_return": 10.0,
        "random_return": 0.0,
        "seconds": 2.0,
    }
    for seed, ret in enumerate([1.0, 2.0, 4.0]):
        grid.append_row(csv_path, {**base, "seed": seed, "return_mean": ret, "score": ret / 10.0})
    grid.append_row(csv_path, {**base, "seed": 3, "status": "error", "error": "boom"})
    grid.append_row(csv_path, {**base, "method": "solo", "seed": 0, "return_mean": 5.0, "score": 0.5})
    summary = {e["method"]: e for e in summarise(grid.read_rows(csv_path))}
    m = summary["m"]
    # values 1, 2, 4: mean 7/3, sample variance 7/3, standard error sqrt(7/3) / sqrt(3) = sqrt(7) / 3
    assert m["return_mean"] == pytest.approx(7 / 3, rel=1e-12)
    assert m["return_se"] == pytest.approx(math.sqrt(7) / 3, rel=1e-12)
    assert m["score_mean"] == pytest.approx(7 / 30, rel=1e-12)
    assert m["score_se"] == pytest.approx(math.sqrt(7) / 30, rel=1e-12)
    assert (m["runs"], m["failed"]) == (3, 1)
    assert summary["solo"]["return_se"] is None  # one seed: no standard error
    table = markdown_table(list(summary.values()), ["m", "solo", "absent"], {"E-v0": {"expert": 10.0, "random": 0.0}})
    assert "| E-v0 | 10 | 2.3 ± 0.9 (0.23 ± 0.09) [1 failed] | 5.0 (0.50) | — | 10.0 | 0.0 |" in table


def test_method_config_routes_overrides() -> None:
    overrides = {
        "solver_steps": 50,
        "estimator_kwargs": {"max_steps": 9},
        "tril_kwargs": {"max_steps": 7},
        "scirl": {"n_iterations": 3},
        "lstd_mu": {"estimator_kwargs": {"reg": 0.1}},
    }
    assert method_config("batchirl", overrides)["batchirl_kwargs"]["estimator_kwargs"] == {"max_steps": 9}
    lstd = method_config("lstd_mu", overrides, "tril")["batchirl_kwargs"]
    assert lstd["estimator"] == "lstd_mu" and lstd["features"] == "tril" and lstd["estimator_kwargs"] == {"reg": 0.1}
    # LSTD-mu stays in the paper's loop whatever weight step the shared settings ask of BatchIRL
    paper = method_config("lstd_mu", {"weight_method": "discriminator", "contrast_kwargs": {"horizon": 3}})
    assert paper["batchirl_kwargs"]["contrast"] is None and paper["batchirl_kwargs"]["weight_method"] == "max_margin"
    assert "contrast_kwargs" not in paper["batchirl_kwargs"]
    scirl = method_config("scirl", overrides)
    assert scirl["solver_steps"] == 50 and scirl["scirl_kwargs"] == {"n_iterations": 3} and "tril_kwargs" not in scirl
    assert method_config("il", overrides)["tril_kwargs"] == {"max_steps": 7}
    assert method_config("random", overrides) == {}
    with pytest.raises(ValueError, match="unknown method"):
        method_config("gail", overrides)


def test_figures_name_their_hardware_and_versions() -> None:
    import os
    import platform

    import stable_baselines3

    line = provenance()
    assert line.startswith(f"{platform.machine()}, {os.cpu_count()} CPUs; ")
    assert f"torch {th.__version__}" in line and f"stable_baselines3 {stable_baselines3.__version__}" in line


def test_tril_alone_reproduces_batchirl_warm_start() -> None:
    # The "tril" method must see BatchIRL's own split and seed: its network equals BatchIRL's pi_0.
    from sb3_batchirl.irl.batch_irl import BatchIRL

    buffer = load_demonstrations(ENV, n_trajectories=3, seed=1)
    tril = run_method("tril", RunSpec(ENV, buffer, 1, method_config("tril", TINY_TRIL))).policy
    tiny: dict[str, Any] = {"n_iterations": 1, "solver_steps": 5, "estimator": "lstd_mu", "features": "handmade"}
    model = BatchIRL("MlpPolicy", buffer, seed=1, device="cpu", tril_kwargs=TINY_TRIL["tril_kwargs"], **tiny)
    model.learn()
    assert model.tril is not None
    for name, value in model.tril.policy.state_dict().items():
        assert th.equal(value, tril.state_dict()[name]), name


def test_random_policy_scores_near_the_random_reference() -> None:
    buffer = load_demonstrations("CartPole-v1")

    def fresh() -> RandomPolicy:
        return RandomPolicy(buffer.observation_space, buffer.action_space, seed=0)  # type: ignore[arg-type]

    assert fresh().predict(buffer.flat()["observations"][0])[0].shape == ()  # a single observation: one action
    mean, _ = score_policy(fresh(), "CartPole-v1", 20, seed=3)
    assert mean == score_policy(fresh(), "CartPole-v1", 20, seed=3)[0]  # seeded policy and episodes: repeatable
    assert abs(mean - float(buffer.random_return)) < 10.0  # type: ignore[arg-type]


def test_end_to_end_tiny_grid(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    argv = [
        "--envs",
        ENV,
        "--sizes",
        "1",
        "--methods",
        "random",
        "il",
        "--seeds",
        "0",
        "--workers",
        "1",
        "--out",
        str(tmp_path),
        "--set",
        "tril_kwargs.max_steps:200",
        "tril_kwargs.eval_interval:100",
    ]
    grid.main(argv)
    rows = grid.read_rows(tmp_path / "runs.csv")
    assert [(r["method"], r["status"]) for r in rows] == [("random", "ok"), ("il", "ok")]
    for row in rows:
        assert json.loads(row["config"])["episodes"] == 20 and "torch" in json.loads(row["versions"])
    table = (tmp_path / "table.md").read_text()
    assert f"| {ENV} | 1 |" in table and "random" in table and "il" in table
    assert (tmp_path / "fig3.png").stat().st_size > 1000
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert {e["method"] for e in summary["summary"]} == {"random", "il"}
    grid.main(argv)  # resumes: nothing is redone
    assert len(grid.read_rows(tmp_path / "runs.csv")) == 2
    assert "0 to do" in capsys.readouterr().out


def test_local_pool_runs_jobs_in_worker_processes() -> None:
    jobs = _jobs(methods=("random",))
    rows: list[dict] = []
    grid.execute(jobs, "local", 2, rows.append)
    assert sorted(r["seed"] for r in rows) == [0, 1] and all(r["status"] == "ok" for r in rows)


def test_ray_backend_errors_clearly_when_missing(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(sys.modules, "ray", None)  # makes `import ray` fail whether or not Ray is installed
    with pytest.raises(RuntimeError, match="pip install"):
        grid.execute(_jobs(methods=("random",)), "ray", 1, lambda row: None)
    with pytest.raises(SystemExit, match="--backend ray needs Ray"):
        grid.main(["--envs", ENV, "--methods", "random", "--backend", "ray", "--out", str(tmp_path)])
    assert not (tmp_path / "runs.csv").exists()


def test_larger_sizes_use_a_generated_and_cached_file(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    # Stand-ins keep it fast: "bundled" means at most 5 trajectories, and generation draws from the bundled file.
    from benchmarks import methods
    from sb3_batchirl.data import bundled

    calls: list[int] = []

    def fake_generate(env_id: str, n_trajectories: int, seed: int = 0) -> Any:
        calls.append(n_trajectories)
        return load_demonstrations(env_id, n_trajectories=n_trajectories, seed=seed)

    monkeypatch.setattr(methods, "BUNDLED_TRAJECTORIES", 5)
    monkeypatch.setattr(bundled, "generate_demonstrations", fake_generate)
    argv = [
        "--envs",
        ENV,
        "--sizes",
        "1",
        "8",
        "--methods",
        "random",
        "--seeds",
        "0",
        "1",
        "--workers",
        "1",
        "--episodes",
        "2",
        "--out",
        str(tmp_path),
    ]
    grid.main(argv)
    cached = methods.generated_path(tmp_path, ENV, 8)
    assert cached.is_file() and calls == [8]
    rows = grid.read_rows(tmp_path / "runs.csv")
    sources = {int(r["n_trajectories"]): json.loads(r["config"])["data"]["source"] for r in rows}
    assert sources == {1: "bundled", 8: "generated"} and all(r["status"] == "ok" for r in rows)
    grid.main([*argv, "--seeds", "2"])  # a new seed of size 8 reuses the cached file
    assert calls == [8]
