"""OfflineDDQN's minibatch loss: the Double-DQN TD error, over BCQ-allowed next actions, plus an optional CQL term.

A minibatch is rows of the packed training tensor ``[s, s', r, terminal, BCQ mask of s' (A columns, BCQ only)]``
that :class:`~sb3_batchirl.offline_dqn.OfflineDDQN` builds once per ``learn``.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch as th
from torch import nn
from torch.nn import functional

from sb3_batchirl.offline_dqn.policies import masked_argmax


@dataclass(frozen=True)
class DoubleDQNLoss:
    """Loss of one minibatch and its detached stats ``[loss, td_loss, cql loss (0 without CQL), mean Q(s, a)]``.

    :param obs_dim: width of the flat observations in a packed row
    :param gamma: discount factor
    :param masked: the rows carry BCQ masks of ``s'``
    :param cql_alpha: weight of the CQL(H) term; 0 for none
    """

    obs_dim: int
    gamma: float
    masked: bool
    cql_alpha: float = 0.0

    def __call__(
        self, q_net: nn.Module, q_net_target: nn.Module, batch: th.Tensor, actions: th.Tensor
    ) -> tuple[th.Tensor, th.Tensor]:
        d = self.obs_dim
        obs, next_obs = batch[:, :d], batch[:, d : 2 * d]
        rewards, terminals = batch[:, 2 * d], batch[:, 2 * d + 1]
        next_mask = batch[:, 2 * d + 2 :] > 0.5 if self.masked else None
        q = q_net(obs)
        with th.no_grad():  # s' only feeds the target: no graph, and backward stays half the size
            best_next = masked_argmax(q_net(next_obs), next_mask)
            q_next = q_net_target(next_obs).gather(1, best_next[:, None]).squeeze(1)
            # 1-step Double-DQN target: y = r + gamma * (1 - terminal) * Q_target(s', argmax_a' Q_online(s', a')),
            # the argmax over BCQ-allowed actions only; time-limit ends have terminal = 0 and bootstrap.
            target = rewards + self.gamma * (1.0 - terminals) * q_next
        q_data = q.gather(1, actions[:, None]).squeeze(1)
        td_loss = functional.smooth_l1_loss(q_data, target)  # Huber, as SB3's DQN
        cql = th.zeros((), device=batch.device)
        loss = td_loss
        if self.cql_alpha > 0:
            # CQL(H) (Kumar et al. 2020, eq. 4): push down a soft max over all actions, up the data's action.
            cql = (th.logsumexp(q, dim=1) - q_data).mean()
            loss = td_loss + self.cql_alpha * cql
        return loss, th.stack([loss, td_loss, cql, q_data.mean()]).detach()
