"""``python -m sb3_batchirl <command>`` (also installed as ``sb3-batchirl``): one entry point for every job.

Each command lives in its own module and is imported only when it runs, so ``--help`` stays fast. User errors
end a command with one line (``--debug`` shows the traceback; see :mod:`sb3_batchirl.cli.common`).
"""

from __future__ import annotations

import sys
from collections.abc import Callable

from sb3_batchirl.cli.common import DEBUG_FLAG, run_command

#: command -> (module, entry function, one-line help)
COMMANDS: dict[str, tuple[str, str, str]] = {
    "train": ("sb3_batchirl.cli.train", "main", "train BatchIRL from the shipped batchirl.yml into logs/batchirl/"),
    "collect": ("sb3_batchirl.cli.commands", "main_collect", "roll out an expert or a saved model into a .npz"),
    "evaluate": ("sb3_batchirl.cli.commands", "main_evaluate", "mean true return of a saved run on the simulator"),
    "enjoy": ("sb3_batchirl.cli.commands", "main_enjoy", "watch (or record) a saved run episode by episode"),
    "quickstart": (
        "sb3_batchirl.cli.quickstart",
        "main",
        "BatchIRL on bundled demos, scored on the simulator",
    ),
    "experts": ("sb3_batchirl.cli.experts", "main", "train or evaluate the expert DQN agents"),
    "data": ("sb3_batchirl.data.__main__", "main", "regenerate bundled demonstrations or print their statistics"),
}


def usage() -> str:
    """The top-level help text listing every command."""
    lines = [f"  {name:<12} {help_}" for name, (_, _, help_) in COMMANDS.items()]
    return (
        "usage: python -m sb3_batchirl <command> [options]\n\ncommands:\n"
        + "\n".join(lines)
        + "\n\n`python -m sb3_batchirl <command> --help` lists a command's options and defaults;"
        + "\nerrors print one line, and --debug after any command shows the traceback."
    )


def main(argv: list[str] | None = None) -> None:
    """Dispatch to the sub-command's entry function.

    :param argv: the arguments after the program name (default ``sys.argv[1:]``)
    """
    args = sys.argv[1:] if argv is None else list(argv)
    if args[:1] == [DEBUG_FLAG]:  # `python -m sb3_batchirl --debug train ...`: the flag goes with the command
        args = [*args[1:], DEBUG_FLAG]
    if not args or args[0] in ("-h", "--help") or args[0] not in COMMANDS:
        print(usage())
        if args and args[0] not in ("-h", "--help"):
            raise SystemExit(f"unknown command {args[0]!r}; choose one of {list(COMMANDS)}")
        return
    module_name, function, _ = COMMANDS[args[0]]
    module = __import__(module_name, fromlist=[function])
    entry: Callable[[list[str]], None] = getattr(module, function)
    run_command(args[0], entry, args[1:])
