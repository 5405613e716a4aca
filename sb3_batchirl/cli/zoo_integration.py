"""Make BatchIRL and OfflineDDQN available to rl-baselines3-zoo (``rl_zoo3``) as ``batchirl`` and ``offline_ddqn``.

The zoo looks algorithms up in its ``ALGOS`` table, which several of its modules import by name (and
``argparse`` reads for its ``--algo`` choices when a script's parser is built), so :func:`register`
adds both classes to every such table it finds before any zoo script runs::

    from sb3_batchirl.cli.zoo_integration import register
    register()                      # False (and nothing done) when rl_zoo3 is not installed

Runs written by ``python -m sb3_batchirl train`` follow the zoo's log layout, so after registering, the
zoo's own ``enjoy`` can replay them::

    python -m sb3_batchirl.cli.zoo_integration enjoy --algo batchirl --env MountainCar-v0 -f logs --no-render
    python -m sb3_batchirl.cli.zoo_integration train --algo batchirl --env MountainCar-v0 -n 1 --eval-freq -1

The zoo's ``train`` reads the shipped ``batchirl.yml`` unless ``--conf-file`` names another.
"""

from __future__ import annotations

import importlib
import sys
from typing import Any

#: Zoo modules that hold an ``ALGOS`` table (the same dict today; updating each keeps older copies in step).
ZOO_MODULES = ("rl_zoo3", "rl_zoo3.utils", "rl_zoo3.train", "rl_zoo3.exp_manager", "rl_zoo3.enjoy")

#: Zoo scripts :func:`main` can run after registering, by command name.
ZOO_SCRIPTS = {"train": ("rl_zoo3.train", "train"), "enjoy": ("rl_zoo3.enjoy", "enjoy")}


def zoo_algorithms() -> dict[str, type[Any]]:
    """The classes this package adds to the zoo, under their zoo names."""
    from sb3_batchirl.irl.batch_irl import BatchIRL
    from sb3_batchirl.offline_dqn.offline_dqn import OfflineDDQN

    return {"batchirl": BatchIRL, "offline_ddqn": OfflineDDQN}


def register() -> bool:
    """Add ``batchirl`` and ``offline_ddqn`` to ``rl_zoo3.ALGOS`` and the zoo modules' copies of it.

    :return: True when the zoo is installed and the algorithms were added, False when ``rl_zoo3`` is absent
    """
    try:
        importlib.import_module("rl_zoo3")
    except ImportError:
        return False
    algorithms = zoo_algorithms()
    for name in ZOO_MODULES:
        try:
            module = importlib.import_module(name)
        except ImportError:  # a zoo module whose own optional dependency is missing: nothing to patch there
            continue
        table = getattr(module, "ALGOS", None)
        if isinstance(table, dict):
            table.update(algorithms)
    return True


def with_default_config(command: str, flags: list[str]) -> list[str]:
    """The zoo's ``train`` flags, with ``--conf-file`` set to the shipped ``batchirl.yml`` when ``--algo batchirl``
    comes without one (the zoo would look for ``hyperparams/batchirl.yml`` inside rl_zoo3, where there is none)."""
    from sb3_batchirl.cli.configs import DEFAULT_CONFIG

    algo = next((flags[i + 1] for i, flag in enumerate(flags[:-1]) if flag == "--algo"), None)
    has_config = any(flag in ("-conf", "--conf-file") or flag.startswith("--conf-file=") for flag in flags)
    if command == "train" and algo == "batchirl" and not has_config:
        return [*flags, "--conf-file", str(DEFAULT_CONFIG)]
    return flags


def main(argv: list[str] | None = None) -> None:
    """``python -m sb3_batchirl.cli.zoo_integration <train|enjoy> [zoo flags]``: a zoo script with our algorithms.

    :param argv: the command and the zoo script's own flags (default ``sys.argv[1:]``)
    """
    args = sys.argv[1:] if argv is None else list(argv)
    if not args or args[0] not in ZOO_SCRIPTS:
        raise SystemExit(f"usage: python -m sb3_batchirl.cli.zoo_integration {{{','.join(ZOO_SCRIPTS)}}} [zoo flags]")
    if not register():
        raise SystemExit("rl_zoo3 is not installed: pip install rl_zoo3 (see the README's Command line section)")
    module_name, function = ZOO_SCRIPTS[args[0]]
    script = getattr(importlib.import_module(module_name), function)
    sys.argv = [f"rl_zoo3 {args[0]}", *with_default_config(args[0], args[1:])]  # the zoo's scripts parse sys.argv
    script()


if __name__ == "__main__":
    main()
