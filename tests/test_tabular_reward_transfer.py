"""A reward learned by max-margin IRL on a tabular MDP, handed to an exact solver, is worth the expert's value.

Everything is exact, so a failure is the method's, not noise: a 5 x 5 gridworld with a goal and lava, one-hot
state-action features, an optimal expert from value iteration, the expert's feature expectations from its
demonstrations (checked against the closed form ``p0 (I - gamma P_pi)^-1 Phi_pi``), and Abbeel & Ng's apprenticeship
loop with the project's QP (:func:`~sb3_batchirl.irl.max_margin.max_margin_weights`) and value iteration as the MDP
solver. The last ``w``'s optimal policy must reach 95% of the expert's value under the TRUE reward, while the loop's
first policy and the optimal policy of a random ``w`` must not (so the test can fail).
"""

from __future__ import annotations

import numpy as np
import torch as th
from gymnasium import spaces
from torch import nn

from sb3_batchirl.data import DemonstrationBuffer
from sb3_batchirl.irl.feature_expectations import expert_feature_expectations
from sb3_batchirl.irl.max_margin import max_margin_weights

SIDE, N_ACTIONS, GAMMA = 5, 4, 0.9
N_STATES = SIDE * SIDE
GOAL, LAVA = 24, (7, 12, 17, 8)  # lava is a wall the expert must walk around
MOVES = ((-1, 0), (1, 0), (0, -1), (0, 1))  # up, down, left, right


def next_state_table() -> np.ndarray:
    """Deterministic moves (walls keep you in place); the goal is absorbing."""
    table = np.zeros((N_STATES, N_ACTIONS), dtype=np.int64)
    for s in range(N_STATES):
        row, col = divmod(s, SIDE)
        for a, (dr, dc) in enumerate(MOVES):
            r, c = min(max(row + dr, 0), SIDE - 1), min(max(col + dc, 0), SIDE - 1)
            table[s, a] = GOAL if s == GOAL else r * SIDE + c
    return table


NEXT = next_state_table()
P0 = np.full(N_STATES, 1.0 / N_STATES)  # uniform starts: the expert's data visits every state
TRUE_REWARD = np.zeros((N_STATES, N_ACTIONS))
TRUE_REWARD[GOAL] = 1.0
TRUE_REWARD[list(LAVA)] = -1.0


def value_iteration(reward: np.ndarray, tol: float = 1e-12) -> np.ndarray:
    """Optimal Q of a (S, A) reward, to ``tol``: the exact MDP solver of the apprenticeship loop."""
    q = np.zeros_like(reward)
    while True:
        new = reward + GAMMA * q.max(axis=1)[NEXT]
        if np.abs(new - q).max() < tol:
            return new
        q = new


def greedy(q: np.ndarray) -> np.ndarray:
    """(S, A) one-hot greedy policy (ties to the lowest action, so it is deterministic)."""
    return np.eye(N_ACTIONS)[q.argmax(axis=1)]


def occupancy(policy: np.ndarray) -> np.ndarray:
    """Discounted state-action occupancy ``mu(s, a) = [p0 (I - gamma P_pi)^-1](s) pi(a | s)``: (S * A,)."""
    p_pi = np.zeros((N_STATES, N_STATES))
    for a in range(N_ACTIONS):
        np.add.at(p_pi, (np.arange(N_STATES), NEXT[:, a]), policy[:, a])
    d = np.linalg.solve((np.eye(N_STATES) - GAMMA * p_pi).T, P0)
    return (d[:, None] * policy).reshape(-1)  # with one-hot (s, a) features this is mu^pi itself


def true_value(policy: np.ndarray) -> float:
    """``E_{s0 ~ p0} V^pi(s0)`` under the true reward."""
    return float(occupancy(policy) @ TRUE_REWARD.reshape(-1))


class OneHotStateAction(nn.Module):
    """``phi(s, a) = onehot(s * A + a)`` on one-hot observations (how Discrete observations reach a feature map)."""

    def forward(self, observations: th.Tensor, actions: th.Tensor) -> th.Tensor:
        onehot_a = nn.functional.one_hot(actions.long(), N_ACTIONS).to(observations.dtype)
        return (observations[:, :, None] * onehot_a[:, None, :]).reshape(len(actions), -1)


def expert_demonstrations(policy: np.ndarray, horizon: int = 400) -> DemonstrationBuffer:
    """One demonstration from every start state; ``gamma^horizon`` ~ 5e-19 makes the cut negligible."""
    obs, acts = [], []
    for start in range(N_STATES):
        s = start
        for _ in range(horizon):
            a = int(policy[s].argmax())
            obs.append(s)
            acts.append(a)
            s = NEXT[s, a]
    obs_arr, acts_arr = np.array(obs), np.array(acts)
    trunc = np.zeros(len(obs), dtype=bool)
    trunc[horizon - 1 :: horizon] = True
    return DemonstrationBuffer(
        spaces.Discrete(N_STATES),
        spaces.Discrete(N_ACTIONS),
        obs_arr,
        acts_arr,
        NEXT[obs_arr, acts_arr],
        np.zeros(len(obs), dtype=bool),
        trunc,
        device="cpu",
    )


def apprenticeship(mu_expert: np.ndarray, max_iterations: int = 40, tol: float = 1e-4) -> tuple[np.ndarray, list]:
    """Abbeel & Ng's max-margin loop from the uniform policy: returns the last w and every iterate's policy."""
    policies = [np.full((N_STATES, N_ACTIONS), 1.0 / N_ACTIONS)]
    mus = [occupancy(policies[0])]
    w = np.zeros_like(mu_expert)
    for _ in range(max_iterations):
        solution = max_margin_weights(mu_expert, np.array(mus))
        if solution.status != "optimal":  # mu_E already in the hull of the iterates: nothing left to separate
            break
        w = solution.w
        if solution.margin < tol:
            break
        policies.append(greedy(value_iteration(w.reshape(N_STATES, N_ACTIONS))))
        mus.append(occupancy(policies[-1]))
    return w, policies


def test_demonstrations_give_the_exact_expert_feature_expectations() -> None:
    expert = greedy(value_iteration(TRUE_REWARD))
    mu_demo = expert_feature_expectations(expert_demonstrations(expert), OneHotStateAction(), GAMMA)
    np.testing.assert_allclose(mu_demo, occupancy(expert), atol=1e-12)


def test_learned_reward_solved_exactly_reaches_the_experts_value() -> None:
    expert = greedy(value_iteration(TRUE_REWARD))
    v_expert = true_value(expert)
    assert v_expert > 1.0  # the goal is worth reaching: a relative tolerance on this value means something
    mu_expert = expert_feature_expectations(expert_demonstrations(expert), OneHotStateAction(), GAMMA)
    w, iterates = apprenticeship(mu_expert)
    assert np.isclose(np.linalg.norm(w), 1.0) and len(iterates) > 2  # a real QP answer, several iterations
    learned = greedy(value_iteration(w.reshape(N_STATES, N_ACTIONS)))
    assert true_value(learned) >= 0.95 * v_expert, (true_value(learned), v_expert)
    # The check can fail: where the loop starts, and the optimum of an unrelated reward, are far from the expert.
    assert true_value(iterates[0]) < 0.95 * v_expert
    random_w = np.random.default_rng(0).normal(size=w.shape)
    assert true_value(greedy(value_iteration(random_w.reshape(N_STATES, N_ACTIONS)))) < 0.95 * v_expert
