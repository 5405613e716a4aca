"""The discriminator weight step: a logistic regression, expert against the contrast's roll-outs, and the inputs
BatchIRL's weight step takes from the contrast (:mod:`sb3_batchirl.irl.contrast`).

The reward stays linear in the basis the regression is fitted on: ``phi(s, a)``, or by default a basis quadratic in
the standardised state (:mod:`sb3_batchirl.features.quadratic`), fitted to where actions lead. The goal states the
demonstrations end in weigh as absorbing states, and Gaussian background states around the data join the contrast.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from functools import partial
from typing import Any

import numpy as np
from gymnasium import spaces

from sb3_batchirl.common.logistic import fit_logistic
from sb3_batchirl.data.buffer import DemonstrationBuffer
from sb3_batchirl.dynamics.ensemble import DynamicsEnsemble
from sb3_batchirl.features import StateActionFeatures, quadratic_feature_map
from sb3_batchirl.irl.contrast import (
    ContrastRollouts,
    ContrastSettings,
    capped,
    check_contrast,
    contrast_gaps,
    contrast_model,
    rollout_contrast,
    rollout_features,
)
from sb3_batchirl.irl.data_cues import actions_steer
from sb3_batchirl.irl.reward_transform import goal_states

__all__ = [
    "absorbing_states",
    "background_states",
    "discriminator_weights",
    "fit_discriminator",
    "weight_step_inputs",
]


def absorbing_states(train: DemonstrationBuffer, gamma: float) -> tuple[np.ndarray, np.ndarray]:
    """The goal states the demonstrations end in, as absorbing states, and their weight in the expert's occupancy.

    A trajectory of ``T`` steps that ends by termination would, in a fixed-horizon view, stay in its last state for
    ever: discounted, that state holds ``gamma^T / (1 - gamma)`` of occupancy against ``(1 - gamma^T) / (1 - gamma)``
    for the ``T`` steps before it (as Kostrikov et al.'s DAC learns a reward for the absorbing state). With each step
    weighing 1, the absorbing state then weighs ``T gamma^T / (1 - gamma^T)``. Without it a discriminator sees the
    goal once per trajectory and has no reason to pay for reaching it.

    :return: ``(observations, weights)`` of the terminal next states, (k, *obs_shape) and (k,); empty when no
        trajectory ends by termination or ``gamma`` is 1
    """
    goals = goal_states(train)
    if gamma >= 1.0:
        return goals[:0], np.zeros(0)
    t = train.trajectory_lengths()[train.traj_terminated].astype(np.float64)
    return goals, t * gamma**t / (1.0 - gamma**t)


def background_states(states: np.ndarray, space: spaces.Box, n: int, width: float, seed: int | None) -> np.ndarray:
    """Up to ``n`` states drawn around ``states``: Gaussian per entry, at their mean with ``width`` times their std,
    those outside the space's finite bounds dropped (noise for :func:`discriminator_weights` to contrast the expert
    with). Dropped, not clipped: clipping would pile the noise up on the bounds, where goals often lie (MountainCar's
    is at the position bound's edge), and teach the reward to avoid them.
    """
    flat = np.asarray(states, dtype=np.float64).reshape(len(states), -1)
    rng = np.random.default_rng(None if seed is None else [seed, 1])  # a stream of its own: roll-outs stay as they were
    low, high = space.low.reshape(-1).astype(np.float64), space.high.reshape(-1).astype(np.float64)
    kept: list[np.ndarray] = []
    for _ in range(8):  # a few rounds of rejection; narrow spaces may still leave fewer than n
        draws = flat.mean(axis=0) + width * flat.std(axis=0) * rng.standard_normal((n, flat.shape[1]))
        kept.append(draws[np.all((draws >= low) & (draws <= high), axis=1)])
        if sum(map(len, kept)) >= n:
            break
    inside = np.concatenate(kept)[:n]
    return inside.astype(space.dtype).reshape(len(inside), *space.shape)


def _discriminator_rows(
    rollouts: Sequence[ContrastRollouts],
    train: DemonstrationBuffer,
    feature_map: StateActionFeatures,
    gamma: float | None,
    states_only: bool,
    background: tuple[np.ndarray, float] | None,
    collapse_actions: bool = True,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """``(expert features, their weights, contrast features, their weights)`` of :func:`discriminator_weights`;
    each class's weights sum to 1/2."""
    flat, space, n_actions = train.flat(), train.observation_space, feature_map.n_actions
    # On a state basis in the concat layout, [basis(s), onehot(a)], a state paired with every action at an equal
    # share leaves the log-loss a function of the state columns alone, with the same weighted column statistics,
    # and the strictly convex fit gives the action columns weight 0 by symmetry. One row per state with a fixed
    # action (constant action columns, so no weight) is then the same fit with n_actions times fewer rows.
    once = states_only and collapse_actions and feature_map.layout == "concat"

    def every_action(obs: np.ndarray, weights: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        # Each state with each action at an equal share: the action columns cannot then tell the classes apart.
        if len(obs) == 0:
            return np.zeros((0, feature_map.dim)), np.zeros(0)
        if once:
            return rollout_features(feature_map, space, obs, np.zeros(len(obs), dtype=np.int64)), weights
        feats = [rollout_features(feature_map, space, obs, np.full(len(obs), a)) for a in range(n_actions)]
        return np.concatenate(feats), np.tile(weights / n_actions, n_actions)

    goals, goal_w = absorbing_states(train, gamma) if gamma is not None else (flat["next_observations"][:0], [])
    goals_x, goals_w = every_action(goals, np.asarray(goal_w, dtype=np.float64))
    if states_only:  # where actions lead: the expert's next states against the roll-outs' later states
        expert, expert_w = every_action(flat["next_observations"], np.ones(train.n_transitions))
        later = [r.observations[r.steps >= 1] for r in rollouts]
        if not any(len(obs) for obs in later):
            raise ValueError(
                "every contrast roll-out stopped at its first step (the dynamics model is unsure everywhere): raise "
                "contrast_kwargs['disagreement_floor'] or use discriminator_features='phi'"
            )
        contrast = every_action(np.concatenate(later), np.ones(sum(map(len, later))))[0]
    else:
        expert = rollout_features(feature_map, space, flat["observations"], flat["actions"])
        expert_w = np.ones(len(expert))
        contrast = np.concatenate(
            [rollout_features(feature_map, space, r.observations, r.paired_actions) for r in rollouts]
        )
    contrast_w = np.full(len(contrast), 0.5 / len(contrast))
    if background is not None and background[1] > 0 and len(background[0]):
        noise = every_action(background[0], np.ones(len(background[0])))[0]
        contrast_w = np.concatenate(
            [contrast_w * (1.0 - background[1]), np.full(len(noise), 0.5 * background[1] / len(noise))]
        )
        contrast = np.concatenate([contrast, noise])
    expert_w = np.concatenate([expert_w, goals_w])
    return np.concatenate([expert, goals_x]), 0.5 * expert_w / expert_w.sum(), contrast, contrast_w


def discriminator_weights(
    rollouts: Sequence[ContrastRollouts],
    train: DemonstrationBuffer,
    feature_map: StateActionFeatures,
    l2: float,
    newton_steps: int = 50,
    gamma: float | None = None,
    states_only: bool = False,
    background: tuple[np.ndarray, float] | None = None,
    collapse_actions: bool = True,
) -> tuple[np.ndarray, float]:
    """Logistic regression, the expert (label 1) against the contrast (label 0), each class of total weight 1/2;
    returns unit-norm ``w`` (the bias, a constant reward offset, is dropped) and the weighted training accuracy.

    On ``phi(s, a)`` the expert's pairs meet the contrast states paired with uniform random actions. With
    ``states_only`` (a state basis such as the quadratic one) the classes are the states actions lead to: the
    expert's next states against the roll-outs' states after their first step, each paired with every action (so
    the reward is a function of the state alone). With ``gamma``, the goal states the demonstrations end in join
    the expert's side as absorbing states, weighted by their discounted occupancy (:func:`absorbing_states`). With
    ``background = (states, share)`` those states join the contrast with ``share`` of its weight.
    Solved by :func:`~sb3_batchirl.common.logistic.fit_logistic` (the columns standardised before the L2 penalty
    applies; Newton's method on a strictly convex problem, exact and deterministic).
    ``collapse_actions`` (with ``states_only`` and a concat-layout map) fits one row per state instead of one per
    state and action: the same weights, ``n_actions`` times fewer rows; ``False`` builds every pair.
    """
    expert, expert_w, contrast, contrast_w = _discriminator_rows(
        rollouts, train, feature_map, gamma, states_only, background, collapse_actions
    )
    y = np.concatenate([np.ones(len(expert)), np.zeros(len(contrast))])
    sample_w = np.concatenate([expert_w, contrast_w])
    fit = fit_logistic(np.concatenate([expert, contrast]), y, sample_w, l2, newton_steps)
    w, accuracy = fit.weights, fit.accuracy
    norm = float(np.linalg.norm(w))
    return (w / norm if norm > 0 else w), accuracy


def fit_discriminator(
    contrast: Sequence[Any],
    train: DemonstrationBuffer,
    val: DemonstrationBuffer,
    pi0: Any,
    feature_map: StateActionFeatures,
    settings: ContrastSettings,
    seed: int | None,
    gamma: float | None = None,
    read_cues: bool = True,
) -> tuple[np.ndarray, list[ContrastRollouts], StateActionFeatures]:
    """``weight_method="discriminator"`` from scratch: the roll-outs, then the discriminator's unit ``w`` and the
    basis it is linear in (``feature_map`` itself, or a quadratic one fitted to the training states).

    It depends on the data split, ``pi_0``, ``phi``, the settings and the seed only (not on any IRL iterate). The
    expert side is the same seeded draw of at most ``settings.max_fit_transitions`` the ensemble is fitted on.
    With ``read_cues``, ``"auto"`` asks the ensemble whether actions steer (:func:`actions_steer`, on ``val``).
    """
    model = contrast_model(train, settings, seed)
    rollouts = rollout_contrast(contrast, train, val, pi0, settings, seed, model)
    steers: Callable[[], bool] | None = None  # asked only where the space allows the quadratic basis
    if read_cues and isinstance(model, DynamicsEnsemble):
        steers = partial(actions_steer, model, capped(val, settings, seed))
    fit_rows = capped(train, settings, seed)
    basis, quadratic = feature_map, settings.discriminator_basis(train.observation_space, steers) == "quadratic"
    background = None
    if quadratic:
        fit_flat = fit_rows.flat()
        states = fit_flat["next_observations"]
        basis = quadratic_feature_map(fit_flat["observations"], train.n_actions)
        n = sum(int((r.steps >= 1).sum()) for r in rollouts)
        assert isinstance(train.observation_space, spaces.Box)  # the quadratic basis is for Box spaces only
        noise = background_states(states, train.observation_space, max(n, 1), settings.background_width, seed)
        background = (noise, settings.background_share)
    w, _ = discriminator_weights(
        rollouts, fit_rows, basis, settings.discriminator_l2, gamma=gamma, states_only=quadratic, background=background
    )
    return w, rollouts, basis


def weight_step_inputs(
    contrast: Sequence[Any],
    contrast_kwargs: dict[str, Any],
    weight_method: str,
    train: DemonstrationBuffer,
    val: DemonstrationBuffer,
    pi0: Any,
    feature_map: StateActionFeatures,
    gamma: float,
    seed: int | None,
    read_cues: bool = True,
) -> tuple[np.ndarray | None, np.ndarray | None, list[ContrastRollouts], StateActionFeatures | None]:
    """What BatchIRL's weight step needs from the contrast: ``(QP rows or None, discriminator w or None, roll-outs,
    the discriminator's basis or None)``.

    Private generators only (the global RNGs are untouched), so a resumed run rebuilds exactly this.
    ``read_cues`` is :func:`fit_discriminator`'s.
    """
    check_contrast(contrast)  # a saved file's "user:NAME" placeholder cannot be learned from
    settings = ContrastSettings.from_kwargs(contrast_kwargs)
    if weight_method == "discriminator":
        w, rollouts, basis = fit_discriminator(contrast, train, val, pi0, feature_map, settings, seed, gamma, read_cues)
        return None, w, rollouts, basis
    rollouts = rollout_contrast(contrast, train, val, pi0, settings, seed)
    return contrast_gaps(rollouts, train, feature_map, gamma, settings.horizon), None, rollouts, None
