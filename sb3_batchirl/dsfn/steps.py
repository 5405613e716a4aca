"""DSFN's per-minibatch TD targets, with everything that does not change between gradient steps folded into rows.

For a fixed policy the target of row ``t`` (:meth:`~sb3_batchirl.dsfn.policies.TargetRule.targets`) is affine in
the target network's two readouts at ``s'``, ``V = E_{a' ~ pi} out(s', a')`` and ``T = out(s', a_next)``:

``y_t = offset_t + v_t * V + k_t * T``

with per-row constants. One-step (Eqn. 2): ``offset = phi``, ``v = gamma * nt``, ``k = 0``. Tree-backup adds
``gamma * nt * lambda * pi(a_next | s') * (G' - T)``. In residual mode the network gives the continuation ``C``
(``mu = phi + gamma * C``), so ``V`` and ``T`` enter scaled by ``gamma`` beside ``E_pi phi(s', .)`` and
``phi(s', a_next)``, and ``phi(s, a)`` moves from the prediction to the target side (the loss is unchanged).
Folding it all once per refresh leaves a step two row gathers and three products instead of a dozen of each.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch as th
from torch import nn

from sb3_batchirl.dsfn.policies import PolicyTables, TargetRule, TransitionTensors


@dataclass(frozen=True)
class StepPlan:
    """Rows one TD step gathers: ``floats = [s, s', pi(. | s'), offset, v, k]`` and ``longs = [a, a_next]``."""

    floats: th.Tensor  # (N, 2 obs_dim + A + d + 2)
    longs: th.Tensor  # (N, 2)
    obs_dim: int
    n_actions: int
    dim: int
    residual: bool
    gamma: float

    @property
    def offset_columns(self) -> slice:
        """Columns of ``offset`` in ``floats``; ``v`` and ``k`` are the two right after."""
        start = 2 * self.obs_dim + self.n_actions
        return slice(start, start + self.dim)


@th.no_grad()
def step_plan(rule: TargetRule, split: TransitionTensors, tables: PolicyTables) -> StepPlan:
    """The rows of ``split`` for policy ``tables``, with one-step targets until :func:`set_returns` is called."""
    n, dim = split.phi.shape
    floats = th.cat([split.obs, split.next_obs, tables.probs, th.zeros(n, dim + 2, device=split.phi.device)], dim=1)
    longs = th.stack([split.actions, split.next_actions], dim=1)
    plan = StepPlan(floats, longs, split.obs.shape[1], split.n_actions, dim, rule.residual, rule.gamma)
    set_returns(plan, rule, split, tables, None)
    return plan


@th.no_grad()
def set_returns(
    plan: StepPlan, rule: TargetRule, split: TransitionTensors, tables: PolicyTables, returns: th.Tensor | None
) -> None:
    """Refold the constants in place for fresh tree-backup returns ``G`` of every row, in the split's order (the
    continuation of row ``t`` is ``G_{t+1}``, used where the data go on from ``s'``); None: one-step targets.

    Written straight into the plan's columns: on big data each (N, d) temporary would cost hundreds of MB.
    """
    gamma, nt = rule.gamma, split.nonterminal
    scale = gamma if rule.residual else 1.0  # V and T in mu units are phi-terms + gamma * readout in residual mode
    offset = plan.floats[:, plan.offset_columns]  # a view: filled in place
    if rule.residual:  # phi(s, a) moves to the prediction side; E_pi phi(s', .) is a constant of the policy
        offset.copy_(tables.exp_phi).mul_(gamma * nt)
    else:
        offset.copy_(split.phi)
    taken_coef = th.zeros_like(nt)
    if returns is not None:
        trace = gamma * nt * rule.trace * tables.next_prob  # 0 where the data end at s'
        offset[:-1].addcmul_(trace[:-1], returns[1:])
        if rule.residual:
            offset.addcmul_(trace, split.phi_next, value=-1.0)
        taken_coef = -trace * scale
    plan.floats[:, plan.offset_columns.stop] = (gamma * nt * scale).squeeze(1)
    plan.floats[:, plan.offset_columns.stop + 1] = taken_coef.squeeze(1)


def step_batch(
    plan: StepPlan, rule: TargetRule, target_net: nn.Module, idx: th.Tensor
) -> tuple[th.Tensor, th.Tensor, th.Tensor]:
    """Rows ``idx``: ``(s, a, y)`` with ``y`` the TD target of the network's raw readout at ``(s, a)`` (times
    ``gamma`` in residual mode, see :func:`predict`)."""
    rows, acts = plan.floats[idx], plan.longs[idx]
    o, n_actions, columns = plan.obs_dim, plan.n_actions, plan.offset_columns
    with th.no_grad():
        out = rule.clamp(target_net(rows[:, o : 2 * o]))
        value = th.bmm(rows[:, 2 * o : 2 * o + n_actions].unsqueeze(1), out).squeeze(1)
        taken = out[th.arange(len(idx), device=out.device), acts[:, 1]]
        coefs = rows[:, columns.stop :]
        target = th.addcmul(th.addcmul(rows[:, columns], coefs[:, :1], value), coefs[:, 1:], taken)
    return rows[:, :o], acts[:, 0], target


def predict(plan: StepPlan, out: th.Tensor, actions: th.Tensor) -> th.Tensor:
    """The network's (B, A, d) output at the data's actions, on the scale of :func:`step_batch`'s targets."""
    pred = out[th.arange(len(out), device=out.device), actions]
    return plan.gamma * pred if plan.residual else pred
