"""State-action features ``phi(s, a) = concat(phi(s), onehot(a))``, scaled so ``||phi(s, a)||_2 <= 1``.

The paper's max-margin analysis needs ``||phi|| <= 1`` (and ``||w|| <= 1``). We scale by a
constant rather than normalising each sample, so the reward ``w . phi(s, a)`` stays linear in the
underlying state features: with ``||phi(s)|| <= B`` the constant ``1 / sqrt(B^2 + 1)`` suffices.
"""

from __future__ import annotations

import math

import torch as th
from torch import nn


class StateActionFeatures(nn.Module):
    """``phi(s, a)`` from a state feature module, for ``n_actions`` discrete actions.

    :param state_features: maps a batch of flattened, preprocessed observations (B, obs_dim) to
        (B, state_dim) state features ``phi(s)``; frozen here (IRL treats phi as fixed)
    :param state_dim: width of ``phi(s)``
    :param n_actions: number of discrete actions
    :param state_norm_bound: an upper bound on ``||phi(s)||_2`` (``sqrt(state_dim)`` for tanh units)
    """

    def __init__(self, state_features: nn.Module, state_dim: int, n_actions: int, state_norm_bound: float) -> None:
        super().__init__()
        if state_dim < 1 or n_actions < 1 or not state_norm_bound > 0:
            raise ValueError("state_dim and n_actions must be >= 1 and state_norm_bound > 0")
        self.state_features = state_features
        for param in self.state_features.parameters():
            param.requires_grad_(False)
        self.state_dim = state_dim
        self.n_actions = n_actions
        self.scale = 1.0 / math.sqrt(state_norm_bound**2 + 1.0)

    @property
    def dim(self) -> int:
        """Width ``d`` of ``phi(s, a)``."""
        return self.state_dim + self.n_actions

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


# ----- hand-made bases of the baselines (LSTD-mu, SCIRL) -----------------------------------------
# The paper gives LSTD-mu and SCIRL fixed, hand-made features instead of TRIL's learned phi(s). This section
# is appended to the module, hence its own imports here.

from typing import TYPE_CHECKING  # noqa: E402

from gymnasium import spaces  # noqa: E402

if TYPE_CHECKING:
    from sb3_batchirl.data.buffer import DemonstrationBuffer

#: The paper's random-Fourier mixture for CartPole and Acrobot: 25 components at each of these RBF gammas.
RFF_GAMMAS: tuple[float, ...] = (0.1, 0.5, 1.0, 5.0)


class RandomFourierStateFeatures(nn.Module):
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
        mean, std = th.as_tensor(mean, dtype=th.float32).reshape(-1), th.as_tensor(std, dtype=th.float32).reshape(-1)
        if mean.shape != std.shape or not all(g > 0 for g in gammas) or n_per_gamma < 1 or not gammas:
            raise ValueError("need mean and std of one shape, positive gammas and n_per_gamma >= 1")
        gen = th.Generator().manual_seed(int(seed))
        obs_dim, self.n_features = mean.numel(), len(gammas) * n_per_gamma
        # W ~ N(0, 2 gamma I) per block: the spectral density of exp(-gamma ||x - y||^2).
        scales = th.cat([th.full((n_per_gamma,), math.sqrt(2.0 * g)) for g in gammas])
        self.register_buffer("weight", th.randn(self.n_features, obs_dim, generator=gen) * scales[:, None])
        self.register_buffer("bias", th.rand(self.n_features, generator=gen) * 2.0 * math.pi)
        self.register_buffer("mean", mean)
        self.register_buffer("std", th.where(std < 1e-8, th.ones_like(std), std))
        self.gammas, self.seed = tuple(float(g) for g in gammas), int(seed)
        self.norm_bound = math.sqrt(2.0)  # sum of D terms (2 / D) cos^2 <= 2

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


class GaussianKernelStateFeatures(nn.Module):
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

    centres: th.Tensor
    sigma: th.Tensor

    def __init__(self, low: th.Tensor, high: th.Tensor, n_per_dim: int = 5, width_scale: float = 1.0) -> None:
        super().__init__()
        low, high = th.as_tensor(low, dtype=th.float64).reshape(-1), th.as_tensor(high, dtype=th.float64).reshape(-1)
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

    ``MountainCar*`` ids get 25 Gaussian kernels on a 5 x 5 grid over the env's observation box (75 dims
    with 3 actions); every other id (CartPole-v1, Acrobot-v1 in the paper) gets 100 random Fourier RBF
    features (25 at each gamma in :data:`RFF_GAMMAS`) on states standardised with ``buffer``'s statistics.
    Given a space instead of an id, a bounded ``Box`` of at most 2 dimensions gets the Gaussian grid and
    anything else the random features.

    :param env_id_or_space: a gymnasium id (made once to read its observation space) or an observation space
    :param buffer: the training demonstrations: standardisation of the random features and ``n_actions``
    :param seed: seeds the random features
    :param n_actions: number of actions when no buffer is given
    """
    if isinstance(env_id_or_space, str):
        import gymnasium as gym

        check_handmade_env(env_id_or_space)
        env = gym.make(env_id_or_space)
        space, env_actions = env.observation_space, getattr(env.action_space, "n", None)
        env.close()
        gaussian = env_id_or_space.startswith("MountainCar")
    else:
        space, env_actions = env_id_or_space, None
        gaussian = isinstance(space, spaces.Box) and space.is_bounded() and 1 <= space.shape[0] <= 2
    n_act = buffer.n_actions if buffer is not None else (n_actions if n_actions is not None else env_actions)
    if n_act is None:
        raise ValueError("pass a buffer (or n_actions) so the number of actions is known")
    state: RandomFourierStateFeatures | GaussianKernelStateFeatures
    if gaussian:
        assert isinstance(space, spaces.Box)
        state = GaussianKernelStateFeatures.from_space(space)
    elif buffer is None:
        raise ValueError("random Fourier features standardise states with the training data: pass buffer")
    else:
        state = RandomFourierStateFeatures.from_buffer(buffer, seed=seed)
    return ProductStateActionFeatures(state, state.n_features, int(n_act), state.norm_bound)
