"""A new user's walkthrough: every command line in the README's ``bash`` blocks runs, in order, on tiny budgets.

The lines are read from README.md at test time (each ``python -m sb3_batchirl...`` or ``sb3-batchirl`` command,
also after ``&&``), run in a temporary folder outside the repository, with budget flags appended per command
(argparse keeps the last value of a flag; ``-params`` items add up, the later value of a key winning). The zoo's
lines run when rl_zoo3 is installed. A line fails the test if it exits non-zero, prints a traceback or (for our
own commands) a warning. ``import sb3_batchirl`` must print nothing at all.
"""

from __future__ import annotations

import importlib.util
import os
import re
import shlex
import subprocess
import sys
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
README = ROOT / "README.md"
TINY_PARAMS = [
    "n_timesteps:1",
    "solver_steps:20",
    "tril_kwargs.max_steps:50",
    "tril_kwargs.eval_interval:25",
    "estimator_kwargs.max_steps:50",
    "estimator_kwargs.eval_interval:25",
    "solver_kwargs.behaviour_steps:20",
]
TINY_DQN = "".join(
    f"{env}:\n  n_timesteps: 200\n  policy: MlpPolicy\n  learning_starts: 50\n  buffer_size: 1000\n"
    for env in ("CartPole-v1", "MountainCar-v0", "Acrobot-v1")
)
#: Flags appended to each command (by its name) so that it runs in seconds; files go to the working folder.
TINY: dict[str, list[str]] = {
    "train": ["--eval-episodes", "1", "-params", *TINY_PARAMS],
    "quickstart": ["--eval-episodes", "2", "-params", *TINY_PARAMS],
    "collect": ["--n-trajectories", "3", "--random-episodes", "2"],
    "evaluate": ["--n-episodes", "1"],
    "enjoy": ["--n-episodes", "1"],
    "experts train": ["--conf-file", "tiny_dqn.yml", "--seeds", "0", "--eval-episodes", "1", "--threshold=-inf"],
    "experts evaluate": ["--eval-episodes", "1"],
    "data generate": ["--n-trajectories", "2"],
    "zoo enjoy": ["-n", "300"],
    "zoo train": [
        "-n",
        "1",
        "-params",
        "solver_steps:20",
        "solver_kwargs:dict(behaviour_steps=20)",
        "tril_kwargs:dict(max_steps=50, eval_interval=25)",
        "estimator_kwargs:dict(max_steps=50, eval_interval=25)",
    ],
}
#: Where a command would write into the installed package unless told otherwise.
OUT_DEFAULTS = {"experts train": ["--out", "experts"], "data generate": ["--out", "generated.npz"]}
#: Modules with sub-commands, by the name their sub-commands go under.
MODULES = {
    "sb3_batchirl.cli.experts": "experts",
    "sb3_batchirl.data": "data",
    "sb3_batchirl.cli.zoo_integration": "zoo",
}


def readme_commands(text: str) -> list[list[str]]:
    """Each command of ours in the text's ``bash`` blocks, as ``[module, *arguments]``."""
    commands = []
    for block in re.findall(r"```(?:bash|sh|shell)\n(.*?)```", text, flags=re.S):
        for line in block.splitlines():
            for part in line.split("&&"):
                words = shlex.split(part, comments=True)
                if words[:2] == ["python", "-m"] and len(words) > 2 and words[2].startswith("sb3_batchirl"):
                    commands.append([words[2], *words[3:]])
                elif words[:1] == ["sb3-batchirl"]:  # the console script runs the same entry point
                    commands.append(["sb3_batchirl", *words[1:]])
    return commands


def command_name(command: list[str]) -> str:
    """``train``, ``experts train``, ``zoo enjoy``, ...: the key of :data:`TINY`."""
    module, args = command[0], command[1:]
    if module == "sb3_batchirl":
        words = args[:2] if args[:1] in (["experts"], ["data"]) else args[:1]
        return " ".join(words)
    if module in MODULES:
        return " ".join([MODULES[module], *args[:1]])
    return module


def _env() -> dict[str, str]:
    return {
        **os.environ,
        "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")]),
        "PYTHONWARNINGS": "default",  # show every warning once, so that none can hide
    }


def _run(argv: list[str], cwd: Path) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", *argv], cwd=cwd, env=_env(), capture_output=True, text=True, timeout=600
    )


def test_the_readme_lists_commands_and_the_parser_finds_them() -> None:
    text = "```bash\npip install x && python -m sb3_batchirl quickstart  # go\nsb3-batchirl train -params a:1\n```"
    assert readme_commands(text) == [["sb3_batchirl", "quickstart"], ["sb3_batchirl", "train", "-params", "a:1"]]
    assert command_name(["sb3_batchirl.cli.experts", "evaluate"]) == "experts evaluate"
    assert command_name(["sb3_batchirl", "data", "stats"]) == "data stats"
    names = {command_name(c) for c in readme_commands(README.read_text())}
    assert {"train", "evaluate", "enjoy", "collect"} <= names, f"the README's command lines: {sorted(names)}"


@pytest.mark.slow  # a dozen subprocesses: 141-151 s on this shared 2-core machine under load
def test_every_readme_command_runs_in_a_fresh_folder(tmp_path: Path) -> None:
    (tmp_path / "tiny_dqn.yml").write_text(TINY_DQN)
    have_zoo = importlib.util.find_spec("rl_zoo3") is not None
    ran = []
    for command in readme_commands(README.read_text()):
        name = command_name(command)
        if name.startswith("zoo ") and not have_zoo:
            continue
        extra = [] if "--out" in command else OUT_DEFAULTS.get(name, [])
        argv = [*command, *extra, *TINY.get(name, [])]
        began = time.perf_counter()
        result = _run(argv, tmp_path)
        print(f"{time.perf_counter() - began:6.1f}s  {shlex.join(argv)}")  # shown with -s: where the time goes
        shown = f"`{shlex.join(argv)}` (exit {result.returncode}):\n{result.stdout[-2000:]}\n{result.stderr[-4000:]}"
        assert result.returncode == 0 and "Traceback" not in result.stderr, shown
        if not name.startswith("zoo "):
            assert "Warning" not in result.stderr, shown
        ran.append(name)
    assert "train" in ran and "evaluate" in ran, ran


def test_import_prints_nothing(tmp_path: Path) -> None:
    result = subprocess.run(
        [sys.executable, "-c", "import sb3_batchirl, sb3_batchirl.envs"],
        cwd=tmp_path,
        env=_env(),
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert result.returncode == 0 and result.stdout == "" and result.stderr == "", result.stdout + result.stderr
    if importlib.util.find_spec("gym") is not None:
        pytest.fail("the legacy gym is installed: SB3 imports it, and it prints its banner (no extra may pull it in)")
