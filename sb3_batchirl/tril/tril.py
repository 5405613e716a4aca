"""TRIL: Transition-Regularized Imitation Learning, the warm start and feature map of batch IRL.

Trains the two-channel :class:`~sb3_batchirl.tril.policies.TRILNetwork` on expert transitions with
``L = CE(a, pi_0(s)) + lambda * MSE(T(s, a), s')`` (s' normalised), stops early on a validation
split, and hands out ``pi_0`` (an SB3 policy) and the feature map ``phi(s, a)``.
"""

from __future__ import annotations

import contextlib
import math
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.utils import get_device
from torch import nn

from sb3_batchirl.common.activations import resolve_activation
from sb3_batchirl.common.preprocessing import flat_obs_dim
from sb3_batchirl.common.save_util import ModelFileError, load_archive, save_archive, space_from_dict, space_to_dict
from sb3_batchirl.common.training import torch_cpu_threads
from sb3_batchirl.common.type_aliases import DemoTensors
from sb3_batchirl.data.buffer import DemonstrationBuffer
from sb3_batchirl.features import StateActionFeatures
from sb3_batchirl.tril.policies import StateEncoder, TRILFeaturesExtractor, TRILNetwork, TRILPolicy

_Data = tuple[th.Tensor, th.Tensor, th.Tensor]  # observations, 0-based actions, normalised next observations


class TRIL:
    """Transition-Regularized Imitation Learning (Lee, Srinivasan & Doshi-Velez, IJCAI 2019).

    Paper: https://www.ijcai.org/proceedings/2019/0835.pdf (defaults from its Appendix Table 2).

    :param buffer: expert demonstrations (a ``DemonstrationBuffer``; a plain SB3 ``ReplayBuffer`` is converted)
    :param validation_buffer: held-out demonstrations for early stopping; None splits off
        ``validation_fraction`` of ``buffer`` by trajectory
    :param transition_weight: lambda, weight of the transition MSE; 0 gives unregularised imitation ("IL")
    :param learning_rate: Adam learning rate
    :param adam_eps: Adam epsilon
    :param batch_size: minibatch size
    :param max_steps: most gradient steps per :meth:`learn`
    :param eval_interval: gradient steps between validation evaluations
    :param patience: stop after this many evaluations in a row without a relative improvement of ``tol``
    :param tol: relative improvement of the validation loss that counts as progress (Table 2: 5e-3)
    :param hidden_sizes: trunk hidden layers
    :param features_dim: width of the feature layer ``phi(s)``
    :param activation: activation name (see ``sb3_batchirl.common.activations.ACTIVATIONS``)
    :param transition_hidden: width of the transition channel's hidden layer
    :param validation_fraction: share of trajectories split off when no validation buffer is given
    :param cpu_threads: torch intra-op threads while :meth:`learn` runs on CPU (restored afterwards); None
        keeps torch's setting. One is fastest for these small layers, and far faster on a loaded machine
    :param device: torch device, or "auto"
    :param seed: seeds the split, the weight initialisation and the minibatches; None draws fresh randomness
    :param verbose: 1 prints each evaluation

    After :meth:`learn`, ``history`` holds one dict per evaluation: ``step``, ``train_loss`` (the paper's loss
    averaged over the interval's minibatches), ``val_loss``, ``val_accuracy``, ``val_ce``, ``val_transition_mse``.
    """

    # The hyperparameters, set from the constructor's keywords (or a saved header) by _set_hyperparams.
    transition_weight: float
    learning_rate: float
    adam_eps: float
    batch_size: int
    max_steps: int
    eval_interval: int
    patience: int
    tol: float
    hidden_sizes: list[int]
    features_dim: int
    activation: str
    transition_hidden: int
    validation_fraction: float
    cpu_threads: int | None
    seed: int | None
    verbose: int
    _train_data: _Data | None
    _val_data: _Data | None

    def __init__(
        self,
        buffer: DemonstrationBuffer | ReplayBuffer,
        validation_buffer: DemonstrationBuffer | ReplayBuffer | None = None,
        *,
        transition_weight: float = 1.4,
        learning_rate: float = 3e-4,
        adam_eps: float = 1e-4,
        batch_size: int = 64,
        max_steps: int = 50_000,
        eval_interval: int = 500,
        patience: int = 5,
        tol: float = 5e-3,
        hidden_sizes: tuple[int, ...] | list[int] = (128, 128),
        features_dim: int = 64,
        activation: str = "tanh",
        transition_hidden: int = 128,
        validation_fraction: float = 0.3,
        cpu_threads: int | None = 1,
        device: th.device | str = "auto",
        seed: int | None = None,
        verbose: int = 0,
    ) -> None:
        # Every keyword is a hyperparameter; taking them from locals() keeps the saved header complete.
        hyperparams = {k: v for k, v in locals().items() if k not in ("self", "buffer", "validation_buffer")}
        self._set_hyperparams(hyperparams)
        train = _as_demo_buffer(buffer, "buffer")
        if validation_buffer is None:
            train, val = train.split((1.0 - self.validation_fraction, self.validation_fraction), seed=self.seed)
        else:
            val = _as_demo_buffer(validation_buffer, "validation_buffer")
            _check_same_spaces(train, val, "validation_buffer")
        self._build(train.observation_space, train.action_space)
        train_t, val_t = train.to_tensors(self.device), val.to_tensors(self.device)
        self.network.normalizer.fit(train_t.observations)
        self._train_data = self._prepare(train_t)
        self._val_data = self._prepare(val_t)
        # Unseeded runs draw the minibatch seed from torch's global RNG, so set_random_seed() still governs them.
        self._generator = th.Generator(device=self.device)
        self._generator.manual_seed(self.seed if self.seed is not None else int(th.randint(2**62, ()).item()))

    # ----- construction -------------------------------------------------------------------------
    def _set_hyperparams(self, hp: dict[str, Any]) -> None:
        hp["hidden_sizes"] = [int(h) for h in hp["hidden_sizes"]]
        resolve_activation(hp["activation"])  # fails early on an unknown name
        if not isinstance(hp["activation"], str):
            raise TypeError("activation must be a name (str) so the model can be saved")
        _check_hyperparams(hp)
        hp["device"] = str(hp["device"])
        self._hyperparams = hp
        for key, value in hp.items():
            setattr(self, key, value)
        self.device = get_device(hp["device"])

    def _build(self, observation_space: spaces.Space, action_space: spaces.Space) -> None:
        if not isinstance(action_space, spaces.Discrete):
            raise ValueError(f"TRIL needs a Discrete action space, got {action_space!r}")
        self.observation_space = observation_space
        self.action_space = action_space
        self.n_actions = int(action_space.n)
        self._action_start = int(action_space.start)
        seeded = th.random.fork_rng(devices=[]) if self.seed is not None else contextlib.nullcontext()
        with seeded:  # a local seed: identical initial weights without resetting the caller's global RNG
            if self.seed is not None:
                th.manual_seed(self.seed)
            self.network = TRILNetwork(flat_obs_dim(observation_space), self.n_actions, **self._network_kwargs())
        self.network.to(self.device)
        self.policy = TRILPolicy(observation_space, action_space, self.network)
        self.optimizer = _adam(self.network, self.learning_rate, self.adam_eps)
        self.history: list[dict[str, Any]] = []
        self.num_steps = 0
        self.best_step = 0
        self.stopped_early = False

    def _network_kwargs(self) -> dict[str, Any]:
        keys = ("hidden_sizes", "features_dim", "activation", "transition_hidden")
        return {key: self._hyperparams[key] for key in keys}

    @th.no_grad()
    def _prepare(self, data: DemoTensors) -> _Data:
        # The normaliser is fixed, so normalised targets and 0-based actions are computed once.
        actions = data.actions - self._action_start
        return data.observations, actions, self.network.normalizer(data.next_observations)

    # ----- training -----------------------------------------------------------------------------
    def _evaluate(self, data: _Data) -> dict[str, float]:
        metrics = self.network.evaluate(*data)
        return {
            "val_loss": metrics["ce"] + self.transition_weight * metrics["transition_mse"],
            **{f"val_{key}": value for key, value in metrics.items()},
        }

    def learn(self) -> TRIL:
        """Train for up to ``max_steps`` gradient steps, stop early on the validation loss, keep the best weights.

        :return: self
        :raises FloatingPointError: if the loss becomes NaN or infinite
        """
        if self._train_data is None or self._val_data is None:
            raise RuntimeError("this TRIL model was loaded without data; build TRIL(buffer) to train")
        self.stopped_early = False
        self.network.train()
        with torch_cpu_threads(self.cpu_threads, self.device):
            best_state = self._train_loop(self._train_data, self._val_data)
        if best_state is not None:
            self.network.load_state_dict(best_state)
        self.network.eval()
        return self

    def _train_loop(self, train: _Data, val: _Data) -> dict[str, th.Tensor] | None:
        """The gradient steps with early stopping; returns the state dict of the best evaluation."""
        obs, actions, targets = train
        losses = th.empty(self.eval_interval, device=self.device)  # filled in place: no per-step host sync
        best_loss, ref_loss, bad_evals, k = math.inf, math.inf, 0, 0
        best_state = None
        for i in range(1, self.max_steps + 1):
            idx = th.randint(len(obs), (self.batch_size,), generator=self._generator, device=self.device)
            loss, total = self.network.loss(obs[idx], actions[idx], targets[idx], self.transition_weight)
            self.optimizer.zero_grad(set_to_none=True)
            total.backward()
            self.optimizer.step()
            losses[k] = loss.detach()
            k += 1
            self.num_steps += 1
            if k < self.eval_interval and i < self.max_steps:
                continue
            val_loss = self._record(losses[:k], val)["val_loss"]
            k = 0
            if val_loss < best_loss:
                best_loss = val_loss
                self.best_step = self.num_steps
                best_state = {key: v.detach().clone() for key, v in self.network.state_dict().items()}
            if val_loss < ref_loss * (1.0 - self.tol):
                ref_loss, bad_evals = val_loss, 0
            else:
                bad_evals += 1
                if bad_evals >= self.patience:
                    self.stopped_early = True
                    break
        return best_state

    def _record(self, losses: th.Tensor, val: _Data) -> dict[str, Any]:
        finite = th.isfinite(losses)
        if not bool(finite.all()):
            first = self.num_steps - len(losses) + 1 + int(th.nonzero(~finite)[0, 0])
            raise FloatingPointError(f"TRIL: the training loss became {float(losses[~finite][0])} at step {first}")
        record = {"step": self.num_steps, "train_loss": float(losses.mean()), **self._evaluate(val)}
        if not math.isfinite(record["val_loss"]):
            raise FloatingPointError(f"TRIL: the validation loss became {record['val_loss']} at step {self.num_steps}")
        self.history.append(record)
        if self.verbose >= 1:
            print(f"TRIL step {self.num_steps}: " + ", ".join(f"{k} {v:.4f}" for k, v in record.items() if k != "step"))
        return record

    # ----- using the result ---------------------------------------------------------------------
    def predict(
        self,
        observation: np.ndarray,
        state: tuple[np.ndarray, ...] | None = None,
        episode_start: np.ndarray | None = None,
        deterministic: bool = True,
    ) -> tuple[np.ndarray, tuple[np.ndarray, ...] | None]:
        """SB3's ``predict`` for ``pi_0`` (greedy by default), so ``evaluate_policy(tril, env)`` works."""
        return self.policy.predict(observation, state, episode_start, deterministic)

    def action_probabilities(self, observations: np.ndarray) -> np.ndarray:
        """``pi_0(a | s)`` for raw observations: (B, n_actions) numpy array."""
        return self.policy.action_probabilities(observations)

    def transition_model(self) -> Callable[[np.ndarray, np.ndarray], np.ndarray]:
        """The transition channel's mean as a model for DSFN: raw observations (B, *obs_shape) and env actions (B,)
        -> predicted next observations, same shape (numpy in and out; Box observation spaces only).

        :raises ValueError: for a non-Box observation space, whose next observation a Gaussian cannot produce
        """
        if not isinstance(self.observation_space, spaces.Box):
            raise ValueError(f"a transition model needs a Box observation space, got {self.observation_space!r}")
        network, shape, start = self.network, self.observation_space.shape, self._action_start

        @th.no_grad()
        def model(observations: np.ndarray, actions: np.ndarray) -> np.ndarray:
            obs = th.as_tensor(np.asarray(observations, dtype=np.float32), device=self.device).reshape(len(actions), -1)
            acts = th.as_tensor(np.asarray(actions).reshape(-1) - start, device=self.device)
            mean, _ = network.transition(obs, acts)  # the normalised next state
            raw = mean * network.normalizer.std + network.normalizer.mean
            return raw.cpu().numpy().reshape(len(actions), *shape)

        return model

    def state_features(self) -> StateEncoder:
        """A frozen copy of the trunk: flattened observation tensor (B, obs_dim) -> ``phi(s)`` (B, features_dim)."""
        return self.network.encoder.frozen_copy()

    def feature_map(self, state_norm_bound: float | None = None) -> StateActionFeatures:
        """``phi(s, a) = concat(phi(s), onehot(a))`` scaled to norm <= 1, for the IRL loop.

        :param state_norm_bound: bound on ``||phi(s)||``; None uses ``sqrt(features_dim)`` for bounded
            activations (tanh); other activations need it given
        """
        state_norm_bound = state_norm_bound or self.network.encoder.norm_bound
        if state_norm_bound is None:
            raise ValueError(f"{self.activation!r} features are unbounded; pass state_norm_bound explicitly")
        return StateActionFeatures(self.state_features(), self.features_dim, self.n_actions, state_norm_bound)

    def features_extractor_kwargs(self, freeze: bool = True) -> dict[str, Any]:
        """``features_extractor_kwargs`` for :class:`~sb3_batchirl.tril.policies.TRILFeaturesExtractor`.

        :param freeze: keep the trunk fixed in the downstream algorithm (False fine-tunes it)
        """
        return TRILFeaturesExtractor.kwargs_from(self.network, freeze=freeze)

    def validation_accuracy(self, buffer: DemonstrationBuffer | ReplayBuffer) -> float:
        """Share of ``buffer``'s transitions where the greedy action of ``pi_0`` is the expert's."""
        demo = _as_demo_buffer(buffer, "buffer")
        _check_same_spaces(self, demo, "buffer")
        return self._evaluate(self._prepare(demo.to_tensors(self.device)))["val_accuracy"]

    # ----- files --------------------------------------------------------------------------------
    def save(self, path: str | Path) -> None:
        """Write the model (JSON header + network state dict, no pickle); ".zip" is added without a suffix."""
        header, tensors = self.archive_parts()
        save_archive(path, header, tensors)

    def archive_parts(self) -> tuple[dict[str, Any], dict[str, Any]]:
        """(JSON header, tensor entries) of this model, for :meth:`save` or for embedding in another archive."""
        header = {
            "kind": "TRIL",
            "hyperparams": self._hyperparams,
            "observation_space": space_to_dict(self.observation_space),
            "action_space": space_to_dict(self.action_space),
            "num_steps": self.num_steps,
            "best_step": self.best_step,
            "stopped_early": self.stopped_early,
            "history": self.history,
        }
        state = {key: v.detach().cpu() for key, v in self.network.state_dict().items()}
        return header, {"network": state}

    @classmethod
    def load(cls, path: str | Path, device: th.device | str = "auto") -> TRIL:
        """Read a model written by :meth:`save`; it predicts exactly as the saved one (it holds no data).

        :raises ModelFileError: for a missing, damaged, foreign or inconsistent file
        """
        header, tensors = load_archive(path, device=get_device(device), expected_kind="TRIL")
        return cls.from_archive_parts(header, tensors, device, source=str(path))

    @classmethod
    def from_archive_parts(
        cls, header: dict[str, Any], tensors: dict[str, Any], device: th.device | str = "auto", source: str = "file"
    ) -> TRIL:
        """Rebuild a model from :meth:`archive_parts` output (the inverse of that method)."""
        self = cls.__new__(cls)
        try:
            self._set_hyperparams({**header["hyperparams"], "device": str(device)})
            self._build(space_from_dict(header["observation_space"]), space_from_dict(header["action_space"]))
            self.network.load_state_dict(tensors["network"])
            self.num_steps = int(header["num_steps"])
            self.best_step = int(header["best_step"])
            self.stopped_early = bool(header["stopped_early"])
            self.history = list(header["history"])
        except (KeyError, TypeError, ValueError, RuntimeError) as err:
            raise ModelFileError(f"{source}: inconsistent TRIL model ({type(err).__name__}: {err})") from err
        self.network.eval()
        self._train_data = None
        self._val_data = None
        return self


def _is_int(value: Any, minimum: int) -> bool:
    return not isinstance(value, bool) and isinstance(value, int | np.integer) and bool(value >= minimum)


def _check_hyperparams(hp: dict[str, Any]) -> None:
    positive = ("batch_size", "max_steps", "eval_interval", "patience", "features_dim", "transition_hidden")
    ranges = {key: ("an integer >= 1", _is_int(hp[key], 1)) for key in positive}
    weight = hp["transition_weight"]
    ranges["transition_weight"] = ("finite and >= 0", math.isfinite(weight) and weight >= 0)
    ranges["learning_rate"] = ("> 0", hp["learning_rate"] > 0)
    ranges["adam_eps"] = ("> 0", hp["adam_eps"] > 0)
    ranges["tol"] = ("in [0, 1)", 0 <= hp["tol"] < 1)
    ranges["validation_fraction"] = ("in (0, 1)", 0 < hp["validation_fraction"] < 1)
    ranges["cpu_threads"] = ("None or an int >= 1", hp["cpu_threads"] is None or _is_int(hp["cpu_threads"], 1))
    ranges["seed"] = ("None or an int >= 0", hp["seed"] is None or _is_int(hp["seed"], 0))
    for key, (expected, ok) in ranges.items():
        if not ok:
            raise ValueError(f"{key} must be {expected}, got {hp[key]!r}")


def _adam(network: nn.Module, lr: float, eps: float) -> th.optim.Adam:
    # The fused kernel is one call per step instead of several per tensor: ~20% of a step at these sizes.
    try:
        return th.optim.Adam(network.parameters(), lr=lr, eps=eps, fused=True)
    except (RuntimeError, TypeError):  # a device or torch build without the fused kernel
        return th.optim.Adam(network.parameters(), lr=lr, eps=eps)


def _as_demo_buffer(buffer: Any, name: str) -> DemonstrationBuffer:
    if not isinstance(buffer, ReplayBuffer):
        raise TypeError(f"{name} must be a DemonstrationBuffer or an SB3 ReplayBuffer, got {type(buffer).__name__}")
    if not isinstance(buffer.action_space, spaces.Discrete):
        raise ValueError(f"TRIL needs a Discrete action space, but {name} has {buffer.action_space!r}")
    return buffer if isinstance(buffer, DemonstrationBuffer) else DemonstrationBuffer.from_replay_buffer(buffer)


def _check_same_spaces(reference: Any, other: DemonstrationBuffer, name: str) -> None:
    if reference.observation_space != other.observation_space or reference.action_space != other.action_space:
        raise ValueError(
            f"{name} has spaces {other.observation_space} / {other.action_space}, but the model uses "
            f"{reference.observation_space} / {reference.action_space}"
        )
