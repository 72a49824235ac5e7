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

Checkpoint faults: ``last.pt`` is never overwritten in place.  A save writes a temporary file,
fsyncs it, moves the current ``last.pt`` to ``last.prev.pt`` and the new file to ``last.pt``, then
fsyncs the folder.  Every checkpoint carries a SHA-256 of its contents (``sha256``, over the
tensors' bytes and the primitives), checked on load.  ``--resume`` takes ``last.pt`` if it loads
and verifies, else ``last.prev.pt`` (with a warning): a run killed in the middle of a save
(before, between or after the two renames) or a truncated / corrupted ``last.pt`` resumes from
the previous good checkpoint; the stale temporary files are deleted (tests/test_ddp.py).

Distributed data parallel (DDP)::

    torchrun --nproc-per-node N -m enhance train SHARDS ...     # any launcher that sets RANK etc.
    enhance train SHARDS --nproc N ...                          # N local processes, loopback

``train()`` joins the process group described by the environment (``RANK``, ``WORLD_SIZE``,
``MASTER_ADDR``, ``MASTER_PORT``; gloo on CPU, nccl on CUDA with one GPU per local rank) and wraps
the model in ``DistributedDataParallel``.  ``--batch-size`` is the **global** batch: each of the
W ranks takes ``batch_size / W`` samples (it must divide), and rank r's part of global batch k is
the r-th contiguous slice of the very batch a single process would use at step k (same
(seed, epoch) order, same per-sample crops and flips: :class:`DistributedEpochSampler`).  The
gradients are averaged over the ranks, so a W-process step is the single-process step up to float
rounding.  BatchNorm sees the global batch too (``TrainConfig.sync_bn``, on by default):
``nn.SyncBatchNorm`` on CUDA, :class:`GlobalBatchNorm` (the same statistics, summed over the
ranks with gloo) on CPU, where ``nn.SyncBatchNorm`` does not run.  That costs one small
all-reduce per BatchNorm layer in the forward and one in the backward pass, each a point where
every rank waits for the slowest (benchmarks/bench_ddp.py measures it); with ``sync_bn=False``
every rank normalises by its own slice of B / W samples, as plain DDP does: faster, but no
longer the single-process computation.  Only rank 0 logs, shows the progress bar, validates
and writes checkpoints; the logged loss is the mean over the ranks.  The checkpoint holds only
world-size independent state (the unwrapped model, the optimizer, the global step / epoch /
batch, rank 0's RNG), so ``--resume`` works with any number of processes, including 1.
"""

from __future__ import annotations

import contextlib
import csv
import dataclasses
import hashlib
import json
import math
import os
import socket
import sys
import tempfile
import time
import warnings
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import torch
from torch import nn
from torch.utils.data import DataLoader, Sampler

from enhance.data import (
    LOADER_CONTEXT,
    PairDataset,
    _worker_init,
    batches_per_epoch,
    epoch_order,
    train_loader,
)
from enhance.losses import get_loss, resolve_loss
from enhance.models import build, pin_kwargs, stored_kwargs

CKPT_FORMAT = "enhance-checkpoint-1"
AMP_MODES = ("none", "bf16", "fp16")
# fields a --resume may change (they set how long / where it runs, not what it computes)
PLOT_EVERY_S = 30.0
RESUME_OVERRIDES = ("epochs", "max_steps", "max_time", "workers", "save_every", "progress")


class NonFiniteLoss(RuntimeError):
    """The training loss became NaN or infinite."""


@dataclass
class TrainConfig:
    """Everything that determines a training run (stored in config.json and every checkpoint)."""

    shards: str
    model: str = "ours71"
    model_kwargs: dict = field(default_factory=dict)
    out: str = "runs/train"
    epochs: int = 100
    milestones: tuple[int, ...] = (30, 50, 80)
    lr_gamma: float = 0.2
    lr: float = 1e-4
    batch_size: int = 8
    crop: int | None = None  # None / 0 = full frames (the paper trains at 1024 x 512)
    flip: bool = True
    loss: str = "auto"
    max_steps: int | None = None
    max_time: float | None = None  # seconds of this invocation
    device: str = "auto"
    amp: str = "none"
    channels_last: bool | None = None  # None = on (see resolve)
    workers: int = -1  # -1 = 0 on CPU, 4 on CUDA
    seed: int = 0
    save_every: int = 0
    val_samples: int = 0
    train_split: str = "train"
    val_split: str = "test"
    grad_clip: float | None = None
    progress: bool = True
    sync_bn: bool = True  # under DDP: BatchNorm statistics over the global batch

    def to_json(self) -> str:
        d = dataclasses.asdict(self)
        d["milestones"] = list(self.milestones)
        return json.dumps(d, sort_keys=True)

    @classmethod
    def from_json(cls, text: str) -> TrainConfig:
        d = json.loads(text)
        names = {f.name for f in dataclasses.fields(cls)}
        d = {k: v for k, v in d.items() if k in names}
        d["milestones"] = tuple(d.get("milestones", ()))
        return cls(**d)


def resolve_device(name: str) -> torch.device:
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    dev = torch.device(name)
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise ValueError("--device cuda requested but CUDA is not available on this machine")
    return dev


def autocast_dtype(amp: str, device: torch.device) -> torch.dtype | None:
    """The autocast dtype of --amp (None = fp32)."""
    if amp not in AMP_MODES:
        raise ValueError(f"--amp must be one of {', '.join(AMP_MODES)}, got {amp!r}")
    if amp == "none":
        return None
    if amp == "fp16" and device.type != "cuda":
        raise ValueError("--amp fp16 needs CUDA; on CPU use --amp bf16")
    return torch.bfloat16 if amp == "bf16" else torch.float16


def lr_at(cfg: TrainConfig, epoch: int) -> float:
    """Step schedule: lr * gamma^(number of milestones reached by ``epoch``, 0-based)."""
    return cfg.lr * cfg.lr_gamma ** sum(1 for m in cfg.milestones if epoch >= m)


def _fsync_dir(directory: Path) -> None:
    """Make a rename in ``directory`` durable (no-op where folders cannot be opened)."""
    try:
        fd = os.open(directory, os.O_RDONLY)
    except OSError:  # pragma: no cover  (e.g. Windows)
        return
    try:
        os.fsync(fd)
    except OSError:  # pragma: no cover
        pass
    finally:
        os.close(fd)


def _write_tmp(obj, path: Path) -> Path:
    """torch.save ``obj`` to a fsynced temporary file beside ``path``; its path."""
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    try:
        with open(tmp, "wb") as f:
            torch.save(obj, f)
            f.flush()
            os.fsync(f.fileno())
    except BaseException:
        with contextlib.suppress(OSError):
            tmp.unlink()
        raise
    return tmp


def atomic_torch_save(obj, path: Path) -> None:
    """torch.save to a temporary file, fsync, rename over ``path``, fsync the folder."""
    path = Path(path)
    os.replace(_write_tmp(obj, path), path)
    _fsync_dir(path.parent)


def atomic_bytes(path: Path, data: bytes) -> None:
    """Write ``data`` to a fsynced temporary file beside ``path``, then rename it over ``path``;
    on any failure the temporary file is removed and ``path`` is untouched."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    try:
        with open(tmp, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    finally:
        with contextlib.suppress(OSError):
            tmp.unlink()


def atomic_text(path: Path, text: str) -> None:
    atomic_bytes(path, text.encode())


def previous_path(path: str | os.PathLike) -> Path:
    """Where :func:`save_checkpoint` keeps the previous checkpoint: last.pt -> last.prev.pt."""
    path = Path(path)
    return path.with_name(f"{path.stem}.prev{path.suffix}")


def save_checkpoint(obj: dict, path: str | os.PathLike, keep_previous: bool = True) -> None:
    """Write a checkpoint so that a kill at any moment leaves a good one to resume from.

    Temporary file + fsync, then the current ``path`` becomes :func:`previous_path` and the new
    file ``path`` (two renames), then the folder is fsynced.  Killed while writing: ``path`` is
    untouched; killed between the renames: ``path`` is missing and the previous one is in place.
    """
    path = Path(path)
    tmp = _write_tmp(obj, path)
    if keep_previous and path.exists():
        os.replace(path, previous_path(path))
    os.replace(tmp, path)
    _fsync_dir(path.parent)


def _hash_into(h, obj) -> None:
    if isinstance(obj, torch.Tensor):
        t = obj.detach().cpu().contiguous()
        h.update(f"T{t.dtype}{tuple(t.shape)}".encode())
        h.update(t.reshape(-1).view(torch.uint8).numpy().tobytes())
    elif isinstance(obj, dict):
        h.update(b"D%d" % len(obj))
        for k in sorted(obj, key=repr):
            h.update(repr(k).encode())
            _hash_into(h, obj[k])
    elif isinstance(obj, list | tuple):
        h.update(b"L%d" % len(obj))
        for v in obj:
            _hash_into(h, v)
    else:
        h.update(f"{type(obj).__name__}:{obj!r}".encode())


def checkpoint_digest(ckpt: dict) -> str:
    """SHA-256 over a checkpoint's contents (tensor bytes, dtypes, shapes, keys, primitives),
    its own ``sha256`` entry left out."""
    h = hashlib.sha256()
    _hash_into(h, {k: v for k, v in ckpt.items() if k != "sha256"})
    return h.hexdigest()


REQUIRED_KEYS = ("model", "optimizer", "scaler", "rng", "config", "step", "epoch")


def load_checkpoint(path: str | os.PathLike, map_location="cpu", verify: bool = True) -> dict:
    """Read a checkpoint with ``weights_only=True``; check its format and (``verify``) its
    SHA-256 when it carries one.  Raises ValueError on anything that does not check out."""
    try:
        ckpt = torch.load(path, map_location=map_location, weights_only=True)
    except FileNotFoundError:
        raise
    except Exception as e:  # a truncated zip, a broken pickle, ...
        raise ValueError(f"{path}: unreadable checkpoint ({type(e).__name__}: {e})") from e
    if not isinstance(ckpt, dict) or ckpt.get("format") != CKPT_FORMAT:
        raise ValueError(f"{path}: not an enhance checkpoint")
    if verify and "sha256" in ckpt and checkpoint_digest(ckpt) != ckpt["sha256"]:
        raise ValueError(f"{path}: checksum mismatch (the file is corrupt)")
    return ckpt


def load_resume_checkpoint(run_dir: str | os.PathLike) -> tuple[dict, Path]:
    """(checkpoint, its path) to resume ``run_dir`` from: ``last.pt`` if it loads, verifies and
    holds a training state, else ``last.prev.pt`` (with a warning)."""
    run_dir = Path(run_dir)
    last = run_dir / "last.pt"
    problems = []
    for path in (last, previous_path(last)):
        if not path.is_file():
            problems.append(f"{path.name}: missing")
            continue
        try:
            ckpt = load_checkpoint(path)
            missing = [k for k in REQUIRED_KEYS if k not in ckpt]
            if missing:
                raise ValueError(f"{path}: incomplete checkpoint (no {', '.join(missing)})")
        except ValueError as e:
            problems.append(str(e))
            continue
        if path != last:
            warnings.warn(
                f"--resume: {'; '.join(problems)}; resuming from the previous checkpoint "
                f"{path} (step {ckpt['step']})",
                RuntimeWarning,
                stacklevel=2,
            )
        return ckpt, path
    raise FileNotFoundError(f"--resume: no good checkpoint in {run_dir} ({'; '.join(problems)})")


def remove_stale_temps(run_dir: str | os.PathLike) -> list[Path]:
    """Delete the temporary files a killed run left behind (``.NAME.tmp-PID``)."""
    gone = []
    for p in Path(run_dir).glob(".*.tmp-*"):
        with contextlib.suppress(OSError):
            p.unlink()
            gone.append(p)
    return gone


def model_from_checkpoint(
    path: str | os.PathLike, device: str | torch.device = "cpu"
) -> tuple[nn.Module, dict]:
    """(model in eval mode on ``device``, checkpoint dict)."""
    ckpt = load_checkpoint(path)
    name = ckpt["model_name"]
    model = build(name, **stored_kwargs(name, json.loads(ckpt["model_kwargs"])))
    model.load_state_dict(ckpt["model"])
    return model.to(device).eval(), ckpt


def _rng_state() -> dict:
    # world-size independent: the CPU generator and the current CUDA device's one (rank 0's)
    state = {"torch": torch.get_rng_state()}
    if torch.cuda.is_available():
        state["cuda"] = torch.cuda.get_rng_state()
    return state


def _set_rng_state(state: dict) -> None:
    torch.set_rng_state(state["torch"])
    cuda = state.get("cuda")
    if cuda is not None and torch.cuda.is_available():
        if isinstance(cuda, list | tuple):  # older checkpoints: every device's state
            cuda = cuda[min(torch.cuda.current_device(), len(cuda) - 1)] if cuda else None
        if cuda is not None:
            torch.cuda.set_rng_state(cuda)


class Logger:
    """log.csv (appended per step) and log.json (rewritten at epoch ends and at the stop)."""

    COLUMNS = ("step", "epoch", "batch", "loss", "lr", "samples_per_s", "elapsed_s")

    def __init__(self, run_dir: Path, upto_step: int | None):
        self.csv_path = run_dir / "log.csv"
        self.json_path = run_dir / "log.json"
        self.steps: list[dict] = []
        self.epochs: list[dict] = []
        if upto_step is not None:
            # a resumed run keeps the history up to its checkpoint (log.csv has every step)
            if self.json_path.is_file():
                doc = json.loads(self.json_path.read_text())
                self.epochs = [e for e in doc.get("epochs", []) if e["last_step"] <= upto_step]
            if self.csv_path.is_file():
                with open(self.csv_path) as f:
                    for row in csv.DictReader(f):
                        r = {k: float(v) for k, v in row.items()}
                        for k in ("step", "epoch", "batch"):
                            r[k] = int(r[k])
                        if r["step"] <= upto_step:
                            self.steps.append(r)
        with open(self.csv_path, "w", newline="") as f:
            w = csv.writer(f)
            w.writerow(self.COLUMNS)
            for r in self.steps:
                w.writerow([r[c] for c in self.COLUMNS])
        self._csv = open(self.csv_path, "a", newline="")  # noqa: SIM115
        self._writer = csv.writer(self._csv)

    def step(self, row: dict) -> None:
        self.steps.append(row)
        self._writer.writerow([row[c] for c in self.COLUMNS])
        self._csv.flush()

    def epoch(self, row: dict) -> None:
        self.epochs.append(row)

    def dump(self, extra: dict | None = None) -> None:
        doc = {"steps": self.steps, "epochs": self.epochs}
        doc.update(extra or {})
        atomic_text(self.json_path, json.dumps(doc) + "\n")

    def plot(self, path: Path, title: str) -> None:
        if not self.steps:
            return
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
        import numpy as np

        s = np.array([r["step"] for r in self.steps])
        loss = np.array([r["loss"] for r in self.steps])
        fig, ax = plt.subplots(figsize=(6, 3.6), dpi=110)
        ax.plot(s, loss, lw=0.7, alpha=0.5, label="step loss")
        if len(loss) >= 5:
            k = max(2, len(loss) // 20)
            sm = np.convolve(loss, np.ones(k) / k, mode="valid")
            ax.plot(s[k - 1 :], sm, lw=1.5, label=f"mean of {k} steps")
        if self.epochs:
            ax.plot(
                [e["last_step"] for e in self.epochs],
                [e["mean_loss"] for e in self.epochs],
                "o-",
                ms=3,
                label="epoch mean",
            )
        ax.set_xlabel("step")
        ax.set_ylabel("training loss")
        ax.set_title(title, fontsize=9)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
        fig.tight_layout()
        tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
        fig.savefig(tmp, format="png")
        plt.close(fig)
        os.replace(tmp, path)

    def close(self) -> None:
        self._csv.close()


class _NullLogger(Logger):
    """What ranks other than 0 log: nothing on disk (the steps are kept for the summary)."""

    def __init__(self):
        self.steps, self.epochs = [], []

    def step(self, row: dict) -> None:
        self.steps.append(row)

    def dump(self, extra: dict | None = None) -> None:
        pass

    def plot(self, path: Path, title: str) -> None:
        pass

    def close(self) -> None:
        pass


def _checkpoint(model, opt, scaler, cfg, pos: dict, extra: dict | None = None) -> dict:
    ckpt = {
        "format": CKPT_FORMAT,
        "model_name": cfg.model,
        "model_kwargs": json.dumps(cfg.model_kwargs, sort_keys=True),
        "config": cfg.to_json(),
        "model": model.state_dict(),
        "optimizer": opt.state_dict(),
        "scaler": scaler.state_dict(),
        "rng": _rng_state(),
        **pos,
        **(extra or {}),
    }
    ckpt["sha256"] = checkpoint_digest(ckpt)
    return ckpt


# ---------------------------------------------------------------------------------------------
# Distributed data parallel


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


def _env_world() -> int:
    return int(os.environ.get("WORLD_SIZE", "1") or 1)


def setup_distributed(device_name: str) -> tuple[DistContext, torch.device]:
    """Join the process group the environment describes (``WORLD_SIZE`` > 1, or an already
    initialised group); (context, this rank's device).  gloo on CPU, nccl on CUDA."""
    import torch.distributed as dist

    world = _env_world()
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


def _teardown(ctx: DistContext) -> None:
    import torch.distributed as dist

    if ctx.owns_group and dist.is_initialized():
        dist.destroy_process_group()


def _mean_over_ranks(ctx: DistContext, values: list[float], device) -> list[float]:
    """The mean of ``values`` over the ranks (one all-reduce)."""
    if not ctx.distributed:
        return values
    import torch.distributed as dist

    t = torch.tensor(values, dtype=torch.float64 if device.type == "cpu" else torch.float32)
    t = t.to(device)
    dist.all_reduce(t)
    return [float(v) / ctx.world for v in t.cpu()]


def _from_rank0(ctx: DistContext, flag: bool, device) -> bool:
    """Rank 0's ``flag`` on every rank (decisions that must agree, e.g. stopping on time)."""
    if not ctx.distributed:
        return flag
    import torch.distributed as dist

    t = torch.tensor([1.0 if flag else 0.0], device=device)
    dist.broadcast(t, 0)
    return bool(t.item())


class DistributedEpochSampler(Sampler):
    """Rank ``rank``'s ``(epoch, index)`` keys of one epoch, from global batch ``start_batch``.

    The DistributedSampler of this harness: global batch k is ``epoch_order(...)[k*B:(k+1)*B]``
    (B = ``batch_size``, the global batch), exactly the batch a single process takes at step k,
    and rank r takes its r-th contiguous slice of B / world samples.  Only full global batches
    (the last incomplete one is dropped, as single-process training does).
    """

    def __init__(
        self,
        n: int,
        seed: int,
        epoch: int,
        batch_size: int,
        rank: int,
        world: int,
        start_batch: int = 0,
        shuffle: bool = True,
    ):
        if batch_size % world:
            raise ValueError(
                f"--batch-size {batch_size} (the global batch) must be a multiple of the "
                f"{world} processes"
            )
        if n < batch_size:
            raise ValueError(
                f"the split holds {n} samples, fewer than one global batch of {batch_size}; "
                "lower --batch-size"
            )
        self.n, self.seed, self.epoch, self.shuffle = n, seed, epoch, shuffle
        self.batch_size, self.rank, self.world = batch_size, rank, world
        self.local = batch_size // world
        self.start_batch = start_batch

    def __iter__(self) -> Iterator[tuple[int, int]]:
        order = epoch_order(self.n, self.seed, self.epoch, self.shuffle)
        for b in range(self.start_batch, self.n // self.batch_size):
            lo = b * self.batch_size + self.rank * self.local
            for i in order[lo : lo + self.local]:
                yield self.epoch, int(i)

    def __len__(self) -> int:
        return max(0, self.n // self.batch_size - self.start_batch) * self.local


def distributed_loader(
    dataset: PairDataset,
    batch_size: int,
    epoch: int,
    seed: int,
    rank: int,
    world: int,
    start_batch: int = 0,
    workers: int = 0,
    pin_memory: bool = False,
) -> DataLoader:
    """Rank ``rank``'s DataLoader of one epoch (batches of ``batch_size / world``)."""
    sampler = DistributedEpochSampler(
        len(dataset), seed, epoch, batch_size, rank, world, start_batch=start_batch
    )
    gen = torch.Generator()
    gen.manual_seed(int(seed) * 1_000_003 + int(epoch))
    return DataLoader(
        dataset,
        batch_size=sampler.local,
        sampler=sampler,
        drop_last=False,
        num_workers=workers,
        worker_init_fn=_worker_init if workers > 0 else None,
        multiprocessing_context=LOADER_CONTEXT if workers > 0 else None,
        generator=gen,
        pin_memory=pin_memory,
        persistent_workers=False,
    )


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


class _Features(nn.Module):
    """``forward`` = the model's ``forward_features``: what DDP wraps (DDP hooks ``forward``)."""

    def __init__(self, net: nn.Module):
        super().__init__()
        self.net = net

    def forward(self, x):
        return self.net.forward_features(x)


def validate(model, cfg: TrainConfig, device, amp_dtype, channels_last) -> dict:
    """PSNR / SSIM of the first ``cfg.val_samples`` pairs of the validation split."""
    from enhance.evaluate import evaluate_model

    res = evaluate_model(
        model,
        cfg.shards,
        split=cfg.val_split,
        device=device,
        amp_dtype=amp_dtype,
        channels_last=channels_last,
        limit=cfg.val_samples,
        progress=False,
    )
    return {"val_psnr": res["model"]["psnr"], "val_ssim": res["model"]["ssim"]}


def train(cfg: TrainConfig, resume: bool = False) -> dict:
    """Run (or resume) training; returns a summary dict.  Raises NonFiniteLoss on NaN / inf.

    Under a distributed launcher (``WORLD_SIZE`` > 1 in the environment, or an initialised
    process group) this is one rank of a DDP run (see the module docstring); the summary's
    ``rank`` says which.
    """
    ctx, device = setup_distributed(cfg.device)
    try:
        return _train(cfg, resume, ctx, device)
    finally:
        _teardown(ctx)


def _train(cfg: TrainConfig, resume: bool, ctx: DistContext, device: torch.device) -> dict:
    run_dir = Path(cfg.out)
    last_path, best_path = run_dir / "last.pt", run_dir / "best.pt"
    main_rank = ctx.is_main
    ckpt = None
    resumed_from = None
    if resume:
        ckpt, resumed_from = load_resume_checkpoint(run_dir)
        stored = TrainConfig.from_json(ckpt["config"])
        for name in RESUME_OVERRIDES:
            setattr(stored, name, getattr(cfg, name))
        stored.out = cfg.out
        stored.model_kwargs = stored_kwargs(stored.model, stored.model_kwargs)
        cfg = stored
    elif last_path.exists() or previous_path(last_path).exists():
        raise FileExistsError(
            f"{run_dir} already holds a run (last.pt); pass --resume or choose another --out"
        )
    else:
        cfg = dataclasses.replace(cfg, model_kwargs=pin_kwargs(cfg.model, cfg.model_kwargs))
    if ctx.distributed and cfg.batch_size % ctx.world:
        raise ValueError(
            f"--batch-size {cfg.batch_size} is the global batch and must be a multiple of the "
            f"{ctx.world} processes"
        )
    if main_rank:
        run_dir.mkdir(parents=True, exist_ok=True)
        if resume:
            remove_stale_temps(run_dir)
            if resumed_from != last_path and last_path.exists():
                # keep the bad file for inspection, out of the way of the next save's rotation
                os.replace(last_path, run_dir / "last.pt.corrupt")

    amp_dtype = autocast_dtype(cfg.amp, device)
    # channels_last by default: with NCHW the ours nets' depthwise convs run ~10x slower on CPU
    channels_last = cfg.channels_last if cfg.channels_last is not None else True
    mem = torch.channels_last if channels_last else torch.contiguous_format
    workers = cfg.workers if cfg.workers >= 0 else (4 if device.type == "cuda" else 0)
    loss_name = resolve_loss(cfg.loss, cfg.model)
    loss_fn = get_loss(loss_name)
    crop = cfg.crop or None
    if cfg.model == "deraindrop" and crop is not None and crop % 4:
        raise ValueError("deraindrop needs --crop to be a multiple of 4")
    if device.type == "cuda":
        torch.backends.cudnn.benchmark = True

    torch.manual_seed(cfg.seed)
    model = build(cfg.model, **cfg.model_kwargs).to(device=device, memory_format=mem)
    if ckpt is not None:
        model.load_state_dict(ckpt["model"])
    net = model  # the plain model: what checkpoints and validation use
    step_model = model.forward_features
    train_module: nn.Module = model
    if ctx.distributed:
        from torch.nn.parallel import DistributedDataParallel as DDP

        if cfg.sync_bn:
            net = convert_sync_batchnorm(model, ctx, device)
        import inspect

        # with synced statistics the buffers agree on every rank: no per-forward broadcast
        sync_kw = (
            "forward_sync_buffers"
            if "forward_sync_buffers" in inspect.signature(DDP.__init__).parameters
            else "broadcast_buffers"
        )
        train_module = DDP(
            _Features(net),
            device_ids=[device.index] if device.type == "cuda" else None,
            **{sync_kw: not cfg.sync_bn},
        )
        step_model = train_module
    opt = torch.optim.Adam(net.parameters(), lr=cfg.lr)
    scaler = torch.amp.GradScaler(device.type, enabled=amp_dtype == torch.float16)
    data = PairDataset(cfg.shards, cfg.train_split, crop=crop, flip=cfg.flip, seed=cfg.seed)
    n_batches = batches_per_epoch(len(data), cfg.batch_size)
    if ctx.distributed and len(data) < cfg.batch_size:
        raise ValueError(
            f"the {cfg.train_split} split holds {len(data)} samples, fewer than one global "
            f"batch of {cfg.batch_size}; lower --batch-size"
        )

    pos = {
        "step": 0,
        "epoch": 0,
        "batch_in_epoch": 0,
        "epoch_loss_sum": 0.0,
        "epoch_loss_n": 0,
        "best_metric": float("nan"),
        "best_epoch": -1,
        "elapsed_s": 0.0,
    }
    if ckpt is not None:
        opt.load_state_dict(ckpt["optimizer"])
        scaler.load_state_dict(ckpt["scaler"])
        _set_rng_state(ckpt["rng"])
        for k in pos:
            pos[k] = ckpt[k]
    resolved = json.loads(cfg.to_json())
    resolved.update(
        resolved_device=str(device),
        resolved_loss=loss_name,
        resolved_channels_last=channels_last,
        resolved_workers=workers,
        train_samples=len(data),
        batches_per_epoch=n_batches,
        parameters=sum(p.numel() for p in net.parameters()),
        torch=torch.__version__,
        threads=torch.get_num_threads(),
        world_size=ctx.world,
        backend=ctx.backend,
        per_rank_batch=cfg.batch_size // ctx.world,
    )
    if resumed_from is not None:
        resolved["resumed_from"] = resumed_from.name
    if main_rank:
        atomic_text(run_dir / "config.json", json.dumps(resolved, indent=1, sort_keys=True) + "\n")
        log = Logger(run_dir, upto_step=pos["step"] if ckpt is not None else None)
    else:
        log = _NullLogger()

    total = cfg.epochs * n_batches
    if cfg.max_steps is not None:
        total = min(total, cfg.max_steps)
    higher_better = cfg.val_samples > 0

    def state(**extra) -> dict:
        return _checkpoint(net, opt, scaler, cfg, pos, {"world_size": ctx.world, **extra})

    def save_last() -> None:
        if main_rank:
            save_checkpoint(state(), last_path)

    def better(metric: float) -> bool:
        best = pos["best_metric"]
        if math.isnan(best):
            return True
        return metric > best if higher_better else metric < best

    from tqdm import tqdm

    bar = tqdm(
        total=total,
        initial=pos["step"],
        unit="step",
        desc=f"train {cfg.model}" + (f" x{ctx.world}" if ctx.distributed else ""),
        disable=not (cfg.progress and main_rank),
        dynamic_ncols=True,
        file=sys.stderr,
    )
    t_start = time.perf_counter()
    last_plot = [t_start]
    elapsed0 = pos["elapsed_s"]
    stop_reason = "epochs"
    train_module.train()
    try:
        while pos["epoch"] < cfg.epochs and pos["step"] < total:
            epoch = pos["epoch"]
            lr = lr_at(cfg, epoch)
            for g in opt.param_groups:
                g["lr"] = lr
            if ctx.distributed:
                loader = distributed_loader(
                    data,
                    cfg.batch_size,
                    epoch,
                    cfg.seed,
                    ctx.rank,
                    ctx.world,
                    start_batch=pos["batch_in_epoch"],
                    workers=workers,
                    pin_memory=device.type == "cuda",
                )
            else:
                loader = train_loader(
                    data,
                    cfg.batch_size,
                    epoch,
                    cfg.seed,
                    start_batch=pos["batch_in_epoch"],
                    workers=workers,
                    pin_memory=device.type == "cuda",
                )
            t_last = time.perf_counter()
            stopped = False
            for deg, clean in loader:
                deg = deg.to(device, non_blocking=True).contiguous(memory_format=mem)
                clean = clean.to(device, non_blocking=True).contiguous(memory_format=mem)
                with torch.autocast(
                    device.type, dtype=amp_dtype or torch.float32, enabled=amp_dtype is not None
                ):
                    out = step_model(deg)
                loss, parts = loss_fn(out, deg, clean)
                value = float(loss.detach())
                if ctx.distributed:
                    # the global batch's loss (and parts): the mean of the ranks' equal slices
                    names = list(parts)
                    means = _mean_over_ranks(ctx, [value] + [parts[k] for k in names], device)
                    value, parts = means[0], dict(zip(names, means[1:], strict=True))
                if not math.isfinite(value):
                    where = (
                        f"{last_path} (step {pos['step']})"
                        if last_path.is_file()
                        else "none was written"
                    )
                    raise NonFiniteLoss(
                        f"training loss became {value} at step {pos['step'] + 1} "
                        f"(epoch {epoch}, lr {lr:g}); stopped without saving this state. "
                        f"Last checkpoint: {where}. Try a lower --lr, --amp none, or "
                        f"--grad-clip."
                    )
                opt.zero_grad(set_to_none=True)
                scaler.scale(loss).backward()
                if cfg.grad_clip:
                    scaler.unscale_(opt)
                    nn.utils.clip_grad_norm_(net.parameters(), cfg.grad_clip)
                scaler.step(opt)
                scaler.update()
                now = time.perf_counter()
                sps = deg.shape[0] * ctx.world / max(now - t_last, 1e-9)
                t_last = now
                pos["step"] += 1
                pos["batch_in_epoch"] += 1
                pos["epoch_loss_sum"] += value
                pos["epoch_loss_n"] += 1
                pos["elapsed_s"] = elapsed0 + now - t_start
                log.step(
                    {
                        "step": pos["step"],
                        "epoch": epoch,
                        "batch": pos["batch_in_epoch"],
                        "loss": value,
                        "lr": lr,
                        "samples_per_s": round(sps, 3),
                        "elapsed_s": round(pos["elapsed_s"], 3),
                        **{f"part_{k}": v for k, v in parts.items()},
                    }
                )
                bar.update(1)
                bar.set_postfix(loss=f"{value:.4f}", samples_s=f"{sps:.1f}", epoch=epoch)
                if cfg.save_every and pos["step"] % cfg.save_every == 0:
                    save_last()
                if pos["step"] >= total:
                    stopped, stop_reason = True, "max_steps"
                    break
                if cfg.max_time is not None and _from_rank0(
                    ctx, now - t_start >= cfg.max_time, device
                ):
                    stopped, stop_reason = True, "max_time"
                    break
            if pos["batch_in_epoch"] >= n_batches or not stopped:
                # epoch finished
                mean = pos["epoch_loss_sum"] / max(pos["epoch_loss_n"], 1)
                row = {"epoch": epoch, "last_step": pos["step"], "mean_loss": mean, "lr": lr}
                metric = mean
                if cfg.val_samples > 0 and main_rank:
                    train_module.eval()
                    row.update(validate(net, cfg, device, amp_dtype, channels_last))
                    train_module.train()
                    metric = row["val_psnr"]
                row["elapsed_s"] = round(pos["elapsed_s"], 3)
                log.epoch(row)
                pos.update(epoch=epoch + 1, batch_in_epoch=0, epoch_loss_sum=0.0, epoch_loss_n=0)
                improved = better(metric)
                if improved:
                    pos["best_metric"], pos["best_epoch"] = float(metric), epoch
                save_last()
                if improved and main_rank:
                    atomic_torch_save(state(), best_path)
                if main_rank and time.perf_counter() - last_plot[0] >= PLOT_EVERY_S:
                    # log.json and the curve at most every PLOT_EVERY_S (and at the stop)
                    log.dump({"config": resolved})
                    log.plot(run_dir / "loss.png", f"{cfg.model} on {Path(cfg.shards).name}")
                    last_plot[0] = time.perf_counter()
            if stopped:
                break
    except KeyboardInterrupt:
        save_last()
        log.dump({"config": resolved, "stopped": "interrupted"})
        bar.close()
        log.close()
        raise
    bar.close()
    save_last()
    if main_rank and not best_path.is_file():
        atomic_torch_save(state(), best_path)
    log.dump({"config": resolved, "stopped": stop_reason})
    log.plot(run_dir / "loss.png", f"{cfg.model} on {Path(cfg.shards).name}")
    log.close()
    if ctx.distributed:
        import torch.distributed as dist

        dist.barrier()  # rank 0's files are complete when any rank returns
    recent = [r["loss"] for r in log.steps[-10:]]
    return {
        "run_dir": str(run_dir),
        "steps": pos["step"],
        "epochs_done": pos["epoch"],
        "stopped": stop_reason,
        "final_loss": recent[-1] if recent else float("nan"),
        "first_loss": log.steps[0]["loss"] if log.steps else float("nan"),
        "recent_mean_loss": sum(recent) / len(recent) if recent else float("nan"),
        "seconds": time.perf_counter() - t_start,
        "loss": loss_name,
        "device": str(device),
        "rank": ctx.rank,
        "world_size": ctx.world,
        "resumed_from": str(resumed_from) if resumed_from is not None else None,
    }


# ---------------------------------------------------------------------------------------------
# Local launcher: ``enhance train --nproc N``


def free_port(host: str = "127.0.0.1") -> int:
    """A TCP port free on ``host`` right now."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        return s.getsockname()[1]


def _loopback_interface() -> str | None:
    with contextlib.suppress(OSError, AttributeError):
        for _, name in socket.if_nameindex():
            if name in ("lo", "lo0"):
                return name
    return None


def _spawned(local_rank, world, port, cfg_json, resume, threads, result_dir) -> None:
    """One process of :func:`launch` (module level: the start method pickles it)."""
    os.environ.update(
        MASTER_ADDR="127.0.0.1",
        MASTER_PORT=str(port),
        RANK=str(local_rank),
        LOCAL_RANK=str(local_rank),
        WORLD_SIZE=str(world),
        LOCAL_WORLD_SIZE=str(world),
    )
    if threads:
        torch.set_num_threads(threads)
    result = Path(result_dir)
    try:
        summary = train(TrainConfig.from_json(cfg_json), resume=resume)
    except BaseException as e:
        (result / f"error-{local_rank}.json").write_text(
            json.dumps({"type": type(e).__name__, "message": str(e)})
        )
        raise
    if local_rank == 0:
        (result / "summary.json").write_text(json.dumps(summary))


_ERRORS = {
    "NonFiniteLoss": NonFiniteLoss,
    "FileExistsError": FileExistsError,
    "FileNotFoundError": FileNotFoundError,
    "ValueError": ValueError,
    "KeyError": KeyError,
}


def launch(
    cfg: TrainConfig, resume: bool = False, nproc: int = 1, threads: int | None = None
) -> dict:
    """``train(cfg, resume)`` as a DDP run of ``nproc`` processes on this machine (loopback,
    a free port; gloo on CPU, nccl with one GPU per process on CUDA); rank 0's summary.

    ``threads``: torch threads per process (default: this machine's cores / nproc).  Inside a
    launcher that already set ``WORLD_SIZE`` (torchrun), or with ``nproc`` <= 1, it is plain
    :func:`train`.  An error of any rank is raised here as the same exception class
    (NonFiniteLoss, FileExistsError, ValueError, ...).
    """
    if nproc <= 1 or _env_world() > 1:
        if threads:
            torch.set_num_threads(threads)
        return train(cfg, resume=resume)
    import multiprocessing

    import torch.multiprocessing as mp

    # forkserver: torch is imported once, in the server, and the ranks fork from it (spawn
    # would import it in every rank: ~2x the start-up on a busy 2-core machine)
    method = "forkserver" if "forkserver" in multiprocessing.get_all_start_methods() else "spawn"
    if method == "forkserver":
        multiprocessing.set_forkserver_preload(["enhance.train"])
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    threads = threads or max(1, (cores or 1) // nproc)
    iface = _loopback_interface()
    saved = {k: os.environ.get(k) for k in ("GLOO_SOCKET_IFNAME",)}
    if iface and not os.environ.get("GLOO_SOCKET_IFNAME"):
        os.environ["GLOO_SOCKET_IFNAME"] = iface  # inherited by the spawned processes
    try:
        with tempfile.TemporaryDirectory(prefix="enhance-launch-") as tmp:
            args = (nproc, free_port(), cfg.to_json(), resume, threads, tmp)
            pc = mp.start_processes(
                _spawned, args=args, nprocs=nproc, join=False, start_method=method
            )
            try:
                while not pc.join():
                    pass
            except KeyboardInterrupt:
                # the processes got the same SIGINT: let rank 0 finish writing last.pt
                for proc in pc.processes:
                    proc.join(timeout=120)
                raise
            except (mp.ProcessRaisedException, mp.ProcessExitedException) as e:
                # the rank that failed first, then any other that left a report
                first = Path(tmp) / f"error-{getattr(e, 'error_index', 0)}.json"
                errors = [first] if first.is_file() else sorted(Path(tmp).glob("error-*.json"))
                if errors:
                    doc = json.loads(errors[0].read_text())
                    cls = _ERRORS.get(doc["type"], RuntimeError)
                    raise cls(doc["message"]) from e
                raise RuntimeError(f"a training process failed: {e}") from e
            return json.loads((Path(tmp) / "summary.json").read_text())
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v
