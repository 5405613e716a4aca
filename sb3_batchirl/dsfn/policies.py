"""The successor-feature network of DSFN and the tensor maths of its targets.

``mu(s, a; theta)`` is read from a single forward pass as ``net(s)[a]``, all ``d`` feature dimensions at
once (the paper's "system of d TD problems" sharing one trunk). Observations are standardised with the
training data's mean and standard deviation (Appendix Table 2: "state normaliser: yes"), stored as buffers
so they travel with the weights. The module also holds what the network is trained on: the transitions as
resident tensors, the feasible box of ``mu``, the tree-backup recursion along the data's trajectories and the
support regulariser.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np
import torch as th
from torch import nn

from sb3_batchirl.data.buffer import DemonstrationBuffer

__all__ = [
    "FeatureMap",
    "SuccessorFeatureNetwork",
    "TransitionTensors",
    "feasible_box",
    "feature_range",
    "reverse_linear_scan",
    "support_loss",
    "transition_tensors",
    "tree_backup_targets",
]

_MIN_STD = 1e-6  # a constant input column (a one-hot state never visited) must not divide by zero


class FeatureMap(Protocol):
    """What DSFN needs from ``phi``: the interface of :class:`~sb3_batchirl.features.StateActionFeatures`."""

    @property
    def dim(self) -> int: ...

    def __call__(self, observations: th.Tensor, actions: th.Tensor) -> th.Tensor: ...

    def all_actions(self, observations: th.Tensor) -> th.Tensor: ...

    def expected(self, observations: th.Tensor, action_probs: th.Tensor) -> th.Tensor: ...

    def to(self, device: th.device) -> Any: ...


class SuccessorFeatureNetwork(nn.Module):
    """MLP ``s -> (n_actions, feature_dim)`` with a built-in observation normaliser.

    :param obs_dim: width of a flattened, preprocessed observation
    :param n_actions: number of discrete actions
    :param feature_dim: width ``d`` of ``phi(s, a)``
    :param net_arch: hidden layer sizes
    :param activation_fn: activation class between hidden layers (tanh in the paper)
    :param obs_mean: (obs_dim,) mean used to standardise inputs, default 0
    :param obs_std: (obs_dim,) standard deviation used to standardise inputs, default 1
    """

    obs_mean: th.Tensor
    obs_std: th.Tensor

    def __init__(
        self,
        obs_dim: int,
        n_actions: int,
        feature_dim: int,
        net_arch: Sequence[int] = (64, 64),
        activation_fn: type[nn.Module] = nn.Tanh,
        obs_mean: th.Tensor | None = None,
        obs_std: th.Tensor | None = None,
    ) -> None:
        super().__init__()
        if min(obs_dim, n_actions, feature_dim) < 1:
            raise ValueError("obs_dim, n_actions and feature_dim must all be >= 1")
        self.obs_dim, self.n_actions, self.feature_dim = obs_dim, n_actions, feature_dim
        mean = th.zeros(obs_dim) if obs_mean is None else th.as_tensor(obs_mean, dtype=th.float32).reshape(obs_dim)
        std = th.ones(obs_dim) if obs_std is None else th.as_tensor(obs_std, dtype=th.float32).reshape(obs_dim)
        self.register_buffer("obs_mean", mean.clone())
        self.register_buffer("obs_std", th.where(std > _MIN_STD, std, th.ones_like(std)))
        layers: list[nn.Module] = []
        width = obs_dim
        for size in net_arch:
            layers += [nn.Linear(width, int(size)), activation_fn()]
            width = int(size)
        self.trunk = nn.Sequential(*layers)
        self.head = nn.Linear(width, n_actions * feature_dim)

    def forward(self, observations: th.Tensor) -> th.Tensor:
        """(B, obs_dim) flattened observations -> (B, n_actions, feature_dim)."""
        hidden = self.trunk((observations - self.obs_mean) / self.obs_std)
        return self.head(hidden).view(-1, self.n_actions, self.feature_dim)

    @staticmethod
    def from_data(
        observations: th.Tensor,
        n_actions: int,
        feature_dim: int,
        net_arch: Sequence[int] = (64, 64),
        activation_fn: type[nn.Module] = nn.Tanh,
    ) -> SuccessorFeatureNetwork:
        """Build a network whose normaliser uses the mean and std of ``observations`` (B, obs_dim)."""
        obs = observations.float()
        std = obs.std(dim=0, unbiased=False) if len(obs) > 1 else th.ones(obs.shape[1])
        return SuccessorFeatureNetwork(
            obs.shape[1], n_actions, feature_dim, net_arch, activation_fn, obs.mean(dim=0).cpu(), std.cpu()
        )


def feasible_box(low: th.Tensor, high: th.Tensor, gamma: float) -> tuple[th.Tensor, th.Tensor]:
    """Bounds of ``mu = sum_t gamma^t phi_t`` per component when every ``phi_t`` lies in ``[low, high]``.

    A sum may stop after one step (a terminal state) or run forever, so both ``low`` and ``low / (1 - gamma)``
    are reachable lower ends (and likewise for ``high``).
    """
    horizon = 1.0 / (1.0 - gamma)
    return th.minimum(low, low * horizon), th.maximum(high, high * horizon)


@th.no_grad()
def feature_range(feature_map: FeatureMap, observations: th.Tensor, chunk: int = 4096) -> tuple[th.Tensor, th.Tensor]:
    """Per-component min and max of ``phi(s, a)`` over the given states and every action, a chunk at a time."""
    low: th.Tensor | None = None
    high: th.Tensor | None = None
    for obs in observations.split(chunk):
        phi = feature_map.all_actions(obs).float().reshape(-1, feature_map.dim)
        lo, hi = phi.min(dim=0).values, phi.max(dim=0).values
        low, high = (lo, hi) if low is None or high is None else (th.minimum(low, lo), th.maximum(high, hi))
    assert low is not None and high is not None, "no observations"
    return low, high


def reverse_linear_scan(b: th.Tensor, c: th.Tensor, max_run: int | None = None) -> th.Tensor:
    """Solve ``G_t = b_t + c_t * G_{t+1}`` (with ``G_N = 0``) for all t at once.

    Pairs ``(b, c)`` compose associatively, ``(b1, c1) o (b2, c2) = (b1 + c1 b2, c1 c2)``, so a doubling
    scan needs only ``log2`` vector steps instead of a python loop over time. A zero ``c_t`` (a trajectory
    end) decouples the trajectories, so the flat transition order can be scanned directly, and the scan can
    stop once it spans the longest run between zeros.

    :param b: (N, d) offsets
    :param c: (N, 1) coefficients
    :param max_run: an upper bound on the length of any run ending in a zero ``c`` (the longest trajectory);
        default N
    :return: (N, d) solution ``G``
    """
    total, coef = b.clone(), c.clone()
    span = len(total) if max_run is None else min(int(max_run), len(total))
    shift = 1
    while shift < span:
        # After this step each entry has absorbed the next 2 * shift terms of the recursion.
        total[:-shift] = total[:-shift] + coef[:-shift] * total[shift:]
        coef[:-shift] = coef[:-shift] * coef[shift:]
        coef[-shift:] = 0.0
        shift *= 2
    return total


def tree_backup_targets(
    phi: th.Tensor,
    nonterminal: th.Tensor,
    next_value: th.Tensor,
    next_taken: th.Tensor,
    next_prob: th.Tensor,
    gamma: float,
    trace: float,
    max_len: int | None = None,
) -> th.Tensor:
    """Tree-backup(lambda) targets of ``mu^pi`` along the data (Precup et al., 2000), no importance ratios.

    ``G_t = phi_t + gamma * nt_t * (V(s') + trace * pi(a_{t+1} | s') * (G_{t+1} - Q(s', a_{t+1})))``,
    where ``V(s') = E_{a' ~ pi} Q(s', a')`` from the target network. Where ``pi`` follows the data the data's
    own continuation replaces the bootstrap; where it deviates only the bootstrap remains. ``trace = 0`` is
    the paper's one-step target (Eqn. 2).

    :param phi: (N, d) ``phi(s_t, a_t)``
    :param nonterminal: (N, 1) 0 where ``s'`` is terminal
    :param next_value: (N, d) ``V(s')``
    :param next_taken: (N, d) ``Q(s', a_{t+1})`` for the data's next action (anything at trajectory ends)
    :param next_prob: (N, 1) ``pi(a_{t+1} | s')``, 0 at trajectory ends (no next action in the data)
    :param gamma: discount factor
    :param trace: lambda in [0, 1]
    :param max_len: length of the longest trajectory (bounds the scan)
    """
    weight = gamma * nonterminal * trace * next_prob
    offsets = phi + gamma * nonterminal * next_value - weight * next_taken
    return reverse_linear_scan(offsets, weight, max_len)


@dataclass
class TransitionTensors:
    """One data split resident on the device: everything DSFN trains on that does not depend on the policy."""

    obs: th.Tensor  # (N, obs_dim) flattened s
    actions: th.Tensor  # (N,)
    next_obs: th.Tensor  # (N, obs_dim) flattened s'
    nonterminal: th.Tensor  # (N, 1): 0 where s' is terminal; time-limit ends stay 1 and bootstrap
    next_actions: th.Tensor  # (N,) data action at s', 0 at trajectory ends (masked by next_known)
    next_known: th.Tensor  # (N, 1): 1 where the data continues from s'
    phi: th.Tensor  # (N, d) phi(s, a)
    phi_next: th.Tensor  # (N, d) phi(s', a_next) where known
    raw_next_obs: np.ndarray  # s' as the env gives it, for the policy
    max_len: int  # longest trajectory, bounds the tree-backup scan


def transition_tensors(buffer: DemonstrationBuffer, feature_map: FeatureMap, device: th.device) -> TransitionTensors:
    """Put ``buffer``'s transitions and their features ``phi(s, a)`` on ``device`` once."""
    data = buffer.to_tensors(device)
    known = (data.next_actions >= 0).unsqueeze(1)
    with th.no_grad():
        phi = feature_map(data.observations, data.actions).float()
    # phi(s', a_next) is the next transition's phi(s, a): shift the table by one inside trajectories.
    phi_next = th.cat([phi[1:], th.zeros_like(phi[:1])]) * known
    return TransitionTensors(
        obs=data.observations,
        actions=data.actions,
        next_obs=data.next_observations,
        nonterminal=(1.0 - data.terminals).unsqueeze(1),
        next_actions=data.next_actions.clamp_min(0),
        next_known=known.float(),
        phi=phi,
        phi_next=phi_next,
        raw_next_obs=buffer.flat()["next_observations"],
        max_len=int(buffer.trajectory_lengths().max()),
    )


def support_loss(out: th.Tensor, actions: th.Tensor, phi_all: th.Tensor | None = None) -> th.Tensor:
    """Mean squared pull of the outputs for the actions the data did not take toward the one-deviation prior.

    :param out: (B, A, d) network outputs at the data states
    :param actions: (B,) the data's actions there
    :param phi_all: (B, A, d) ``phi(s, .)`` when ``out`` is ``mu`` itself; None when ``out`` is the continuation
        ``C``, whose prior is simply ``C(s, a') = C(s, a_data)``
    """
    n_actions, dim = out.shape[1], out.shape[2]
    rows = th.arange(len(actions), device=out.device)
    prior = out[rows, actions].detach().unsqueeze(1).expand_as(out)
    if phi_all is not None:  # phi(s, a') - phi(s, a_data) + stopgrad(mu(s, a_data))
        prior = phi_all - phi_all[rows, actions].unsqueeze(1) + prior
    off = 1.0 - nn.functional.one_hot(actions, n_actions).to(out.dtype).unsqueeze(2)
    return (((out - prior) ** 2) * off).sum() / (len(actions) * (n_actions - 1) * dim)
