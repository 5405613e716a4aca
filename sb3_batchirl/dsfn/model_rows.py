"""Model rows: one-step continuations of the actions the data did not take, from a transition model.

Expert-only data hold one action per state, so DSFN never sees a target for ``mu(s, a')`` with ``a'`` off the
data's support; without help the network's value there is whatever its weights extrapolate to. Given a model
``s' = f(s, a')`` (TRIL's transition channel, or the true dynamics in a check), every data state gets one extra
row per untaken action, whose TD target is the one-step rule of Eqn. 2 at the predicted next state:

``mu(s, a') <- phi(s, a') + gamma * E_{a'' ~ pi(s'_hat)} mu_target(s'_hat, a'')``

The bootstrap at ``s'_hat`` is read where the network is trained (the predicted state lies next to the data when
one step is small), so an off-support action is valued by where it leads, not by the action's one-hot alone.
The rows carry no next data action, so the tree-backup recursion never crosses them, and they are never
terminal: a model of ``s'`` says nothing about termination.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import replace

import numpy as np
import torch as th
from gymnasium import spaces

from sb3_batchirl.common.preprocessing import obs_array_to_tensor
from sb3_batchirl.dsfn.policies import FeatureMap, TransitionTensors

__all__ = ["TransitionModel", "with_model_rows"]

#: ``(observations (B, *obs_shape), actions (B,)) -> predicted next observations (B, *obs_shape)``, numpy in and out
TransitionModel = Callable[[np.ndarray, np.ndarray], np.ndarray]

_CHUNK = 16_384  # model calls and phi evaluations a chunk at a time: bounded memory on big data


@th.no_grad()
def with_model_rows(
    split: TransitionTensors,
    raw_obs: np.ndarray,
    model: TransitionModel,
    feature_map: FeatureMap,
    observation_space: spaces.Space,
) -> TransitionTensors:
    """``split`` with one model row per (data state, untaken action) appended after the data's rows.

    :param split: the data's transitions (their order, and so every index into them, is kept)
    :param raw_obs: (N, *obs_shape) the rows' states as the env gives them (what ``model`` reads)
    :param model: predicted next observation for a batch of states and actions
    :param feature_map: ``phi``
    :param observation_space: the data's observation space (to flatten the model's output like the data)
    :raises ValueError: if the model returns the wrong shape or non-finite values
    """
    n, n_actions = len(split.obs), split.n_actions
    if n_actions < 2:
        return split
    # Every action except the data's, for every row: (N * (A - 1),), row-major so row t's alternatives are adjacent
    others = th.arange(n_actions - 1, device=split.obs.device).unsqueeze(0).expand(n, -1)
    actions = (others + (others >= split.actions.unsqueeze(1)).long()).reshape(-1)
    rows = th.arange(n, device=split.obs.device).repeat_interleave(n_actions - 1)
    actions_np = actions.cpu().numpy()
    rows_np = rows.cpu().numpy()
    predicted = []
    for start in range(0, len(rows_np), _CHUNK):
        batch_obs = raw_obs[rows_np[start : start + _CHUNK]]
        out = np.asarray(model(batch_obs, actions_np[start : start + _CHUNK]))
        if out.shape != batch_obs.shape or not np.all(np.isfinite(out)):
            raise ValueError(
                f"the transition model must return finite next observations of shape {batch_obs.shape}; got "
                f"shape {out.shape}{'' if out.shape != batch_obs.shape else ' with NaN or inf'}"
            )
        predicted.append(out.astype(raw_obs.dtype, copy=False))
    raw_next = np.concatenate(predicted)
    obs = split.obs[rows]
    next_obs = obs_array_to_tensor(raw_next, observation_space, split.obs.device).to(split.next_obs.dtype)
    phi = th.cat([feature_map(o, a).float() for o, a in zip(obs.split(_CHUNK), actions.split(_CHUNK), strict=True)])
    m = len(rows)
    zeros = th.zeros(m, 1, device=obs.device)
    return replace(
        split,
        obs=th.cat([split.obs, obs]),
        actions=th.cat([split.actions, actions]),
        next_obs=th.cat([split.next_obs, next_obs]),
        nonterminal=th.cat([split.nonterminal, zeros + 1.0]),
        next_actions=th.cat([split.next_actions, th.zeros(m, dtype=split.next_actions.dtype, device=obs.device)]),
        next_known=th.cat([split.next_known, zeros]),
        phi=th.cat([split.phi, phi]),
        phi_next=th.cat([split.phi_next, th.zeros_like(phi)]),
        raw_next_obs=np.concatenate([split.raw_next_obs, raw_next.reshape(m, *split.raw_next_obs.shape[1:])]),
    )
