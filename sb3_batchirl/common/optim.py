"""Update-step helpers for the small networks trained here, where per-call Python overhead dominates the maths."""

from __future__ import annotations

from collections.abc import Sequence

import torch as th


def clip_grad_norm(params: Sequence[th.Tensor], max_norm: float) -> None:
    """Scale the gradients of ``params`` so their joint L2 norm is at most ``max_norm``.

    The formula of ``torch.nn.utils.clip_grad_norm_`` (coefficient ``max_norm / (norm + 1e-6)``, capped at 1), in
    three fused calls: torch's version regroups the tensors by device and dtype on every call, which on CPU costs
    about as much as a whole Adam step of a two-layer MLP.

    :param params: parameters whose ``.grad`` to scale (those without one are skipped)
    :param max_norm: the bound on the joint gradient norm
    """
    grads = [p.grad for p in params if p.grad is not None]
    if not grads:
        return
    total = th.linalg.vector_norm(th.stack(th._foreach_norm(grads)))
    th._foreach_mul_(grads, (max_norm / (total + 1e-6)).clamp(max=1.0))
