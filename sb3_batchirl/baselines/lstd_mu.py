"""LSTD-mu: feature expectations ``mu^pi`` of any policy in closed form, by least-squares TD with a vector reward.

Klein, Geist & Pietquin, "Batch, Off-policy and Model-free Apprenticeship Learning", EWRL 2011. LSTD-Q
(Lagoudakis & Parr, 2003) with the "reward" replaced by the feature vector ``phi(s, a)``: one linear system,
``d`` right-hand sides. :class:`LSTDMu` is an :class:`~sb3_batchirl.common.type_aliases.Estimator`, as
:class:`~sb3_batchirl.dsfn.DSFN` is, so the max-margin loop can use either.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch as th
from scipy.spatial import cKDTree
from torch import nn

from sb3_batchirl.common.policies import action_probabilities, one_hot
from sb3_batchirl.common.preprocessing import obs_array_to_tensor
from sb3_batchirl.data.buffer import DemonstrationBuffer

__all__ = ["DataPolicy", "LSTDMu", "LSTDMuError", "LSTDMuResult"]

_CHUNK = 65_536  # rows per float64 block when summing the N outer products (bounds peak memory)


class LSTDMuError(np.linalg.LinAlgError):
    """The LSTD-mu system is singular or too ill-conditioned to solve (a ``LinAlgError``, hence a ``ValueError``)."""


@dataclass(frozen=True)
class LSTDMuResult:
    """Outcome of one :meth:`LSTDMu.evaluate` call.

    :param mu: (d,) ``mu^pi``: mean over the start states of ``E_{a ~ pi(s0)} mu(s0, a)``
    :param xi: (k, d) ``Xi = A^{-1} B``, so that ``mu^pi(s, a) = Xi^T psi(s, a)``
    :param condition_number: 2-norm condition number of ``A`` (ridge included)
    :param reg: the ridge added to ``A``
    :param off_support_mass: mean probability ``pi`` puts on actions other than the data's next action, over
        the transitions whose next action is known (0 for the expert's own actions)
    :param train_seconds: wall-clock seconds of the call
    :param n_steps: gradient steps taken: 0, the solution is in closed form
    :param val_td_error: None: nothing is fitted by gradient descent, so there is no validation TD error
    """

    mu: np.ndarray
    xi: np.ndarray
    condition_number: float
    reg: float
    off_support_mass: float
    train_seconds: float
    n_steps: int = 0
    val_td_error: float | None = None


class DataPolicy:
    """The expert read off the data: ``pi(a | s) = N(s, a) / N(s)`` at states in the data, else the nearest one's.

    Continuous demonstrations rarely revisit a state, so at data states this is the expert's action there;
    tabular data gives the empirical policy. Elsewhere (e.g. the state after a time-limit cut) the distribution
    of the nearest data state in standardised coordinates is used: the expert as a 1-nearest-neighbour policy.

    :param buffer: the demonstrations
    """

    def __init__(self, buffer: DemonstrationBuffer) -> None:
        self.observation_space = buffer.observation_space
        self.n_actions = buffer.n_actions
        flat = obs_array_to_tensor(buffer.flat()["observations"], self.observation_space, th.device("cpu"))
        obs = flat.double().numpy()
        std = obs.std(axis=0)
        self._mean = obs.mean(axis=0)
        self._std = np.where(std < 1e-8, 1.0, std)
        states, inverse = np.unique(self._scale(obs), axis=0, return_inverse=True)
        counts = np.zeros((len(states), self.n_actions))
        np.add.at(counts, (inverse.reshape(-1), buffer.flat()["actions"]), 1.0)
        self._probs = counts / counts.sum(axis=1, keepdims=True)
        self._tree = cKDTree(states)

    def _scale(self, obs: np.ndarray) -> np.ndarray:
        return (obs - self._mean) / self._std

    def action_probabilities(self, observations: np.ndarray) -> np.ndarray:
        """(B, n_actions) probabilities at raw observations (B, *obs_shape)."""
        flat = obs_array_to_tensor(np.asarray(observations), self.observation_space, th.device("cpu"))
        _, nearest = self._tree.query(self._scale(flat.double().numpy()), k=1)
        return self._probs[np.asarray(nearest, dtype=np.int64).reshape(-1)]


def _device(module: nn.Module) -> th.device:
    """Where a feature module lives (its first parameter or buffer; CPU for parameter-free modules)."""
    tensors = [*module.parameters(), *module.buffers()]
    return tensors[0].device if tensors else th.device("cpu")


def _features(module: Any, obs: th.Tensor, actions: th.Tensor | None = None, probs: Any = None) -> th.Tensor:
    """``module(obs, actions)`` or ``module.expected(obs, probs)`` on the module's own device, as float64 CPU."""
    device = _device(module)
    with th.no_grad():
        if probs is None:
            assert actions is not None
            out = module(obs.to(device), actions.to(device))
        else:
            out = module.expected(obs.to(device), th.as_tensor(probs, dtype=th.float32, device=device))
    return out.double().cpu()


class LSTDMu:
    """Closed-form off-policy feature expectations (LSTD-mu) over a linear basis ``psi(s, a)``.

    With ``psi_i = psi(s_i, a_i)``, ``phi_i = phi(s_i, a_i)`` and ``c_i = 0`` where ``s'_i`` is terminal, 1
    otherwise (a time-limit cut bootstraps), the fixed point of the projected Bellman equation is
    ``Xi = A^{-1} B`` with ``A = sum_i psi_i (psi_i - gamma c_i E_{a' ~ pi(s'_i)} psi(s'_i, a'))^T + reg I``
    and ``B = sum_i psi_i phi_i^T``; then ``mu^pi(s, a) = Xi^T psi(s, a)``. ``reg`` is added to the *summed*
    matrix (Klein et al.'s form), so its relative weight shrinks as the data grow. The policy-independent parts
    (``psi_i``, ``sum_i psi_i psi_i^T``, ``B``) are computed once; each :meth:`evaluate` adds one pass over the data
    for ``E_pi psi(s', .)`` and a ``k x k`` solve. ``psi_i`` is kept as an (N, k) float64 array.

    :param buffer: the demonstrations (expert-only data is enough; any behaviour policy works)
    :param feature_map: the vector reward ``phi(s, a)``: ``forward(obs, actions) -> (B, d)`` and ``dim``
    :param gamma: discount factor in [0, 1)
    :param basis: ``psi(s, a)`` with ``forward``, ``expected(obs, probs)``, ``all_actions`` and ``dim``; default
        ``feature_map`` itself (which then needs those methods too)
    :param reg: ridge added to ``A`` (>= 0); raise it when the system is reported singular
    :param max_condition: largest condition number of ``A`` accepted before :class:`LSTDMuError` is raised
    """

    def __init__(
        self,
        buffer: DemonstrationBuffer,
        feature_map: Any,
        gamma: float = 0.99,
        basis: Any = None,
        reg: float = 1e-3,
        max_condition: float = 1e10,
    ) -> None:
        if not 0.0 <= gamma < 1.0 or not reg >= 0.0 or not max_condition > 1.0:
            raise ValueError(f"need 0 <= gamma < 1, reg >= 0, max_condition > 1; got {gamma}, {reg}, {max_condition}")
        self.buffer = buffer
        self.feature_map = feature_map
        self.basis = feature_map if basis is None else basis
        self.gamma = float(gamma)
        self.reg = float(reg)
        self.max_condition = float(max_condition)
        self.n_actions = buffer.n_actions
        self.dim = int(self.feature_map.dim)
        self.basis_dim = int(self.basis.dim)
        data = buffer.to_tensors("cpu")
        flat = buffer.flat()
        self._obs_space = buffer.observation_space
        self._next_obs = data.next_observations
        self._start_obs = data.start_observations
        self._raw_next_obs = flat["next_observations"]
        self._raw_start_obs = flat["observations"][buffer.traj_starts]
        self._continues = (1.0 - data.terminals.double()).unsqueeze(1)  # c_i: only true terminals cut the sum
        self._next_actions = data.next_actions.numpy()
        self._start_actions = flat["actions"][buffer.traj_starts]
        self.psi = _features(self.basis, data.observations, data.actions)  # (N, k) psi_i
        phi = _features(feature_map, data.observations, data.actions)  # (N, d) phi_i
        self._gram = self.psi.T @ self.psi  # sum_i psi_i psi_i^T, the policy-independent part of A
        self._b = (self.psi.T @ phi).numpy()  # B = sum_i psi_i phi_i^T
        self.xi: np.ndarray | None = None

    # ----- policies ---------------------------------------------------------------------------------
    def _data_tables(self) -> tuple[np.ndarray, np.ndarray]:
        """``pi(. | s')`` and ``pi(. | s0)`` for the expert's own actions in the data."""
        n = len(self._next_actions)
        known = self._next_actions >= 0
        probs = np.zeros((n, self.n_actions))
        probs[known] = one_hot(self._next_actions[known], self.n_actions, int(known.sum()))
        # After a time-limit cut the data has no next action, but the sum must go on: ask the data's expert.
        open_ends = ~known & (self._continues[:, 0].numpy() > 0)
        if open_ends.any():
            probs[open_ends] = DataPolicy(self.buffer).action_probabilities(self._raw_next_obs[open_ends])
        start = one_hot(self._start_actions, self.n_actions, len(self._start_actions))
        return probs, start

    def _policy_tables(self, policy: Any, deterministic: bool, start_obs: np.ndarray | None) -> tuple[Any, Any]:
        if isinstance(policy, str):
            if policy != "data" or start_obs is not None:
                raise ValueError('policy "data" (the expert\'s own actions) is the only string accepted, with its s0')
            return self._data_tables()
        probs = action_probabilities(policy, self._raw_next_obs, self.n_actions, deterministic)
        raw_start = self._raw_start_obs if start_obs is None else np.asarray(start_obs)
        return probs, action_probabilities(policy, raw_start, self.n_actions, deterministic)

    # ----- the linear system --------------------------------------------------------------------------
    def _system(self, next_probs: np.ndarray) -> np.ndarray:
        """``A = sum_i psi_i (psi_i - gamma c_i E_pi psi(s'_i, .))^T + reg I`` in float64, block by block."""
        cross = th.zeros(self.basis_dim, self.basis_dim, dtype=th.float64)
        for lo in range(0, len(self.psi), _CHUNK):
            hi = lo + _CHUNK
            next_psi = _features(self.basis, self._next_obs[lo:hi], probs=next_probs[lo:hi])  # E_{a'~pi} psi(s', a')
            cross += self.psi[lo:hi].T @ (self._continues[lo:hi] * next_psi)
        return (self._gram - self.gamma * cross).numpy() + self.reg * np.eye(self.basis_dim)

    def _solve(self, a: np.ndarray) -> tuple[np.ndarray, float]:
        """``Xi = A^{-1} B``, refusing singular or ill-conditioned ``A`` with advice on ``reg``."""
        cond = float(np.linalg.cond(a)) if np.all(np.isfinite(a)) else float("inf")
        advice = f"raise reg (now {self.reg:g}), e.g. reg={max(10 * self.reg, 1e-3):g}, or use a smaller basis"
        if not np.isfinite(cond) or cond > self.max_condition:
            raise LSTDMuError(
                f"the LSTD-mu matrix A is singular or ill-conditioned (condition number {cond:.3g} > max_condition "
                f"{self.max_condition:.3g}): the data do not pin down every basis direction; {advice}"
            )
        try:
            return np.linalg.solve(a, self._b), cond
        except np.linalg.LinAlgError as err:
            raise LSTDMuError(f"the LSTD-mu matrix A is singular: {advice}") from err

    # ----- public API ---------------------------------------------------------------------------------
    def evaluate(
        self,
        policy: Any,
        warm_start: bool = True,
        deterministic: bool = True,
        start_observations: np.ndarray | None = None,
    ) -> LSTDMuResult:
        """Solve for ``mu^pi`` of a fixed policy and return its value at the start states.

        :param policy: anything :func:`~sb3_batchirl.common.policies.action_probabilities` accepts, or ``"data"``
            for the expert's own next actions (after a time-limit cut, :class:`DataPolicy`'s choice)
        :param warm_start: accepted for DSFN's interface; the solution is in closed form, so it changes nothing
        :param deterministic: greedy actions for SB3 policies
        :param start_observations: raw (n, *obs_shape) start states; default the data's ``s_0``
        :raises LSTDMuError: when ``A`` is singular or its condition number exceeds ``max_condition``
        """
        del warm_start
        began = time.perf_counter()
        next_probs, start_probs = self._policy_tables(policy, deterministic, start_observations)
        self.xi = None  # a failed solve must not leave the previous policy's Xi behind for mu_sa
        self.xi, cond = self._solve(self._system(next_probs))
        start = self._start_obs if start_observations is None else self._flat(start_observations)
        # mu^pi = mean over s0 of E_{a ~ pi(s0)} Xi^T psi(s0, a)
        mu = (_features(self.basis, start, probs=start_probs).numpy() @ self.xi).mean(axis=0)
        known = self._next_actions >= 0
        on = next_probs[known, self._next_actions[known]] if known.any() else np.ones(1)
        return LSTDMuResult(
            mu=mu,
            xi=self.xi,
            condition_number=cond,
            reg=self.reg,
            off_support_mass=float(1.0 - on.mean()),
            train_seconds=time.perf_counter() - began,
        )

    def training_state(self) -> dict[str, Any]:
        """Nothing: each :meth:`evaluate` is solved afresh in closed form, so a checkpoint carries no state."""
        return {}

    def load_training_state(self, state: dict[str, Any]) -> None:
        """Accept :meth:`training_state`'s empty state (the interface of a learned estimator such as DSFN).

        :raises ValueError: if ``state`` is not empty (it came from another estimator)
        """
        if state:
            raise ValueError(f"LSTD-mu keeps no training state, got entries {sorted(state)}")

    def _flat(self, observations: np.ndarray) -> th.Tensor:
        return obs_array_to_tensor(np.asarray(observations), self._obs_space, th.device("cpu"))

    def _xi(self) -> np.ndarray:
        if self.xi is None:
            raise RuntimeError("call evaluate(policy) before asking for mu(s, a)")
        return self.xi

    def mu_sa(self, observations: np.ndarray, actions: np.ndarray) -> np.ndarray:
        """(B, d) ``mu(s, a) = Xi^T psi(s, a)`` of the last evaluated policy, at raw observations and actions."""
        acts = th.as_tensor(np.asarray(actions, dtype=np.int64).reshape(-1))
        return _features(self.basis, self._flat(observations), acts).numpy() @ self._xi()

    def mu_all(self, observations: np.ndarray) -> np.ndarray:
        """(B, A, d) ``mu(s, a)`` for every action of the last evaluated policy."""
        with th.no_grad():
            psi_all = self.basis.all_actions(self._flat(observations).to(_device(self.basis))).double().cpu().numpy()
        return psi_all @ self._xi()
