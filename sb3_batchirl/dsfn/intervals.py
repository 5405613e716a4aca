"""What DSFN's data can and cannot say about ``mu^pi``: a support score and confidence intervals.

Expert-only data show one action per visited state. Along a logged trajectory a policy ``pi`` either follows the
data (takes the logged action) or leaves it; after it leaves, nothing in the data says what ``mu`` it collects,
whatever a network extrapolates there. So the interval has two parts:

- **identification**: the tree-backup recursion of DSFN (Precup et al., 2000) with every value the data do not
  pin down replaced by its feasible extreme. Along trajectory ``t`` with logged next action ``a_{t+1}``,

  ``L_t = phi_t + gamma nt_t (sum_{a' != a_{t+1}} pi(a' | s') (phi(s', a') + gamma c_lo) + pi(a_{t+1} | s') L_{t+1})``

  where ``gamma * c_lo`` bounds the unseen continuation after ``(s', a')`` (``c_lo = min(0, mu_lo)``: it may
  terminate, or go on anywhere in the feasible box ``[mu_lo, mu_hi]``); at a time-limit cut the whole of
  ``mu(s', .)`` is unseen (and may be 0, for a return cut at the same limit); at a terminal state nothing is
  left. ``H_t`` is the same with ``c_hi = max(0, mu_hi)``.
  For every behaviour policy and every ``pi``, ``E[L_0] <= mu^pi <= E[H_0]`` (tree-backup needs no importance
  ratios, so this holds for stochastic ``pi`` and deterministic experts alike), and where ``pi`` follows the data
  to a terminal state ``L = H`` is the logged discounted sum itself.
- **sampling**: the means of ``L`` and ``H`` over the data's start states estimate ``E[L_0]`` and ``E[H_0]``;
  one-sided Student-t bounds at ``(1 - level) / 2`` each make the union a ``level`` interval.

``support = 1 - E[gamma^tau]`` with ``tau`` the first step at which ``pi`` leaves the data (an action the data did
not take there, or running past a time-limit cut; ``tau = inf`` when it follows the data into a terminal state):
1 when ``pi`` follows the data throughout, 0 when it leaves at the first step. The width of the identification part
is at most ``(1 - support)`` times the box's (per coordinate).

The bounds use no network, so they cost two passes of the recursion over the data, and they are only as sound as
the box: its default is ``phi``'s range over the data (see :func:`~sb3_batchirl.dsfn.policies.mu_box`), which a
policy that leaves the data may exceed; pass DSFN ``feature_bounds`` to bound ``phi`` everywhere.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch as th

from sb3_batchirl.dsfn.policies import PolicyTables, TransitionTensors, tree_backup_targets

__all__ = ["LowSupportWarning", "StartBounds", "mean_interval", "start_bounds"]


class LowSupportWarning(UserWarning):
    """The evaluated policy spends much of its discounted time where the data say nothing: ``mu`` is extrapolated
    there, so read the interval (``DSFNResult.interval``) before trusting the point estimate."""


@dataclass(frozen=True)
class StartBounds:
    """Identification bounds at each start state, and the start states' support."""

    low: np.ndarray  # (n, d) E_{a ~ pi(s0)} of the lower bound on mu(s0, a)
    high: np.ndarray  # (n, d) the same, upper
    support: np.ndarray  # (n,) 1 - E[gamma^tau] from each start


@th.no_grad()
def start_bounds(
    split: TransitionTensors,
    tables: PolicyTables,
    start_rows: th.Tensor | None,
    start_probs: th.Tensor,
    start_phi: th.Tensor,
    box: tuple[th.Tensor, th.Tensor],
    gamma: float,
) -> StartBounds:
    """Bounds on ``E_{a ~ pi(s0)} mu(s0, a)`` at start states (see the module docstring).

    :param split: the training transitions in trajectory order (rows without a logged next action end a run)
    :param tables: ``pi`` on ``split``'s next states
    :param start_rows: (n,) the rows of ``split`` where the start states' trajectories begin; None when the start
        states are not the data's (then only ``phi(s0, .)`` is known: every continuation is unseen)
    :param start_probs: (n, A) ``pi(. | s0)``
    :param start_phi: (n, A, d) ``phi(s0, .)``
    :param box: ``(mu_lo, mu_hi)``, (d,) each: the feasible box of ``mu``
    :param gamma: discount factor
    """
    cont_lo, cont_hi = box[0].clamp(max=0.0), box[1].clamp(min=0.0)  # an unseen continuation may also be 0 (ended)
    first_phi = (start_probs.unsqueeze(2) * start_phi).sum(dim=1)  # E_{a ~ pi(s0)} phi(s0, a)
    if start_rows is None:
        low, high = first_phi + gamma * cont_lo, first_phi + gamma * cont_hi
        zeros = np.zeros(len(start_probs))
        return StartBounds(low.double().cpu().numpy(), high.double().cpu().numpy(), zeros)
    ends = []
    for cont in (cont_lo, cont_hi):
        row_bound = _row_bounds(split, tables, cont, gamma)[start_rows]
        ends.append(_at_start(row_bound, cont, split, tables, start_rows, start_probs, first_phi, gamma))
    # E[gamma^tau] along the data: the same recursion with phi = 0 and 1 for "left the data" at the next step
    ones = th.ones_like(tables.next_prob)
    leave = tree_backup_targets(
        th.zeros_like(ones), split.nonterminal, ones, ones.clone(), tables.next_prob, gamma, 1.0, split.max_len
    )[start_rows].squeeze(1)
    follow = start_probs.gather(1, split.actions[start_rows].unsqueeze(1)).squeeze(1)  # pi(a0 | s0)
    support = 1.0 - ((1.0 - follow) + follow * leave)
    return StartBounds(ends[0], ends[1], support.clamp(0.0, 1.0).double().cpu().numpy())


def _row_bounds(split: TransitionTensors, tables: PolicyTables, cont: th.Tensor, gamma: float) -> th.Tensor:
    """(N, d) tree-backup bound of ``mu(s_t, a_t)`` along the data with every unseen continuation at ``cont``."""
    # V(s') = E_pi phi(s', .) + gamma * cont and Q(s', a_next) = phi(s', a_next) + gamma * cont: where pi takes the
    # logged action, the recursion swaps Q's bound for the data's own continuation L_{t+1}
    value = tables.exp_phi + gamma * cont
    taken = split.phi_next + gamma * cont
    # At a time-limit cut the data stop though the process may go on: both a truncated sum (nothing more, as a
    # Monte-Carlo return cut at the same limit) and any continuation stay inside the bound
    cut = (split.nonterminal * (1.0 - split.next_known)).bool().squeeze(1)
    value[cut] = value[cut].clamp(max=0.0) if bool((cont <= 0).all()) else value[cut].clamp(min=0.0)
    # consume: the result is built in value's storage (on big data each (N, d) temporary is hundreds of MB)
    return tree_backup_targets(
        split.phi, split.nonterminal, value, taken, tables.next_prob, gamma, 1.0, split.max_len, consume=True
    )


def _at_start(
    row_bound: th.Tensor,
    cont: th.Tensor,
    split: TransitionTensors,
    tables: PolicyTables,
    start_rows: th.Tensor,
    start_probs: th.Tensor,
    first_phi: th.Tensor,
    gamma: float,
) -> np.ndarray:
    """``E_{a ~ pi(s0)}`` of the bound: the logged action's row bound, ``phi(s0, a) + gamma * cont`` for the rest."""
    follow = start_probs.gather(1, split.actions[start_rows].unsqueeze(1))  # (n, 1) pi(a0 | s0)
    off = first_phi + gamma * cont - follow * (split.phi[start_rows] + gamma * cont)
    return (off + follow * row_bound).double().cpu().numpy()


def mean_interval(
    low: np.ndarray, high: np.ndarray, level: float, box: tuple[np.ndarray, np.ndarray]
) -> tuple[np.ndarray, np.ndarray]:
    """A ``level`` confidence interval for ``mu``: Student-t bounds on the mean of ``low`` from below and of ``high``
    from above, each at ``(1 - level) / 2``, cut to the feasible box.

    :param low: (n, d) per-start lower bounds
    :param high: (n, d) per-start upper bounds
    :param level: nominal coverage, in (0, 1)
    :param box: ``(lo, hi)``, (d,) each: where ``mu`` lies whatever the data
    :raises ValueError: if ``level`` is not in (0, 1)
    """
    if not 0.0 < level < 1.0:
        raise ValueError(f"level must be a coverage in (0, 1), e.g. 0.9; got {level!r}")
    box_lo, box_hi = (np.asarray(b, dtype=np.float64) for b in box)
    n = len(low)
    if n < 2:  # one start state: no estimate of the sampling spread, only the box is sure
        return box_lo.copy(), box_hi.copy()
    from scipy.stats import t as student_t  # scipy comes with osqp, a dependency

    quantile = float(student_t.ppf(1.0 - (1.0 - level) / 2.0, df=n - 1))
    lo = low.mean(axis=0) - quantile * low.std(axis=0, ddof=1) / np.sqrt(n)
    hi = high.mean(axis=0) + quantile * high.std(axis=0, ddof=1) / np.sqrt(n)
    return np.clip(lo, box_lo, box_hi), np.clip(hi, box_lo, box_hi)
