"""Distributed data parallel: joining the process group, the global BatchNorm, agreeing on values
across ranks.

``setup_distributed`` joins the process group described by the environment (``RANK``,
``WORLD_SIZE``, ``MASTER_ADDR``, ``MASTER_PORT``; gloo on CPU, nccl on CUDA with one GPU per local
rank).  BatchNorm sees the global batch (``TrainConfig.sync_bn``, on by default):
``nn.SyncBatchNorm`` on CUDA, :class:`GlobalBatchNorm` (the same statistics, summed over the
ranks with gloo) on CPU, where ``nn.SyncBatchNorm`` does not run.  That costs one small
all-reduce per BatchNorm layer in the forward and one in the backward pass
(benchmarks/bench_ddp.py measures it).
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from dataclasses import dataclass

import torch
from torch import nn

from enhance.engine.runtime import resolve_device


@dataclass
class DistContext:
    """This process's place in the run: rank, world size, local rank, process group."""

    rank: int = 0
    world: int = 1
    local_rank: int = 0
    backend: str | None = None
    owns_group: bool = False  # this train() call initialised the process group
    bn_group: object = None  # a second group for the BatchNorm statistics

    @property
    def distributed(self) -> bool:
        return self.world > 1

    @property
    def is_main(self) -> bool:
        return self.rank == 0


def env_world() -> int:
    return int(os.environ.get("WORLD_SIZE", "1") or 1)


def env_rank() -> int:
    """This process's global rank as the launcher's environment says (0 without a launcher)."""
    return int(os.environ.get("RANK", "0") or 0)


def setup_distributed(device_name: str) -> tuple[DistContext, torch.device]:
    """Join the process group the environment describes (``WORLD_SIZE`` > 1, or an already
    initialised group); (context, this rank's device).  gloo on CPU, nccl on CUDA."""
    import torch.distributed as dist

    world = env_world()
    if not (dist.is_available() and (world > 1 or dist.is_initialized())):
        return DistContext(), resolve_device(device_name)
    local_rank = int(os.environ.get("LOCAL_RANK", "0"))
    dev = resolve_device(device_name)
    if dev.type == "cuda":
        dev = torch.device("cuda", local_rank % torch.cuda.device_count())
        torch.cuda.set_device(dev)
    owns = False
    if not dist.is_initialized():
        backend = "nccl" if dev.type == "cuda" else "gloo"
        dist.init_process_group(backend, init_method="env://")
        owns = True
    ctx = DistContext(
        rank=dist.get_rank(),
        world=dist.get_world_size(),
        local_rank=local_rank,
        backend=dist.get_backend(),
        owns_group=owns,
    )
    if ctx.world > 1:
        # the BatchNorm collectives run in the forward and the backward pass; their own group
        # keeps them out of the sequence of DDP's gradient all-reduces
        ctx.bn_group = dist.new_group(list(range(ctx.world)))
    return ctx, dev


def teardown(ctx: DistContext) -> None:
    import torch.distributed as dist

    if ctx.owns_group and dist.is_initialized():
        dist.destroy_process_group()


def mean_over_ranks(ctx: DistContext, values: list[float], device) -> list[float]:
    """The mean of ``values`` over the ranks (one all-reduce)."""
    if not ctx.distributed:
        return values
    import torch.distributed as dist

    t = torch.tensor(values, dtype=torch.float64 if device.type == "cpu" else torch.float32)
    t = t.to(device)
    dist.all_reduce(t)
    return [float(v) / ctx.world for v in t.cpu()]


def any_rank(ctx: DistContext, flags: Sequence[bool], device) -> list[bool]:
    """Each flag OR-ed over the ranks (decisions that must agree, e.g. stopping on time or on an
    interrupt): one small all-reduce; the flags themselves in a single process."""
    if not ctx.distributed:
        return list(flags)
    import torch.distributed as dist

    t = torch.tensor([float(f) for f in flags], device=device)
    dist.all_reduce(t, op=dist.ReduceOp.MAX)
    return [bool(v) for v in t.tolist()]


def min_over_ranks(ctx: DistContext, value: int, device) -> int:
    """The smallest of the ranks' ``value`` (one small all-reduce)."""
    if not ctx.distributed:
        return value
    import torch.distributed as dist

    t = torch.tensor([float(value)], device=device)
    dist.all_reduce(t, op=dist.ReduceOp.MIN)
    return int(t.item())


def _sum_over_ranks(t: torch.Tensor, group) -> torch.Tensor:
    import torch.distributed as dist

    dist.all_reduce(t, group=group)
    return t


class _GlobalBatchNormFn(torch.autograd.Function):
    """Training-mode BatchNorm over the global batch, on the fused CPU kernels.

    Forward: each rank's per-channel count, mean and biased variance (the fused
    ``batch_norm_update_stats`` kernel) are summed in one all-reduce as n, n * mean and
    n * (var + mean^2), in float64 (no cancellation worth speaking of); the output is the fused
    ``batch_norm`` kernel with those global statistics.  Backward, as nn.SyncBatchNorm's: the
    fused kernel gives dy * w / sigma and the local sums of dy and dy * x_hat, one all-reduce
    makes them global, and grad_input gets the global-mean terms; the weight and bias gradients
    stay local (DDP averages them).
    """

    @staticmethod
    def forward(ctx, x, weight, bias, eps, group, running):
        # mean and biased variance; torch.var_mean over N, H, W is ~20x slower on CPU
        mean, var = torch.batch_norm_update_stats(x, None, None, 0.0)
        mean, var = mean.double(), var.double()
        n = torch.full_like(mean, x.numel() // x.shape[1])
        sums = _sum_over_ranks(torch.stack([n, n * mean, n * (var + mean * mean)]), group)
        total = sums[0]
        g_mean = sums[1] / total
        g_var = (sums[2] / total - g_mean * g_mean).clamp_min(0)
        if running is not None:  # (running_mean, running_var, momentum factor)
            rm, rv, f = running
            rm.mul_(1 - f).add_(g_mean.to(rm.dtype), alpha=f)
            rv.mul_(1 - f).add_((g_var * total / (total - 1).clamp_min(1)).to(rv.dtype), alpha=f)
        mean32, var32 = g_mean.to(x.dtype), g_var.to(x.dtype)
        y = torch.batch_norm(x, weight, bias, mean32, var32, False, 0.0, eps, False)
        ctx.save_for_backward(x, weight, mean32, var32)
        ctx.eps, ctx.group, ctx.total = eps, group, total
        return y

    @staticmethod
    def backward(ctx, dy):
        x, weight, mean, var = ctx.saved_tensors
        w = weight if weight is not None else torch.ones_like(mean)
        # eval-mode backward with the global statistics: dy * w * invstd, sum dy * x_hat, sum dy
        gi, gw, gb = torch.ops.aten.native_batch_norm_backward(
            dy, x, w, mean, var, None, None, False, ctx.eps, [True, True, True]
        )
        sums = _sum_over_ranks(torch.stack([gb, gw]).double(), ctx.group) / ctx.total
        invstd = torch.rsqrt(var.double() + ctx.eps)
        wi = w.double() * invstd
        a = -wi * invstd * sums[1]  # d/dx of the variance term, per channel
        c = -wi * sums[0] - a * mean.double()  # the mean terms
        shape = [1, -1] + [1] * (x.dim() - 2)
        gi.addcmul_(x, a.to(gi.dtype).view(shape)).add_(c.to(gi.dtype).view(shape))
        return (
            gi,
            gw if weight is not None and ctx.needs_input_grad[1] else None,
            gb if ctx.needs_input_grad[2] else None,
            None,
            None,
            None,
        )


class GlobalBatchNorm(nn.modules.batchnorm._BatchNorm):
    """BatchNorm whose training statistics are those of the global batch of all ranks.

    What ``nn.SyncBatchNorm`` computes, for the CPU (gloo) backend, where ``nn.SyncBatchNorm``
    refuses to run (its fused kernels exist for GPUs only): :class:`_GlobalBatchNormFn`, one
    all-reduce of per-channel sums in the forward and one in the backward pass, so the
    normalisation, the running statistics and the gradients equal those of one process holding
    the whole batch, up to float rounding.  Same parameters and buffers as ``nn.BatchNorm*d``
    (checkpoints load into the plain model).  Outside training, or in a single process, it is
    the plain BatchNorm.
    """

    group = None
    world = 1
    rank = 0

    def _check_input_dim(self, input):
        if input.dim() < 2:
            raise ValueError(f"expected at least 2D input (got {input.dim()}D input)")

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if not self.training or self.world <= 1:
            return super().forward(x)
        self._check_input_dim(x)
        running = None
        if self.track_running_stats:
            self.num_batches_tracked.add_(1)
            f = 1.0 / float(self.num_batches_tracked) if self.momentum is None else self.momentum
            running = (self.running_mean, self.running_var, f)
        weight = self.weight if self.affine else None
        bias = self.bias if self.affine else None
        with torch.autocast(x.device.type, enabled=False):
            y = _GlobalBatchNormFn.apply(x.float(), weight, bias, self.eps, self.group, running)
        return y.to(x.dtype)


def convert_sync_batchnorm(module: nn.Module, ctx: DistContext, device) -> nn.Module:
    """BatchNorm over the global batch: nn.SyncBatchNorm on CUDA, GlobalBatchNorm elsewhere."""
    if device.type == "cuda":
        return nn.SyncBatchNorm.convert_sync_batchnorm(module, ctx.bn_group)
    if isinstance(module, nn.modules.batchnorm._BatchNorm) and not isinstance(
        module, GlobalBatchNorm
    ):
        new = GlobalBatchNorm(
            module.num_features,
            module.eps,
            module.momentum,
            module.affine,
            module.track_running_stats,
            device=device,
        )
        new.load_state_dict(module.state_dict())
        new.train(module.training)
        new.group, new.world, new.rank = ctx.bn_group, ctx.world, ctx.rank
        return new
    for name, child in list(module.named_children()):
        new = convert_sync_batchnorm(child, ctx, device)
        if new is not child:
            setattr(module, name, new)
    return module
