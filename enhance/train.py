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
:func:`~enhance.engine.loop.fit`; this module is its plain objective, :class:`RecoveryObjective`.
Task-driven training (``enhance.taskdriven``) is the other.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from enhance.engine.config import NonFiniteLoss, TrainConfig
from enhance.engine.launch import launch as launch_processes
from enhance.engine.loop import Objective, RunStart, Validation, fit, prepare_run
from enhance.engine.runtime import Runtime
from enhance.losses import get_loss, resolve_loss
from enhance.models import build, model_info

__all__ = [
    "NonFiniteLoss",
    "RecoveryObjective",
    "TrainConfig",
    "launch",
    "psnr_validation",
    "train",
]


class RecoveryObjective(Objective):
    """The model's own recovery loss (``enhance.losses``; Charbonnier for ours) on
    (degraded, clean) pairs: ``loss(model.forward_features(degraded), degraded, clean)``.
    The forward pass runs under the run's autocast, the loss in float32."""

    kind = "recovery"
    plannable = True

    def __init__(self, enhancer: nn.Module, loss_name: str):
        super().__init__()
        self.enhancer = enhancer
        self.loss_name = loss_name
        self.loss_fn = get_loss(loss_name)

    def training_loss(self, batch, runtime: Runtime) -> tuple[Tensor, dict[str, float]]:
        degraded, clean = batch
        with runtime.autocast():
            out = self.enhancer.forward_features(degraded)
        return self.loss_fn(out, degraded, clean)


def psnr_validation(cfg: TrainConfig) -> Validation:
    """PSNR / SSIM of the first ``cfg.val_samples`` pairs of ``cfg.val_split``; best = PSNR."""

    def run(model: nn.Module, rt: Runtime) -> dict:
        from enhance.evaluate import evaluate_model

        res = evaluate_model(
            model,
            cfg.shards,
            split=cfg.val_split,
            device=rt.device,
            amp_dtype=rt.amp_dtype,
            channels_last=rt.channels_last,
            limit=cfg.val_samples,
            progress=False,
        )
        return {"val_psnr": res["model"]["psnr"], "val_ssim": res["model"]["ssim"]}

    return Validation(run, "val_psnr", higher_better=True)


def train(cfg: TrainConfig, resume: bool = False) -> dict:
    """Run (or resume) plain training; returns a summary dict.  Raises NonFiniteLoss on NaN /
    inf.  Under a distributed launcher this is one rank of a DDP run (module docstring)."""
    from enhance.augment import crop_size
    from enhance.data import OnlinePairDataset, PairDataset

    start: RunStart = prepare_run(cfg, resume, RecoveryObjective.kind)
    with start:  # the run folder's lock, released however this ends
        cfg = start.cfg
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
        return fit(start, objective, data, validate=validate)


def launch(
    cfg: TrainConfig, resume: bool = False, nproc: int = 1, threads: int | None = None
) -> dict:
    """:func:`train` as a DDP run of ``nproc`` local processes (``enhance.engine.launch``)."""
    return launch_processes(train, (cfg, resume), nproc=nproc, threads=threads)
