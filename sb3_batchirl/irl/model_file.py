"""What a :class:`~sb3_batchirl.irl.batch_irl.BatchIRL` model file adds to the offline base class's, read back.

The file keeps the lasting part of the model's :class:`~sb3_batchirl.irl.run_state.BatchIRLRunState`: the history,
the chosen iterate, ``mu_E``, every iterate's policy, the TRIL model, the feature map and, from version 3, the
discriminator's own reward basis. From format version 2 the
feature map is rebuilt from its own description (``header["feature_map"]``, written by
:meth:`~sb3_batchirl.features.StateActionFeatures.config`); a version-1 file, which has none, is described from
its tensors instead (a TRIL encoder, a Gaussian grid or random Fourier features: the only kinds it could hold).
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import numpy as np
import torch as th

from sb3_batchirl.features import RFF_GAMMAS, STATE_FEATURES, StateActionFeatures, feature_map_from_config
from sb3_batchirl.irl.checkpoint import _is_int, parse_history
from sb3_batchirl.irl.records import IRLIteration
from sb3_batchirl.irl.reward_transform import parse_reward_transform
from sb3_batchirl.irl.run_state import BatchIRLRunState
from sb3_batchirl.tril.tril import TRIL

if TYPE_CHECKING:
    from sb3_batchirl.irl.model_io import BatchIRLFiles

__all__ = ["BATCHIRL_FILE_VERSION", "model_file_header", "model_file_tensors", "restore_model_file"]

# Format versions. 2: contrast settings, reward_transform, pi_0 as a candidate (best_iteration may be 0); 3: the
# discriminator's own reward basis (reward_features) and the transform's clip bounds; 4: a reward on that basis scores
# the next state, and the transform names its tail ("soft"); 5: a gain's upper clip is a quantile of the data's
# values (the transform's cap_quantile); 6: the transform holds its soft tail's share (tail_share)
BATCHIRL_FILE_VERSION = 6


def model_file_header(
    run: BatchIRLRunState, env_id: str | None, reward_transform: dict[str, Any] | None
) -> dict[str, Any]:
    """The JSON that ``BatchIRL.save`` adds to the offline base class's header."""
    own = run.reward_features
    return {
        "history": [row.to_dict() for row in run.history],
        "best_iteration": run.best_iteration,
        "mu_expert": None if run.mu_expert is None else run.mu_expert.tolist(),
        "tril": None if run.tril is None else run.tril.archive_parts()[0],
        "feature_map": None if run.feature_map is None else run.feature_map.config(),
        "reward_features": None if own is None else own.config(),
        "env_id": env_id,
        "batchirl_version": BATCHIRL_FILE_VERSION,
        "reward_transform": reward_transform,
    }


def model_file_tensors(run: BatchIRLRunState) -> dict[str, Any]:
    """The tensors that ``BatchIRL.save`` adds: every iterate's policy, TRIL, the feature map, the reward basis."""
    tensors: dict[str, Any] = {f"iterate_{i + 1}": state for i, state in enumerate(run.iterate_states)}
    if run.tril is not None:
        tensors["tril"] = run.tril.archive_parts()[1]
    for name, module in (("feature_map", run.feature_map), ("reward_features", run.reward_features)):
        if module is not None:
            tensors[name] = {k: v.detach().cpu() for k, v in module.state_dict().items()}
    return tensors


def restore_model_file(model: BatchIRLFiles, header: dict[str, Any], tensors: dict[str, Any], source: str) -> None:
    """Put what ``BatchIRL.save`` adds to a model file into ``model.run_state``, checked.

    Wrap the call in :func:`~sb3_batchirl.irl.checkpoint.bad_file_errors`: a misfit raises ``ValueError``,
    ``KeyError`` or ``TypeError``.
    """
    run = model.run_state
    run.history = parse_history(header["history"])
    best = header["best_iteration"]
    first = 0 if header.get("batchirl_version", 1) >= 2 else 1  # from v2, TRIL's pi_0 (0) may be the chosen policy
    if best is not None and not (_is_int(best) and first <= best < len(run.history) and len(run.history) > 1):
        raise ValueError(f"best_iteration {best!r} is not an iteration of the history")
    run.best_iteration = best
    model.reward_transform = parse_reward_transform(header.get("reward_transform"))
    run.mu_expert = None if header["mu_expert"] is None else np.asarray(header["mu_expert"], dtype=np.float64)
    run.iterate_states = [tensors[f"iterate_{i}"] for i in range(1, len(run.history))]
    if header["tril"] is not None:
        run.tril = TRIL.from_archive_parts(header["tril"], tensors["tril"], model.device, source)
    if "feature_map" not in tensors:
        return
    if model.features == "tril" and run.tril is None:
        raise ValueError("the file has a TRIL feature map but no TRIL model")
    state = tensors["feature_map"]
    n_actions = int(model.action_space.n)  # type: ignore[attr-defined]
    if header["format_version"] >= 2:
        config = header["feature_map"]
    else:
        config = _version_1_config(model.features, run.tril, state, n_actions, model.seed)
    feature_map = feature_map_from_config(config, state)
    dim = len(run.history[0].mu) if run.history else feature_map.dim
    if feature_map.n_actions != n_actions or feature_map.dim != dim:
        raise ValueError(
            f"the feature map has {feature_map.n_actions} actions and {feature_map.dim} features, the model "
            f"{n_actions} actions and mu of {dim}"
        )
    run.feature_map = feature_map
    basis = _reward_features(header, tensors, n_actions, run.history)
    run.reward_features = None if basis is None else basis.to(model.device)


def _reward_features(
    header: dict[str, Any], tensors: dict[str, Any], n_actions: int, history: list[IRLIteration]
) -> StateActionFeatures | None:
    """The discriminator's own reward basis (file version 3), checked against the saved weights; None if none."""
    config = header.get("reward_features")
    widths = {len(row.weights) for row in history if row.weights is not None}
    if config is None:
        dim = len(history[0].mu) if history else 0
        if widths - {dim}:
            raise ValueError(f"the saved weights have {sorted(widths)} features, the feature map {dim}")
        return None
    if "reward_features" not in tensors:
        raise ValueError("the header names a reward basis but the file holds no reward_features tensors")
    basis = feature_map_from_config(config, tensors["reward_features"])
    if basis.n_actions != n_actions or widths - {basis.dim}:
        raise ValueError(f"the reward basis has {basis.dim} features, the saved weights {sorted(widths)}")
    return basis


def _version_1_config(
    features: str, tril: TRIL | None, state: dict[str, th.Tensor], n_actions: int, seed: int | None
) -> dict[str, Any]:
    """The feature-map config that a version-1 file left out, read off its tensors (it held one of three kinds).

    Version 1 always built the hand-made bases with their default widths (``width_scale`` 1, 25 features per RFF
    gamma); every tensor is then loaded over the skeleton, so only the layout and sizes matter here.
    """
    if features == "tril":
        assert tril is not None  # checked by the caller
        return tril.feature_map().config()
    if "state_features.centres" in state:
        centres = state["state_features.centres"].double()
        n, dim = centres.shape
        kind = "gaussian_grid"
        arguments: dict[str, Any] = {
            "low": centres.min(dim=0).values.tolist(),
            "high": centres.max(dim=0).values.tolist(),
            "n_per_dim": round(n ** (1.0 / dim)),
            "width_scale": 1.0,
        }
    else:
        kind = "random_fourier"
        arguments = {
            "obs_dim": int(state["state_features.mean"].numel()),
            "gammas": list(RFF_GAMMAS),
            "n_per_gamma": int(state["state_features.weight"].shape[0]) // len(RFF_GAMMAS),
            "seed": int(seed or 0),
        }
    basis = STATE_FEATURES[kind].from_config(arguments)
    return {
        "layout": "product",
        "state_dim": basis.n_features,
        "n_actions": n_actions,
        "state_norm_bound": basis.norm_bound,
        "state_features": {"kind": kind, **arguments},
    }
