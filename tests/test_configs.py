"""zoo_configs/batchirl.yml and sb3_batchirl.cli.configs: parsing, defaults, -params and every config error."""

from __future__ import annotations

import inspect
from pathlib import Path
from typing import Any

import pytest
import torch as th
import yaml

from sb3_batchirl.cli.configs import DEFAULT_CONFIG, batchirl_kwargs, load_config, parse_params, validate_config
from sb3_batchirl.cli.zoo import read_yaml
from sb3_batchirl.common.activations import resolve_activation
from sb3_batchirl.common.kwargs_check import ConfigError
from sb3_batchirl.dsfn.dsfn import DSFN
from sb3_batchirl.irl.batch_irl import BatchIRL
from sb3_batchirl.offline_dqn.offline_dqn import OfflineDDQN
from sb3_batchirl.offline_dqn.policies import DEFAULT_NET_ARCH, OfflineQPolicy
from sb3_batchirl.tril.tril import TRIL

ENVS = ("CartPole-v1", "MountainCar-v0", "Acrobot-v1")


def _write(tmp_path: Path, data: Any) -> Path:
    path = tmp_path / "conf.yml"
    path.write_text(data if isinstance(data, str) else yaml.safe_dump(data))
    return path


def _same(config_value: Any, default: Any) -> bool:
    if isinstance(default, type):  # activation classes are written by name
        return resolve_activation(config_value) is default
    if isinstance(default, tuple):
        return list(config_value) == list(default)
    return config_value == default


@pytest.mark.parametrize("env_id", ENVS)
def test_shipped_config_parses_for_every_env(env_id: str) -> None:
    hp = load_config(env_id)
    assert hp["policy"] == "MlpPolicy" and isinstance(hp["n_timesteps"], int)
    for key in ("tril_kwargs", "estimator_kwargs", "solver_kwargs", "policy_kwargs"):
        assert isinstance(hp[key], dict) and hp[key]
    n_timesteps, policy, kwargs = batchirl_kwargs(hp)
    assert (n_timesteps, policy) == (hp["n_timesteps"], "MlpPolicy")
    assert kwargs["estimator_kwargs"]["activation_fn"] is th.nn.Tanh
    assert kwargs["policy_kwargs"]["activation_fn"] is th.nn.Tanh
    assert kwargs["policy_kwargs"]["optimizer_class"] is th.optim.Adam
    assert hp["estimator_kwargs"]["activation_fn"] == "tanh", "the config itself keeps names"


def test_config_values_are_the_class_defaults() -> None:
    """The shipped file documents BatchIRL's defaults; it must not drift from the signatures."""
    default = read_yaml(DEFAULT_CONFIG)["default"]
    sections = {None: BatchIRL, "tril_kwargs": TRIL, "estimator_kwargs": DSFN, "solver_kwargs": OfflineDDQN}
    for section, cls in sections.items():
        values = {k: v for k, v in default.items() if not isinstance(v, dict)} if section is None else default[section]
        params = inspect.signature(cls).parameters
        for key, value in values.items():
            if key == "n_timesteps":
                assert value == params["n_iterations"].default
                continue
            assert _same(value, params[key].default), f"{section}.{key}: {value!r} != {params[key].default!r}"
    policy = default["policy_kwargs"]
    assert policy["net_arch"] == list(DEFAULT_NET_ARCH)
    assert (
        resolve_activation(policy["activation_fn"])
        is inspect.signature(OfflineQPolicy).parameters["activation_fn"].default
    )


def test_env_entry_and_params_override_default(tmp_path: Path) -> None:
    conf = _write(
        tmp_path,
        {
            "default": {"gamma": 0.9, "tril_kwargs": {"max_steps": 10, "batch_size": 8}},
            "Foo-v0": {"tril_kwargs": {"max_steps": 20}},
        },
    )
    hp = load_config("Foo-v0", conf, parse_params(["tril_kwargs.batch_size:16", "gamma:0.5", "n_timesteps:3"]))
    assert hp == {"gamma": 0.5, "n_timesteps": 3, "tril_kwargs": {"max_steps": 20, "batch_size": 16}}


def test_float_tags_become_ints_where_ints_are_wanted(tmp_path: Path) -> None:
    text = (
        "default:\n  n_timesteps: !!float 1e1\n  solver_steps: !!float 3e3\n"
        "  tril_kwargs:\n    max_steps: !!float 5e4\n    learning_rate: !!float 1e-3\nX-v0: {}\n"
    )
    conf = _write(tmp_path, text)
    hp = load_config("X-v0", conf)
    assert hp["n_timesteps"] == 10 and type(hp["n_timesteps"]) is int
    assert hp["solver_steps"] == 3000 and type(hp["solver_steps"]) is int
    assert type(hp["tril_kwargs"]["max_steps"]) is int and hp["tril_kwargs"]["learning_rate"] == 1e-3


@pytest.mark.parametrize(
    ("params", "match"),
    [
        (
            ["gama:0.9"],
            r"-params: unknown key 'gama' \(did you mean gamma\?\); allowed keys: \[.*'gamma'.*'n_timesteps'",
        ),
        (
            ["tril_kwargs.max_stpes:10"],
            r"-params: tril_kwargs: unknown key 'max_stpes' \(did you mean max_steps\?\); allowed keys: \[.*'tol'",
        ),
        (["estimator_kwargs.foo:1"], r"estimator_kwargs: unknown key 'foo'; allowed keys: \[.*'net_arch'"),
        (
            ["solver_kwargs.buffer_size:10"],
            r"solver_kwargs: unknown key 'buffer_size'( \(did you mean \w+\?\))?; allowed keys: \[.*'tau'",
        ),
        (["policy_kwargs.foo:1"], r"policy_kwargs: unknown key 'foo'; allowed keys: \['activation_fn'"),
        (["seed:3"], r"-params: key 'seed' cannot be set with -params \(set it on the command line with --seed\)"),
        (["tril_kwargs.seed:3"], r"-params: tril_kwargs: key 'seed' cannot be set with -params \(BatchIRL passes it"),
        (["solver_kwargs.gamma:0.5"], r"solver_kwargs: key 'gamma' cannot be set"),
        (["solver_kwargs.patience:2"], r"'patience' cannot be set with -params \(unused"),
        (["policy_kwargs.bcq_threshold:0.1"], r"set solver_kwargs.bcq_threshold"),
        (["gamma:high"], r"'gamma' must be of type .*float.*, got str 'high'"),
        (["n_trajectories:2.5"], r"'n_trajectories' must be of type int \| None"),
        (["n_timesteps:2.5"], r"'n_timesteps' \(IRL iterations\) must be an integer"),
        (["n_timesteps:'10'"], r"'n_timesteps' \(IRL iterations\) must be an integer"),
        (["tril_kwargs.hidden_sizes:64"], r"'hidden_sizes' must be of type"),
        (["estimator_kwargs.residual:3"], r"'residual' must be of type bool \| None"),
        (["tril_kwargs:[1, 2]"], r"'tril_kwargs' must be of type dict"),
        (["solver_kwargs.learning_rate:fast"], r"'learning_rate' must not be a string"),
        (
            ["weight_method:qp"],
            r"weight_method must be one of \['max_margin', 'projection', 'discriminator'\], got 'qp'",
        ),
        (["estimator_kwargs.mode:fast"], r"estimator_kwargs.mode must be one of \['plain', 'robust'\]"),
        (["solver_kwargs.behaviour:iql"], r"solver_kwargs.behaviour must be one of \['bcq', 'cql', 'none'\]"),
        (["policy:CnnPolicy"], r"policy must be one of \['MlpPolicy'\]"),
        (["estimator_kwargs.activation_fn:swish"], r"estimator_kwargs.activation_fn: unknown activation 'swish'"),
        (["policy_kwargs.activation_fn:Sigmoid"], r"policy_kwargs.activation_fn: unknown activation 'Sigmoid'; "),
        (["tril_kwargs.activation:nn.Softplus"], r"tril_kwargs.activation: unknown activation"),
        (["policy_kwargs.activation_fn:3"], r"activation must be a string"),
        (["policy_kwargs.optimizer_class:LBFGS"], r"optimizer_class 'LBFGS' is unknown; allowed: \['Adam'"),
        (["estimator:lstd_mu"], r"LSTDMu|estimator_kwargs: unknown key .*estimator_kwargs:null"),
    ],
)
def test_every_config_error_names_the_key(params: list[str], match: str) -> None:
    with pytest.raises(ConfigError, match=match):
        load_config("CartPole-v1", overrides=parse_params(params))


def test_lstd_mu_takes_its_own_kwargs() -> None:
    hp = load_config("CartPole-v1", overrides=parse_params(["estimator:lstd_mu", "estimator_kwargs:null"]))
    assert hp["estimator_kwargs"] is None
    assert validate_config({"estimator": "lstd_mu", "estimator_kwargs": {"reg": 0.01}})["estimator_kwargs"]["reg"]
    with pytest.raises(ConfigError, match=r"estimator_kwargs: key 'basis' cannot be set"):
        validate_config({"estimator": "lstd_mu", "estimator_kwargs": {"basis": 1}})


def test_unknown_env_id_lists_the_known_ones() -> None:
    with pytest.raises(ConfigError, match=r"unknown env id 'Pendulum-v1'; known env ids: \['Acrobot-v1', 'Cart"):
        load_config("Pendulum-v1")


@pytest.mark.parametrize(
    ("text", "match"),
    [
        ("- a\n- b\n", "must hold a mapping of env ids"),
        ("default: [1, 2]\nX-v0: {}\n", "entry 'default' must be a mapping"),
        ("X-v0: 3\n", "entry 'X-v0' must be a mapping"),
        ("X-v0: {a: [1\n", "is not valid YAML"),
        ("X-v0:\n  policy_kwargs: dict(net_arch=[8])\n", r"policy_kwargs must be a mapping, got the string"),
    ],
)
def test_malformed_files(tmp_path: Path, text: str, match: str) -> None:
    with pytest.raises(ConfigError, match=match):
        load_config("X-v0", _write(tmp_path, text))


def test_missing_file_and_empty_entry(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="does not exist"):
        load_config("CartPole-v1", tmp_path / "nope.yml")
    assert load_config("X-v0", _write(tmp_path, "X-v0:\n")) == {}


@pytest.mark.parametrize("item", ["gamma", ":3", "tril_kwargs..max_steps:3", ".gamma:1", "gamma:[1,"])
def test_bad_params_items(item: str) -> None:
    with pytest.raises(ConfigError, match="override"):
        parse_params([item])


def test_eval_like_strings_stay_strings(tmp_path: Path) -> None:
    marker = tmp_path / "pwned"
    payload = f"__import__('pathlib').Path('{marker}').touch()"
    parsed = parse_params([f"weight_method:{payload}", "policy_kwargs:dict(net_arch=[8])"])
    assert parsed == {"weight_method": payload, "policy_kwargs": "dict(net_arch=[8])"}
    for params in (
        [f"weight_method:{payload}"],
        ["policy_kwargs:dict(net_arch=[8])"],
        [f"estimator_kwargs.activation_fn:{payload}"],
        [f"solver_kwargs.learning_rate:{payload}"],
        [f"tril_kwargs.activation:{payload}"],
        [f"policy_kwargs.optimizer_class:{payload}"],
    ):
        with pytest.raises(ConfigError):
            load_config("CartPole-v1", overrides=parse_params(params))
    conf = _write(tmp_path, f'X-v0:\n  features: "{payload}"\n  policy_kwargs: "dict(net_arch=[8])"\n')
    with pytest.raises(ConfigError):
        load_config("X-v0", conf)
    assert not marker.exists()


def test_validate_config_is_idempotent_on_a_written_config(tmp_path: Path) -> None:
    hp = load_config("MountainCar-v0", overrides=parse_params(["tril_kwargs.hidden_sizes:[32]"]))
    path = tmp_path / "config.yml"
    path.write_text(yaml.safe_dump(hp))
    assert validate_config(yaml.safe_load(path.read_text())) == hp
