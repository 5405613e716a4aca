"""``python -m sb3_batchirl train | collect | evaluate | enjoy`` with tiny budgets, the zoo log layout, the zoo."""

from __future__ import annotations

import csv
import importlib
import importlib.util
import os
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch as th
import yaml
from stable_baselines3.common.evaluation import evaluate_policy

from sb3_batchirl import BatchIRL, cli, load_demonstrations
from sb3_batchirl.cli import runs, train, zoo_integration
from sb3_batchirl.cli.commands import main_collect, main_enjoy, main_evaluate
from sb3_batchirl.cli.configs import load_config, parse_params

ROOT = Path(__file__).resolve().parent.parent
ENV = "MountainCar-v0"  # small bundled data: the fastest env to learn from
TINY = [
    "n_timesteps:1",
    "solver_steps:20",
    "tril_kwargs.max_steps:50",
    "tril_kwargs.eval_interval:25",
    "estimator_kwargs.max_steps:50",
    "estimator_kwargs.eval_interval:25",
]
TRAIN_ARGS = ["--env", ENV, "--n-trajectories", "3", "--seed", "0", "--device", "cpu", "-params", *TINY]


def _run(args: list[str], cwd: Path, module: str = "sb3_batchirl") -> subprocess.CompletedProcess[str]:
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")])}
    result = subprocess.run(
        [sys.executable, "-m", module, *args], cwd=cwd, env=env, capture_output=True, text=True, timeout=300
    )
    assert result.returncode == 0, f"{args} failed:\n{result.stdout}\n{result.stderr}"
    return result


@pytest.fixture(autouse=True)
def _restore_torch_threads() -> Iterator[None]:
    """The commands set torch to one thread (as the zoo's --num-threads); keep that out of other tests."""
    previous = th.get_num_threads()
    yield
    th.set_num_threads(previous)


@pytest.fixture(scope="module")
def workdir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A folder holding one finished run, trained through the real command line (quietly)."""
    path = tmp_path_factory.mktemp("cli")
    result = _run(["train", *TRAIN_ARGS, "--verbose", "0"], path)
    assert result.stdout == "", "--verbose 0 must be quiet"
    return path


def test_train_writes_the_zoo_layout(workdir: Path) -> None:
    run = workdir / "logs" / "batchirl" / f"{ENV}_1"
    for name in (f"{ENV}.zip", "history.csv", "reward_weights.csv", f"{ENV}/config.yml", f"{ENV}/args.yml"):
        assert (run / name).is_file(), name
    config = yaml.safe_load((run / ENV / "config.yml").read_text())
    assert config == load_config(ENV, overrides={**parse_params(TINY), "n_trajectories": 3})
    args = yaml.safe_load((run / ENV / "args.yml").read_text())
    assert args["env"] == ENV and args["params"] == TINY and args["seed"] == 0 and args["demos"] == "bundled"

    model = BatchIRL.load(run / f"{ENV}.zip", env=gym.make(ENV))
    with (run / "history.csv").open() as f:
        rows = list(csv.DictReader(f))
    assert list(rows[0]) == list(train.HISTORY_COLUMNS)
    assert [int(r["iteration"]) for r in rows] == [h.iteration for h in model.history] == [0, 1]
    assert rows[0]["policy"] == "TRIL" and rows[0]["margin"] == "" and rows[1]["qp_status"] == "optimal"
    assert float(rows[1]["distance"]) == pytest.approx(model.history[1].distance)
    with (run / "reward_weights.csv").open() as f:
        rows = list(csv.DictReader(f))
    np.testing.assert_allclose([float(r["weight"]) for r in rows], model.weights)
    # MountainCar (2 entries): the discriminator's quadratic basis, then one entry per action
    state = ["s0", "s1", "s0*s0", "s0*s1", "s1*s1"]
    names = [f"quadratic_{n}" for n in state] + [f"action={a}" for a in range(3)]
    assert [r["feature"] for r in rows] == names
    assert not (run.parent / f"{ENV}_1{runs.INCOMPLETE}").exists(), "the finished run was renamed into place"
    env = gym.make(ENV)
    env.reset(seed=0)
    th.set_num_threads(1)  # acting with a small network: one thread is far faster on a busy CPU
    mean, _ = evaluate_policy(model, env, n_eval_episodes=1)
    assert -200.0 <= mean < 0.0


def test_evaluate_and_enjoy_the_latest_run(workdir: Path) -> None:
    out = _run(["evaluate", "--env", ENV, "-f", "logs", "--no-render", "--n-episodes", "1"], workdir).stdout
    assert f"{ENV}: mean return" in out and "over 1 episodes" in out
    out = _run(["enjoy", "--env", ENV, "-f", "logs", "--exp-id", "1", "--no-render", "--n-episodes", "1"], workdir)
    assert "episode 1: return" in out.stdout


def test_collect_then_train_on_the_file(workdir: Path) -> None:
    out = workdir / "demos" / "mc.npz"
    _run(
        [
            "collect",
            "--env",
            ENV,
            "--n-trajectories",
            "3",
            "--seed",
            "1",
            "--out",
            str(out),
            "--random-episodes",
            "2",
            "--verbose",
            "0",
        ],
        workdir,
    )
    buffer = load_demonstrations(out)
    assert buffer.n_trajectories == 3 and buffer.env_id == ENV and buffer.random_return is not None
    assert np.mean(buffer.trajectory_returns()) > -200.0, "the bundled expert reaches the flag"
    args = train.build_parser().parse_args(
        [*TRAIN_ARGS, "--demos", str(out), "-f", str(workdir / "l2"), "--verbose", "0"]
    )
    run = train.run(args)
    assert run == workdir / "l2" / "batchirl" / f"{ENV}_1" and (run / f"{ENV}.zip").is_file()


def test_collect_from_a_saved_model(workdir: Path) -> None:
    model = workdir / "logs" / "batchirl" / f"{ENV}_1" / f"{ENV}.zip"
    out = workdir / "from_model.npz"
    main_collect(
        [
            "--env",
            ENV,
            "--n-trajectories",
            "1",
            "--model",
            str(model),
            "--out",
            str(out),
            "--random-episodes",
            "0",
            "--verbose",
            "0",
        ]
    )
    assert load_demonstrations(out).n_trajectories == 1


def test_run_ids_increment_as_the_zoos(tmp_path: Path) -> None:
    for name in (f"{ENV}_1", f"{ENV}_4", f"{ENV}_9_old", f"{ENV}_x", "Acrobot-v1_12", f"Big{ENV}_30"):
        (tmp_path / "batchirl" / name).mkdir(parents=True)
    assert runs.latest_run_id(tmp_path / "batchirl", ENV) == 4
    run = runs.new_run_dir(tmp_path, ENV, "batchirl")
    assert run == tmp_path / "batchirl" / f"{ENV}_5{runs.INCOMPLETE}" and (run / ENV).is_dir()
    assert runs.latest_run_id(tmp_path / "batchirl", ENV) == 4, "an unfinished run is not the latest"
    assert runs.new_run_dir(tmp_path, ENV, "batchirl").name == f"{ENV}_6{runs.INCOMPLETE}", "5 is reserved"
    assert runs.finish_run(run, ENV) == tmp_path / "batchirl" / f"{ENV}_5"
    assert runs.latest_run_id(tmp_path / "batchirl", ENV) == 5


@pytest.mark.parametrize(
    ("argv", "match"),
    [
        (["--env", "Pendulum-v1"], r"unknown env id 'Pendulum-v1'; known env ids"),
        (
            ["--env", ENV, "-params", "tril_kwargs.max_stpes:3"],
            r"ConfigError: -params: tril_kwargs: unknown key 'max_stpes' \(did you mean max_steps\?\)",
        ),
        (["--env", ENV, "-params", "gamma"], r"ConfigError: override 'gamma' must look like key:value"),
        (["--env", ENV, "--demos", "nope.npz"], r"--demos 'nope.npz': no such file"),
        (["--env", ENV, "--n-trajectories", "500"], r"ValueError: n_trajectories must be in \[1, 100\], got 500"),
    ],
)
def test_train_errors_are_messages(argv: list[str], match: str, tmp_path: Path) -> None:
    with pytest.raises(SystemExit, match=f"^sb3_batchirl train: .*{match}") as raised:
        cli.main(["train", *argv, "-f", str(tmp_path)])
    assert "\n" not in str(raised.value.code)
    assert not (tmp_path / "batchirl").exists() or not any((tmp_path / "batchirl").iterdir()), "no half-made run"


def test_run_command_errors_are_messages(workdir: Path, tmp_path: Path) -> None:
    with pytest.raises(SystemExit, match="no batchirl runs for CartPole-v1"):
        main_evaluate(["--env", "CartPole-v1", "-f", str(tmp_path)])
    with pytest.raises(SystemExit, match="no model at"):
        main_enjoy(["--env", ENV, "-f", str(workdir / "logs"), "--exp-id", "7", "--no-render"])
    if importlib.util.find_spec("moviepy") is None:
        with pytest.raises(SystemExit, match="--record needs moviepy"):
            main_enjoy(["--env", ENV, "-f", str(workdir / "logs"), "--record", "--n-episodes", "1"])
    if importlib.util.find_spec("tensorboard") is None:
        with pytest.raises(SystemExit, match="needs tensorboard"):
            train.main(["--env", ENV, "-tb", str(tmp_path / "tb"), "-f", str(tmp_path)])


def test_enjoy_without_pygame_runs_unrendered(workdir: Path) -> None:
    if importlib.util.find_spec("pygame") is not None:
        pytest.skip("pygame is installed: enjoy renders")
    out = _run(["enjoy", "--env", ENV, "-f", "logs", "--n-episodes", "1"], workdir)
    assert out.stderr.count("running without rendering") == 1 and "pygame" in out.stderr
    assert "episode 1: return" in out.stdout


def test_dispatcher_lists_every_command(capsys: pytest.CaptureFixture[str]) -> None:
    cli.main(["--help"])
    text = capsys.readouterr().out
    for name in ("train", "collect", "evaluate", "enjoy", "quickstart", "experts", "data"):
        assert f"  {name} " in text
    with pytest.raises(SystemExit, match="unknown command 'trian'"):
        cli.main(["trian"])


def test_register_without_the_zoo(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(sys.modules, "rl_zoo3", None)  # makes `import rl_zoo3` raise ImportError
    assert zoo_integration.register() is False
    with pytest.raises(SystemExit, match="rl_zoo3 is not installed"):
        zoo_integration.main(["enjoy"])


def test_zoo_registration_and_zoo_enjoy(workdir: Path) -> None:
    pytest.importorskip("rl_zoo3")
    assert zoo_integration.register() is True
    modules = [importlib.import_module(m) for m in ("rl_zoo3", "rl_zoo3.train", "rl_zoo3.exp_manager", "rl_zoo3.enjoy")]
    for module in modules:
        assert module.ALGOS["batchirl"] is BatchIRL and module.ALGOS["offline_ddqn"].__name__ == "OfflineDDQN"
    _, path, _ = importlib.import_module("rl_zoo3.utils").get_model_path(0, str(workdir / "logs"), "batchirl", ENV)
    assert Path(path) == workdir / "logs" / "batchirl" / f"{ENV}_1" / f"{ENV}.zip"
    out = _run(
        ["enjoy", "--algo", "batchirl", "--env", ENV, "-f", "logs", "--no-render", "-n", "250"],
        workdir,
        module="sb3_batchirl.cli.zoo_integration",
    )
    assert "Mean reward" in out.stdout
