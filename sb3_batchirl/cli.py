"""``python -m sb3_batchirl <command>`` (also installed as ``sb3-batchirl``): one entry point for every job."""

from __future__ import annotations

import sys
from collections.abc import Callable

COMMANDS: dict[str, tuple[str, str]] = {
    "quickstart": ("sb3_batchirl.quickstart", "BatchIRL on bundled demonstrations, scored on the simulator"),
    "experts": ("sb3_batchirl.experts", "train or evaluate the expert DQN agents"),
    "data": ("sb3_batchirl.data.__main__", "regenerate bundled demonstrations or print their statistics"),
    "quality": ("sb3_batchirl.benchmarks.quality", "the quality benchmark (normalised scores, DSFN accuracy)"),
}


def main(argv: list[str] | None = None) -> None:
    """Dispatch to the sub-command's own ``main``."""
    args = sys.argv[1:] if argv is None else list(argv)
    if not args or args[0] in ("-h", "--help") or args[0] not in COMMANDS:
        lines = [f"  {name:<12} {help_}" for name, (_, help_) in COMMANDS.items()]
        print("usage: python -m sb3_batchirl <command> [options]\n\ncommands:\n" + "\n".join(lines))
        if args and args[0] not in ("-h", "--help"):
            raise SystemExit(f"unknown command {args[0]!r}")
        return
    module = __import__(COMMANDS[args[0]][0], fromlist=["main"])
    entry: Callable[[list[str]], None] = module.main
    entry(args[1:])
