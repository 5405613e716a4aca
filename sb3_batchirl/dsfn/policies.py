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

from sb3_batchirl.common.policies import action_probabilities
from sb3_batchirl.data.buffer import DemonstrationBuffer

__all__ = [
    "FeatureMap",
    "PolicyTables",
    "SuccessorFeatureNetwork",
    "TargetRule",
    "TransitionTensors",
    "mu_box",
    "policy_tables",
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


@th.no_grad()
def mu_box(
    feature_map: FeatureMap, observations: th.Tensor, gamma: float, bounds: tuple[Any, Any] | None = None
) -> tuple[th.Tensor, th.Tensor]:
    """Feasible box of ``mu = sum_t gamma^t phi_t``: per-component bounds when every ``phi_t`` lies in ``[lo, hi]``.

    ``(lo, hi)`` are ``bounds`` if given, else the range of ``phi(s, a)`` over ``observations`` and every action
    (computed a chunk at a time). A sum may stop after one step (a terminal state) or run forever, so both ``lo``
    and ``lo / (1 - gamma)`` are reachable ends (likewise for ``hi``).
    """
    if bounds is None:
        lows, highs = [], []
        for obs in observations.split(4096):  # bounded memory: only one chunk of phi(s, .) at a time
            phi = feature_map.all_actions(obs).float().reshape(-1, feature_map.dim)
            lows.append(phi.min(dim=0).values)
            highs.append(phi.max(dim=0).values)
        low, high = th.stack(lows).min(dim=0).values, th.stack(highs).max(dim=0).values
    else:
        low, high = (th.as_tensor(np.asarray(b), dtype=th.float32, device=observations.device) for b in bounds)
    low, high, horizon = low.reshape(feature_map.dim), high.reshape(feature_map.dim), 1.0 / (1.0 - gamma)
    return th.minimum(low, low * horizon), th.maximum(high, high * horizon)


def reverse_linear_scan(b: th.Tensor, c: th.Tensor, max_run: int | None = None, consume: bool = False) -> th.Tensor:
    """Solve ``G_t = b_t + c_t * G_{t+1}`` (with ``G_N = 0``) for all t at once.

    Pairs ``(b, c)`` compose associatively, ``(b1, c1) o (b2, c2) = (b1 + c1 b2, c1 c2)``, so a doubling
    scan needs only ``log2`` vector steps instead of a python loop over time. A zero ``c_t`` (a trajectory
    end) decouples the trajectories, so the flat transition order can be scanned directly, and the scan can
    stop once it spans the longest run between zeros.

    :param b: (N, d) offsets
    :param c: (N, 1) coefficients
    :param max_run: an upper bound on the length of any run ending in a zero ``c`` (the longest trajectory);
        default N
    :param consume: reuse ``b``'s storage (its values are lost), saving one (N, d) copy on big data
    :return: (N, d) solution ``G``
    """
    total, coef = (b if consume else b.clone()), c.clone()
    spare_total, spare_coef = th.empty_like(total), th.empty_like(coef)
    span = len(total) if max_run is None else min(int(max_run), len(total))
    shift = 1
    while shift < span:
        # After this step each entry has absorbed the next 2 * shift terms of the recursion. Written into spare
        # buffers, swapped each step: one pass per step, no temporaries or copy-back.
        th.addcmul(total[:-shift], coef[:-shift], total[shift:], out=spare_total[:-shift])
        spare_total[-shift:] = total[-shift:]
        th.mul(coef[:-shift], coef[shift:], out=spare_coef[:-shift])
        spare_coef[-shift:] = 0.0
        total, spare_total, coef, spare_coef = spare_total, total, spare_coef, coef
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
    consume: bool = False,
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
    :param consume: build the result in ``next_value``'s storage (its values are lost): on big data each (N, d)
        temporary is hundreds of MB
    """
    weight = gamma * nonterminal * trace * next_prob
    offsets = next_value if consume else next_value.clone()
    offsets.mul_(gamma * nonterminal).add_(phi).addcmul_(weight, next_taken, value=-1.0)
    return reverse_linear_scan(offsets, weight, max_len, consume=True)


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
    n_actions: int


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
        n_actions=buffer.n_actions,
    )


@dataclass
class PolicyTables:
    """Policy-dependent tensors of one split, computed once per evaluation (the policy is fixed)."""

    probs: th.Tensor  # (N, A) pi(. | s')
    next_prob: th.Tensor  # (N, 1) pi(a_next | s'), 0 at trajectory ends
    exp_phi: th.Tensor  # (N, d) E_{a' ~ pi} phi(s', a')


@th.no_grad()
def policy_tables(policy: Any, split: TransitionTensors, feature_map: FeatureMap, deterministic: bool) -> PolicyTables:
    """Ask ``policy`` once for ``pi(. | s')`` on every next state of ``split`` and derive what the targets need."""
    probs_np = action_probabilities(policy, split.raw_next_obs, split.n_actions, deterministic)
    probs = th.as_tensor(probs_np, dtype=th.float32, device=split.obs.device)
    next_prob = probs.gather(1, split.next_actions.unsqueeze(1)) * split.next_known
    return PolicyTables(probs=probs, next_prob=next_prob, exp_phi=feature_map.expected(split.next_obs, probs).float())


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


@dataclass(frozen=True)
class TargetRule:
    """How DSFN reads ``mu`` from the network and forms its targets.

    :param gamma: discount factor
    :param trace: tree-backup lambda (0: the one-step target of Eqn. 2)
    :param residual: the network outputs the continuation ``C`` with ``mu(s, a) = phi(s, a) + gamma * C(s, a)``
    :param clip: clamp outputs (``mu``, or ``C``, itself an expected ``mu``) to the feasible box ``[low, high]``
    :param low: (d,) lower corner of the feasible box of ``mu``
    :param high: (d,) upper corner
    """

    gamma: float
    trace: float
    residual: bool
    clip: bool
    low: th.Tensor
    high: th.Tensor

    def clamp(self, out: th.Tensor) -> th.Tensor:
        """Outputs projected onto the feasible box when clipping is on (else unchanged)."""
        return out.clamp(self.low, self.high) if self.clip else out

    def next_values(
        self,
        net: nn.Module,
        split: TransitionTensors,
        tables: PolicyTables,
        idx: th.Tensor | slice,
        count: bool = False,
    ) -> tuple[th.Tensor, th.Tensor, int]:
        """``V(s') = E_pi mu(s', .)`` and ``Q(s', a_next)`` for rows ``idx`` (indices, or a slice for a full pass
        without gather copies), both (B, d) in mu units; and, if ``count``, how many output entries the box clamped."""
        raw = net(split.next_obs[idx])
        out = self.clamp(raw)
        n_clamped = int((out != raw).sum()) if count else 0
        taken = out[th.arange(len(out), device=out.device), split.next_actions[idx]]
        # (B, 1, A) @ (B, A, d): the expectation over a' as one batched product (a broadcast multiply and sum
        # over a (B, A, d) temporary is ~5x slower on CPU)
        value = th.bmm(tables.probs[idx].unsqueeze(1), out).squeeze(1)
        if self.residual:  # mu(s', a') = phi(s', a') + gamma * C(s', a')
            value = tables.exp_phi[idx] + self.gamma * value
            taken = split.phi_next[idx] + self.gamma * taken
        return value, taken, n_clamped

    @th.no_grad()
    def targets(self, net: nn.Module, split: TransitionTensors, tables: PolicyTables) -> tuple[th.Tensor, float]:
        """Tree-backup targets of the whole split in order with bootstraps from ``net``, and the clamped share.

        (Minibatch targets are the same formula with the last pass's returns for the continuation, folded into
        rows by :mod:`sb3_batchirl.dsfn.steps`.)
        """
        value, taken, n_total = th.empty_like(split.phi), th.empty_like(split.phi), 0
        for start in range(0, len(split.obs), 8192):  # bounded memory: one chunk of (B, A, d) outputs at a time
            rows = slice(start, start + 8192)
            value[rows], taken[rows], n_clamped = self.next_values(net, split, tables, rows, count=True)
            n_total += n_clamped
        returns = tree_backup_targets(
            split.phi,
            split.nonterminal,
            value,
            taken,
            tables.next_prob,
            self.gamma,
            self.trace,
            split.max_len,
            consume=True,
        )  # trace 0 is Eqn. 2 exactly
        return returns, n_total / max(returns.numel() * split.n_actions, 1)

    def predict(self, out: th.Tensor, split: TransitionTensors, idx: th.Tensor | slice) -> th.Tensor:
        """``mu(s, a_data)`` in mu units from the network's (B, A, d) output on ``split.obs[idx]`` (with gradient)."""
        pred = out[th.arange(len(out), device=out.device), split.actions[idx]]
        return split.phi[idx] + self.gamma * pred if self.residual else pred

    def mu_all(self, out: th.Tensor, phi_all: th.Tensor) -> th.Tensor:
        """(B, A, d) estimates from the network's output; projecting onto the box only moves them toward the truth."""
        out = self.clamp(out)
        return phi_all + self.gamma * out if self.residual else out
