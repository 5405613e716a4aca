"""Dynamics ensembles fitted on the demonstrations only, with a disagreement score (where the model does not know).

Used to roll contrast policies out without the simulator (:mod:`sb3_batchirl.irl.contrast`), with pessimism as in
MOPO (Yu et al., NeurIPS 2020) and CLARE (Yue et al., ICLR 2023): a roll-out stops where the members disagree.

* :class:`DynamicsEnsemble` (``Box`` observations): ``K`` MLPs, trained together as one batched network, each on its
  own bootstrap stream of minibatches, predict the standardised state change ``s' - s`` from ``(s, a)``. A
  termination head is trained only when the data hold terminal transitions; otherwise nothing ever terminates.
* :class:`TabularEnsemble` (``Discrete`` observations): ``K`` empirical transition tables, each from a bootstrap
  resample of the transitions; a pair no member has seen has infinite disagreement.

Both follow :class:`DynamicsModel`: ``step(obs, actions, generator) -> (next_obs, terminated, disagreement)``.
"""

from __future__ import annotations

import contextlib
import itertools
import math
from typing import Protocol

import numpy as np
import torch as th
from gymnasium import spaces
from torch import nn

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


class _BatchedLinear(nn.Module):
    """``K`` independent linear layers applied to a (K, B, n_in) batch in one ``baddbmm``."""

    def __init__(self, n_members: int, n_in: int, n_out: int) -> None:
        super().__init__()
        bound = 1.0 / math.sqrt(n_in)  # nn.Linear's default initialisation, member by member
        self.weight = nn.Parameter(th.empty(n_members, n_in, n_out).uniform_(-bound, bound))
        self.bias = nn.Parameter(th.empty(n_members, 1, n_out).uniform_(-bound, bound))

    def forward(self, x: th.Tensor) -> th.Tensor:
        return th.baddbmm(self.bias, x, self.weight)


class DynamicsEnsemble:
    """``K`` MLP next-state predictors for ``Box`` observations, fitted on demonstrations.

    :param buffer: the demonstrations (the training split)
    :param n_members: ensemble size ``K`` (at least 2 to measure disagreement; 5 by default)
    :param hidden_sizes: hidden layers of every member
    :param steps: gradient steps (all members at once)
    :param batch_size: minibatch size of each member
    :param learning_rate: Adam learning rate
    :param seed: seeds the initialisation and the minibatches (locally: the global RNGs are left alone)
    """

    def __init__(
        self,
        buffer: DemonstrationBuffer,
        n_members: int = 5,
        hidden_sizes: tuple[int, ...] = (64, 64),
        steps: int = 2000,
        batch_size: int = 256,
        learning_rate: float = 1e-3,
        seed: int | None = None,
    ) -> None:
        if not isinstance(buffer.observation_space, spaces.Box):
            raise ValueError("DynamicsEnsemble needs Box observations; use TabularEnsemble for Discrete ones")
        _check_sizes(n_members, steps, batch_size, hidden_sizes)
        flat = buffer.flat()
        obs = flat["observations"].reshape(buffer.n_transitions, -1).astype(np.float64)
        nxt = flat["next_observations"].reshape(buffer.n_transitions, -1).astype(np.float64)
        self.obs_shape = buffer.observation_space.shape
        self.n_actions, self.n_members = buffer.n_actions, n_members
        self._obs_mean, self._obs_std = obs.mean(axis=0), _std(obs)
        self._delta_mean, self._delta_std = (nxt - obs).mean(axis=0), _std(nxt - obs)
        self._low = buffer.observation_space.low.reshape(-1).astype(np.float64)
        self._high = buffer.observation_space.high.reshape(-1).astype(np.float64)
        terminal = flat["terminations"]
        self.learns_terminations = bool(terminal.any())  # none in the data: none invented
        width = obs.shape[1]
        seeded = th.random.fork_rng(devices=[]) if seed is not None else contextlib.nullcontext()
        with seeded:
            if seed is not None:
                th.manual_seed(seed)
            sizes = [width + self.n_actions, *hidden_sizes]
            layers: list[nn.Module] = []
            for n_in, n_out in itertools.pairwise(sizes):
                layers += [_BatchedLinear(n_members, n_in, n_out), nn.SiLU()]
            layers.append(_BatchedLinear(n_members, sizes[-1], width + 1))  # state change, termination logit
            self.network = nn.Sequential(*layers)
            self.train_loss = self._fit(obs, flat["actions"], nxt, terminal, steps, batch_size, learning_rate, seed)
        self.network.eval().requires_grad_(False)

    def _inputs(self, obs: np.ndarray, actions: np.ndarray) -> th.Tensor:
        x = th.as_tensor((obs - self._obs_mean) / self._obs_std, dtype=th.float32)
        onehot = nn.functional.one_hot(th.as_tensor(actions, dtype=th.long), self.n_actions).float()
        return th.cat([x, onehot], dim=1)

    def _fit(
        self,
        obs: np.ndarray,
        actions: np.ndarray,
        nxt: np.ndarray,
        terminal: np.ndarray,
        steps: int,
        batch_size: int,
        learning_rate: float,
        seed: int | None,
    ) -> float:
        inputs = self._inputs(obs, actions)
        targets = th.as_tensor((nxt - obs - self._delta_mean) / self._delta_std, dtype=th.float32)
        ends = th.as_tensor(terminal, dtype=th.float32)
        # Rare terminal transitions get the weight of all the others, so the head does not learn "never".
        pos_weight = th.tensor(max(float((1 - ends).sum()) / max(float(ends.sum()), 1.0), 1.0))
        gen = th.Generator().manual_seed(seed if seed is not None else int(th.randint(2**62, ()).item()))
        optimizer = th.optim.Adam(self.network.parameters(), lr=learning_rate)
        loss = th.zeros(())
        for _ in range(steps):
            # Each member draws its own minibatch (with replacement): a bootstrap stream per member.
            idx = th.randint(len(inputs), (self.n_members, batch_size), generator=gen)
            out = self.network(inputs[idx])
            loss = nn.functional.mse_loss(out[..., :-1], targets[idx])
            if self.learns_terminations:
                bce = nn.functional.binary_cross_entropy_with_logits(out[..., -1], ends[idx], pos_weight=pos_weight)
                loss = loss + bce
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            optimizer.step()
        if not math.isfinite(float(loss.detach())):
            raise FloatingPointError("DynamicsEnsemble: the training loss is NaN/inf")
        return float(loss)

    @th.no_grad()
    def predict(self, observations: np.ndarray, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Every member's prediction: (K, B, obs_dim) next observations and (K, B) termination probabilities."""
        obs = np.asarray(observations, dtype=np.float64).reshape(len(observations), -1)
        x = self._inputs(obs, np.asarray(actions).reshape(-1))
        out = self.network(x.expand(self.n_members, -1, -1)).double().numpy()
        nxt = obs + self._delta_mean + out[..., :-1] * self._delta_std
        done = 1.0 / (1.0 + np.exp(-out[..., -1])) if self.learns_terminations else np.zeros(out.shape[:2])
        return np.clip(nxt, self._low, self._high), done

    def disagreement(self, observations: np.ndarray, actions: np.ndarray) -> np.ndarray:
        """(B,) largest distance of a member's prediction from the members' mean, in units of the data's
        state-change std (the MOPO-style score: 0 where the members agree)."""
        nxt, _ = self.predict(observations, actions)
        scaled = nxt / self._delta_std
        return np.linalg.norm(scaled - scaled.mean(axis=0), axis=2).max(axis=0)

    def step(
        self, observations: np.ndarray, actions: np.ndarray, generator: np.random.Generator
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """One model step: a random member's prediction per row (MOPO), terminal where the members' mean
        probability exceeds 1/2, and the disagreement of the step."""
        nxt, done = self.predict(observations, actions)
        member = generator.integers(self.n_members, size=nxt.shape[1])
        rows = np.arange(nxt.shape[1])
        scaled = nxt / self._delta_std
        disagreement = np.linalg.norm(scaled - scaled.mean(axis=0), axis=2).max(axis=0)
        next_obs = nxt[member, rows].reshape(len(rows), *self.obs_shape)
        return next_obs, done.mean(axis=0) > 0.5, disagreement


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
        _check_sizes(n_members, 1, 1, ())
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


def _check_sizes(n_members: int, steps: int, batch_size: int, hidden_sizes: tuple[int, ...]) -> None:
    if isinstance(n_members, bool) or not isinstance(n_members, int) or n_members < 2:
        raise ValueError(f"n_members must be an integer >= 2 (disagreement needs two members), got {n_members!r}")
    for name, value in (("steps", steps), ("batch_size", batch_size)):
        if isinstance(value, bool) or not isinstance(value, int) or value < 1:
            raise ValueError(f"{name} must be an integer >= 1, got {value!r}")
    if any(int(h) < 1 for h in hidden_sizes):
        raise ValueError(f"hidden_sizes must be >= 1, got {list(hidden_sizes)}")
