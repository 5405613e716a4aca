"""Exact planning on ICU-Sepsis with any reward, and the exact worth of the policy it gives.

A reward ``R(s, a)`` on the 713 patient states and the 25 joint actions ``5 * fluid + vaso`` is a table; with the
known model ``tx_mat`` the ``R``-optimal policy and its exact survival follow without sampling. Two kinds of
control, as the ICU-Sepsis paper (all 25 actions) and the BatchIRL paper (fluids from the clinicians, the 5
vasopressor bins chosen) use:

- ``control="joint"``: ``pi(s) = argmax_a Q(s, a)``;
- ``control="vaso"``: the fluid bin ``f ~ p_clin(f | s)`` comes first and is seen, then ``v(s, f) = argmax_v
  Q(s, 5 f + v)``, so ``V(s) = sum_f p_clin(f | s) max_v Q(s, 5 f + v)``.

``Q(s, a) = R(s, a) + gamma sum_{s'} P(s' | s, a) V(s')`` with ``V = 0`` at death, survival and the absorbing
state: nothing is paid after an episode ends, as in the demonstrations, whose trajectories end there. Planning is
policy iteration (exact policy evaluation by a linear solve, greedy improvement until no action changes), which
reaches the fixed point value iteration converges to. Policies are (713, 25) tables ``pi(a | s)``.
"""

from __future__ import annotations

import numpy as np

from sb3_batchirl.data.buffer import DemonstrationBuffer
from sb3_batchirl.envs.sepsis import LEAKY_FEATURES, N_BINS, N_PATIENT_STATES, SEPSIS_FEATURES, SURVIVAL, SepsisModel

__all__ = [
    "CONTROLS",
    "evaluate_reward",
    "expected_next_state_reward",
    "joint_action_demonstrations",
    "optimal_policy",
    "policy_from_actions",
    "reward_observations",
    "survival",
    "uniform_policy",
]

CONTROLS = ("joint", "vaso")
N_JOINT = N_BINS * N_BINS
_TIE = 1e-12  # an action is switched only for a larger gain: policy iteration cannot cycle on ties


def _check_control(control: str) -> None:
    if control not in CONTROLS:
        raise ValueError(f"control must be one of {CONTROLS}, got {control!r}")


def _keep(drop_leaky: bool) -> list[int]:
    return [k for k, f in enumerate(SEPSIS_FEATURES) if not (drop_leaky and f in LEAKY_FEATURES)]


def reward_observations(model: SepsisModel, control: str, drop_leaky: bool = False) -> np.ndarray:
    """The observations a reward is asked about: (713, d) centroids (``joint``), or (713 * 5, d + 1) centroid and
    fluid bin of every (s, f), s-major (``vaso``: as :func:`~.sepsis.generate_sepsis_demonstrations` makes them)."""
    _check_control(control)
    feats = model.state_cluster_centers[:N_PATIENT_STATES][:, _keep(drop_leaky)]
    if control == "joint":
        return feats.astype(np.float32)
    fluid = np.tile(np.arange(N_BINS, dtype=np.float64), N_PATIENT_STATES)[:, None]
    return np.concatenate([np.repeat(feats, N_BINS, axis=0), fluid], axis=1).astype(np.float32)


def expected_next_state_reward(model: SepsisModel, scored: np.ndarray, control: str) -> np.ndarray:
    """``R(s, a) = E[r(s, a, s')]`` for a reward that pays a transition for where it leads, from ``scored``, the
    (713, 25) table of that reward at each observation as the state led to (``scored[s', 5 f + v]``: the
    observation of ``(s', f)`` under the action ``5 f + v``; ``joint`` ignores ``f`` in the observation).

    A step into a patient state ``s'`` is paid ``scored[s', a]`` (``vaso``: the fluid ``f'`` of that observation is
    the clinicians', ``f' ~ p_clin(f' | s')``, with the vasopressor bin ``v`` of ``a``). A step that ends the episode
    (death or survival) is paid for the last patient observation, as the demonstrations, which repeat it as the
    terminal next observation (:func:`~.sepsis.generate_sepsis_demonstrations`), pay it.
    """
    _check_control(control)
    f = np.asarray(scored, dtype=np.float64)
    if f.shape != (N_PATIENT_STATES, N_JOINT) or not np.all(np.isfinite(f)):
        raise ValueError(f"scored must be a finite ({N_PATIENT_STATES}, {N_JOINT}) table, got {f.shape}")
    move = model.tx_mat[:N_PATIENT_STATES, :, :N_PATIENT_STATES]
    ends = 1.0 - move.sum(axis=2)  # death, survival (and the absorbing state, never entered from a patient)
    if control == "joint":
        landed = np.einsum("sat,ta->sa", move, f)
    else:  # a in 5 f + v: the next observation carries the clinicians' next fluid, the action's v is kept
        fluid = model.clinician_fluid()[:N_PATIENT_STATES]  # (713, 5) p_clin(f' | s')
        by_vaso = np.einsum("tf,tfv->tv", fluid, f.reshape(N_PATIENT_STATES, N_BINS, N_BINS))  # (713, 5)
        landed = np.einsum("sat,ta->sa", move, np.tile(by_vaso, (1, N_BINS)))
    return landed + ends * f


def joint_action_demonstrations(buffer: DemonstrationBuffer) -> DemonstrationBuffer:
    """The same clinician transitions with all 25 actions: the fluid bin leaves the observation for the action.

    :param buffer: made by :func:`~sb3_batchirl.envs.sepsis.generate_sepsis_demonstrations` (last column: fluid bin)
    """
    from gymnasium import spaces

    if buffer.metadata.get("generator") != "sb3_batchirl.envs.sepsis" or buffer.n_actions != N_BINS:
        raise ValueError("need a 5-action buffer made by generate_sepsis_demonstrations (fluid bin as last column)")
    flat = buffer.flat()
    fluid = np.rint(flat["observations"][:, -1]).astype(np.int64)
    obs, next_obs = flat["observations"][:, :-1], flat["next_observations"][:, :-1]
    return DemonstrationBuffer(
        spaces.Box(-np.inf, np.inf, shape=(obs.shape[1],), dtype=np.float32),
        spaces.Discrete(N_JOINT),
        observations=obs,
        actions=N_BINS * fluid + flat["actions"],
        next_observations=next_obs,
        terminations=flat["terminations"],
        truncations=flat["truncations"],
        rewards=flat["rewards"],
        trajectory_ids=buffer.trajectory_ids,
        expert_return=buffer.expert_return,
        metadata={**buffer.metadata, "actions": "joint", "feature_names": buffer.metadata["feature_names"][:-1]},
    )


def uniform_policy(model: SepsisModel, control: str) -> np.ndarray:
    """Random: all 25 actions uniform (``joint``), or the clinicians' fluids with uniform vasopressors (``vaso``)."""
    _check_control(control)
    if control == "joint":
        return np.full((N_PATIENT_STATES, N_JOINT), 1.0 / N_JOINT)
    return np.repeat(model.clinician_fluid()[:N_PATIENT_STATES] / N_BINS, N_BINS, axis=1)


def policy_from_actions(model: SepsisModel, actions: np.ndarray, control: str) -> np.ndarray:
    """A (713, 25) table from greedy actions: (713,) joint actions, or (713 * 5,) vaso bins per (s, f) s-major."""
    _check_control(control)
    acts = np.asarray(actions, dtype=np.int64).reshape(-1)
    if control == "joint":
        if acts.shape != (N_PATIENT_STATES,) or acts.min() < 0 or acts.max() >= N_JOINT:
            raise ValueError(f"need {N_PATIENT_STATES} joint actions in [0, {N_JOINT}), got {acts.shape}")
        return np.eye(N_JOINT)[acts]
    if acts.shape != (N_PATIENT_STATES * N_BINS,) or acts.min() < 0 or acts.max() >= N_BINS:
        raise ValueError(f"need {N_PATIENT_STATES * N_BINS} vaso bins in [0, {N_BINS}), got {acts.shape}")
    vaso = np.eye(N_BINS)[acts].reshape(N_PATIENT_STATES, N_BINS, N_BINS)  # (s, f, v)
    return (model.clinician_fluid()[:N_PATIENT_STATES, :, None] * vaso).reshape(N_PATIENT_STATES, N_JOINT)


def _patient_chain(model: SepsisModel, policy: np.ndarray) -> np.ndarray:
    pi = np.asarray(policy, dtype=np.float64)
    if pi.shape != (N_PATIENT_STATES, N_JOINT) or np.any(pi < 0) or not np.allclose(pi.sum(axis=1), 1.0, atol=1e-6):
        raise ValueError(f"a policy is a ({N_PATIENT_STATES}, {N_JOINT}) table of probabilities, got {pi.shape}")
    return np.einsum("sa,sat->st", pi, model.tx_mat[:N_PATIENT_STATES])


def _values(model: SepsisModel, policy: np.ndarray, reward: np.ndarray, gamma: float) -> np.ndarray:
    chain = _patient_chain(model, policy)[:, :N_PATIENT_STATES]
    r_pi = (policy * reward).sum(axis=1)
    return np.linalg.solve(np.eye(N_PATIENT_STATES) - gamma * chain, r_pi)


def optimal_policy(
    model: SepsisModel, reward: np.ndarray, gamma: float, control: str = "joint", max_iterations: int = 200
) -> tuple[np.ndarray, np.ndarray]:
    """The ``reward``-optimal policy by policy iteration, and its values ``V(s)`` on the 713 patient states.

    :param model: the MDP
    :param reward: (713, 25) ``R(s, 5 f + v)``
    :param gamma: discount in [0, 1)
    :param control: ``"joint"`` or ``"vaso"`` (see the module docstring)
    :param max_iterations: most improvement steps (it stops when no action changes; a few suffice)
    """
    _check_control(control)
    r = np.asarray(reward, dtype=np.float64)
    if r.shape != (N_PATIENT_STATES, N_JOINT) or not np.all(np.isfinite(r)):
        raise ValueError(f"reward must be a finite ({N_PATIENT_STATES}, {N_JOINT}) table, got {r.shape}")
    if not 0.0 <= gamma < 1.0:
        raise ValueError(f"gamma must lie in [0, 1), got {gamma}")
    width = N_JOINT if control == "joint" else N_BINS
    choice = np.zeros(N_PATIENT_STATES * (1 if control == "joint" else N_BINS), dtype=np.int64)
    move = model.tx_mat[:N_PATIENT_STATES, :, :N_PATIENT_STATES]  # death, survival: V = 0
    for _ in range(max_iterations):
        policy = policy_from_actions(model, choice, control)
        values = _values(model, policy, r, gamma)
        q = (r + gamma * np.einsum("sat,t->sa", move, values)).reshape(len(choice), width)
        best = q.argmax(axis=1)
        better = q[np.arange(len(choice)), best] > q[np.arange(len(choice)), choice] + _TIE
        if not better.any():
            return policy, values
        choice = np.where(better, best, choice)
    raise RuntimeError(f"policy iteration did not settle in {max_iterations} steps")


def survival(model: SepsisModel, policy: np.ndarray) -> dict[str, float]:
    """Exact probability of reaching survival from ``d_0``, and the expected number of steps, without a horizon.

    A policy that keeps some patients in care forever has no finite expected length (``inf``); its survival is
    then summed step by step until the mass still in care is below 1e-12.
    """
    chain = _patient_chain(model, policy)
    q, b, start = chain[:, :N_PATIENT_STATES], chain[:, SURVIVAL], model.d_0[:N_PATIENT_STATES]
    system = np.eye(N_PATIENT_STATES) - q
    if np.linalg.cond(system) < 1e12:
        return {
            "survival": float(start @ np.linalg.solve(system, b)),
            "expected_steps": float(start @ np.linalg.solve(system, np.ones(N_PATIENT_STATES))),
        }
    total, x = 0.0, start
    for _ in range(1_000_000):
        total, x = total + float(x @ b), x @ q
        if x.sum() < 1e-12:
            break
    return {"survival": total, "expected_steps": float("inf")}


def evaluate_reward(model: SepsisModel, policy: np.ndarray, reward: np.ndarray, gamma: float) -> dict[str, float]:
    """A policy's exact worth under ``reward``: the expected discounted return from ``d_0`` and the mean reward per
    step (weighted by the discounted occupancy, so it does not depend on how long episodes last)."""
    chain = _patient_chain(model, policy)[:, :N_PATIENT_STATES]
    start = model.d_0[:N_PATIENT_STATES]
    r_pi = (policy * np.asarray(reward, dtype=np.float64)).sum(axis=1)
    occupancy = np.linalg.solve((np.eye(N_PATIENT_STATES) - gamma * chain).T, start)
    return {"return": float(occupancy @ r_pi), "per_step": float(occupancy @ r_pi / occupancy.sum())}
