"""RED, random expert distillation (Wang, Ciliberto, Amadori & Demiris, ICML 2019): a reward from expert data alone.

A fixed, randomly initialised network ``f(s, a)`` is distilled into a trained one ``f_hat(s, a)`` on the expert's
pairs only; where the two agree the pair looks like the expert's. The reward is
``r(s, a) = exp(-sigma ||f_hat(s, a) - f(s, a)||^2)``, in (0, 1]: near 1 on the expert's support and falling
off it. :class:`REDReward` is called like :class:`~sb3_batchirl.rewards.LearnedReward`, ``(obs, actions) ->
(B,) float32`` with ``all_actions(obs) -> (B, n_actions)``, so it drops into the same wrappers and benchmarks.

The inputs of both networks are ``concat(standardised flattened observation, onehot(a))``, standardised with the
expert data's statistics. ``sigma=None`` sets ``sigma = 1 / mean`` of the fitted error on the expert's pairs
(our choice, the paper leaves sigma a hyperparameter): an average expert pair then scores ``exp(-1)``.
"""

from __future__ import annotations

import numpy as np
import torch as th
from gymnasium import spaces
from torch import nn

from sb3_batchirl.common.preprocessing import Standardize, flat_obs_dim, obs_array_to_tensor
from sb3_batchirl.data.buffer import DemonstrationBuffer

__all__ = ["RED", "REDReward"]


def _mlp(in_dim: int, hidden_sizes: tuple[int, ...], out_dim: int) -> nn.Sequential:
    layers: list[nn.Module] = []
    for width in hidden_sizes:
        layers += [nn.Linear(in_dim, width), nn.ReLU()]
        in_dim = width
    layers.append(nn.Linear(in_dim, out_dim))
    return nn.Sequential(*layers)


class REDReward:
    """``r(s, a) = exp(-sigma ||f_hat(s, a) - f(s, a)||^2)`` of a fitted :class:`RED`.

    :param red: the fitted distillation
    """

    def __init__(self, red: RED) -> None:
        if red.sigma is None:
            raise RuntimeError("call RED.learn() before asking for its reward")
        self.red = red
        self.sigma = float(red.sigma)
        self.observation_space = red.observation_space
        self.n_actions = red.n_actions

    def __call__(
        self,
        observations: np.ndarray,
        actions: np.ndarray,
        next_observations: np.ndarray | None = None,
        dones: np.ndarray | None = None,
    ) -> np.ndarray:
        """Rewards of (B, *obs_shape) observations and (B,) actions, as a (B,) float32 array.

        :param observations: the states ``s``
        :param actions: the actions ``a``
        :param next_observations: accepted for imitation's ``RewardFn`` call, as ``LearnedReward`` does (only its
            length is checked)
        :param dones: likewise
        """
        error = self.red.squared_error(observations, actions)
        for name, extra in (("next_observations", next_observations), ("dones", dones)):
            if extra is not None and len(extra) != len(error):
                raise ValueError(f"got {len(error)} observations but {len(extra)} {name}")
        return np.exp(-self.sigma * error).astype(np.float32)

    def all_actions(self, observations: np.ndarray) -> np.ndarray:
        """Rewards of every action: (B, n_actions)."""
        obs = np.asarray(observations)
        batch = len(obs_array_to_tensor(obs, self.observation_space, th.device("cpu")))
        tiled = np.repeat(obs, self.n_actions, axis=0)
        acts = np.tile(np.arange(self.n_actions), batch)
        return self(tiled, acts).reshape(batch, self.n_actions)


class RED:
    """Fit ``f_hat`` to a fixed random ``f`` on the expert's (s, a) pairs.

    :param buffer: the expert demonstrations (a ``Discrete`` action space)
    :param hidden_sizes: hidden layers of ``f`` and of ``f_hat`` (ReLU)
    :param out_dim: width of the random embedding ``f(s, a)``
    :param sigma: the reward's sharpness (> 0); None: ``1 / mean`` fitted error on the expert's pairs
    :param learning_rate: Adam learning rate of ``f_hat``
    :param n_steps: gradient steps
    :param batch_size: pairs per step
    :param seed: seeds ``f``, ``f_hat`` and the minibatches
    """

    def __init__(
        self,
        buffer: DemonstrationBuffer,
        hidden_sizes: tuple[int, ...] | list[int] = (128, 128),
        out_dim: int = 32,
        sigma: float | None = None,
        learning_rate: float = 1e-3,
        n_steps: int = 3000,
        batch_size: int = 256,
        seed: int = 0,
    ) -> None:
        if not isinstance(buffer.action_space, spaces.Discrete):
            raise ValueError(f"RED needs a Discrete action space, got {buffer.action_space!r}")
        if sigma is not None and not sigma > 0:
            raise ValueError(f"sigma must be > 0 (or None to set it from the data), got {sigma}")
        if n_steps < 1 or batch_size < 1 or out_dim < 1 or not learning_rate > 0:
            raise ValueError("RED needs n_steps, batch_size and out_dim >= 1 and learning_rate > 0")
        self.buffer = buffer
        self.observation_space = buffer.observation_space
        self.n_actions = buffer.n_actions
        self.sigma = sigma
        self.learning_rate = learning_rate
        self.n_steps = n_steps
        self.batch_size = batch_size
        self.seed = seed
        in_dim = flat_obs_dim(self.observation_space)
        with th.random.fork_rng(devices=[]):  # seeded without touching torch's global RNG
            th.manual_seed(seed)
            self.target = _mlp(in_dim + self.n_actions, tuple(hidden_sizes), out_dim).requires_grad_(False)
            self.predictor = _mlp(in_dim + self.n_actions, tuple(hidden_sizes), out_dim)
        self.normalizer = Standardize(in_dim)
        self.normalizer.fit(self._flat(buffer.flat()["observations"]))
        self.history: list[float] = []  # mean squared error on each minibatch

    def _flat(self, observations: np.ndarray) -> th.Tensor:
        return obs_array_to_tensor(np.asarray(observations), self.observation_space, th.device("cpu"))

    def _inputs(self, observations: np.ndarray, actions: np.ndarray) -> th.Tensor:
        obs = self._flat(observations)
        acts = th.as_tensor(np.asarray(actions).reshape(-1)).long()
        if acts.shape[0] != obs.shape[0]:
            raise ValueError(f"got {obs.shape[0]} observations but {acts.shape[0]} actions")
        if acts.numel() and (acts.min() < 0 or acts.max() >= self.n_actions):
            raise ValueError(f"actions must be in [0, {self.n_actions})")
        onehot = nn.functional.one_hot(acts, self.n_actions).float()
        return th.cat([self.normalizer(obs), onehot], dim=1)

    def squared_error(self, observations: np.ndarray, actions: np.ndarray) -> np.ndarray:
        """(B,) ``||f_hat(s, a) - f(s, a)||^2`` at raw observations and actions."""
        x = self._inputs(observations, actions)
        with th.no_grad():
            return ((self.predictor(x) - self.target(x)) ** 2).sum(dim=1).double().numpy()

    def learn(self) -> RED:
        """Fit ``f_hat`` on the expert's pairs (and set ``sigma`` if None); returns self."""
        flat = self.buffer.flat()
        x = self._inputs(flat["observations"], flat["actions"])
        with th.no_grad():
            y = self.target(x)
        optimiser = th.optim.Adam(self.predictor.parameters(), lr=self.learning_rate)
        gen = th.Generator().manual_seed(self.seed)
        for _ in range(self.n_steps):
            idx = th.randint(len(x), (min(self.batch_size, len(x)),), generator=gen)
            loss = ((self.predictor(x[idx]) - y[idx]) ** 2).sum(dim=1).mean()
            optimiser.zero_grad()
            loss.backward()
            optimiser.step()
            self.history.append(float(loss.detach()))
        if self.sigma is None:
            self.sigma = 1.0 / max(float(self.squared_error(flat["observations"], flat["actions"]).mean()), 1e-12)
        return self

    @property
    def reward(self) -> REDReward:
        """The reward of the fitted distillation (a new view each call; it follows later fitting)."""
        return REDReward(self)
