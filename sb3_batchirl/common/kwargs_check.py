"""Check keyword arguments from a config against a callable's signature and type hints.

A config is user input: an unknown key or a value of the wrong type must be an error that names
the key and what is allowed, rather than a crash deep inside training. Only the simple types that
configs hold are checked (numbers, strings, bools, None, lists, tuples, mappings, Literal and
unions of those); anything else is accepted as is.
"""

from __future__ import annotations

import inspect
import types
import typing
from collections.abc import Callable, Mapping, Sequence
from typing import Any

from stable_baselines3.common.vec_env import VecEnv


class ConfigError(ValueError):
    """A config file or override is malformed (unknown key, wrong type, unknown env id)."""


class KwargsError(ValueError):
    """A keyword argument is unknown or has the wrong type."""


def allowed_keys(func: Callable[..., Any], exclude: Sequence[str] = ()) -> list[str]:
    """Names of the keyword arguments ``func`` accepts (positional-only and ``*args`` excluded)."""
    params = inspect.signature(func).parameters.values()
    kinds = (inspect.Parameter.POSITIONAL_OR_KEYWORD, inspect.Parameter.KEYWORD_ONLY)
    return [p.name for p in params if p.kind in kinds and p.name not in exclude and not p.name.startswith("_")]


def _matches(value: Any, hint: Any) -> bool:
    origin = typing.get_origin(hint)
    if hint is Any or hint is inspect.Parameter.empty:
        return True
    if hint is type(None):
        return value is None
    if origin in (typing.Union, types.UnionType):
        return any(_matches(value, arg) for arg in typing.get_args(hint))
    if origin is typing.Literal:
        return value in typing.get_args(hint)
    if hint is float:
        return isinstance(value, (int, float)) and not isinstance(value, bool)
    if hint is int:
        return isinstance(value, int) and not isinstance(value, bool)
    if hint in (bool, str):
        return isinstance(value, hint)
    container = origin or hint
    if container in (list, tuple, Sequence, typing.Sequence):
        args = [a for a in typing.get_args(hint) if a is not Ellipsis]
        return (
            isinstance(value, (list, tuple)) and all(_matches(v, args[0]) for v in value)
            if args
            else isinstance(value, (list, tuple))
        )
    if container in (dict, Mapping, typing.Mapping):
        return isinstance(value, Mapping)
    return True  # classes, callables and other objects: not expressible in a config, left to the callee


def check_kwargs(func: Callable[..., Any], kwargs: Mapping[str, Any], where: str, exclude: Sequence[str] = ()) -> None:
    """Raise :class:`KwargsError` naming the first unknown key or mistyped value in ``kwargs``.

    :param func: the callable the keywords are for (a class checks its ``__init__``)
    :param kwargs: the keywords from the config
    :param where: where they came from, for the message (``"batchirl.yml: CartPole-v1.tril_kwargs"``)
    :param exclude: keywords that configs may not set
    """
    allowed = allowed_keys(func, exclude)
    target = func.__init__ if inspect.isclass(func) else func  # type: ignore[misc]
    try:
        # SB3's GymEnv alias names "VecEnv" as a forward reference that the callee's module may not import.
        hints = typing.get_type_hints(target, localns={"VecEnv": VecEnv})
    except (NameError, TypeError):
        hints = {}
    for key, value in kwargs.items():
        if key not in allowed:
            raise KwargsError(f"{where}: unknown key {key!r}; allowed keys: {sorted(allowed)}")
        hint = hints.get(key, Any)
        if not _matches(value, hint):
            raise KwargsError(
                f"{where}: {key!r} must be of type {_describe(hint)}, got {type(value).__name__} {value!r}"
            )


def _describe(hint: Any) -> str:
    return str(hint).replace("typing.", "")
