"""What every command shares: parsers that show their defaults, and one-line messages for user errors.

Errors a user can cause and fix (a bad file, a bad key, a missing optional package, a diverged run) end the
command with one line on stderr naming the class and the problem; ``--debug`` (or ``SB3_BATCHIRL_DEBUG=1``)
shows the traceback instead. Anything else is a bug and keeps its traceback.
"""

from __future__ import annotations

import argparse
import os
from collections.abc import Callable
from typing import Any

import numpy as np

#: Flag, accepted by every command, that shows the traceback of an error instead of its one-line message.
DEBUG_FLAG = "--debug"
DEBUG_ENV = "SB3_BATCHIRL_DEBUG"
EPILOG = f"Errors print one line; {DEBUG_FLAG} (or {DEBUG_ENV}=1) shows the traceback."


class HelpFormatter(argparse.ArgumentDefaultsHelpFormatter, argparse.RawDescriptionHelpFormatter):
    """``--help`` lists each option's default and keeps the description's line breaks."""


def make_parser(prog: str, description: str) -> argparse.ArgumentParser:
    """An ``ArgumentParser`` for ``python -m sb3_batchirl <prog>`` whose ``--help`` shows the defaults."""
    parser = argparse.ArgumentParser(
        prog=f"python -m sb3_batchirl {prog}", description=description, formatter_class=HelpFormatter, epilog=EPILOG
    )
    parser.add_argument(DEBUG_FLAG, action="store_true", help="show the traceback of an error")
    return parser


def learn_with_progress(model: Any, show: bool, **learn_kwargs: Any) -> None:
    """``model.learn(**learn_kwargs)``, under bars for each stage and the IRL iterations when ``show``."""
    if not show:
        model.learn(**learn_kwargs)
        return
    from sb3_batchirl.common.progress import show_progress

    total = learn_kwargs.get("total_timesteps") or model.n_iterations
    with show_progress(overall=("IRL iterations", int(total))) as display:

        def advance(_locals: dict[str, Any], _globals: dict[str, Any]) -> bool:
            display.advance()
            return True

        model.learn(**learn_kwargs, callback=advance)  # SB3 calls it once per IRL iteration


def check_env_id(env_id: str) -> None:
    """Refuse an env id gymnasium does not know, with its own suggestion (``Did you mean ...``).

    :raises SystemExit: naming the id and how to make it known
    """
    import gymnasium as gym

    try:
        gym.spec(env_id)
    except gym.error.Error as err:
        raise SystemExit(
            f"--env {env_id!r}: {' '.join(str(err).split())} (not registered with gymnasium: check the id, "
            "or import the package that registers it)"
        ) from None


def user_errors() -> tuple[type[BaseException], ...]:
    """The exception classes the package documents for bad input, missing extras and numerical failure.

    ``ValueError`` covers ``ConfigError``, ``ModelFileError``, ``DemonstrationFileError``,
    ``CheckpointMismatchError`` and ``MaxMarginError``; ``LinAlgError`` covers ``LSTDMuError``.
    """
    import gymnasium as gym

    return (ValueError, TypeError, FloatingPointError, np.linalg.LinAlgError, OSError, ImportError, gym.error.Error)


def one_line(command: str, err: BaseException) -> str:
    """``sb3_batchirl <command>: <Class>: <message>`` on one line, with the hint for the traceback."""
    message = " ".join(str(err).split()) or repr(err)
    return f"sb3_batchirl {command}: {type(err).__name__}: {message} (run with {DEBUG_FLAG} for the traceback)"


def run_command(command: str, entry: Callable[[list[str]], None], argv: list[str]) -> None:
    """Run a command's entry function, turning user errors into a one-line exit (unless ``--debug``).

    :param command: the command's name, for the message
    :param entry: the command's entry function
    :param argv: its arguments; ``--debug`` among them is taken out here
    """
    debug = DEBUG_FLAG in argv or os.environ.get(DEBUG_ENV, "") not in ("", "0")
    argv = [arg for arg in argv if arg != DEBUG_FLAG]
    if debug:
        entry(argv)
        return
    try:
        entry(argv)
    except SystemExit as err:  # a command's own message: the same one-line form (argparse's int codes pass)
        if isinstance(err.code, str) and not err.code.startswith("sb3_batchirl "):
            raise SystemExit(f"sb3_batchirl {command}: {err.code}") from None
        raise
    except KeyboardInterrupt:
        raise SystemExit(f"sb3_batchirl {command}: interrupted") from None
    except user_errors() as err:
        raise SystemExit(one_line(command, err)) from None
