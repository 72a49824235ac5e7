"""``enhance train``: train an enhancement model on weathergen shards.

Defaults are the paper's recipe (section IV-A): Adam, lr 1e-4 divided by 5 at epochs 30, 50 and
80, 100 epochs, batch 8, full 1024 x 512 frames (``--crop`` gives random crops instead), random
flips, and each model's own loss (``enhance.losses``: Charbonnier for ours).  Every value is an
option of :class:`TrainConfig`.

Run folder (``--out``)::

    config.json   the resolved configuration
    log.csv       one row per step: step, epoch, batch, loss, lr, samples_per_s, elapsed_s
    log.json      the same steps with the loss parts, plus one summary per epoch
    loss.png      the loss curve
    last.pt       the latest state (every --save-every steps, every epoch end, at the stop)
    last.prev.pt  the state last.pt held before the latest save (the fallback of --resume)
    best.pt       the best finished epoch (highest validation PSNR with --val-samples, else the
                  lowest mean training loss; the final state when no epoch finished)

Checkpoints are written atomically (temporary file, fsync, ``os.replace``) and hold only tensors
and primitive containers, so ``torch.load(path, weights_only=True)`` reads them: the model and
optimizer state dicts, the GradScaler state, the torch RNG states (as tensors), the position
(step, epoch, batch within the epoch, the epoch's running loss) and the configuration as a JSON
string.

Exact resume: the order of epoch e is a permutation drawn from (seed, e) and every crop/flip from
(seed, e, index) (``enhance.data``), the learning rate is a function of the epoch, and the
checkpoint stores the step, so ``--resume`` continues a killed run with the very batches and
optimizer state it would have seen: the parameters after resuming from step k to step n equal
those of an uninterrupted run to step n (tests/test_train.py).

Online weather (``--online``, :class:`enhance.data.OnlinePairDataset`): the training pairs are
rendered on the fly from the train split's clean frames and depth with the shards' own sampling
ranges (``weathergen.transforms``), new weather each epoch, none written; sample (epoch, index)
draws its weather from (seed, epoch, index) like its crop, so resume stays exact. Validation
still scores the stored pairs of ``--val-split``.

Ctrl-C finishes the step in flight, saves ``last.pt`` and stops (exact to resume); a second
Ctrl-C stops at once.

Checkpoint faults (``enhance.engine.checkpoint``): ``last.pt`` is never overwritten in place. A
save writes a temporary file, fsyncs it, moves the current ``last.pt`` to ``last.prev.pt`` and the
new file to ``last.pt``, then fsyncs the folder.  Every checkpoint carries a SHA-256 of its contents
(``sha256``, over the tensors' bytes and the primitives), checked on load.  ``--resume`` takes
``last.pt`` if it loads and verifies, else ``last.prev.pt`` (with a warning): a run killed in the
middle of a save (before, between or after the two renames) or a truncated / corrupted ``last.pt``
resumes from the previous good checkpoint; the stale temporary files are deleted
(tests/test_ddp.py).

Distributed data parallel (DDP)::

    torchrun --nproc-per-node N -m enhance train SHARDS ...     # any launcher that sets RANK etc.
    enhance train SHARDS --nproc N ...                          # N local processes, loopback

``train()`` joins the process group described by the environment (``RANK``, ``WORLD_SIZE``,
``MASTER_ADDR``, ``MASTER_PORT``; gloo on CPU, nccl on CUDA with one GPU per local rank) and wraps
the model in ``DistributedDataParallel``.  ``--batch-size`` is the **global** batch: each of the W
ranks takes ``batch_size / W`` samples (it must divide), and rank r's part of global batch k is the
r-th contiguous slice of the very batch a single process would use at step k (same (seed, epoch)
order, same per-sample crops and flips: :class:`enhance.data.EpochSampler`).  The gradients are
averaged over the ranks, so a W-process step is the single-process step up to float
rounding.  BatchNorm sees the global batch too (``TrainConfig.sync_bn``, on by default):
``nn.SyncBatchNorm`` on CUDA, :class:`enhance.engine.ddp.GlobalBatchNorm` (the same statistics,
summed over the ranks with gloo) on CPU, where ``nn.SyncBatchNorm`` does not run. That costs one
small all-reduce per BatchNorm layer in the forward and one in the backward pass, each a point
where every rank waits for the slowest (benchmarks/bench_ddp.py measures it); with
``sync_bn=False`` every rank normalises by its own slice of B / W samples, as plain DDP does:
faster, but no longer the single-process computation.  Only rank 0 logs, shows the progress bar,
validates and writes checkpoints; the logged loss is the mean over the ranks.  The checkpoint holds
only world-size independent state (the unwrapped model, the optimizer, the global step / epoch /
batch, rank 0's RNG), so ``--resume`` works with any number of processes, including 1.

The loop itself (run folder, checkpoints, resume, DDP, interrupt) is ``enhance.engine``'s
:func:`~enhance.engine.loop.fit`, the objectives are ``enhance.objectives``'.  This module is the
one entry of a training run, :func:`train`: plain (:class:`~enhance.objectives.RecoveryObjective`
on the shards' pairs) or, when the configuration holds a task (``TrainConfig.task``),
task-driven (``enhance.taskdriven``).  A resume trains what the run folder's checkpoint stored.
"""

from __future__ import annotations

import torch

from enhance.engine.config import NonFiniteLoss, TaskOptions, TrainConfig
from enhance.engine.launch import launch as launch_processes
from enhance.engine.loop import RunParts, RunStart, fit, prepare_run
from enhance.evaluate import psnr_validation
from enhance.losses import resolve_loss
from enhance.models import build, model_info
from enhance.objectives import RecoveryObjective

__all__ = [
    "NonFiniteLoss",
    "RunParts",
    "TaskOptions",
    "TrainConfig",
    "launch",
    "psnr_validation",
    "train",
]


def recovery_run(cfg: TrainConfig) -> RunParts:
    """Plain training: the model's recovery loss on the split's (degraded, clean) pairs, stored
    or rendered on the fly (``cfg.online``)."""
    from enhance.augment import crop_size
    from enhance.data import OnlinePairDataset, PairDataset

    crop = crop_size(cfg.crop)
    multiple = model_info(cfg.model).input_multiple
    if crop is not None and any(c % multiple for c in crop):
        raise ValueError(f"{cfg.model} needs --crop to be a multiple of {multiple}")
    torch.manual_seed(cfg.seed)
    objective = RecoveryObjective(
        build(cfg.model, **cfg.model_kwargs), resolve_loss(cfg.loss, cfg.model)
    )
    pairs = OnlinePairDataset if cfg.online else PairDataset
    data = pairs(cfg.shards, cfg.train_split, crop=cfg.crop, flip=cfg.flip, seed=cfg.seed)
    validate = psnr_validation(cfg) if cfg.val_samples > 0 else None
    return RunParts(objective, data, validate=validate)


def train(cfg: TrainConfig, resume: bool = False) -> dict:
    """Run (or resume) a training run; returns a summary dict.  What trains is the
    configuration's ``kind`` (on ``resume``: the run's stored configuration's, so the run
    continues as it was started whatever ``cfg.task`` says): plain training, task-driven
    training (``enhance.taskdriven``) or the pre-training of a task network
    (``enhance.taskpretrain``).  Raises NonFiniteLoss on NaN / inf.  Under a distributed
    launcher this is one rank of a DDP run (module docstring)."""
    start: RunStart = prepare_run(cfg, resume)
    with start:  # the run folder's lock, released however this ends
        parts = run_parts(start.cfg, start.checkpoint)
        return fit(
            start,
            parts.objective,
            parts.data,
            collate_fn=parts.collate_fn,
            validate=parts.validate,
            hooks=parts.hooks,
        )


def run_parts(cfg: TrainConfig, checkpoint: dict | None = None) -> RunParts:
    """The objective, data, validation and hooks of the run ``cfg`` (``checkpoint``: the one a
    resume continues from)."""
    if cfg.kind == "task-driven":
        from enhance.taskdriven import task_driven_run

        return task_driven_run(cfg, checkpoint)
    if cfg.kind == "task-pretrain":
        from enhance.taskpretrain import task_pretrain_run

        return task_pretrain_run(cfg, checkpoint)
    return recovery_run(cfg)


def launch(
    cfg: TrainConfig, resume: bool = False, nproc: int = 1, threads: int | None = None
) -> dict:
    """:func:`train` as a DDP run of ``nproc`` local processes (``enhance.engine.launch``)."""
    return launch_processes(train, (cfg, resume), nproc=nproc, threads=threads)
