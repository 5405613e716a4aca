"""Helpers of the training loops: torch's thread count, early stopping on a validation error, gradient clipping.

The networks trained here are small, so per-call Python and threading overhead, not arithmetic, sets the pace.
"""

from __future__ import annotations

import math
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass

import torch as th


@contextmanager
def torch_cpu_threads(n_threads: int | None, device: th.device) -> Iterator[None]:
    """Cap torch's intra-op threads on CPU for a block, restoring the old count after it.

    Small MLP updates are dominated by per-op overhead: extra threads only add synchronisation, and when
    the cores are shared they make each step several times slower (measured: 2.3 ms vs 30-90 ms per step).

    :param n_threads: threads to use, or None to leave torch's setting alone
    :param device: the training device; nothing changes unless it is the CPU
    """
    previous = th.get_num_threads()
    if n_threads is None or device.type != "cpu" or n_threads == previous:
        yield
        return
    th.set_num_threads(n_threads)
    try:
        yield
    finally:
        th.set_num_threads(previous)


@dataclass
class PatienceStopper:
    """Early stopping: ``update(error)`` is True once ``patience`` checks in a row failed to lower the best
    error by more than ``min_delta``.

    :param patience: checks without improvement tolerated
    :param min_delta: smallest decrease that counts as an improvement
    """

    patience: int
    min_delta: float = 0.0
    best: float = math.inf
    bad_checks: int = 0

    def update(self, error: float) -> bool:
        """Record one check; return whether to stop."""
        if error < self.best - self.min_delta:
            self.best = error
            self.bad_checks = 0
        else:
            self.best = min(self.best, error)
            self.bad_checks += 1
        return self.bad_checks >= self.patience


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
