"""Networks of TRIL (Transition-Regularized Imitation Learning) and their SB3 faces.

:class:`TRILNetwork` is the paper's two-channel network (Fig. 2): a shared trunk maps the
normalised state to ``phi(s)``; the action channel classifies the expert action (``pi_0``) and the
transition channel predicts the normalised next state from ``(phi(s), onehot(a))`` through a
Gaussian output layer. :class:`TRILPolicy` lets SB3's ``predict`` and ``evaluate_policy`` drive
``pi_0``; :class:`TRILFeaturesExtractor` hands the learned trunk to any SB3 algorithm.
"""

from __future__ import annotations

import copy
import itertools
import math
from collections.abc import Sequence
from typing import Any

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor
from stable_baselines3.common.type_aliases import PyTorchObs
from torch import nn

from sb3_batchirl.common.activations import ACTIVATIONS, resolve_activation
from sb3_batchirl.common.preprocessing import flat_obs_dim, flatten_obs
from sb3_batchirl.features import SavedStateFeatures, register_state_features

#: Activations whose outputs lie in [-1, 1], so ``||phi(s)||_2 <= sqrt(features_dim)``.
BOUNDED_ACTIVATIONS = (nn.Tanh, nn.Hardtanh, nn.Softsign, nn.Sigmoid)


class ObservationNormalizer(nn.Module):
    """Fixed affine map ``(x - mean) / std`` with statistics of the training observations.

    The statistics are buffers, not parameters: they travel in ``state_dict`` but are never trained.

    :param obs_dim: width of a flattened observation
    :param min_std: floor on a dimension's std, so a near-constant dimension is not blown up
    """

    mean: th.Tensor
    std: th.Tensor

    def __init__(self, obs_dim: int, min_std: float = 1e-3) -> None:
        super().__init__()
        self.min_std = float(min_std)
        self.register_buffer("mean", th.zeros(obs_dim))
        self.register_buffer("std", th.ones(obs_dim))

    @th.no_grad()
    def fit(self, observations: th.Tensor) -> ObservationNormalizer:
        """Set mean/std from (N, obs_dim) observations; exactly constant dimensions get std 1.

        :param observations: training observations, flattened and preprocessed
        :return: self
        """
        obs = observations.detach().cpu().double()  # once, on CPU: float64 sums are exact enough, and MPS has none
        std = obs.std(dim=0, unbiased=False) if len(obs) > 1 else th.zeros_like(obs[0])
        # A constant dimension carries no information; std 1 keeps it a harmless constant offset of 0.
        std = th.where(std < 1e-12, th.ones_like(std), std.clamp_min(self.min_std))
        self.mean.copy_(obs.mean(dim=0).float())
        self.std.copy_(std.float())
        return self

    def forward(self, x: th.Tensor) -> th.Tensor:
        return (x - self.mean) / self.std


@register_state_features
class StateEncoder(SavedStateFeatures):
    """Normaliser, hidden layers and feature layer: flattened observation (B, obs_dim) -> ``phi(s)`` (B, d).

    The state basis of TRIL's feature map: saved by kind ``"tril_encoder"`` (see :meth:`config`).

    :param obs_dim: width of a flattened, preprocessed observation
    :param hidden_sizes: widths of the hidden layers before the feature layer
    :param features_dim: width ``d`` of ``phi(s)``
    :param activation: activation name (see :func:`sb3_batchirl.common.activations.resolve_activation`) or class
    """

    kind = "tril_encoder"

    def __init__(
        self,
        obs_dim: int,
        hidden_sizes: Sequence[int] = (128, 128),
        features_dim: int = 64,
        activation: str | type[nn.Module] = "tanh",
    ) -> None:
        super().__init__()
        if obs_dim < 1 or features_dim < 1 or any(int(h) < 1 for h in hidden_sizes):
            raise ValueError(f"layer widths must be >= 1, got obs_dim={obs_dim}, {list(hidden_sizes)}, {features_dim}")
        act = resolve_activation(activation)
        self.normalizer = ObservationNormalizer(obs_dim)
        layers: list[nn.Module] = []
        sizes = [obs_dim, *(int(h) for h in hidden_sizes), features_dim]
        for n_in, n_out in itertools.pairwise(sizes):
            layers += [nn.Linear(n_in, n_out), act()]
        self.mlp = nn.Sequential(*layers)
        self.features_dim = features_dim
        self.n_features = features_dim
        self.obs_dim = obs_dim
        self.hidden_sizes = [int(h) for h in hidden_sizes]
        self.activation = activation
        # ``sqrt(features_dim)`` if the feature layer's activation is bounded by 1 (tanh), else None (unbounded)
        self.norm_bound = math.sqrt(features_dim) if isinstance(self.mlp[-1], BOUNDED_ACTIVATIONS) else None

    def config(self) -> dict[str, Any]:
        """``obs_dim``, ``hidden_sizes``, ``features_dim`` and the activation's name.

        :raises TypeError: for an activation class outside :data:`~sb3_batchirl.common.activations.ACTIVATIONS`
        """
        names = {cls: name for name, cls in ACTIVATIONS.items()}
        name = self.activation if isinstance(self.activation, str) else names.get(self.activation)
        if name is None:
            raise TypeError(f"activation {self.activation!r} has no name in ACTIVATIONS, so it cannot be saved")
        return {
            "obs_dim": self.obs_dim,
            "hidden_sizes": self.hidden_sizes,
            "features_dim": self.features_dim,
            "activation": name,
        }

    @classmethod
    def state_shapes(cls, config: dict[str, Any]) -> dict[str, tuple[int, ...]]:
        """The normaliser's ``mean`` and ``std`` (obs_dim,), and a weight and bias per linear layer."""
        sizes = [int(config["obs_dim"]), *(int(h) for h in config["hidden_sizes"]), int(config["features_dim"])]
        shapes: dict[str, tuple[int, ...]] = {"normalizer.mean": (sizes[0],), "normalizer.std": (sizes[0],)}
        for i, (n_in, n_out) in enumerate(itertools.pairwise(sizes)):  # Linear, activation, Linear, ...
            shapes[f"mlp.{2 * i}.weight"] = (n_out, n_in)
            shapes[f"mlp.{2 * i}.bias"] = (n_out,)
        return shapes

    @classmethod
    def from_config(cls, config: dict[str, Any]) -> StateEncoder:
        """An encoder of :meth:`config`'s widths and activation (its saved weights then load)."""
        return cls(config["obs_dim"], config["hidden_sizes"], config["features_dim"], str(config["activation"]))

    def forward(self, observations: th.Tensor) -> th.Tensor:
        return self.mlp(self.normalizer(observations))

    def frozen_copy(self) -> StateEncoder:
        """An independent copy in eval mode with ``requires_grad=False``, for fixed IRL features."""
        return copy.deepcopy(self).eval().requires_grad_(False)


class TRILNetwork(nn.Module):
    """The two-channel TRIL network.

    :param obs_dim: width of a flattened, preprocessed observation
    :param n_actions: number of discrete actions
    :param hidden_sizes: trunk hidden layers (Table 2: two of 128)
    :param features_dim: width of the feature layer ``phi(s)`` (64 in the authors' code)
    :param activation: activation of every hidden layer (Table 2: tanh)
    :param transition_hidden: width of the transition channel's hidden layer
    """

    def __init__(
        self,
        obs_dim: int,
        n_actions: int,
        hidden_sizes: Sequence[int] = (128, 128),
        features_dim: int = 64,
        activation: str | type[nn.Module] = "tanh",
        transition_hidden: int = 128,
    ) -> None:
        super().__init__()
        if n_actions < 1 or transition_hidden < 1:
            raise ValueError(f"n_actions and transition_hidden must be >= 1, got {n_actions}, {transition_hidden}")
        self.obs_dim = obs_dim
        self.n_actions = n_actions
        self.hidden_sizes = [int(h) for h in hidden_sizes]
        self.activation = activation
        self.encoder = StateEncoder(obs_dim, hidden_sizes, features_dim, activation)
        self.action_head = nn.Linear(features_dim, n_actions)
        self.transition_net = nn.Sequential(
            nn.Linear(features_dim + n_actions, transition_hidden),
            resolve_activation(activation)(),
            nn.Linear(transition_hidden, obs_dim),
        )
        # State-independent, as in the authors' code: the noise scale of each next-state dimension.
        self.transition_log_std = nn.Parameter(th.zeros(obs_dim))

    @property
    def normalizer(self) -> ObservationNormalizer:
        """The input normaliser (also the scale of the transition channel's targets)."""
        return self.encoder.normalizer

    def features(self, observations: th.Tensor) -> th.Tensor:
        """``phi(s)``: (B, obs_dim) flattened observations -> (B, features_dim)."""
        return self.encoder(observations)

    def logits(self, observations: th.Tensor) -> th.Tensor:
        """Action-channel logits of ``pi_0``: (B, n_actions)."""
        return self.action_head(self.features(observations))

    def transition_from_features(self, features: th.Tensor, actions: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
        """Gaussian over the normalised next state given ``phi(s)`` and 0-based actions: (mean, log_std)."""
        onehot = nn.functional.one_hot(actions.long(), self.n_actions).to(features.dtype)
        mean = self.transition_net(th.cat([features, onehot], dim=1))
        return mean, self.transition_log_std.expand_as(mean)

    def transition(self, observations: th.Tensor, actions: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
        """Predicted normalised next state for (B, obs_dim) observations and (B,) 0-based actions.

        :return: (mean, log_std), both (B, obs_dim); compare with ``normalizer(s')``
        """
        return self.transition_from_features(self.features(observations), actions)

    def loss(
        self, observations: th.Tensor, actions: th.Tensor, targets: th.Tensor, transition_weight: float
    ) -> tuple[th.Tensor, th.Tensor]:
        """The paper's loss ``CE + lambda * MSE`` and the loss to minimise, which adds the log-std's NLL.

        :param observations: (B, obs_dim) flattened observations
        :param actions: (B,) 0-based expert actions
        :param targets: (B, obs_dim) normalised next states ``normalizer(s')``
        :param transition_weight: lambda; 0 leaves the transition channel out (plain imitation)
        :return: (paper loss, loss to minimise), scalars
        """
        phi = self.features(observations)
        loss = nn.functional.cross_entropy(self.action_head(phi), actions)
        if transition_weight == 0:
            return loss, loss
        mean, log_std = self.transition_from_features(phi, actions)
        loss = loss + transition_weight * nn.functional.mse_loss(mean, targets)
        # The NLL sees a detached mean, so it fits sigma only and the paper's loss drives everything else.
        nll = (0.5 * (targets - mean.detach()).pow(2) * th.exp(-2.0 * log_std) + log_std).mean()
        return loss, loss + nll

    @th.no_grad()
    def evaluate(
        self, observations: th.Tensor, actions: th.Tensor, targets: th.Tensor, chunk_size: int = 65_536
    ) -> dict[str, float]:
        """Mean cross-entropy, per-dimension transition MSE and greedy accuracy over a whole data set.

        :param chunk_size: rows per forward pass, so a large set fits in memory
        :return: ``{"ce", "transition_mse", "accuracy"}``
        """
        ce = mse = correct = th.zeros((), device=observations.device)
        for start in range(0, len(observations), chunk_size):
            rows = slice(start, start + chunk_size)
            phi = self.features(observations[rows])
            logits = self.action_head(phi)
            mean, _ = self.transition_from_features(phi, actions[rows])
            ce = ce + nn.functional.cross_entropy(logits, actions[rows], reduction="sum")
            mse = mse + nn.functional.mse_loss(mean, targets[rows], reduction="sum")
            correct = correct + (logits.argmax(dim=1) == actions[rows]).sum()
        n = len(observations)
        return {"ce": float(ce) / n, "transition_mse": float(mse) / (n * self.obs_dim), "accuracy": float(correct) / n}


def _check_discrete_range(observations: th.Tensor, space: spaces.Space) -> None:
    # SB3 checks shapes only; an out-of-range Discrete state would surface as an obscure one_hot error.
    if isinstance(space, spaces.Discrete) and observations.numel():
        low, high = int(space.start), int(space.start + space.n)
        if int(observations.min()) < low or int(observations.max()) >= high:
            raise ValueError(f"observations must lie in [{low}, {high}) for {space}")


class TRILPolicy(BasePolicy):
    """``pi_0`` of a :class:`TRILNetwork` as an SB3 policy (``predict``, ``evaluate_policy``).

    :param observation_space: the demonstrations' observation space (``Box`` or ``Discrete``)
    :param action_space: a ``Discrete`` action space
    :param network: the trained network (shared, not copied)
    """

    def __init__(self, observation_space: spaces.Space, action_space: spaces.Space, network: TRILNetwork) -> None:
        if not isinstance(action_space, spaces.Discrete):
            raise ValueError(f"TRILPolicy needs a Discrete action space, got {action_space!r}")
        if network.n_actions != int(action_space.n) or network.obs_dim != flat_obs_dim(observation_space):
            raise ValueError("the network's input/output widths do not match the spaces")
        super().__init__(observation_space, action_space, normalize_images=False)
        self.network = network
        self._action_start = int(action_space.start)

    def _flat(self, observations: th.Tensor) -> th.Tensor:
        _check_discrete_range(observations, self.observation_space)
        return flatten_obs(observations, self.observation_space)

    def _predict(self, observation: PyTorchObs, deterministic: bool = False) -> th.Tensor:
        assert isinstance(observation, th.Tensor), "TRIL takes Box or Discrete observations, not dicts"
        logits = self.network.logits(self._flat(observation))
        actions = logits.argmax(dim=1) if deterministic else th.distributions.Categorical(logits=logits).sample()
        return actions + self._action_start

    def forward(self, obs: th.Tensor, deterministic: bool = False) -> th.Tensor:
        return self._predict(obs, deterministic=deterministic)

    def action_probabilities(self, observations: np.ndarray) -> np.ndarray:
        """``pi_0(a | s)`` for raw observations, one or a batch: (B, n_actions) numpy array.

        :raises ValueError: for an observation whose shape does not fit the observation space
        """
        self.set_training_mode(False)
        obs_tensor, _ = self.obs_to_tensor(observations)  # SB3's shape check
        assert isinstance(obs_tensor, th.Tensor)
        with th.no_grad():
            probs = th.softmax(self.network.logits(self._flat(obs_tensor)), dim=1)
        return probs.cpu().numpy()

    def _get_constructor_parameters(self) -> dict[str, Any]:
        return dict(observation_space=self.observation_space, action_space=self.action_space)


class TRILFeaturesExtractor(BaseFeaturesExtractor):
    """TRIL's normaliser and trunk, ``phi(s)``, as a features extractor for any SB3 algorithm.

    Use it through ``policy_kwargs=dict(features_extractor_class=TRILFeaturesExtractor,
    features_extractor_kwargs=tril.features_extractor_kwargs())``. SB3 preprocesses observations
    before the extractor (one-hot for ``Discrete``; that one-hot assumes ``start == 0``).

    :param observation_space: the env's observation space
    :param hidden_sizes: trunk hidden layers; must match the TRIL model the weights came from
    :param features_dim: width of ``phi(s)``
    :param activation: activation name
    :param trunk_state: ``StateEncoder`` state dict (normaliser and layers) to start from; None leaves
        the initial weights, e.g. for a loader that restores the owning policy's ``state_dict`` afterwards
    :param freeze: keep the trunk fixed (``requires_grad=False``); False fine-tunes it with the algorithm
    """

    def __init__(
        self,
        observation_space: spaces.Space,
        hidden_sizes: Sequence[int] = (128, 128),
        features_dim: int = 64,
        activation: str = "tanh",
        trunk_state: dict[str, th.Tensor] | None = None,
        freeze: bool = True,
    ) -> None:
        super().__init__(observation_space, features_dim)
        self.encoder = StateEncoder(flat_obs_dim(observation_space), hidden_sizes, features_dim, activation)
        if trunk_state is not None:
            self.encoder.load_state_dict(trunk_state)
        self.freeze = bool(freeze)
        self.encoder.requires_grad_(not self.freeze)

    def forward(self, observations: th.Tensor) -> th.Tensor:
        return self.encoder(observations.reshape(observations.shape[0], -1).float())

    @staticmethod
    def kwargs_from(network: TRILNetwork, freeze: bool = True) -> dict[str, Any]:
        """The ``features_extractor_kwargs`` that rebuild ``network``'s trunk (weights copied to CPU).

        :param network: a trained network whose activation is given by name
        :param freeze: keep the trunk fixed downstream (False fine-tunes it)
        """
        if not isinstance(network.activation, str):
            raise ValueError("the network's activation must be a name to be passed as a keyword argument")
        return dict(
            hidden_sizes=list(network.hidden_sizes),
            features_dim=network.encoder.features_dim,
            activation=network.activation,
            trunk_state={key: v.detach().cpu().clone() for key, v in network.encoder.state_dict().items()},
            freeze=freeze,
        )
