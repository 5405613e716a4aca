"""``phi(s, a)`` from a state basis ``phi(s)``, and feature maps that say what they are.

:meth:`StateActionFeatures.config` gives a map's layout and its state basis's kind and constructor arguments
(JSON data); :func:`feature_map_from_config` rebuilds the map from that and its ``state_dict`` alone, with no env
id or data. The state bases a file can name are registered by kind (:func:`register_state_features`).
"""

from __future__ import annotations

import math
from typing import Any, ClassVar, TypeVar

import torch as th
from torch import nn

SavedStateFeaturesT = TypeVar("SavedStateFeaturesT", bound="SavedStateFeatures")


class SavedStateFeatures(nn.Module):
    """A state basis ``phi(s)`` that a model file can name: a ``kind`` and JSON-able constructor arguments.

    Subclasses set :attr:`kind`, ``n_features`` and ``norm_bound``, implement :meth:`config`,
    :meth:`state_shapes` and :meth:`from_config`, and are registered with :func:`register_state_features`.
    """

    kind: ClassVar[str]
    n_features: int
    norm_bound: float | None

    def config(self) -> dict[str, Any]:
        """The JSON-able arguments that :meth:`from_config` rebuilds this module's skeleton from."""
        raise NotImplementedError

    @classmethod
    def state_shapes(cls, config: dict[str, Any]) -> dict[str, tuple[int, ...]]:
        """The ``state_dict`` shapes that ``config`` implies, found without building anything (so a file whose
        header and tensors disagree is refused before a crafted size can allocate memory)."""
        raise NotImplementedError

    @classmethod
    def from_config(cls: type[SavedStateFeaturesT], config: dict[str, Any]) -> SavedStateFeaturesT:
        """A module of this kind whose ``state_dict`` then loads the saved tensors."""
        raise NotImplementedError


#: State bases by kind, as model files name them (``"tril_encoder"`` is registered by ``sb3_batchirl.tril``).
STATE_FEATURES: dict[str, type[SavedStateFeatures]] = {}
StateFeaturesClass = TypeVar("StateFeaturesClass", bound=type[SavedStateFeatures])


def register_state_features(cls: StateFeaturesClass) -> StateFeaturesClass:
    """Class decorator: let model files name ``cls`` by its ``kind`` (refusing a kind taken by another class)."""
    if STATE_FEATURES.get(cls.kind, cls) is not cls:
        raise ValueError(f"state-feature kind {cls.kind!r} is taken by {STATE_FEATURES[cls.kind].__qualname__}")
    STATE_FEATURES[cls.kind] = cls
    return cls


class StateActionFeatures(nn.Module):
    """``phi(s, a)`` from a state feature module, for ``n_actions`` discrete actions.

    :param state_features: maps a batch of flattened, preprocessed observations (B, obs_dim) to
        (B, state_dim) state features ``phi(s)``; frozen here (IRL treats phi as fixed)
    :param state_dim: width of ``phi(s)``
    :param n_actions: number of discrete actions
    :param state_norm_bound: an upper bound on ``||phi(s)||_2`` (``sqrt(state_dim)`` for tanh units)
    """

    #: how ``phi(s)`` and the action combine, as :meth:`config` records it
    layout: ClassVar[str] = "concat"

    def __init__(self, state_features: nn.Module, state_dim: int, n_actions: int, state_norm_bound: float) -> None:
        super().__init__()
        if state_dim < 1 or n_actions < 1 or not state_norm_bound > 0:
            raise ValueError("state_dim and n_actions must be >= 1 and state_norm_bound > 0")
        self.state_features = state_features
        for param in self.state_features.parameters():
            param.requires_grad_(False)
        self.state_dim = state_dim
        self.n_actions = n_actions
        self.state_norm_bound = float(state_norm_bound)
        self.scale = 1.0 / math.sqrt(state_norm_bound**2 + 1.0)

    @property
    def dim(self) -> int:
        """Width ``d`` of ``phi(s, a)``."""
        return self.state_dim + self.n_actions

    def config(self) -> dict[str, Any]:
        """What this map is, as JSON data: :func:`feature_map_from_config` rebuilds it from this and its tensors.

        :raises TypeError: if the state basis is not a registered :class:`SavedStateFeatures`
        """
        basis = self.state_features
        if not isinstance(basis, SavedStateFeatures) or STATE_FEATURES.get(basis.kind) is not type(basis):
            raise TypeError(
                f"a {type(basis).__name__} state basis cannot be saved by kind: subclass SavedStateFeatures and "
                "register it with sb3_batchirl.features.register_state_features"
            )
        return {
            "layout": self.layout,
            "state_dim": self.state_dim,
            "n_actions": self.n_actions,
            "state_norm_bound": self.state_norm_bound,
            "state_features": {"kind": basis.kind, **basis.config()},
        }

    @th.no_grad()
    def state(self, observations: th.Tensor) -> th.Tensor:
        """Scaled state part: (B, state_dim)."""
        return self.state_features(observations) * self.scale

    @th.no_grad()
    def forward(self, observations: th.Tensor, actions: th.Tensor) -> th.Tensor:
        """``phi(s, a)`` for paired observations (B, obs_dim) and actions (B,): (B, d)."""
        onehot = nn.functional.one_hot(actions.long(), self.n_actions).to(observations.dtype)
        return th.cat([self.state(observations), onehot * self.scale], dim=1)

    @th.no_grad()
    def all_actions(self, observations: th.Tensor) -> th.Tensor:
        """``phi(s, a)`` for every action: (B, n_actions, d)."""
        state = self.state(observations)
        batch = state.shape[0]
        eye = th.eye(self.n_actions, dtype=state.dtype, device=state.device) * self.scale
        return th.cat([state.unsqueeze(1).expand(batch, self.n_actions, -1), eye.expand(batch, -1, -1)], dim=2)

    @th.no_grad()
    def expected(self, observations: th.Tensor, action_probs: th.Tensor) -> th.Tensor:
        """``E_{a ~ pi(s)} phi(s, a)`` given (B, n_actions) probabilities: (B, d)."""
        return th.cat([self.state(observations), action_probs.to(observations.dtype) * self.scale], dim=1)


class ProductStateActionFeatures(StateActionFeatures):
    """``phi(s, a) = phi(s) (x) onehot(a)``: a copy of ``phi(s)`` per action, as the baselines' papers use.

    Entry ``a * state_dim + j`` holds ``phi_j(s)`` when the action is ``a`` and 0 otherwise, so a linear
    function of ``phi(s, a)`` is a separate linear function of ``phi(s)`` per action (tabular one-hot
    ``(s, a)`` features when ``phi(s)`` is one-hot). ``||phi(s, a)|| = ||phi(s)||``, so the constant scale is
    ``1 / state_norm_bound``. Same interface as :class:`StateActionFeatures`; only the layout differs.

    :param state_features: maps (B, obs_dim) flattened observations to (B, state_dim); frozen here
    :param state_dim: width of ``phi(s)``
    :param n_actions: number of discrete actions
    :param state_norm_bound: an upper bound on ``||phi(s)||_2``
    """

    layout = "product"

    def __init__(self, state_features: nn.Module, state_dim: int, n_actions: int, state_norm_bound: float) -> None:
        super().__init__(state_features, state_dim, n_actions, state_norm_bound)
        self.scale = 1.0 / float(state_norm_bound)

    @property
    def dim(self) -> int:
        """Width ``d = state_dim * n_actions`` of ``phi(s, a)``."""
        return self.state_dim * self.n_actions

    @th.no_grad()
    def expected(self, observations: th.Tensor, action_probs: th.Tensor) -> th.Tensor:
        """``E_{a ~ pi(s)} phi(s, a) = pi(. | s) (x) phi(s)``: (B, d)."""
        state = self.state(observations)
        return (action_probs.to(state.dtype)[:, :, None] * state[:, None, :]).reshape(state.shape[0], -1)

    @th.no_grad()
    def forward(self, observations: th.Tensor, actions: th.Tensor) -> th.Tensor:
        """``phi(s, a)`` for paired observations (B, obs_dim) and actions (B,): (B, d)."""
        return self.expected(observations, nn.functional.one_hot(actions.long(), self.n_actions))

    @th.no_grad()
    def all_actions(self, observations: th.Tensor) -> th.Tensor:
        """``phi(s, a)`` for every action: (B, n_actions, d)."""
        state = self.state(observations)
        eye = th.eye(self.n_actions, dtype=state.dtype, device=state.device)
        out = eye[None, :, :, None] * state[:, None, None, :]  # (B, A, A, state_dim): block a of row a
        return out.reshape(state.shape[0], self.n_actions, -1)


# ----- rebuilding a saved feature map ----------------------------------------------------------------
LAYOUTS: dict[str, type[StateActionFeatures]] = {
    StateActionFeatures.layout: StateActionFeatures,
    ProductStateActionFeatures.layout: ProductStateActionFeatures,
}


def feature_map_from_config(config: Any, state: dict[str, th.Tensor]) -> StateActionFeatures:
    """Rebuild a feature map from its :meth:`~StateActionFeatures.config` and ``state_dict`` (nothing else).

    The config is checked against the tensors' shapes before anything is built, so a crafted file is refused
    rather than allocating what its header claims.

    :param config: JSON data written by :meth:`StateActionFeatures.config`
    :param state: the map's ``state_dict``
    :raises ValueError: an unknown layout or state-feature kind, or a config that does not fit the tensors
    """
    basis_config = config.get("state_features") if isinstance(config, dict) else None
    if not isinstance(basis_config, dict) or config.get("layout") not in LAYOUTS:
        raise ValueError(f"not a feature-map config (layouts {sorted(LAYOUTS)}): {str(config)[:200]}")
    kind = basis_config.get("kind")
    if kind not in STATE_FEATURES:
        raise ValueError(
            f"unknown state-feature kind {kind!r} (known: {sorted(STATE_FEATURES)}); import the module that "
            "registers it (sb3_batchirl.features.register_state_features) before loading"
        )
    basis_cls = STATE_FEATURES[kind]
    arguments = {k: v for k, v in basis_config.items() if k != "kind"}
    prefix = "state_features."
    saved = {k.removeprefix(prefix): tuple(v.shape) for k, v in state.items() if k.startswith(prefix)}
    expected = basis_cls.state_shapes(arguments)
    if saved != expected:
        raise ValueError(f"the {kind} config implies tensors {expected}, the file holds {saved}")
    basis = basis_cls.from_config(arguments)
    state_dim, n_actions = config.get("state_dim"), config.get("n_actions")
    if state_dim != basis.n_features or not isinstance(n_actions, int) or isinstance(n_actions, bool):
        raise ValueError(f"state_dim {state_dim!r} is not the basis width {basis.n_features}, or bad n_actions")
    bound = config.get("state_norm_bound")
    if isinstance(bound, bool) or not isinstance(bound, int | float) or not math.isfinite(bound):
        raise ValueError(f"state_norm_bound must be a finite number, got {bound!r}")
    feature_map = LAYOUTS[config["layout"]](basis, basis.n_features, n_actions, float(bound))
    feature_map.load_state_dict(state)
    return feature_map
