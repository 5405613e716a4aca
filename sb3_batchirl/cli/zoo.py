"""rl-baselines3-zoo style YAML configs: read, merge ``default`` with an env's entry, validate.

The zoo keeps one top-level key per env id (and optionally ``default``); each value is a mapping of
the algorithm's keyword arguments plus zoo keys such as ``n_timesteps`` and ``policy``. Unlike the
zoo, nothing here is ever ``eval``-ed: ``policy_kwargs`` must be a mapping, and class names
(activation functions) resolve through a fixed table.
"""

from __future__ import annotations

import copy
import sys
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import yaml

from sb3_batchirl.common.kwargs_check import ConfigError


def _installed_config_dir() -> Path | None:
    """``share/sb3_batchirl/zoo_configs`` as the installed distribution records it (any prefix: venv, ``--user``,
    ``--prefix``), or None when the package is not installed as a distribution."""
    from importlib import metadata

    try:
        files = metadata.distribution("sb3_batchirl").files or []
    except metadata.PackageNotFoundError:
        return None
    for file in files:
        if file.name == "batchirl.yml" and file.parent.name == "zoo_configs":
            return Path(str(file.locate())).resolve().parent
    return None


def _config_dir() -> Path:
    """``zoo_configs/`` next to the package in a checkout (or an editable install), else the copy that
    ``pip install`` puts under ``<prefix>/share/sb3_batchirl/zoo_configs``."""
    checkout = Path(__file__).resolve().parents[2] / "zoo_configs"
    if checkout.is_dir():
        return checkout
    candidates = [_installed_config_dir(), Path(sys.prefix) / "share" / "sb3_batchirl" / "zoo_configs"]
    return next((path for path in candidates if path is not None and path.is_dir()), checkout)


#: Directory of the shipped zoo-style configs (``python -m sb3_batchirl train --help`` prints it).
CONFIG_DIR = _config_dir()


def read_yaml(path: str | Path) -> dict[str, Any]:
    """Read a zoo-style YAML file with the safe loader and check its top level is a mapping."""
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"config file {str(path)!r} does not exist")
    try:
        with path.open() as f:
            data = yaml.safe_load(f)
    except yaml.YAMLError as exc:
        raise ConfigError(f"config file {str(path)!r} is not valid YAML: {exc}") from exc
    if not isinstance(data, dict):
        raise ConfigError(f"config file {str(path)!r} must hold a mapping of env ids at the top")
    return data


def deep_merge(base: Mapping[str, Any], override: Mapping[str, Any]) -> dict[str, Any]:
    """Return ``base`` updated by ``override``, merging nested mappings key by key."""
    merged = copy.deepcopy(dict(base))
    for key, value in override.items():
        if isinstance(value, Mapping) and isinstance(merged.get(key), Mapping):
            merged[key] = deep_merge(merged[key], value)
        else:
            merged[key] = copy.deepcopy(value)
    return merged


def env_hyperparams(data: Mapping[str, Any], env_id: str, source: str = "config") -> dict[str, Any]:
    """Select ``env_id``'s entry from a parsed zoo file, on top of its ``default`` entry.

    :raises ConfigError: when the file has neither the env id nor a ``default`` entry
    """
    if env_id not in data and "default" not in data:
        known = sorted(k for k in data if k != "default")
        raise ConfigError(f"{source} has no entry for env {env_id!r}; known env ids: {known}")
    default = data.get("default") or {}
    entry = data.get(env_id) or {}
    for name, value in (("default", default), (env_id, entry)):
        if not isinstance(value, Mapping):
            raise ConfigError(f"{source}: entry {name!r} must be a mapping of hyperparameters")
    return deep_merge(default, entry)


def parse_overrides(items: list[str] | None) -> dict[str, Any]:
    """Parse the zoo's ``-params key:value`` overrides; dotted keys reach nested mappings.

    Values are read with YAML's safe loader (``1e-3``, ``[64, 64]``, ``true``), never evaluated.

    :raises ConfigError: for an item without ``:``
    """
    result: dict[str, Any] = {}
    for item in items or []:
        key, sep, raw = item.partition(":")
        if not sep or not key:
            raise ConfigError(f"override {item!r} must look like key:value (nested keys as a.b:value)")
        try:
            value = yaml.safe_load(raw)
        except yaml.YAMLError as exc:
            raise ConfigError(f"override {item!r}: cannot parse the value {raw!r}: {exc}") from exc
        node = result
        *parents, leaf = key.split(".")
        for part in parents:
            node = node.setdefault(part, {})
            if not isinstance(node, dict):
                raise ConfigError(f"override {item!r} conflicts with another override of {part!r}")
        node[leaf] = value
    return result
