"""One optimizer step's gradient in micro-batches (gradient accumulation).

The loss of a batch is a mean over its samples, so the loss of the whole batch is the sum of
each micro-batch's loss weighted by its share of the samples, and so is its gradient: the
optimizer sees the gradient of the whole batch.  BatchNorm in training mode is the exception: it
normalises each micro-batch by that micro-batch's statistics (as each DDP rank does without
``sync_bn``), which no single pass can avoid (every layer's statistics would need the whole
batch's previous layers).  Its running statistics are the whole batch's, up to float rounding
(:class:`BatchNormStats`): each micro-batch's mean and variance are combined into the batch's,
and the running averages take one update per step, as without micro-batches.
"""

from __future__ import annotations

import contextlib
from collections.abc import Callable, Iterator
from typing import Any

import torch
from torch import Tensor, nn

_BN = nn.modules.batchnorm._BatchNorm


class BatchNormStats:
    """While installed, every training BatchNorm of ``module`` records each forward's batch mean
    and variance (momentum 1, so its running buffers hold them); :meth:`collect` after each
    micro-batch stores them with the sample count; leaving applies one running-average update
    with the statistics of all collected micro-batches together, as one batch would."""

    def __init__(self, module: nn.Module):
        self.bns: list[Any] = [
            m
            for m in module.modules()
            if isinstance(m, _BN) and m.training and m.track_running_stats
        ]
        self.counts: dict[Any, int] = {}
        self.sums: dict[Any, list[Tensor]] = {}

    def _count(self, bn: Any, args: tuple) -> None:
        x = args[0]
        self.counts[bn] = x.numel() // x.shape[1] * max(int(getattr(bn, "world", 1)), 1)

    def collect(self) -> None:
        """Add the micro-batch just run (forward and backward) to the step's statistics."""
        for bn in self.bns:
            n = self.counts[bn]
            mean = bn.running_mean.double()
            var = bn.running_var.double() * (n - 1) / n  # the kernel stores the unbiased one
            s = self.sums.setdefault(bn, [torch.zeros_like(mean) for _ in range(3)])
            s[0] += n
            s[1] += n * mean
            s[2] += n * (var + mean * mean)

    @contextlib.contextmanager
    def installed(self) -> Iterator[BatchNormStats]:
        saved = [
            (
                bn,
                bn.momentum,
                bn.running_mean.clone(),
                bn.running_var.clone(),
                bn.num_batches_tracked.clone(),
            )
            for bn in self.bns
        ]
        hooks = [bn.register_forward_pre_hook(self._count) for bn in self.bns]
        for bn in self.bns:
            bn.momentum = 1.0
        completed = False
        try:
            yield self
            completed = True
        finally:
            for h in hooks:
                h.remove()
            for bn, momentum, mean0, var0, tracked in saved:
                bn.momentum = momentum
                if completed and bn in self.sums:
                    self._update(bn, momentum, mean0, var0, tracked)
                else:  # stopped inside the step: it never happened
                    bn.running_mean.copy_(mean0)
                    bn.running_var.copy_(var0)
                    bn.num_batches_tracked.copy_(tracked)

    def _update(self, bn: Any, momentum, mean0: Tensor, var0: Tensor, tracked: Tensor):
        """One running-average update from the state before the step with the step's statistics."""
        n, s1, s2 = self.sums[bn]
        mean = s1 / n
        var = (s2 / n - mean * mean).clamp_min(0) * n / (n - 1).clamp_min(1)
        f = 1.0 / float(tracked + 1) if momentum is None else momentum
        bn.running_mean.copy_((1 - f) * mean0 + f * mean.to(mean0.dtype))
        bn.running_var.copy_((1 - f) * var0 + f * var.to(var0.dtype))
        bn.num_batches_tracked.copy_(tracked + 1)


def split_batch(batch, size: int) -> list:
    """``batch`` (a tuple or list of tensors with the samples along dim 0) in pieces of at most
    ``size`` samples."""
    n = int(batch[0].shape[0])
    return [type(batch)(x[i : i + size] for x in batch) for i in range(0, n, size)]


def accumulate(
    chunks: list,
    forward: Callable[[object], tuple[Tensor, dict[str, float]]],
    backward: Callable[[Tensor], None],
    batch_len: Callable[[object], int],
    module: nn.Module,
    no_sync: Callable[[], contextlib.AbstractContextManager] | None = None,
    done: Callable[[int, int], None] | None = None,
) -> tuple[float, dict[str, float]]:
    """Forward and backward of each chunk of one batch, the gradients summed; returns the whole
    batch's loss and parts (each the chunks' values weighted by their share of the samples).
    ``no_sync`` (DDP's): held for every chunk but the last, so gradients all-reduce once.
    ``done(i, n)`` after chunk i of n (1-based; a progress display).  One chunk runs exactly
    as an unsplit step."""
    if len(chunks) == 1:
        loss, parts = forward(chunks[0])
        backward(loss)
        return float(loss.detach()), parts
    total = sum(batch_len(c) for c in chunks)
    value, summed = 0.0, dict[str, float]()
    stats = BatchNormStats(module)
    with stats.installed():
        for i, chunk in enumerate(chunks):
            share = batch_len(chunk) / total
            last = i == len(chunks) - 1
            with contextlib.nullcontext() if last or no_sync is None else no_sync():
                loss, parts = forward(chunk)
                backward(loss * share)
            stats.collect()
            if done is not None:
                done(i + 1, len(chunks))
            value += share * float(loss.detach())
            for k, v in parts.items():
                summed[k] = summed.get(k, 0.0) + share * float(v)
    return value, summed
