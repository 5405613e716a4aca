"""Policy of :class:`~sb3_batchirl.offline_dqn.OfflineDDQN`: an online and a target Q-network, plus an
optional behaviour-cloning network whose probability ratios form the discrete-BCQ action mask.

The behaviour network is fitted once, before Q-learning, and then frozen: it models the fixed data's
behaviour policy, which no reward changes, so fitting it jointly with Q (as discrete BCQ does) would only
repeat that work at every Q update and move the mask under Q's feet.

The networks take *flattened, preprocessed* observations (``DemoTensors`` rows, see
:mod:`sb3_batchirl.common.preprocessing`): the training loop feeds device-resident tensors straight in,
without SB3's per-call feature extraction. :meth:`OfflineQPolicy._predict` does that preprocessing for
raw observations, so SB3's ``predict`` and ``evaluate_policy`` work unchanged.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.torch_layers import create_mlp
from stable_baselines3.common.type_aliases import PyTorchObs, Schedule
from torch import nn

from sb3_batchirl.common.preprocessing import Standardize, flat_obs_dim, flatten_obs, obs_array_to_tensor

#: Defaults from the paper's appendix Table 2 (DQN column): 2 x 128 tanh, Adam eps 1e-4.
DEFAULT_NET_ARCH = (128, 128)
DEFAULT_OPTIMIZER_KWARGS = {"eps": 1e-4}
#: OfflineDDQN's BCQ ratio threshold (see its docstring for the measurement).
DEFAULT_BCQ_THRESHOLD = 0.6


def bcq_mask(logits: th.Tensor, threshold: float) -> th.Tensor:
    """Discrete-BCQ support mask: ``pi_b(a|s) / max_a pi_b(a|s) >= threshold`` (Fujimoto et al. 2019, Alg. 1).

    Computed in log space (``log pi_b(a|s) - max_a log pi_b(a|s) >= log threshold``), which never
    underflows; the most likely action always passes, so every row allows at least one action.

    :param logits: (B, A) behaviour-network logits
    :param threshold: the ratio tau in [0, 1]; 0 allows every action
    :return: (B, A) bool, True where the action is in the behaviour policy's support
    """
    log_probs = th.log_softmax(logits, dim=1)
    log_tau = math.log(threshold) if threshold > 0 else -math.inf
    return log_probs - log_probs.max(dim=1, keepdim=True).values >= log_tau


def masked_argmax(q_values: th.Tensor, mask: th.Tensor | None) -> th.Tensor:
    """(B,) argmax over the allowed actions only (all actions when ``mask`` is None)."""
    if mask is not None:
        q_values = q_values.masked_fill(~mask, -math.inf)
    return q_values.argmax(dim=1)


def raw_obs_to_flat(
    observation: Any, space: spaces.Space, device: th.device, owner: str = "predict"
) -> tuple[th.Tensor, bool]:
    """Raw observation(s) as an env gives them -> ((B, obs_dim) float tensor, whether a batch was given).

    :raises ValueError: for a shape (or, for ``Discrete``, a dtype or value) that does not fit ``space``
    """
    obs = np.asarray(observation)
    if isinstance(space, spaces.Discrete):
        batched = obs.ndim == 1 or (obs.ndim == 2 and obs.shape[1] == 1)
        if not (obs.ndim == 0 or batched) or not np.issubdtype(obs.dtype, np.integer):
            raise ValueError(
                f"{owner}: observation of dtype {obs.dtype} shape {obs.shape} does not fit {space}; "
                "expected an integer or an (n,) integer batch"
            )
        obs = obs.reshape(-1)
        if np.any((obs < space.start) | (obs >= space.start + space.n)):
            raise ValueError(f"{owner}: observation {obs} outside {space}")
    else:
        shape = space.shape
        assert shape is not None
        batched = obs.ndim == len(shape) + 1 and obs.shape[1:] == shape
        if obs.shape != shape and not batched:
            raise ValueError(
                f"{owner}: observation of shape {obs.shape} does not match the observation space {space}; "
                f"expected {shape} or (n_envs, {', '.join(map(str, shape))})"
            )
        obs = obs.reshape(-1, *shape)
    return obs_array_to_tensor(obs, space, device), batched


class OfflineQPolicy(BasePolicy):
    """Q-network, target Q-network and (for BCQ) a behaviour network, all MLPs on flat observations.

    :param observation_space: a ``Box`` or ``Discrete`` observation space
    :param action_space: a ``Discrete`` action space
    :param lr_schedule: learning-rate schedule; ``lr_schedule(1)`` is the initial rate
    :param net_arch: hidden layer sizes of each network (default ``[128, 128]``, paper Table 2)
    :param activation_fn: activation between hidden layers (default ``nn.Tanh``, paper Table 2)
    :param bcq_threshold: if not None, build a behaviour network and mask actions whose probability
        ratio to the most likely action is below this value (discrete BCQ); None for no mask
    :param normalize_observations: standardise inputs by the training data's mean and std (set once, by
        ``OfflineDDQN`` when it first sees data; stored with the weights)
    :param optimizer_class: optimizer of all trainable networks (default Adam)
    :param optimizer_kwargs: its keyword arguments, learning rate excluded (default ``{"eps": 1e-4}``)
    """

    action_space: spaces.Discrete
    behaviour_fitted: th.Tensor  # bool buffer: set once fit_behaviour() has run

    def __init__(
        self,
        observation_space: spaces.Space,
        action_space: spaces.Discrete,
        lr_schedule: Schedule,
        net_arch: list[int] | None = None,
        activation_fn: type[nn.Module] = nn.Tanh,
        bcq_threshold: float | None = None,
        normalize_observations: bool = True,
        optimizer_class: type[th.optim.Optimizer] = th.optim.Adam,
        optimizer_kwargs: dict[str, Any] | None = None,
    ) -> None:
        if optimizer_kwargs is None:
            optimizer_kwargs = dict(DEFAULT_OPTIMIZER_KWARGS)
        if optimizer_class in (th.optim.Adam, th.optim.AdamW) and not {"fused", "foreach"} & set(optimizer_kwargs):
            # The fused kernel is ~4x faster than the per-tensor loop torch uses on CPU by default.
            optimizer_kwargs = {**optimizer_kwargs, "fused": True}
        super().__init__(
            observation_space,
            action_space,
            optimizer_class=optimizer_class,
            optimizer_kwargs=optimizer_kwargs,
            normalize_images=False,
        )
        if bcq_threshold is not None and not 0.0 <= bcq_threshold <= 1.0:
            raise ValueError(f"bcq_threshold must be in [0, 1], got {bcq_threshold}")
        self.net_arch = list(DEFAULT_NET_ARCH if net_arch is None else net_arch)
        bad = [w for w in self.net_arch if isinstance(w, bool) or not isinstance(w, int | np.integer) or w < 1]
        if bad:
            raise ValueError(
                f"net_arch {self.net_arch} has layer widths {bad} that are not positive integers; "
                f"give each hidden layer at least one unit (e.g. net_arch=[128, 128]), or [] for no hidden layer"
            )
        self.activation_fn = activation_fn
        self.bcq_threshold = bcq_threshold
        self.normalize_observations = bool(normalize_observations)
        self.obs_dim = flat_obs_dim(observation_space)
        self.n_actions = int(action_space.n)
        self._build(lr_schedule)

    def _make_mlp(self) -> nn.Sequential:
        layers = create_mlp(self.obs_dim, self.n_actions, self.net_arch, self.activation_fn)
        # Every network shares the one standardiser: unscaled inputs (MountainCar's velocity is ~1e-2) would
        # leave tanh units blind to a dimension.
        return nn.Sequential(self.obs_scaler, *layers) if self.normalize_observations else nn.Sequential(*layers)

    def fit_observation_scale(self, flat_obs: th.Tensor) -> None:
        """Standardise inputs by the mean and std of (B, obs_dim) training observations, the first time only:
        a warm-started or loaded model keeps the scale its weights were trained with."""
        if self.normalize_observations and not bool(self.obs_scaler.fitted):
            self.obs_scaler.fit(flat_obs)

    def _build(self, lr_schedule: Schedule) -> None:
        self.obs_scaler = Standardize(self.obs_dim)
        self.q_net = self._make_mlp()
        self.q_net_target = self._make_mlp()
        self.q_net_target.load_state_dict(self.q_net.state_dict())
        self.q_net_target.requires_grad_(False)
        self.q_net_target.train(False)
        # The behaviour network is fitted by fit_behaviour() with its own optimizer, then frozen.
        self.behaviour_net = self._make_mlp() if self.bcq_threshold is not None else None
        self.register_buffer("behaviour_fitted", th.zeros((), dtype=th.bool))
        self.optimizer = self.optimizer_class(  # type: ignore[call-arg]
            self.trainable_parameters(), lr=lr_schedule(1), **self.optimizer_kwargs
        )

    def trainable_parameters(self) -> list[nn.Parameter]:
        """Parameters the optimizer updates: the online Q-network's (the behaviour network has its own fit)."""
        return list(self.q_net.parameters())

    def fit_behaviour(
        self, flat_obs: th.Tensor, actions: th.Tensor, steps: int, batch_size: int, lr: float, generator: th.Generator
    ) -> float:
        """Fit ``pi_b(a|s)`` to the data's actions by cross-entropy, then mark it fitted (saved with the weights).

        :param flat_obs: (N, obs_dim) training observations
        :param actions: (N,) the data's actions
        :param steps: gradient steps on minibatches of ``batch_size`` drawn with ``generator``
        :param lr: learning rate of a fresh optimizer of the policy's class and keyword arguments
        :return: the mean cross-entropy over the last tenth of the steps
        """
        assert self.behaviour_net is not None, "fit_behaviour needs a behaviour network (bcq_threshold set)"
        net = self.behaviour_net.requires_grad_(True)
        net.train(True)
        optimizer = self.optimizer_class(net.parameters(), lr=lr, **self.optimizer_kwargs)  # type: ignore[call-arg]
        idx = th.randint(len(actions), (steps, batch_size), generator=generator, device=actions.device)
        losses = th.empty(steps, device=actions.device)
        for i, rows in enumerate(idx):
            loss = nn.functional.cross_entropy(net(flat_obs[rows]), actions[rows])
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            optimizer.step()
            losses[i] = loss.detach()
        net.train(self.training)
        net.requires_grad_(False)  # frozen: Q-learning's backward never reaches it
        self.behaviour_fitted.fill_(True)
        tail = losses[-max(1, steps // 10) :]
        if not bool(th.isfinite(tail).all()):
            raise FloatingPointError("OfflineDDQN: NaN/inf loss while fitting the BCQ behaviour network")
        return float(tail.mean())

    # ----- maths on flat observations ---------------------------------------------------------
    def allowed_actions(self, flat_obs: th.Tensor) -> th.Tensor | None:
        """(B, A) bool BCQ support mask for flat observations, or None when there is no behaviour network."""
        if self.behaviour_net is None or self.bcq_threshold is None:
            return None
        return bcq_mask(self.behaviour_net(flat_obs), self.bcq_threshold)

    def greedy_actions(self, flat_obs: th.Tensor) -> th.Tensor:
        """(B,) greedy actions for flat observations, restricted to the BCQ support when there is one."""
        return masked_argmax(self.q_net(flat_obs), self.allowed_actions(flat_obs))

    def flatten(self, observation: PyTorchObs) -> th.Tensor:
        """Raw observation tensor (as ``obs_to_tensor`` makes it) -> (B, obs_dim) float."""
        assert isinstance(observation, th.Tensor), "OfflineQPolicy supports Box and Discrete observations only"
        return flatten_obs(observation, self.observation_space)

    # ----- SB3 policy interface -----------------------------------------------------------------
    def forward(self, obs: PyTorchObs, deterministic: bool = True) -> th.Tensor:
        return self._predict(obs, deterministic=deterministic)

    def _predict(self, observation: PyTorchObs, deterministic: bool = True) -> th.Tensor:
        # Greedy either way: offline control has no exploration (exploration_rate stays 0).
        return self.greedy_actions(self.flatten(observation))

    def set_training_mode(self, mode: bool) -> None:
        self.q_net.train(mode)
        if self.behaviour_net is not None:
            self.behaviour_net.train(mode)
        self.training = mode

    def _get_constructor_parameters(self) -> dict[str, Any]:
        data = super()._get_constructor_parameters()
        data.update(
            net_arch=self.net_arch,
            activation_fn=self.activation_fn,
            bcq_threshold=self.bcq_threshold,
            normalize_observations=self.normalize_observations,
            lr_schedule=self._dummy_schedule,
            optimizer_class=self.optimizer_class,
            optimizer_kwargs=self.optimizer_kwargs,
        )
        return data


MlpPolicy = OfflineQPolicy
