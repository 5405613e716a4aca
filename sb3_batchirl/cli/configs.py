"""BatchIRL's zoo-style config (``zoo_configs/batchirl.yml``): load, apply ``-params``, validate, build kwargs.

A config is user input, so every problem is a :class:`~sb3_batchirl.cli.zoo.ConfigError` naming the key and what
is allowed: top-level keys are checked against ``BatchIRL``'s signature plus the zoo keys, nested mappings
against the classes they are passed to (``TRIL``, ``DSFN`` or ``LSTDMu``, ``OfflineDDQN``, ``OfflineQPolicy``).
Strings are never evaluated; activation and optimizer names resolve through fixed lists.
"""

from __future__ import annotations

import copy
import difflib
import inspect
import math
import types
import typing
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import torch as th

from sb3_batchirl.base_class import decode_policy_kwargs
from sb3_batchirl.cli.zoo import CONFIG_DIR, deep_merge, parse_overrides, read_yaml
from sb3_batchirl.common.activations import resolve_activation
from sb3_batchirl.common.kwargs_check import ConfigError, KwargsError, allowed_keys, check_kwargs

#: The config shipped with the repository.
DEFAULT_CONFIG = CONFIG_DIR / "batchirl.yml"

#: Zoo keys that are not ``BatchIRL`` keywords.
ZOO_KEYS: dict[str, str] = {"n_timesteps": "IRL iterations, passed to learn(total_timesteps)"}

#: ``BatchIRL`` keywords that come from the command line, never from the config (flag to use instead).
CLI_KEYS: dict[str, str] = {
    "buffer": "--demos",
    "env": "--env",
    "seed": "--seed",
    "device": "--device",
    "verbose": "--verbose",
    "tensorboard_log": "-tb/--tensorboard-log",
}

#: Optimizer names ``policy_kwargs.optimizer_class`` may use (a fixed list of ``torch.optim`` classes).
OPTIMIZERS: tuple[str, ...] = ("Adam", "AdamW", "SGD", "RMSprop")

_BATCHIRL_SET = "BatchIRL passes it itself"
#: Keys whose strings are names resolved through fixed lists (activation and optimizer classes).
_NAMED_KEYS = ("activation", "activation_fn", "optimizer_class")
_NO_VALIDATION = "unused: BatchIRL gives its solver no validation data and runs solver_steps per iteration"


#: Keywords each nested mapping may not set, with the reason (BatchIRL passes them, or they have no effect).
_PASSED = dict.fromkeys(("buffer", "validation_buffer", "feature_map", "gamma", "seed", "device"), _BATCHIRL_SET)
_EXCLUDED: dict[str, dict[str, str]] = {
    "tril_kwargs": {**_PASSED, "validation_fraction": "BatchIRL passes its own validation split"},
    "estimator_kwargs": {**_PASSED, "feature_bounds": "computed from the data"},
    "solver_kwargs": {
        **_PASSED,
        **dict.fromkeys(("validation_interval", "patience", "min_delta"), _NO_VALIDATION),
        "policy": "set `policy` at the top level",
        "policy_kwargs": "set `policy_kwargs` at the top level",
        "env": "offline: never stepped",
        "reward_fn": "the learned reward, set by BatchIRL each iteration",
        "tensorboard_log": "use -tb/--tensorboard-log",
    },
    "policy_kwargs": {
        **dict.fromkeys(("observation_space", "action_space"), "taken from the data"),
        "lr_schedule": "set solver_kwargs.learning_rate",
        "bcq_threshold": "set solver_kwargs.bcq_threshold",
    },
}


def _nested_targets(estimator: str) -> dict[str, tuple[Callable[..., Any], dict[str, str]]]:
    """For each nested mapping: the class it is passed to, and the keywords it may not set."""
    from sb3_batchirl.offline_dqn.offline_dqn import OfflineDDQN
    from sb3_batchirl.offline_dqn.policies import OfflineQPolicy
    from sb3_batchirl.tril.tril import TRIL

    if estimator == "lstd_mu":
        from sb3_batchirl.baselines.lstd_mu import LSTDMu

        lstd_excluded = {**dict.fromkeys(("buffer", "feature_map", "gamma"), _BATCHIRL_SET), "basis": "not data"}
        estimator_target: tuple[Callable[..., Any], dict[str, str]] = (LSTDMu, lstd_excluded)
    else:
        from sb3_batchirl.dsfn.dsfn import DSFN

        estimator_target = (DSFN, _EXCLUDED["estimator_kwargs"])
    return {
        "tril_kwargs": (TRIL, _EXCLUDED["tril_kwargs"]),
        "estimator_kwargs": estimator_target,
        "solver_kwargs": (OfflineDDQN, _EXCLUDED["solver_kwargs"]),
        "policy_kwargs": (OfflineQPolicy, _EXCLUDED["policy_kwargs"]),
    }


def _choices() -> dict[str, tuple[str, ...]]:
    """String keywords with a fixed set of values, by dotted key (checked before anything is built)."""
    from sb3_batchirl.dsfn.dsfn import MODES
    from sb3_batchirl.irl.batch_irl import WEIGHT_METHODS, BatchIRL
    from sb3_batchirl.irl.estimators import ESTIMATORS, FEATURES
    from sb3_batchirl.offline_dqn.offline_dqn import BEHAVIOURS

    return {
        "policy": tuple(BatchIRL.policy_aliases),
        "weight_method": WEIGHT_METHODS,
        "estimator": ESTIMATORS,
        "features": FEATURES,
        "estimator_kwargs.mode": tuple(MODES),
        "solver_kwargs.behaviour": BEHAVIOURS,
    }


def _accepts_only_int(hint: Any) -> bool:
    """True for ``int`` and unions with ``int`` but not ``float`` (where ``!!float 5e4`` must become 50000)."""
    args = typing.get_args(hint) if typing.get_origin(hint) in (typing.Union, types.UnionType) else (hint,)
    return int in args and float not in args


def _hints(func: Callable[..., Any]) -> dict[str, Any]:
    """Resolved type hints; SB3's ``GymEnv`` names ``"VecEnv"``, which the defining modules never import."""
    from stable_baselines3.common.vec_env import VecEnv

    target = func.__init__ if isinstance(func, type) else func  # type: ignore[misc]
    try:
        return typing.get_type_hints(target, localns={"VecEnv": VecEnv})
    except (NameError, TypeError):
        return {}


def _checkable(func: Callable[..., Any]) -> Callable[..., Any]:
    """A stand-in with ``func``'s signature and already-resolved hints, for ``check_kwargs``.

    ``check_kwargs`` resolves hints without SB3's ``VecEnv`` in scope and then skips every type check of
    ``BatchIRL`` and ``OfflineDDQN``; handing it resolved hints keeps them all.
    """

    def stand_in(**kwargs: Any) -> None:
        """Never called."""

    stand_in.__signature__ = inspect.signature(func)  # type: ignore[attr-defined]
    stand_in.__annotations__ = _hints(func)
    return stand_in


def _accepts_str(hint: Any) -> bool:
    args = typing.get_args(hint) if typing.get_origin(hint) in (typing.Union, types.UnionType) else (hint,)
    return any(a is Any or a is str or typing.get_origin(a) is typing.Literal for a in args)


def _coerce_ints(func: Callable[..., Any], values: dict[str, Any]) -> dict[str, Any]:
    """Integral floats (YAML's ``!!float 5e4``) become ints where the signature wants an int, as the zoo does."""
    hints = _hints(func)
    out = dict(values)
    for key, value in values.items():
        if (
            isinstance(value, float)
            and math.isfinite(value)
            and value.is_integer()
            and _accepts_only_int(hints.get(key))
        ):
            out[key] = int(value)
    return out


def _check_keys(func: Callable[..., Any], values: Mapping[str, Any], where: str, banned: Mapping[str, str]) -> None:
    """Reject keys the config may not set (with the reason), then unknown keys and wrong types."""
    allowed = sorted(allowed_keys(func, exclude=tuple(banned)))
    for key in values:
        if key in banned:
            raise ConfigError(
                f"{where}: key {key!r} cannot be set in a config ({banned[key]}); allowed keys: {allowed}"
            )
    try:
        check_kwargs(_checkable(func), values, where, exclude=tuple(banned))
    except KwargsError as err:
        raise ConfigError(str(err)) from err
    hints = _hints(func)
    for key, value in values.items():
        # check_kwargs lets anything through for callables and classes; a string there would only fail later.
        if isinstance(value, str) and key not in _NAMED_KEYS and not _accepts_str(hints.get(key, Any)):
            raise ConfigError(f"{where}: {key!r} must not be a string, got {value!r} (strings are never evaluated)")


def _check_names(hp: dict[str, Any], where: str) -> None:
    """Activation and optimizer names must be in the fixed lists; string choices must be allowed values."""
    named = [("tril_kwargs", "activation"), ("policy_kwargs", "activation_fn")]
    if hp.get("estimator", "dsfn") == "dsfn":
        named.append(("estimator_kwargs", "activation_fn"))
    for section, key in named:
        value = (hp.get(section) or {}).get(key)
        if value is not None:
            try:
                resolve_activation(value)
            except ConfigError as err:
                raise ConfigError(f"{where}: {section}.{key}: {err}") from err
    optimizer = (hp.get("policy_kwargs") or {}).get("optimizer_class")
    if optimizer is not None and optimizer not in OPTIMIZERS:
        raise ConfigError(
            f"{where}: policy_kwargs.optimizer_class {optimizer!r} is unknown; allowed: {list(OPTIMIZERS)}"
        )
    for dotted, allowed in _choices().items():
        section, _, key = dotted.rpartition(".")
        node = (hp.get(section) or {}) if section else hp
        if key in node and node[key] not in allowed:
            raise ConfigError(f"{where}: {dotted} must be one of {list(allowed)}, got {node[key]!r}")


def _check_n_timesteps(value: Any, where: str) -> int | None:
    """``n_timesteps`` (IRL iterations) as an int; ``!!float 1e1`` is fine, ``10.5`` or ``"10"`` are not."""
    if isinstance(value, float) and value.is_integer():
        value = int(value)
    if value is not None and (not isinstance(value, int) or isinstance(value, bool)):
        raise ConfigError(f"{where}: 'n_timesteps' (IRL iterations) must be an integer, got {value!r}")
    return value


def _check_nested(top: dict[str, Any], where: str) -> None:
    """Check (and int-coerce in place) each nested mapping against the class it is passed to."""
    targets = _nested_targets(str(top.get("estimator", "dsfn")))
    for section, (func, excluded) in targets.items():
        if top.get(section) is None:
            continue
        top[section] = _coerce_ints(func, top[section])
        try:
            _check_keys(func, top[section], f"{where}: {section}", excluded)
        except ConfigError as err:
            if section == "estimator_kwargs" and top.get("estimator") == "lstd_mu":  # `default` holds DSFN keys
                raise ConfigError(f"{err} (estimator lstd_mu: drop the DSFN keys with estimator_kwargs:null)") from err
            raise


def validate_config(hp: Mapping[str, Any], where: str = "config") -> dict[str, Any]:
    """Check a merged BatchIRL config and return it with integral floats made ints (still plain YAML data).

    :param hp: one env's hyperparameters (``default`` merged with the env's entry and the overrides)
    :param where: where they came from, for messages (``"zoo_configs/batchirl.yml: CartPole-v1"``)
    :raises ConfigError: naming the first unknown key, wrong type, bad name or value
    """
    from sb3_batchirl.irl.batch_irl import BatchIRL

    out = copy.deepcopy(dict(hp))
    if "n_timesteps" in out:
        out["n_timesteps"] = _check_n_timesteps(out["n_timesteps"], where)
    banned = {k: f"set it on the command line with {flag}" for k, flag in CLI_KEYS.items()}
    top = _coerce_ints(BatchIRL, {k: v for k, v in out.items() if k not in ZOO_KEYS})
    known = sorted({*allowed_keys(BatchIRL, exclude=tuple(banned)), *ZOO_KEYS})
    for key, value in top.items():
        if key not in known and key not in banned:
            raise ConfigError(f"{where}: unknown key {key!r}; allowed keys: {known}")
        if key.endswith("_kwargs") and isinstance(value, str):
            raise ConfigError(
                f"{where}: {key} must be a mapping, got the string {value!r} "
                "(strings are never evaluated: write a YAML mapping)"
            )
    _check_keys(BatchIRL, top, where, banned)
    _check_nested(top, where)
    _check_names(top, where)
    out.update(top)
    return out


def load_config(
    env_id: str, conf_file: str | Path | None = None, overrides: Mapping[str, Any] | None = None
) -> dict[str, Any]:
    """One env's validated hyperparameters: ``default``, then the env's entry, then ``overrides``.

    :param env_id: a top-level key of the file (an entry may be empty to take the defaults)
    :param conf_file: the YAML file (default :data:`DEFAULT_CONFIG`)
    :param overrides: nested overrides, as :func:`parse_params` returns them
    :raises ConfigError: for a missing file, an unknown env id or any invalid entry
    """
    path = Path(conf_file) if conf_file is not None else DEFAULT_CONFIG
    data = read_yaml(path)
    known = sorted(str(k) for k in data if k != "default")
    if env_id not in data:
        raise ConfigError(
            f"{path}: unknown env id {env_id!r}; known env ids: {known} "
            f"(add an entry `{env_id}: {{}}` to use the defaults)"
        )
    entries = {name: data.get(name) or {} for name in ("default", env_id)}
    for name, entry in entries.items():
        if not isinstance(entry, Mapping):
            raise ConfigError(f"{path}: entry {name!r} must be a mapping of hyperparameters, got {entry!r}")
    merged = deep_merge(deep_merge(entries["default"], entries[env_id]), overrides or {})
    if overrides:
        check_override_keys(overrides, str(merged.get("estimator", "dsfn")))
    return validate_config(merged, where=f"{path}: {env_id}")


def _nested_key_hint(key: str, estimator: str) -> str:
    """`` (did you mean solver_kwargs.learning_rate?)`` when ``key`` is a key of a nested mapping, or a close match."""
    targets = _nested_targets(estimator)
    order = ["solver_kwargs", *(s for s in targets if s != "solver_kwargs")]  # the solver's first: BatchIRL's MDP
    sections = [
        f"{section}.{key}"
        for section in order
        if key in allowed_keys(targets[section][0], exclude=tuple(targets[section][1]))
    ]
    if sections:
        return f" (did you mean {' or '.join(sections)}?)"
    return ""


def check_override_keys(overrides: Mapping[str, Any], estimator: str = "dsfn") -> None:
    """Blame an unknown ``-params`` key on ``-params`` (not the file), with the nested key it may have meant.

    :raises ConfigError: for a top-level key BatchIRL does not take or a nested key its target does not take
    """
    from sb3_batchirl.irl.batch_irl import BatchIRL

    known = sorted({*allowed_keys(BatchIRL, exclude=tuple(CLI_KEYS)), *ZOO_KEYS})
    targets = _nested_targets(estimator)
    for key, value in overrides.items():
        if key in CLI_KEYS:
            raise ConfigError(
                f"-params: key {key!r} cannot be set with -params (set it on the command line with {CLI_KEYS[key]})"
            )
        if key not in known:
            hint = _nested_key_hint(key, estimator) or _close(key, known)
            raise ConfigError(f"-params: unknown key {key!r}{hint}; allowed keys: {known}")
        if key in targets and isinstance(value, Mapping):
            func, excluded = targets[key]
            allowed = sorted(allowed_keys(func, exclude=tuple(excluded)))
            for sub in value:
                if sub in excluded:
                    raise ConfigError(f"-params: {key}: key {sub!r} cannot be set with -params ({excluded[sub]})")
                if sub not in allowed:
                    raise ConfigError(
                        f"-params: {key}: unknown key {sub!r}{_close(sub, allowed)}; allowed keys: {allowed}"
                    )


def _close(key: str, candidates: list[str]) -> str:
    match = difflib.get_close_matches(key, candidates, n=1)
    return f" (did you mean {match[0]}?)" if match else ""


def parse_params(items: list[str] | None) -> dict[str, Any]:
    """The zoo's ``-params key:value`` items as a nested mapping (``a.b:1`` -> ``{"a": {"b": 1}}``).

    :raises ConfigError: for an item without ``key:``, an empty dotted part or a value YAML cannot read
    """
    for item in items or []:
        key = item.partition(":")[0]
        if key and any(not part for part in key.split(".")):
            raise ConfigError(f"override {item!r}: empty part in the dotted key {key!r}")
    return parse_overrides(items)


def batchirl_kwargs(hp: Mapping[str, Any]) -> tuple[int | None, str, dict[str, Any]]:
    """Split a validated config into ``(n_timesteps, policy, BatchIRL keyword arguments)``.

    Activation and optimizer names become classes here, just before construction, so that configs and
    ``config.yml`` keep names.
    """
    kwargs = copy.deepcopy(dict(hp))
    n_timesteps = kwargs.pop("n_timesteps", None)
    policy = str(kwargs.pop("policy", "MlpPolicy"))
    estimator = dict(kwargs.get("estimator_kwargs") or {})
    if kwargs.get("estimator", "dsfn") == "dsfn" and "activation_fn" in estimator:
        estimator["activation_fn"] = resolve_activation(estimator["activation_fn"])
        kwargs["estimator_kwargs"] = estimator
    if kwargs.get("policy_kwargs") is not None:
        policy_kwargs = dict(kwargs["policy_kwargs"])
        if isinstance(policy_kwargs.get("optimizer_class"), str):
            policy_kwargs["optimizer_class"] = getattr(th.optim, policy_kwargs["optimizer_class"])
        kwargs["policy_kwargs"] = decode_policy_kwargs(policy_kwargs)
    return n_timesteps, policy, kwargs
