"""Dynamics ensembles fitted on the demonstrations only, with a disagreement score (where the model does not know).

Used to roll contrast policies out without the simulator (:mod:`sb3_batchirl.irl.contrast`), with pessimism as in
MOPO (Yu et al., NeurIPS 2020) and CLARE (Yue et al., ICLR 2023): a roll-out stops where the members disagree.

* :class:`DynamicsEnsemble` (``Box`` observations): ``K`` ridge regressions on their own random Fourier features,
  each fitted to a bootstrap resample, predict the standardised state change ``s' - s`` from ``(s, a)``. A
  termination score is fitted only when the data hold terminal transitions; otherwise nothing ever terminates.
* :class:`TabularEnsemble` (``Discrete`` observations): ``K`` empirical transition tables, each from a bootstrap
  resample of the transitions; a pair no member has seen has infinite disagreement.

Both follow :class:`DynamicsModel`: ``step(obs, actions, generator) -> (next_obs, terminated, disagreement)``.
"""

from __future__ import annotations

from typing import Protocol

import numpy as np
import torch as th
from gymnasium import spaces

from sb3_batchirl.data.buffer import DemonstrationBuffer

__all__ = ["DynamicsEnsemble", "DynamicsModel", "TabularEnsemble", "fit_dynamics"]


class DynamicsModel(Protocol):
    """A learned (or exact) model the contrast roll-outs step in."""

    def step(
        self, observations: np.ndarray, actions: np.ndarray, generator: np.random.Generator
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(B, *obs_shape) observations and (B,) 0-based actions -> next observations, (B,) terminated flags and
        (B,) disagreement (0 where the model is sure, ``inf`` where it knows nothing)."""
        ...


class DynamicsEnsemble:
    """``K`` next-state predictors for ``Box`` observations, fitted on demonstrations in closed form.

    Each member is a ridge regression on its own random Fourier features (an RBF kernel on the standardised
    ``(s, onehot(a))``; Rahimi & Recht, 2007), fitted to a bootstrap resample of the transitions: the members
    agree where the data are and extrapolate differently away from them. They predict the standardised state
    change ``s' - s``. A termination score is fitted the same way (class-balanced) only when the data hold terminal
    transitions; otherwise nothing ever terminates. Closed form: exact, deterministic and fast on a CPU.

    :param buffer: the demonstrations (the training split)
    :param n_members: ensemble size ``K`` (at least 2 to measure disagreement)
    :param n_features: random features of each member
    :param lengthscale: RBF lengthscale on standardised inputs
    :param ridge: L2 penalty of each member's regression (per transition)
    :param seed: seeds the features and the resamples
    """

    def __init__(
        self,
        buffer: DemonstrationBuffer,
        n_members: int = 5,
        n_features: int = 256,
        lengthscale: float = 1.0,
        ridge: float = 1e-4,
        seed: int | None = None,
    ) -> None:
        if not isinstance(buffer.observation_space, spaces.Box):
            raise ValueError("DynamicsEnsemble needs Box observations; use TabularEnsemble for Discrete ones")
        _check_sizes(n_members, n_features)
        if not (lengthscale > 0 and ridge > 0):
            raise ValueError(f"lengthscale and ridge must be > 0, got {lengthscale}, {ridge}")
        flat = buffer.flat()
        obs = flat["observations"].reshape(buffer.n_transitions, -1).astype(np.float64)
        nxt = flat["next_observations"].reshape(buffer.n_transitions, -1).astype(np.float64)
        self.obs_shape = buffer.observation_space.shape
        self.n_actions, self.n_members = buffer.n_actions, n_members
        self._obs_mean, self._obs_std = obs.mean(axis=0), _std(obs)
        self._delta_mean, self._delta_std = (nxt - obs).mean(axis=0), _std(nxt - obs)
        self._low = buffer.observation_space.low.reshape(-1).astype(np.float64)
        self._high = buffer.observation_space.high.reshape(-1).astype(np.float64)
        terminal = flat["terminations"].astype(np.float64)
        self.learns_terminations = bool(terminal.any())  # none in the data: none invented
        rng = np.random.default_rng(seed)
        width = obs.shape[1] + self.n_actions
        self._proj = rng.normal(0.0, 1.0 / lengthscale, size=(n_members, width, n_features))
        self._phase = rng.uniform(0.0, 2.0 * np.pi, size=(n_members, 1, n_features))
        targets = np.concatenate([(nxt - obs - self._delta_mean) / self._delta_std, terminal[:, None]], axis=1)
        # Terminal rows weigh as much as all the others together, so the score does not learn "never".
        balance = np.where(terminal > 0, max((1 - terminal).sum() / max(terminal.sum(), 1.0), 1.0), 1.0)
        x = self._inputs(obs, flat["actions"])
        self._coef = np.stack(
            [
                self._fit_member(k, x, targets, balance, rng.integers(len(x), size=len(x)), ridge)
                for k in range(n_members)
            ]
        )

    def _inputs(self, obs: np.ndarray, actions: np.ndarray) -> np.ndarray:
        onehot = np.eye(self.n_actions)[np.asarray(actions, dtype=np.int64).reshape(-1)]
        return np.concatenate([(obs - self._obs_mean) / self._obs_std, onehot], axis=1)

    def _features(self, k: int, x: np.ndarray) -> np.ndarray:
        d = self._proj.shape[2]
        return np.concatenate([np.sqrt(2.0 / d) * np.cos(x @ self._proj[k] + self._phase[k]), np.ones((len(x), 1))], 1)

    def _fit_member(
        self, k: int, x: np.ndarray, targets: np.ndarray, balance: np.ndarray, rows: np.ndarray, ridge: float
    ) -> np.ndarray:
        """Ridge regression of member ``k`` on the bootstrap ``rows`` (the termination column class-balanced)."""
        feats = self._features(k, x[rows])
        coef = np.empty((feats.shape[1], targets.shape[1]))
        penalty = ridge * len(rows) * np.eye(feats.shape[1])
        coef[:, :-1] = np.linalg.solve(feats.T @ feats + penalty, feats.T @ targets[rows, :-1])
        weighted = feats * balance[rows, None]
        coef[:, -1] = np.linalg.solve(weighted.T @ feats + penalty, weighted.T @ targets[rows, -1])
        return coef

    @property
    def change_std(self) -> np.ndarray:
        """(obs_dim,) the per-entry std of the training data's state change ``s' - s`` (1 where it is constant): the
        unit of :meth:`disagreement`."""
        return self._delta_std.copy()

    def predict(self, observations: np.ndarray, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Every member's prediction: (K, B, obs_dim) next observations and (K, B) termination scores."""
        obs = np.asarray(observations, dtype=np.float64).reshape(len(observations), -1)
        x = self._inputs(obs, actions)
        out = np.stack([self._features(k, x) @ self._coef[k] for k in range(self.n_members)])
        nxt = obs + self._delta_mean + out[..., :-1] * self._delta_std
        done = out[..., -1] if self.learns_terminations else np.zeros(out.shape[:2])
        return np.clip(nxt, self._low, self._high), done

    def sample(self, observations: np.ndarray, actions: np.ndarray, generator: np.random.Generator) -> np.ndarray:
        """One random member's predicted next observation per row, computing that member alone (a ``K``-th of
        :meth:`step`'s cost; no termination score or disagreement): what a long model roll-out needs per step."""
        obs = np.asarray(observations, dtype=np.float64).reshape(len(observations), -1)
        x = self._inputs(obs, actions)
        member = generator.integers(self.n_members, size=len(x))
        delta = np.empty_like(obs)
        scale = np.sqrt(2.0 / self._proj.shape[2])
        for k in np.unique(member):
            rows = member == k
            # _features without the bias column, with torch's vectorised cos (2-4x numpy's on these sizes)
            angles = th.as_tensor(x[rows] @ self._proj[k] + self._phase[k])
            cos = th.cos_(angles).numpy()
            delta[rows] = scale * (cos @ self._coef[k][:-1, :-1]) + self._coef[k][-1, :-1]
        nxt = obs + self._delta_mean + delta * self._delta_std
        return np.clip(nxt, self._low, self._high).reshape(len(obs), *self.obs_shape)

    def _disagreement(self, nxt: np.ndarray) -> np.ndarray:
        scaled = nxt / self._delta_std
        return np.linalg.norm(scaled - scaled.mean(axis=0), axis=2).max(axis=0)

    def disagreement(self, observations: np.ndarray, actions: np.ndarray) -> np.ndarray:
        """(B,) largest distance of a member's prediction from the members' mean, in units of the data's
        state-change std (the MOPO-style score: 0 where the members agree)."""
        return self._disagreement(self.predict(observations, actions)[0])

    def step(
        self, observations: np.ndarray, actions: np.ndarray, generator: np.random.Generator
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """One model step: a random member's prediction per row (MOPO), terminal where the members' mean
        termination score exceeds 1/2, and the disagreement of the step."""
        nxt, done = self.predict(observations, actions)
        member = generator.integers(self.n_members, size=nxt.shape[1])
        next_obs = nxt[member, np.arange(nxt.shape[1])].reshape(nxt.shape[1], *self.obs_shape)
        return next_obs, done.mean(axis=0) > 0.5, self._disagreement(nxt)


class TabularEnsemble:
    """``K`` empirical transition tables for ``Discrete`` observations, each from a bootstrap resample.

    :param buffer: the demonstrations (the training split)
    :param n_members: ensemble size ``K``
    :param seed: seeds the resamples
    """

    def __init__(self, buffer: DemonstrationBuffer, n_members: int = 5, seed: int | None = None) -> None:
        space = buffer.observation_space
        if not isinstance(space, spaces.Discrete):
            raise ValueError("TabularEnsemble needs Discrete observations; use DynamicsEnsemble for Box ones")
        _check_sizes(n_members, 1)
        flat = buffer.flat()
        self.start, n_states, self.n_actions = int(space.start), int(space.n), buffer.n_actions
        s = flat["observations"].astype(np.int64) - self.start
        nxt = flat["next_observations"].astype(np.int64) - self.start
        rng = np.random.default_rng(seed)
        # counts[k, s, a, s'] and terminal counts[k, s, a]; one bootstrap resample of the transitions per member
        self.counts = np.zeros((n_members, n_states, self.n_actions, n_states))
        self.ends = np.zeros((n_members, n_states, self.n_actions))
        for k in range(n_members):
            rows = rng.integers(len(s), size=len(s))
            np.add.at(self.counts[k], (s[rows], flat["actions"][rows], nxt[rows]), 1.0)
            np.add.at(self.ends[k], (s[rows], flat["actions"][rows]), flat["terminations"][rows].astype(float))
        self.n_members = n_members

    def step(
        self, observations: np.ndarray, actions: np.ndarray, generator: np.random.Generator
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """A random member's empirical next state per row; disagreement is the largest total-variation distance
        of a member's next-state distribution from the members' mean, ``inf`` where a member never saw the pair."""
        s = np.asarray(observations, dtype=np.int64).reshape(-1) - self.start
        a = np.asarray(actions, dtype=np.int64).reshape(-1)
        counts = self.counts[:, s, a]  # (K, B, S)
        totals = counts.sum(axis=2)
        seen = np.all(totals > 0, axis=0)
        probs = counts / np.maximum(totals, 1.0)[..., None]
        disagreement = np.where(seen, 0.5 * np.abs(probs - probs.mean(axis=0)).sum(axis=2).max(axis=0), np.inf)
        member = generator.integers(self.n_members, size=len(s))
        chosen = probs[member, np.arange(len(s))]
        chosen[~seen] = np.eye(chosen.shape[1])[s[~seen]]  # unseen: stays put (the roll-out stops here anyway)
        cumulative = np.cumsum(chosen, axis=1)
        draws = generator.random(len(s))[:, None]
        nxt = np.minimum((cumulative < draws).sum(axis=1), chosen.shape[1] - 1)
        end_share = self.ends[member, s, a] / np.maximum(totals[member, np.arange(len(s))], 1.0)
        return nxt + self.start, seen & (end_share > 0.5), disagreement


def fit_dynamics(
    buffer: DemonstrationBuffer,
    n_members: int = 5,
    seed: int | None = None,
    **kwargs: object,
) -> DynamicsEnsemble | TabularEnsemble:
    """The ensemble for the buffer's observation space (keyword arguments go to :class:`DynamicsEnsemble`)."""
    if isinstance(buffer.observation_space, spaces.Discrete):
        return TabularEnsemble(buffer, n_members=n_members, seed=seed)
    return DynamicsEnsemble(buffer, n_members=n_members, seed=seed, **kwargs)  # type: ignore[arg-type]


def _std(x: np.ndarray) -> np.ndarray:
    std = x.std(axis=0)
    return np.where(std > 1e-8, std, 1.0)  # a constant column keeps unit scale


def _check_sizes(n_members: int, n_features: int) -> None:
    if isinstance(n_members, bool) or not isinstance(n_members, int) or n_members < 2:
        raise ValueError(f"n_members must be an integer >= 2 (disagreement needs two members), got {n_members!r}")
    if isinstance(n_features, bool) or not isinstance(n_features, int) or n_features < 1:
        raise ValueError(f"n_features must be an integer >= 1, got {n_features!r}")
