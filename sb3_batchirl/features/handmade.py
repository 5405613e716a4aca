"""The hand-made state bases of the baselines (LSTD-mu, SCIRL, ``BatchIRL(features="handmade")``).

The paper gives LSTD-mu and SCIRL fixed, hand-made features instead of TRIL's learned ``phi(s)``: random
Fourier features for CartPole and Acrobot, a grid of Gaussian kernels for MountainCar. The basis of each env id
comes from :data:`HANDMADE_BASES`, which a user can extend (:func:`register_handmade_basis`).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import TYPE_CHECKING, Any

import torch as th
from gymnasium import spaces

from sb3_batchirl.features.base import ProductStateActionFeatures, SavedStateFeatures, register_state_features

if TYPE_CHECKING:
    from sb3_batchirl.data.buffer import DemonstrationBuffer

#: The paper's random-Fourier mixture for CartPole and Acrobot: 25 components at each of these RBF gammas.
RFF_GAMMAS: tuple[float, ...] = (0.1, 0.5, 1.0, 5.0)


@register_state_features
class RandomFourierStateFeatures(SavedStateFeatures):
    """Random Fourier features (Rahimi & Recht, 2007) of a mixture of RBF kernels, on standardised states.

    For one kernel ``k(x, y) = exp(-gamma ||x - y||^2)`` the features ``sqrt(2 / D) cos(W x + b)`` with
    ``W ~ N(0, 2 gamma I)`` and ``b ~ U(0, 2 pi)`` satisfy ``E[phi(x) . phi(y)] = k(x, y)``. Blocks of
    ``n_per_gamma`` components at several gammas, all scaled by ``sqrt(2 / D)`` with ``D`` the total, give
    ``phi(x) . phi(y) ~ mean_gamma k_gamma(x, y)``: a multi-scale kernel. ``||phi(x)||^2 <= 2`` always.

    :param mean: (obs_dim,) mean of the flattened training observations
    :param std: (obs_dim,) their standard deviation; entries below 1e-8 count as 1 (constant inputs)
    :param gammas: RBF kernel gammas, one block each
    :param n_per_gamma: components per gamma (the paper: 25, so 100 in all)
    :param seed: seeds ``W`` and ``b`` (a private torch generator, so global RNG state is untouched)
    """

    kind = "random_fourier"
    weight: th.Tensor
    bias: th.Tensor
    mean: th.Tensor
    std: th.Tensor

    def __init__(
        self,
        mean: th.Tensor,
        std: th.Tensor,
        gammas: tuple[float, ...] = RFF_GAMMAS,
        n_per_gamma: int = 25,
        seed: int = 0,
    ) -> None:
        super().__init__()
        mean = th.as_tensor(mean, dtype=th.float32).reshape(-1)
        std = th.as_tensor(std, dtype=th.float32).reshape(-1)
        if mean.shape != std.shape or not all(g > 0 for g in gammas) or n_per_gamma < 1 or not gammas:
            raise ValueError("need mean and std of one shape, positive gammas and n_per_gamma >= 1")
        gen = th.Generator().manual_seed(int(seed))
        obs_dim = mean.numel()
        self.n_features = len(gammas) * n_per_gamma
        # W ~ N(0, 2 gamma I) per block: the spectral density of exp(-gamma ||x - y||^2).
        scales = th.cat([th.full((n_per_gamma,), math.sqrt(2.0 * g)) for g in gammas])
        self.register_buffer("weight", th.randn(self.n_features, obs_dim, generator=gen) * scales[:, None])
        self.register_buffer("bias", th.rand(self.n_features, generator=gen) * 2.0 * math.pi)
        self.register_buffer("mean", mean)
        self.register_buffer("std", th.where(std < 1e-8, th.ones_like(std), std))
        self.gammas = tuple(float(g) for g in gammas)
        self.n_per_gamma = int(n_per_gamma)
        self.seed = int(seed)
        self.norm_bound = math.sqrt(2.0)  # sum of D terms (2 / D) cos^2 <= 2

    def config(self) -> dict[str, Any]:
        """``obs_dim``, ``gammas``, ``n_per_gamma`` and ``seed`` (the statistics and draws are tensors)."""
        return {
            "obs_dim": self.mean.numel(),
            "gammas": list(self.gammas),
            "n_per_gamma": self.n_per_gamma,
            "seed": self.seed,
        }

    @classmethod
    def state_shapes(cls, config: dict[str, Any]) -> dict[str, tuple[int, ...]]:
        """``weight`` (D, obs_dim), ``bias`` (D,), ``mean`` and ``std`` (obs_dim,)."""
        n, obs_dim = len(config["gammas"]) * int(config["n_per_gamma"]), int(config["obs_dim"])
        return {"weight": (n, obs_dim), "bias": (n,), "mean": (obs_dim,), "std": (obs_dim,)}

    @classmethod
    def from_config(cls, config: dict[str, Any]) -> RandomFourierStateFeatures:
        """The skeleton of :meth:`config`'s module (zero mean, unit std until the saved tensors load)."""
        obs_dim = int(config["obs_dim"])
        gammas = tuple(float(g) for g in config["gammas"])
        return cls(th.zeros(obs_dim), th.ones(obs_dim), gammas, int(config["n_per_gamma"]), int(config["seed"]))

    @classmethod
    def from_buffer(cls, buffer: DemonstrationBuffer, **kwargs: object) -> RandomFourierStateFeatures:
        """Fit the standardisation to a buffer's flattened observations ``s`` (keyword arguments as ``__init__``)."""
        obs = buffer.to_tensors("cpu").observations.double()
        return cls(obs.mean(dim=0).float(), obs.std(dim=0, unbiased=False).float(), **kwargs)  # type: ignore[arg-type]

    def forward(self, observations: th.Tensor) -> th.Tensor:
        """(B, obs_dim) flattened observations -> (B, n_features), in the input's floating dtype."""
        dtype = observations.dtype if observations.is_floating_point() else th.float32
        x = (observations.to(dtype) - self.mean.to(dtype)) / self.std.to(dtype)
        proj = x @ self.weight.to(dtype).T + self.bias.to(dtype)
        return math.sqrt(2.0 / self.n_features) * th.cos(proj)


def _theta_bound(spacing_over_width: float, terms: int = 50) -> float:
    """``max_x sum_j exp(-((x - c_j) / sigma)^2)`` over an infinite grid ``c_j = j h``: attained at ``x = c_0``.

    By Poisson summation the sum is periodic in ``x`` with positive Fourier coefficients, so its maximum is
    at a grid point; a finite grid only drops terms. Hence this bounds each factor of ``||phi||^2`` below.
    """
    return 1.0 + 2.0 * sum(math.exp(-((m * spacing_over_width) ** 2)) for m in range(1, terms))


@register_state_features
class GaussianKernelStateFeatures(SavedStateFeatures):
    """Gaussian kernels on a regular grid over a bounded box: the paper's MountainCar basis (5 x 5 = 25).

    ``phi_k(s) = exp(-0.5 sum_d ((s_d - c_kd) / sigma_d)^2)`` with centres ``c_k`` on an ``n_per_dim``-point
    grid per dimension from ``low`` to ``high`` and ``sigma_d = width_scale * (high_d - low_d) / (n_per_dim - 1)``
    (the grid spacing; the paper does not give its widths). ``norm_bound`` is exact-or-above: the kernel is a
    product over dimensions, so ``||phi||^2`` factorises into per-dimension sums bounded by :func:`_theta_bound`.

    :param low: (obs_dim,) lower corner of the box (e.g. the observation space's ``low``)
    :param high: (obs_dim,) upper corner
    :param n_per_dim: grid points per dimension (>= 2)
    :param width_scale: kernel width in units of the grid spacing
    """

    kind = "gaussian_grid"
    centres: th.Tensor
    sigma: th.Tensor

    def __init__(self, low: th.Tensor, high: th.Tensor, n_per_dim: int = 5, width_scale: float = 1.0) -> None:
        super().__init__()
        low = th.as_tensor(low, dtype=th.float64).reshape(-1)
        high = th.as_tensor(high, dtype=th.float64).reshape(-1)
        if n_per_dim < 2 or not width_scale > 0 or low.shape != high.shape:
            raise ValueError("need n_per_dim >= 2, width_scale > 0 and low, high of one shape")
        if not bool(th.all(th.isfinite(low) & th.isfinite(high) & (high > low))):
            raise ValueError("the box must be finite with high > low in every dimension")
        axes = [th.linspace(float(lo), float(hi), n_per_dim, dtype=th.float64) for lo, hi in zip(low, high)]
        # Centres in row-major order over the grid: the first dimension varies slowest.
        centres = th.stack([g.reshape(-1) for g in th.meshgrid(*axes, indexing="ij")], dim=1)
        self.register_buffer("centres", centres.float())
        self.register_buffer("sigma", (width_scale * (high - low) / (n_per_dim - 1)).float())
        self.n_features = centres.shape[0]
        self.norm_bound = math.sqrt(_theta_bound(1.0 / width_scale) ** low.numel())
        self.low = low.tolist()
        self.high = high.tolist()
        self.n_per_dim = int(n_per_dim)
        self.width_scale = float(width_scale)

    def config(self) -> dict[str, Any]:
        """The box ``low``, ``high``, ``n_per_dim`` and ``width_scale``."""
        return {"low": self.low, "high": self.high, "n_per_dim": self.n_per_dim, "width_scale": self.width_scale}

    @classmethod
    def state_shapes(cls, config: dict[str, Any]) -> dict[str, tuple[int, ...]]:
        """``centres`` (n_per_dim ** obs_dim, obs_dim) and ``sigma`` (obs_dim,)."""
        obs_dim, n_per_dim = len(config["low"]), int(config["n_per_dim"])
        if not 1 <= obs_dim <= 16 or not 2 <= n_per_dim <= 2**20:  # a grid in more dimensions does not fit memory
            raise ValueError(f"a Gaussian grid needs 1 to 16 dimensions and 2 to 2**20 points each, got {config}")
        return {"centres": (n_per_dim**obs_dim, obs_dim), "sigma": (obs_dim,)}

    @classmethod
    def from_config(cls, config: dict[str, Any]) -> GaussianKernelStateFeatures:
        """The grid of :meth:`config` (its saved tensors then load over the same values)."""
        low, high = th.tensor(config["low"], dtype=th.float64), th.tensor(config["high"], dtype=th.float64)
        return cls(low, high, int(config["n_per_dim"]), float(config["width_scale"]))

    @classmethod
    def from_space(cls, space: spaces.Box, **kwargs: float) -> GaussianKernelStateFeatures:
        """A grid over a bounded ``Box`` observation space (keyword arguments as ``__init__``)."""
        if not isinstance(space, spaces.Box) or not space.is_bounded():
            raise ValueError(f"Gaussian kernels need a bounded Box observation space, got {space}")
        return cls(th.as_tensor(space.low).reshape(-1), th.as_tensor(space.high).reshape(-1), **kwargs)  # type: ignore[arg-type]

    def forward(self, observations: th.Tensor) -> th.Tensor:
        """(B, obs_dim) observations -> (B, n_features) kernel values in ``(0, 1]``."""
        dtype = observations.dtype if observations.is_floating_point() else th.float32
        z = (observations.to(dtype)[:, None, :] - self.centres.to(dtype)) / self.sigma.to(dtype)
        return th.exp(-0.5 * (z**2).sum(dim=2))


#: ``builder(observation_space, buffer, seed) -> state basis``: one hand-made basis, fitted to an env's space and
#: its training demonstrations (None when only the space is known).
HandmadeBasis = Callable[[spaces.Space, "DemonstrationBuffer | None", int], SavedStateFeatures]


def gaussian_grid_basis(space: spaces.Space, buffer: DemonstrationBuffer | None, seed: int) -> SavedStateFeatures:
    """The paper's MountainCar basis: 25 Gaussian kernels on a 5 x 5 grid over the bounded observation box."""
    if not isinstance(space, spaces.Box):
        raise ValueError(f"Gaussian kernels need a bounded Box observation space, got {space}")
    return GaussianKernelStateFeatures.from_space(space)


def random_fourier_basis(space: spaces.Space, buffer: DemonstrationBuffer | None, seed: int) -> SavedStateFeatures:
    """The paper's CartPole and Acrobot basis: 100 random Fourier RBF features on standardised states."""
    if buffer is None:
        raise ValueError("random Fourier features standardise states with the training data: pass buffer")
    return RandomFourierStateFeatures.from_buffer(buffer, seed=seed)


#: The hand-made basis of each env id (exact ids); other ids get :func:`random_fourier_basis`. Extend it with
#: :func:`register_handmade_basis`: the feature map then records its basis, so saved models need no entry.
HANDMADE_BASES: dict[str, HandmadeBasis] = {
    "MountainCar-v0": gaussian_grid_basis,
    "CartPole-v1": random_fourier_basis,
    "Acrobot-v1": random_fourier_basis,
}


def register_handmade_basis(env_id: str, builder: HandmadeBasis) -> None:
    """Use ``builder`` for ``env_id``'s hand-made features (``features="handmade"``, LSTD-mu, SCIRL).

    :param env_id: the exact gymnasium id that demonstrations name
    :param builder: ``(observation_space, buffer, seed) -> state basis``; the basis must be a registered
        :class:`SavedStateFeatures` for models using it to be saved
    """
    if not isinstance(env_id, str) or not callable(builder):
        raise TypeError("register_handmade_basis(env_id: str, builder: callable)")
    HANDMADE_BASES[env_id] = builder


def check_handmade_env(env_id: str | None) -> None:
    """The hand-made features are chosen by env id and read its observation space: the id must be one gymnasium knows.

    :raises ValueError: for data without an env id, or an id gymnasium cannot make
    """
    import gymnasium as gym

    if env_id is None:
        raise ValueError("hand-made features need demonstrations that name their env id")
    try:
        gym.spec(env_id)
    except gym.error.Error as err:
        raise ValueError(
            f"hand-made features for env id {env_id!r}: gymnasium does not know it ({err}); import the package that "
            "registers it first, or use features='tril'"
        ) from None


def handmade_feature_map(
    env_id_or_space: str | spaces.Space,
    buffer: DemonstrationBuffer | None = None,
    seed: int = 0,
    n_actions: int | None = None,
) -> ProductStateActionFeatures:
    """The paper's hand-made baseline features for an env: a state basis times ``onehot(a)``.

    An env id takes its basis from :data:`HANDMADE_BASES`: ``MountainCar-v0`` gets 25 Gaussian kernels on a
    5 x 5 grid over the env's observation box (75 dims with 3 actions); every other id (CartPole-v1,
    Acrobot-v1 in the paper) 100 random Fourier RBF features (25 at each gamma in :data:`RFF_GAMMAS`) on states
    standardised with ``buffer``'s statistics. Given a space instead of an id, a bounded ``Box`` of at most 2
    dimensions gets the Gaussian grid and anything else the random features.

    :param env_id_or_space: a gymnasium id (made once to read its observation space) or an observation space
    :param buffer: the training demonstrations: standardisation of the random features and ``n_actions``
    :param seed: seeds the random features
    :param n_actions: number of actions when no buffer is given
    """
    if isinstance(env_id_or_space, str):
        import gymnasium as gym

        check_handmade_env(env_id_or_space)
        env = gym.make(env_id_or_space)
        space = env.observation_space
        env_actions = getattr(env.action_space, "n", None)
        env.close()
        builder = HANDMADE_BASES.get(env_id_or_space, random_fourier_basis)
    else:
        space = env_id_or_space
        env_actions = None
        small_box = isinstance(space, spaces.Box) and space.is_bounded() and 1 <= space.shape[0] <= 2
        builder = gaussian_grid_basis if small_box else random_fourier_basis
    n_act = buffer.n_actions if buffer is not None else (n_actions if n_actions is not None else env_actions)
    if n_act is None:
        raise ValueError("pass a buffer (or n_actions) so the number of actions is known")
    state = builder(space, buffer, seed)
    if state.norm_bound is None:
        raise ValueError(f"the hand-made basis {type(state).__name__} of {env_id_or_space} has no norm bound")
    return ProductStateActionFeatures(state, state.n_features, int(n_act), state.norm_bound)
