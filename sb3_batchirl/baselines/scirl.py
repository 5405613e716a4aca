"""SCIRL: Structured Classification for Inverse Reinforcement Learning.

Klein, Geist, Piot & Pietquin, "Inverse Reinforcement Learning through Structured Classification", NIPS 2012.
With the reward ``R_theta(s) = theta . phi(s)`` the expert's Q-function is ``theta . mu_E(s, a)``, where
``mu_E(s, a)`` is the expert's feature expectation of the *state* features. SCIRL fits ``theta`` as a linear
structured (multi-class, margin) classifier of the expert's actions with that score, then uses
``theta . phi(s)`` as the reward. Both ingredients are estimated from the batch alone.

Design choices (documented because the paper leaves them open for these feature maps):

* ``phi(s)`` is ``feature_map.state(obs)``: the scaled state block of a concat ``phi(s, a)`` (so ``theta`` is
  the state part of a reward over ``phi(s, a)``) or the state features behind a product ``phi(s) (x) onehot(a)``.
  ``feature_map`` itself is the LSTD basis ``psi(s, a)`` that represents ``mu_E(s, a)`` over states and actions.
* Training scores use Klein et al.'s heuristic ``mu_E(s, a != a_E) = heuristic_factor * mu_E(s, a_E)`` (or,
  with ``other_actions="estimate"``, the linear representation ``Xi^T psi(s, a)``); :meth:`SCIRL.classifier_predict`
  at arbitrary states needs every action's ``mu_E`` and always uses ``Xi^T psi(s, a)``.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch as th
from gymnasium import spaces
from torch import nn

from sb3_batchirl.baselines.lstd_mu import LSTDMu, _device, _features
from sb3_batchirl.common.preprocessing import obs_array_to_tensor
from sb3_batchirl.data.buffer import DemonstrationBuffer

__all__ = ["SCIRL", "StateReward", "monte_carlo_state_mu", "structured_hinge_descent"]


class _StateCumulant(nn.Module):
    """``phi(s)`` as a state-action module that ignores the action (LSTD-mu's vector reward for SCIRL)."""

    source: Any

    def __init__(self, source: nn.Module, use_state_method: bool, probe: th.Tensor) -> None:
        super().__init__()
        self.source = source
        self.use_state_method = use_state_method
        self.dim = int(self.state(probe[:1].to(_device(source))).shape[1])

    def state(self, observations: th.Tensor) -> th.Tensor:
        with th.no_grad():
            return self.source.state(observations) if self.use_state_method else self.source(observations)

    def forward(self, observations: th.Tensor, actions: th.Tensor) -> th.Tensor:
        return self.state(observations)


class StateReward:
    """``R(s) = w . phi(s)``, callable as ``(obs, actions) -> (B,) float32`` with the actions ignored.

    :param state_features: maps (B, obs_dim) flattened observations to (B, k) ``phi(s)``
    :param weights: (k,) ``w``
    :param observation_space: the space raw observations come from
    """

    def __init__(self, state_features: _StateCumulant, weights: np.ndarray, observation_space: spaces.Space) -> None:
        self.state_features = state_features
        self.observation_space = observation_space
        self.weights = np.asarray(weights, dtype=np.float64)

    def __call__(self, observations: np.ndarray, actions: np.ndarray | None = None) -> np.ndarray:
        obs = obs_array_to_tensor(np.asarray(observations), self.observation_space, _device(self.state_features))
        return (self.state_features.state(obs).double().cpu().numpy() @ self.weights).astype(np.float32)


def monte_carlo_state_mu(buffer: DemonstrationBuffer, state_phi: np.ndarray, gamma: float) -> np.ndarray:
    """``mu_E(s_i, a_i) = sum_{t >= i} gamma^(t - i) phi(s_t)`` along the rest of each trajectory: (N, k).

    A trajectory cut by a time limit gives a truncated sum (nothing is bootstrapped: the tail after the cut is
    missing), so states near a cut are underestimated; LSTD-mu bootstraps instead.

    :param buffer: the demonstrations
    :param state_phi: (N, k) ``phi(s_i)`` for every transition
    :param gamma: discount factor
    """
    lengths = buffer.trajectory_lengths()
    steps_to_end = np.repeat(buffer.traj_ends, lengths) - 1 - np.arange(buffer.n_transitions)
    out = np.array(state_phi, dtype=np.float64)
    # Backward recursion G_i = phi_i + gamma G_{i+1}, all trajectories at once, one step from their ends at a time.
    for r in range(1, int(lengths.max())):
        rows = np.flatnonzero(steps_to_end == r)
        out[rows] += gamma * out[rows + 1]
    return out


def structured_hinge_descent(
    table: np.ndarray,
    expert_actions: np.ndarray,
    learning_rate: float = 0.1,
    n_iterations: int = 1000,
    l2: float = 0.0,
    batch_size: int | None = None,
    seed: int = 0,
) -> tuple[np.ndarray, list[float]]:
    """Subgradient descent for a linear structured classifier with score ``theta . table[i, a]``.

    Minimises ``mean_i [max_a (theta . mu_ia + L_ia) - theta . mu_{i a_i}] + l2 / 2 ||theta||^2`` with margin
    ``L_ia = 0`` for the expert action and 1 elsewhere, by steps ``learning_rate / (scale^2 sqrt(t + 1))`` from 0,
    where ``scale`` is the mean norm of the score differences ``mu_ia - mu_{i a_i}``: the margin fixes
    ``||theta||`` near ``1 / scale`` and subgradients have norm near ``scale``, so this makes ``learning_rate``
    (and the number of steps needed) independent of the size of ``mu`` (which grows like ``1 / (1 - gamma)``).
    Since subgradient steps do not decrease the objective monotonically, the iterate with the lowest (full-data)
    objective is returned.

    :param table: (N, A, k) ``mu(s_i, a)`` for every sample and action
    :param expert_actions: (N,) the expert's actions
    :param learning_rate: initial step size
    :param n_iterations: number of subgradient steps
    :param l2: weight of the ridge penalty
    :param batch_size: samples per step (None: all, i.e. deterministic descent)
    :param seed: seeds the minibatches
    :return: ``(theta, objectives)``: (k,) best weights and the objective before each step
    """
    n, n_actions, k = table.shape
    acts = np.asarray(expert_actions, dtype=np.int64).reshape(-1)
    rows = np.arange(n)
    margin = np.ones((n, n_actions))
    margin[rows, acts] = 0.0  # L(s_i, a) = 0 on the expert action, 1 elsewhere
    rng = np.random.default_rng(seed)
    diff_norms = np.linalg.norm(table - table[rows, acts][:, None, :], axis=2)[margin > 0]
    scale = float(diff_norms.mean()) if diff_norms.size and diff_norms.mean() > 0 else 1.0
    theta, best, best_obj, history = np.zeros(k), np.zeros(k), np.inf, []
    for t in range(n_iterations + 1):
        scores = table @ theta
        augmented = scores + margin
        # The SCIRL objective: mean_i [max_a (theta . mu_E(s_i, a) + L(s_i, a)) - theta . mu_E(s_i, a_i)]
        obj = float((augmented.max(axis=1) - scores[rows, acts]).mean() + 0.5 * l2 * theta @ theta)
        history.append(obj)
        if obj < best_obj:
            best, best_obj = theta.copy(), obj
        if t == n_iterations or obj == 0.0:
            break
        idx = rows if batch_size is None or batch_size >= n else rng.choice(n, size=batch_size, replace=False)
        worst = augmented[idx].argmax(axis=1)
        # Subgradient of the hinge: mu(s_i, a*) - mu(s_i, a_i), a* the most violating action.
        grad = (table[idx, worst] - table[idx, acts[idx]]).mean(axis=0) + l2 * theta
        theta = theta - learning_rate / (scale**2 * np.sqrt(t + 1.0)) * grad
    return best, history


class SCIRL:
    """SCIRL from expert demonstrations alone: ``mu_E`` by LSTD-mu or Monte Carlo, then a structured classifier.

    :param buffer: the expert demonstrations
    :param feature_map: state-action map ``psi(s, a)`` with ``forward``, ``expected``, ``all_actions``, ``dim``
        and (unless ``state_feature_map`` is given) ``state(obs)``; e.g. ``features.handmade_feature_map(...)``
    :param state_feature_map: module mapping flattened observations to the reward features ``phi(s)``; default
        ``feature_map.state``
    :param gamma: discount factor in [0, 1)
    :param mu_estimator: ``"lstd"`` (LSTD-mu on the expert's own next actions) or ``"mc"`` (discounted sums along
        the data, truncated at time-limit cuts; ``Xi`` is then the ridge regression of those sums on ``psi``)
    :param heuristic_factor: ``mu_E(s, a != a_E) = heuristic_factor * mu_E(s, a_E)``; default ``gamma``
    :param other_actions: ``"heuristic"`` (the paper) or ``"estimate"`` (``Xi^T psi(s, a)`` for the other actions)
    :param learning_rate: initial subgradient step size
    :param n_iterations: subgradient steps
    :param l2: ridge penalty on ``theta``
    :param batch_size: samples per subgradient step (None: all)
    :param reg: ridge of LSTD-mu (or of the Monte-Carlo regression)
    :param seed: seeds the minibatches and, in :meth:`solve`, the DQN
    """

    def __init__(
        self,
        buffer: DemonstrationBuffer,
        feature_map: nn.Module,
        state_feature_map: nn.Module | None = None,
        gamma: float = 0.99,
        mu_estimator: str = "lstd",
        heuristic_factor: float | None = None,
        other_actions: str = "heuristic",
        learning_rate: float = 0.1,
        n_iterations: int = 1000,
        l2: float = 0.0,
        batch_size: int | None = None,
        reg: float = 1e-3,
        seed: int = 0,
    ) -> None:
        if mu_estimator not in ("lstd", "mc") or other_actions not in ("heuristic", "estimate"):
            raise ValueError(
                f'mu_estimator must be "lstd" or "mc" and other_actions "heuristic" or "estimate"; '
                f"got {mu_estimator!r}, {other_actions!r}"
            )
        if not 0.0 <= gamma < 1.0 or n_iterations < 0 or l2 < 0:
            raise ValueError("need 0 <= gamma < 1, n_iterations >= 0 and l2 >= 0")
        self.buffer = buffer
        self.gamma = float(gamma)
        self.feature_map: Any = feature_map
        self.mu_estimator = mu_estimator
        self.other_actions = other_actions
        self.heuristic_factor = self.gamma if heuristic_factor is None else float(heuristic_factor)
        self.learning_rate = float(learning_rate)
        self.n_iterations = int(n_iterations)
        self.l2 = float(l2)
        self.batch_size = batch_size
        self.reg = float(reg)
        self.seed = int(seed)
        self._data = buffer.to_tensors("cpu")
        source = feature_map if state_feature_map is None else state_feature_map
        self.state_features = _StateCumulant(source, state_feature_map is None, self._data.observations)
        self.theta: np.ndarray | None = None  # the classifier's (and reward's) weights, set by learn()
        self.xi: np.ndarray | None = None  # mu_E(s, a) = Xi^T psi(s, a), set by learn()
        self.history: list[float] = []  # the classification objective before each subgradient step
        self.training_accuracy = float("nan")  # argmax of the training scores equals the expert's action
        self.model: Any = None

    def _expert_mu(self) -> tuple[np.ndarray, np.ndarray]:
        """``mu_E(s_i, a_i)`` (N, k) for the data and ``Xi`` (k_psi, k) representing ``mu_E(s, a)`` elsewhere."""
        if self.mu_estimator == "lstd":
            lstd = LSTDMu(self.buffer, self.state_features, self.gamma, basis=self.feature_map, reg=self.reg)
            xi = lstd.evaluate("data").xi
            return lstd.psi.numpy() @ xi, xi  # mu_E(s_i, a_i) = Xi^T psi(s_i, a_i)
        data = self._data
        mu = monte_carlo_state_mu(
            self.buffer, _features(self.state_features, data.observations, data.actions).numpy(), self.gamma
        )
        psi = _features(self.feature_map, data.observations, data.actions).numpy()
        # Xi = argmin ||Psi Xi - M||^2 + reg ||Xi||^2: a Monte-Carlo regression giving mu_E(s, a) at any (s, a)
        xi = np.linalg.solve(psi.T @ psi + self.reg * np.eye(psi.shape[1]), psi.T @ mu)
        return mu, xi

    def _table(self, mu: np.ndarray) -> np.ndarray:
        """(N, A, k) training scores' features: the expert's ``mu_E`` and the other actions' stand-ins."""
        acts = self._data.actions.numpy()
        rows = np.arange(len(acts))
        if self.other_actions == "heuristic":
            # Klein et al.'s heuristic: mu_E(s, a != a_E) = heuristic_factor * mu_E(s, a_E)
            table = np.repeat(self.heuristic_factor * mu[:, None, :], self.buffer.n_actions, axis=1)
        else:
            table = self._mu_all_flat(self._data.observations)
        table[rows, acts] = mu
        return table

    def learn(self) -> SCIRL:
        """Estimate ``mu_E``, fit ``theta`` by structured classification; returns self."""
        mu, self.xi = self._expert_mu()
        table = self._table(mu)
        self.theta, self.history = structured_hinge_descent(
            table,
            self._data.actions.numpy(),
            self.learning_rate,
            self.n_iterations,
            self.l2,
            self.batch_size,
            self.seed,
        )
        scores = table @ self.theta
        self.training_accuracy = float(np.mean(scores.argmax(axis=1) == self._data.actions.numpy()))
        return self

    def _fitted(self) -> tuple[np.ndarray, np.ndarray]:
        if self.theta is None or self.xi is None:
            raise RuntimeError("call learn() first")
        return self.theta, self.xi

    def _mu_all_flat(self, obs: th.Tensor) -> np.ndarray:
        with th.no_grad():
            psi_all = self.feature_map.all_actions(obs.to(_device(self.feature_map))).double().cpu().numpy()
        return psi_all @ self.xi  # mu_E(s, a) = Xi^T psi(s, a) for every action

    def mu_all(self, observations: np.ndarray) -> np.ndarray:
        """(B, A, k) ``mu_E(s, a) = Xi^T psi(s, a)`` at raw observations."""
        self._fitted()
        return self._mu_all_flat(
            obs_array_to_tensor(np.asarray(observations), self.buffer.observation_space, th.device("cpu"))
        )

    def classifier_scores(self, observations: np.ndarray) -> np.ndarray:
        """(B, A) classifier scores ``theta . mu_E(s, a)``."""
        return self.mu_all(observations) @ self._fitted()[0]

    def classifier_predict(self, observations: np.ndarray) -> np.ndarray:
        """(B,) the classifier's action ``argmax_a theta . mu_E(s, a)``."""
        return self.classifier_scores(observations).argmax(axis=1)

    @property
    def reward(self) -> StateReward:
        """``R(s) = theta . phi(s) / ||theta||`` (unit norm as the paper's ``||w|| <= 1``; scale does not change
        the optimal policy), callable as ``(obs, actions) -> rewards`` with the actions ignored."""
        theta = self._fitted()[0]
        norm = float(np.linalg.norm(theta))
        if norm == 0.0:
            raise RuntimeError("theta is zero (no subgradient step helped): raise n_iterations or learning_rate")
        return StateReward(self.state_features, theta / norm, self.buffer.observation_space)

    def solve(self, n_steps: int = 30_000, **dqn_kwargs: Any) -> Any:
        """Train an :class:`~sb3_batchirl.offline_dqn.OfflineDDQN` on the buffer relabelled with :attr:`reward`.

        :param n_steps: gradient steps of the DQN
        :param dqn_kwargs: further ``OfflineDDQN`` keyword arguments (``seed`` defaults to this SCIRL's)
        :return: the trained model (an SB3 model: usable with ``evaluate_policy``); also kept as ``self.model``
        """
        # Imported here: the estimation and classification above need nothing of the DQN stack.
        from sb3_batchirl.offline_dqn import OfflineDDQN

        dqn_kwargs.setdefault("seed", self.seed)
        self.model = OfflineDDQN("MlpPolicy", self.buffer, reward_fn=self.reward, **dqn_kwargs)
        self.model.learn(total_timesteps=int(n_steps))
        return self.model
