"""Activation functions by name: the fixed table that configs and model files resolve through, never eval."""

from __future__ import annotations

import torch as th

from sb3_batchirl.common.kwargs_check import ConfigError

#: Activation names a config may use, mapped to the classes they mean. A fixed list, never eval.
ACTIVATIONS: dict[str, type[th.nn.Module]] = {
    "tanh": th.nn.Tanh,
    "relu": th.nn.ReLU,
    "elu": th.nn.ELU,
    "leaky_relu": th.nn.LeakyReLU,
    "gelu": th.nn.GELU,
    "silu": th.nn.SiLU,
}


def resolve_activation(name: str | type[th.nn.Module]) -> type[th.nn.Module]:
    """Map an activation name from a config (``"tanh"``, ``"nn.Tanh"``, ...) to its class.

    :param name: a name from :data:`ACTIVATIONS`, optionally prefixed ``nn.`` and in any case,
        or a ``torch.nn.Module`` subclass (returned unchanged)
    :raises ConfigError: for a name outside the fixed list
    """
    if isinstance(name, type) and issubclass(name, th.nn.Module):
        return name
    if not isinstance(name, str):
        raise ConfigError(f"activation must be a string, got {type(name).__name__}")
    key = name.lower().removeprefix("nn.").removeprefix("th.nn.").removeprefix("torch.nn.")
    aliases = {cls.__name__.lower(): cls for cls in ACTIVATIONS.values()}
    if key in ACTIVATIONS:
        return ACTIVATIONS[key]
    if key in aliases:
        return aliases[key]
    raise ConfigError(f"unknown activation {name!r}; allowed: {sorted(ACTIVATIONS)}")
