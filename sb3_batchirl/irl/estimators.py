"""The pluggable parts of the IRL loop: where the data come from, the feature map and the mu estimator."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import torch as th
from gymnasium import spaces

from sb3_batchirl.common.activations import resolve_activation
from sb3_batchirl.common.type_aliases import Estimator
from sb3_batchirl.data.buffer import DemonstrationBuffer
from sb3_batchirl.data.bundled import load_demonstrations
from sb3_batchirl.features import StateActionFeatures, handmade_feature_map

ESTIMATORS = ("dsfn", "lstd_mu")
FEATURES = ("tril", "handmade")


def resolve_demonstrations(
    buffer: DemonstrationBuffer | str | Path | None, env: Any, n_trajectories: int | None, seed: int | None
) -> DemonstrationBuffer | None:
    """The demonstrations to learn from: a buffer, a bundled env id or path, or the env's bundled data.

    :param buffer: what the user passed
    :param env: the (vectorised) env, whose id names bundled data when ``buffer`` is None
    :param n_trajectories: keep this many trajectories (seeded draw); None keeps all
    :param seed: seed of that draw
    """
    if buffer is None and env is not None:
        env_id = _env_id(env)
        if env_id is None:
            raise ValueError("pass buffer=...: the env has no id that names bundled demonstrations")
        buffer = env_id
    if buffer is None:
        return None
    if isinstance(buffer, (str, Path)):
        buffer = load_demonstrations(buffer)
    if not isinstance(buffer, DemonstrationBuffer):
        raise TypeError(f"buffer must be a DemonstrationBuffer, an env id or a path, got {type(buffer).__name__}")
    if n_trajectories is not None:
        buffer = buffer.subsample(n_trajectories, seed=seed)
    return buffer


def _env_id(env: Any) -> str | None:
    specs = env.get_attr("spec") if hasattr(env, "get_attr") else [getattr(env, "spec", None)]
    return getattr(specs[0], "id", None) if specs else None


def make_feature_map(
    kind: str, tril: Any, buffer: DemonstrationBuffer | None, observation_space: spaces.Space, seed: int | None
) -> StateActionFeatures:
    """``phi(s, a)``: TRIL's learned features (the paper), or the paper's hand-made baseline features.

    The hand-made basis of the demonstrations' env id comes from :data:`sb3_batchirl.features.HANDMADE_BASES`; the
    map records its own kind (:meth:`~sb3_batchirl.features.StateActionFeatures.config`), so a saved model is
    rebuilt without it.
    """
    if kind == "tril":
        return tril.feature_map()
    if kind == "handmade":
        if buffer is None or buffer.env_id is None:
            raise ValueError("hand-made features need demonstrations that name their env id")
        return handmade_feature_map(buffer.env_id, buffer, seed=seed or 0)
    raise ValueError(f"features must be one of {FEATURES}, got {kind!r}")


#: DSFN options BatchIRL adds for expert-only data unless given: the one-deviation prior for unseen actions. On
#: BatchIRL's iterates (3 tasks x 5 seeds, 10 trajectories) it cut the worst error against Monte Carlo from 42-50%
#: to 15-27% and raised MountainCar's score (``python -m benchmarks.quality``).
EXPERT_DATA_DSFN: dict[str, Any] = {"support_weight": 1.0}


#: DSFN trains on at most this many of the training transitions (whole trajectories, drawn with the run's seed)
#: and checks its stopping rule on at most ``DSFN_MAX_VALIDATION_TRANSITIONS`` of the validation ones. Its SGD
#: draws at most max_steps x batch_size = 1.6M rows, and stopping early far fewer (about 120k per evaluation on
#: 2e5 transitions), while each of its per-transition tables costs d floats a row (264 bytes with TRIL's 66
#: features) and each of its full passes grows with them: past these sizes more data cost memory and time and add
#: little to the fit. Both keep every split of up to 1000 bundled trajectories whole (CartPole: 350k and 150k).
DSFN_MAX_TRAIN_TRANSITIONS = 400_000
DSFN_MAX_VALIDATION_TRANSITIONS = 150_000


def make_estimator(
    kind: str,
    train: DemonstrationBuffer,
    val: DemonstrationBuffer,
    feature_map: StateActionFeatures,
    gamma: float,
    seed: int | None,
    device: th.device,
    kwargs: dict[str, Any],
    tril: Any = None,
) -> Estimator:
    """The off-policy feature-expectation :class:`~sb3_batchirl.common.type_aliases.Estimator` named ``kind``.

    :param tril: the run's fitted :class:`~sb3_batchirl.tril.TRIL`, for ``transition_model="tril"``
    """
    if kind == "dsfn":
        from sb3_batchirl.dsfn.dsfn import DSFN

        if isinstance(kwargs.get("activation_fn"), str):  # configs and saved models keep names, never classes
            kwargs = {**kwargs, "activation_fn": resolve_activation(kwargs["activation_fn"])}
        model = kwargs.get("transition_model")
        if model is not None and (model != "tril" or tril is None):
            # A name, not a callable: configs and model files hold data only, and the callable is rebuilt from TRIL
            raise ValueError(
                f'BatchIRL takes transition_model="tril" (TRIL\'s transition channel) or None, got '
                f"{model!r}; pass a callable model to DSFN itself"
            )
        if model == "tril":
            kwargs = {**kwargs, "transition_model": tril.transition_model()}
        if kwargs.get("mode", "robust") == "robust" and kwargs.get("transition_model") is None:
            # None (a config's "null") means "the default", here BatchIRL's, not DSFN's; with a model the rows
            # it adds value the untaken actions, and the one-deviation prior would pull against them
            kwargs = {**kwargs, **{k: v for k, v in EXPERT_DATA_DSFN.items() if kwargs.get(k) is None}}
        if kwargs.get("min_support") is None:
            # BatchIRL's iterates leave expert-only data by construction: their support goes into the history
            # row and the iteration line rather than a warning per evaluation
            kwargs = {**kwargs, "min_support": 0.0}
        draw = 0 if seed is None else seed  # the same draw when a run is resumed
        train = train.subsample_transitions(DSFN_MAX_TRAIN_TRANSITIONS, seed=draw)
        val = val.subsample_transitions(DSFN_MAX_VALIDATION_TRANSITIONS, seed=draw)
        return DSFN(train, feature_map, gamma=gamma, validation_buffer=val, seed=seed, device=device, **kwargs)
    if kind == "lstd_mu":
        from sb3_batchirl.baselines.lstd_mu import LSTDMu

        return LSTDMu(train, feature_map, gamma=gamma, **kwargs)
    raise ValueError(f"estimator must be one of {ESTIMATORS}, got {kind!r}")
