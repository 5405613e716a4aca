"""Two things the demonstrations say about what their expert wanted, read by BatchIRL's ``"auto"`` settings.

* **Are the endings goals?** An expert that ends its episodes in states of a kind it does not otherwise visit
  (MountainCar's flag, Acrobot's raised tip) reached a goal, and a reward of the cost's sign (finishing sooner pays)
  says so. Where the state does not tell when an episode ends (a patient's stay ends by discharge or by death from
  states that look like any other), an ending is an outcome, not a place the expert went to, and no sign is
  implied: ``reward_sign="auto"`` then centres the reward. Read as the held-out AUC of a logistic classifier,
  terminal transitions against the others, on the states they lead to (:func:`ending_auc`).
* **Do actions steer?** A reward of the state alone (the discriminator's quadratic basis, fitted to where actions
  lead) guides an agent only as far as its actions decide where it goes. Where the next state is mostly noise
  beyond an action's reach, the reward must value the actions themselves, and
  ``contrast_kwargs["discriminator_features"]="auto"`` takes ``phi(s, a)``. Read as the dynamics ensemble's
  action effect over its error on held-out demonstrations (:func:`action_effect_ratio`).

Measured (``benchmarks/data_cues.py``, every dataset split as a default run splits it): the ending AUC is
0.919-1.000 on MountainCar and Acrobot (10 and 100 demonstrations, seeds 0-4) and 0.67-0.69 on ICU-Sepsis (10,000
clinician patients, 5 and 25 actions, seeds 0-2); the action effect ratio is 8.1-176 on the three classic tasks and
0.16-0.19 on ICU-Sepsis. The thresholds lie between, and on the classic tasks every choice is what it was before.
"""

from __future__ import annotations

import numpy as np
import torch as th
from gymnasium import spaces

from sb3_batchirl.common.logistic import fit_logistic
from sb3_batchirl.common.preprocessing import obs_array_to_tensor
from sb3_batchirl.data.buffer import DemonstrationBuffer
from sb3_batchirl.dynamics.ensemble import DynamicsEnsemble
from sb3_batchirl.features.quadratic import MAX_QUADRATIC_OBS_DIM, QuadraticStateFeatures

__all__ = [
    "AUTO_RULES",
    "CUE_ROWS",
    "GOAL_AUC",
    "MIN_ENDINGS",
    "STEER_RATIO",
    "action_effect_ratio",
    "actions_steer",
    "ending_auc",
    "endings_are_goals",
]

#: The version of what BatchIRL's ``"auto"`` settings mean: 1 read endings as goals always and chose the
#: discriminator's basis by the observation space alone; 2 reads the two cues of this module. A checkpoint resumes
#: under the rules its run began with.
AUTO_RULES = 2
#: Endings whose held-out classifier reaches this AUC are goals.
GOAL_AUC = 0.8
#: The ending cue needs at least this many trajectories that end by termination.
MIN_ENDINGS = 5
#: Actions steer when their median effect on the predicted next state is at least this many median errors.
STEER_RATIO = 1.0
#: Each cue reads at most this many transitions (whole trajectories, drawn with seed 0).
CUE_ROWS = 20_000


def _state_basis(observations: np.ndarray, space: spaces.Space) -> np.ndarray:
    """Quadratic in the standardised state for a ``Box`` of at most 64 entries, else the flattened observation
    (one-hot for a ``Discrete`` one), as float64 columns."""
    flat = obs_array_to_tensor(observations, space, th.device("cpu")).to(th.float64)
    if isinstance(space, spaces.Box) and flat.shape[1] <= MAX_QUADRATIC_OBS_DIM:
        return QuadraticStateFeatures.from_observations(flat.numpy())(flat).numpy()
    return flat.numpy()


def _auc(scores: np.ndarray, positive: np.ndarray) -> float:
    """The probability that a positive row scores above a negative one, ties counting one half."""
    _, inverse, counts = np.unique(scores, return_inverse=True, return_counts=True)
    ranks = (np.cumsum(counts) - (counts - 1) / 2.0)[inverse]  # 1-based, ties at their average rank
    n_pos = float(positive.sum())
    return float((ranks[positive].sum() - n_pos * (n_pos + 1) / 2) / (n_pos * (len(scores) - n_pos)))


def ending_auc(demos: DemonstrationBuffer, max_rows: int = CUE_ROWS, folds: int = 5) -> float | None:
    """How well the state an action leads to tells a terminal transition from the others: the AUC (0.5: not at
    all) of an L2-penalised logistic regression on :func:`_state_basis` of the next states, scored on trajectories
    it was not fitted on (``folds``-fold cross-validation over whole trajectories, drawn with seed 0, the held-out
    scores pooled). Held out, because in-sample a wide basis fits even a coin toss on small data (ICU-Sepsis,
    1127 features: a balanced accuracy of 0.93 in-sample on 70 patients, 0.70 on 7,000), and a ranking, because a
    boundary fitted to a few endings can miss them all by a shift while still ranking them first.

    :param demos: the demonstrations (at most ``max_rows`` transitions are read)
    :param max_rows: most transitions read
    :param folds: cross-validation folds (>= 2)
    :return: the AUC, or None when fewer than :data:`MIN_ENDINGS` trajectories end by termination or every
        transition does (too few endings to judge)
    """
    rows = demos.subsample_transitions(max_rows, seed=0)
    flat = rows.flat()
    y = flat["terminations"].astype(np.float64)
    if int(rows.traj_terminated.sum()) < MIN_ENDINGS or y.min() == y.max():
        return None
    x = _state_basis(flat["next_observations"], rows.observation_space)
    traj_fold = np.random.default_rng(0).permutation(rows.n_trajectories) % folds
    fold = np.repeat(traj_fold, rows.trajectory_lengths())
    scores = np.full(len(y), np.nan)
    for k in range(folds):
        fit_rows, held = fold != k, fold == k
        fit_y = y[fit_rows]
        if not held.any() or fit_y.min() == fit_y.max():
            continue
        n_ends = float(fit_y.sum())
        weights = np.where(fit_y > 0, 0.5 / n_ends, 0.5 / (len(fit_y) - n_ends))  # each class weighs 1/2
        fit = fit_logistic(x[fit_rows], fit_y, weights, l2=1e-3)
        scores[held] = x[held] @ fit.weights + fit.bias
    scored = ~np.isnan(scores)
    ends = y[scored] > 0
    if ends.all() or not ends.any():
        return None
    return _auc(scores[scored], ends)


def endings_are_goals(demos: DemonstrationBuffer) -> bool:
    """Whether the states the demonstrations end in tell their endings apart (:data:`GOAL_AUC`); True where that
    cannot be measured (nothing ends, or too few trajectories do), as the sign rule read every ending before."""
    auc = ending_auc(demos)
    return auc is None or auc >= GOAL_AUC


def action_effect_ratio(model: DynamicsEnsemble, held_out: DemonstrationBuffer, max_rows: int = CUE_ROWS) -> float:
    """How far the actions move the predicted next state, against how far the held-out next states fall from it.

    On the non-terminal held-out transitions: the median, over states, of the largest distance between the
    ensemble's mean predictions under two actions, over the median distance of the actual next state from the mean
    prediction under the action taken; both in units of the data's per-entry state-change std.

    :param model: the dynamics ensemble fitted on the training demonstrations
    :param held_out: demonstrations it was not fitted on (at most ``max_rows`` transitions are read)
    :param max_rows: most transitions read
    :return: the ratio (inf when the predictions are exact or there is one action; nan without a non-terminal
        transition)
    """
    if model.n_actions < 2:
        return float("inf")  # one action: nothing to choose, a state reward loses nothing
    flat = held_out.subsample_transitions(max_rows, seed=0).flat()
    live = ~flat["terminations"]
    if not live.any():
        return float("nan")
    obs = np.asarray(flat["observations"])[live]
    taken, landed = flat["actions"][live], np.asarray(flat["next_observations"])[live]
    n, scale = len(obs), model.change_std
    means = np.stack([model.predict(obs, np.full(n, a))[0].mean(axis=0) for a in range(model.n_actions)])
    error = np.linalg.norm((means[taken, np.arange(n)] - landed.reshape(n, -1)) / scale, axis=1)
    pairs = [(i, j) for i in range(model.n_actions) for j in range(i)]
    effect = np.max([np.linalg.norm((means[i] - means[j]) / scale, axis=1) for i, j in pairs], axis=0)
    typical_error = float(np.median(error))
    return float(np.median(effect)) / typical_error if typical_error > 0 else float("inf")


def actions_steer(model: DynamicsEnsemble, held_out: DemonstrationBuffer) -> bool:
    """Whether the actions decide where they lead (:data:`STEER_RATIO`); True where it cannot be measured."""
    ratio = action_effect_ratio(model, held_out)
    return bool(np.isnan(ratio) or ratio >= STEER_RATIO)
