"""The training loop: ``fit(cfg, objective, data, validate=..., hooks=...)``.

One loop serves every kind of training (plain recovery, task-driven, the pre-training of a task
network): what differs is the :class:`Objective` (what a batch's loss is, which parameters
train, what else a checkpoint holds) and the data.  Written once here: the run folder
(config.json, logs, loss curve, rotated SHA-256 checkpoints), exact resume, DDP, the memory plan
before the first step (a ``plannable`` objective's step in micro-batches and / or checkpointed
when it would not fit the memory: ``enhance.engine.memplan``; every resume plans again), the
learning-rate schedule, gradient clipping, the NaN stop, ``max_steps`` / ``max_time`` (agreed
across ranks), the progress bar, validation and ``best.pt``, and the interrupt.

Interrupt (Ctrl-C / SIGINT, and SIGTERM, what a batch scheduler or ``kill`` sends): the step in
flight finishes, ``last.pt`` is written with the state after that step (weights, optimizer,
BatchNorm statistics and position all of the same step, so ``--resume`` continues exactly), then
``KeyboardInterrupt`` is raised.  A second Ctrl-C stops at once without saving (the latest saved
checkpoint stays); a second SIGTERM changes nothing (a scheduler may deliver it to every process
of the job and the launcher forwards it too; the stop-now signal after a grace period is
SIGKILL).  Under DDP every rank stops at the same step (the flag is all-reduced with the step's
other stop conditions).
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import math
import os
import signal
import sys
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path

import torch
from torch import Tensor, nn

import enhance.engine.ddp as ddp
from enhance.data import batches_per_epoch, train_loader
from enhance.engine.checkpoint import (
    atomic_torch_save,
    load_resume_checkpoint,
    previous_path,
    remove_stale_temps,
    save_checkpoint,
    set_rng_state,
    training_state,
)
from enhance.engine.config import (
    LEGACY_TASK_KEY,
    RESUME_OVERRIDES,
    NonFiniteLoss,
    ResumeConflict,
    TaskOptions,
    TrainConfig,
    lr_at,
    option_name,
    resume_conflicts,
)
from enhance.engine.logging import PLOT_EVERY_S, Logger, NullLogger
from enhance.engine.memplan import MemoryPlan, StepDoesNotFit, local_processes, plan_training_step
from enhance.engine.microbatch import accumulate, split_batch
from enhance.engine.runtime import Runtime
from enhance.models import pin_kwargs, stored_kwargs
from runkit.atomicio import atomic_write_text
from runkit.interrupt import Interrupted
from runkit.runlock import FolderLock

OBJECTIVE_KEY = "objective"  # checkpoint entry: the Objective.kind that wrote it
# checkpoint entry: the samples of one BatchNorm group of a micro-batched plan (the micro-batch
# of all ranks with synced statistics, of one rank without)
MICRO_BATCH_KEY = "micro_batch"


class Objective(nn.Module):
    """What one training step minimises.  Subclasses set ``kind`` and ``enhancer`` (the network
    checkpoints store under ``model``) and implement :meth:`training_loss`."""

    kind = "recovery"
    loss_name = "?"
    # whether fit plans the step's memory (enhance.engine.memplan): the batch is a tuple of
    # image tensors (samples along dim 0) and the loss a mean over its samples
    plannable = False
    nonfinite_hint = "Try a lower --lr, --amp none, or --grad-clip."
    enhancer: nn.Module

    def training_loss(self, batch, runtime: Runtime) -> tuple[Tensor, dict[str, float]]:
        """(scalar loss to minimise, float parts to log) of a batch already on the device."""
        raise NotImplementedError

    def trainable_parameters(self) -> list[nn.Parameter]:
        return list(self.enhancer.parameters())

    def batch_to(self, batch, runtime: Runtime):
        """The loader's batch on the run's device and memory format."""
        return type(batch)(runtime.to_device(x) for x in batch)

    def batch_len(self, batch) -> int:
        return int(batch[0].shape[0])

    def sample_size(self, batch) -> tuple[int, int]:
        """(height, width) of one sample of a plannable batch, px."""
        h, w = batch[0].shape[-2:]
        return int(h), int(w)

    def probe_batch(self, batch, height: int, width: int):
        """The first sample of a plannable batch, cropped to its top-left height x width."""
        return type(batch)(x[:1, ..., :height, :width] for x in batch)

    def split_batch(self, batch, size: int) -> list:
        """A plannable batch in micro-batches of at most ``size`` samples."""
        return split_batch(batch, size)

    def probe_loss(self, batch, runtime: Runtime) -> Tensor:
        """The loss of a :meth:`probe_batch`, whose memory the plan measures (by default the
        training loss itself)."""
        return self.training_loss(batch, runtime)[0]

    def extra_state(self) -> dict:
        """Entries checkpoints hold besides the enhancer (tensors and primitives only)."""
        return {}

    def load_extra_state(self, ckpt: dict) -> None:
        """Restore what :meth:`extra_state` saved (before the objective moves to the device)."""

    def describe(self) -> dict:
        """Entries for config.json and the summary."""
        return {}

    def postfix(self, parts: dict[str, float]) -> dict[str, str]:
        """Progress-bar fields besides the loss."""
        return {}

    def network_label(self, cfg: TrainConfig) -> str:
        """What trains, as the memory plan's line names it (by default the model)."""
        return cfg.model


class _Step(nn.Module):
    """``forward`` = the objective's training loss: what DDP wraps (DDP hooks ``forward``)."""

    def __init__(self, objective: Objective):
        super().__init__()
        self.objective = objective

    def forward(self, batch, runtime: Runtime):
        return self.objective.training_loss(batch, runtime)


@dataclass
class Validation:
    """Epoch-end validation: ``fn(enhancer, runtime)`` -> a row of metrics; ``metric`` (a key of
    that row) picks ``best.pt`` in the direction ``higher_better``."""

    fn: Callable[[nn.Module, Runtime], dict]
    metric: str
    higher_better: bool = True


@dataclass
class RunParts:
    """What :func:`enhance.engine.fit` trains in a run: the objective, its data (and how the
    data batches), the epoch-end validation and the hooks."""

    objective: Objective
    data: torch.utils.data.Dataset
    collate_fn: Callable | None = None
    validate: Validation | None = None
    hooks: Sequence[Hook] = ()


class Hook:
    """Called by :func:`fit` on rank 0 and every other rank; override what you need.  Set
    ``run.stop = True`` to end the run after the current step (saved, like max_steps)."""

    def after_step(self, run: RunState, record: dict) -> None:
        """After each optimizer step; ``record`` is the logged row."""

    def after_epoch(self, run: RunState, row: dict) -> None:
        """After each finished epoch (and its validation, before the save)."""

    def after_run(self, run: RunState, summary: dict) -> None:
        """At the end of a run that was not interrupted."""


@dataclass
class RunStart:
    """A run about to start: its (for a resume: stored) configuration and checkpoint."""

    cfg: TrainConfig
    checkpoint: dict | None = None
    resumed_from: Path | None = None
    lock: FolderLock | None = None  # the run folder's, held by the main rank until fit ends

    def release(self) -> None:
        """Let another run have the folder (``fit`` does this when it ends)."""
        if self.lock is not None:
            self.lock.release()

    def __enter__(self) -> RunStart:
        return self

    def __exit__(self, *exc: object) -> None:
        self.release()  # also when the caller fails before it reaches fit


@dataclass
class RunState:
    """The live state :class:`Hook` methods see."""

    cfg: TrainConfig
    objective: Objective
    pos: dict
    rank: int
    world: int
    stop: bool = False


def checkpoint_kind(ckpt: dict) -> str:
    """The :attr:`Objective.kind` that wrote ``ckpt`` (checkpoints before the field was
    recorded: task-driven when they hold ``task_config``)."""
    legacy = "task-driven" if LEGACY_TASK_KEY in ckpt else "recovery"
    return str(ckpt.get(OBJECTIVE_KEY) or legacy)


def stored_config(ckpt: dict) -> TrainConfig:
    """The configuration a checkpoint holds; one written before ``TrainConfig.task`` keeps its
    task under ``task_config``."""
    cfg = TrainConfig.from_json(ckpt["config"])
    if cfg.task is None and LEGACY_TASK_KEY in ckpt:
        cfg.task = TaskOptions.from_json(ckpt[LEGACY_TASK_KEY])
    return cfg


def prepare_run(cfg: TrainConfig, resume: bool = False, kind: str | None = None) -> RunStart:
    """The configuration a run starts from.  A fresh run pins the model keywords
    (``enhance.models.pin_kwargs``) and refuses a folder that already holds a run; a resume
    loads the folder's good checkpoint (``load_resume_checkpoint``), checks (given a ``kind``)
    it was written by that kind of training, and takes its stored configuration
    (:func:`stored_config`: the objective is the stored one) with the fields of
    ``RESUME_OVERRIDES`` from ``cfg``.

    The main rank locks the run folder first (``runkit.runlock``; FolderBusy naming the
    holder when another run has it) and the returned :class:`RunStart` holds the lock until
    :func:`fit` ends: two trainings into one folder refuse instead of mixing checkpoints."""
    lock = FolderLock(cfg.out).acquire() if ddp.env_rank() == 0 else None
    try:
        start = _prepare_run(cfg, resume, kind)
    except BaseException:
        if lock is not None:
            lock.release()
        raise
    start.lock = lock
    return start


def _prepare_run(cfg: TrainConfig, resume: bool, kind: str | None) -> RunStart:
    run_dir = Path(cfg.out)
    last = run_dir / "last.pt"
    if not resume:
        if last.exists() or previous_path(last).exists():
            raise FileExistsError(
                f"{run_dir} already holds a run (last.pt); pass --resume or choose another --out"
            )
        return RunStart(
            dataclasses.replace(cfg, model_kwargs=pin_kwargs(cfg.model, cfg.model_kwargs))
        )
    ckpt, path = load_resume_checkpoint(run_dir)
    found = checkpoint_kind(ckpt)
    if kind is not None and found != kind:
        how = "with --task" if found == "task-driven" else "without --task"
        raise ValueError(f"{run_dir}: a {found} run, not {kind} (resume it {how})")
    stored = stored_config(ckpt)
    conflicts = resume_conflicts(stored, cfg)
    if conflicts:
        allowed = ", ".join(option_name(n) for n in RESUME_OVERRIDES)
        raise ResumeConflict(
            f"{run_dir}: --resume continues the run as stored, but was given "
            f"{'; '.join(conflicts)}. Only {allowed} may change on --resume: drop the "
            "others, or train a new run into another --out"
        )
    for name in RESUME_OVERRIDES:
        setattr(stored, name, getattr(cfg, name))
    stored.out = cfg.out
    stored.model_kwargs = stored_kwargs(stored.model, stored.model_kwargs)
    return RunStart(stored, ckpt, path)


class _Interrupt:
    """SIGINT and SIGTERM while installed: the first sets ``requested`` (the loop stops after
    the step in flight); a second SIGINT raises KeyboardInterrupt at once, a second SIGTERM is
    ignored.  ``signal`` is the first one's number.  A no-op outside the main thread."""

    SIGNALS = (signal.SIGINT, signal.SIGTERM)

    def __init__(self):
        self.requested = False
        self.signal: int | None = None
        self._previous: dict[int, object] = {}

    def _handler(self, signum, frame):
        if self.requested:
            if signum == signal.SIGINT:
                raise KeyboardInterrupt
            return
        self.requested, self.signal = True, signum
        again = " (Ctrl-C again to stop now)" if signum == signal.SIGINT else ""
        print(
            f"\ninterrupt ({signal.Signals(signum).name}): finishing this step and saving "
            f"last.pt{again}",
            file=sys.stderr,
        )

    @contextlib.contextmanager
    def installed(self) -> Iterator[_Interrupt]:
        if threading.current_thread() is not threading.main_thread():
            yield self
            return
        self._previous = {sig: signal.signal(sig, self._handler) for sig in self.SIGNALS}
        try:
            yield self
        finally:
            for sig, previous in self._previous.items():
                signal.signal(sig, previous)


def _memory_plan(cfg, objective, data, collate_fn, rt, ctx, ckpt) -> MemoryPlan | None:
    """Plan the memory of the run's next step (``enhance.engine.memplan``) on its first batch,
    agree on it across ranks, apply its checkpointing and print its line (main rank); None for
    an objective that is not ``plannable`` or a run with no step left."""
    if not objective.plannable:
        return None
    epoch, start, step = (
        (ckpt["epoch"], ckpt["batch_in_epoch"], ckpt["step"]) if ckpt is not None else (0, 0, 0)
    )
    if epoch >= cfg.epochs or step >= (cfg.max_steps or math.inf):
        return None
    loader = train_loader(
        data,
        cfg.batch_size,
        epoch,
        cfg.seed,
        start_batch=start,
        workers=rt.workers,
        rank=ctx.rank,
        world=ctx.world,
        collate_fn=collate_fn,
    )
    first = next(iter(loader), None)
    if first is None:
        return None
    batch = objective.batch_to(first, rt)
    error: StepDoesNotFit | None = None
    try:
        group = int(ckpt.get(MICRO_BATCH_KEY) or 0) if ckpt is not None else 0
        ranks = ctx.world if cfg.sync_bn else 1
        keep = group // ranks if group and group % ranks == 0 else None
        plan = plan_training_step(
            objective,
            batch,
            rt,
            cfg.memory_budget,
            cfg.auto_fit,
            local_processes(),
            keep,
        )
    except StepDoesNotFit as e:
        error = e
    if ctx.distributed:
        ok = error is None
        failed, ckpt_any, layer_any = ddp.any_rank(
            ctx, [not ok, ok and plan.checkpoint, ok and plan.per_layer], rt.device
        )
        if failed:
            raise error or StepDoesNotFit("the step does not fit on another rank (see its error)")
        micro = ddp.min_over_ranks(ctx, plan.micro_batch, rt.device)
        plan = dataclasses.replace(
            plan, micro_batch=micro, checkpoint=ckpt_any, per_layer=layer_any
        )
    elif error is not None:
        raise error
    if plan.checkpoint:
        objective.enhancer.grad_checkpoint = plan.level
    if ctx.is_main:
        h, w = objective.sample_size(batch)
        amp = str(rt.amp_dtype).replace("torch.", "") if rt.amp_dtype else "fp32"
        each = " per process" if ctx.distributed else ""
        net = objective.network_label(cfg)
        what = f"{plan.batch} x {w}x{h}{each} ({net}, {amp} on {rt.device.type})"
        print(plan.line(what), flush=True)  # stdout: stderr is for progress and errors
    return plan


def fit(
    cfg: TrainConfig | RunStart,
    objective: Objective,
    data: torch.utils.data.Dataset,
    *,
    collate_fn: Callable | None = None,
    validate: Validation | None = None,
    hooks: Sequence[Hook] = (),
) -> dict:
    """Train ``objective`` on ``data`` (a Dataset taking ``(epoch, index)`` keys, batched by
    ``collate_fn``) as ``cfg`` says; returns a summary dict.  ``cfg`` is a
    :class:`TrainConfig` (a fresh run) or what :func:`prepare_run` returned (fresh or resumed;
    build the objective from its ``cfg``).  Raises NonFiniteLoss on a NaN / infinite loss.

    Under a distributed launcher (``WORLD_SIZE`` > 1, or an initialised process group) this is
    one rank of a DDP run (see ``enhance.train``); the summary's ``rank`` says which.
    """
    start = cfg if isinstance(cfg, RunStart) else prepare_run(cfg, False, objective.kind)
    try:
        ctx, device = ddp.setup_distributed(start.cfg.device)
        try:
            return _fit(start, objective, data, collate_fn, validate, hooks, ctx, device)
        finally:
            ddp.teardown(ctx)
    finally:
        start.release()


def _fit(start: RunStart, objective, data, collate_fn, validate, hooks, ctx, device) -> dict:
    """The run: set up (:class:`_Training`), then epochs of steps until a stop, each finished
    epoch scored and saved, then the finish (the summary)."""
    t = _Training(start, objective, data, collate_fn, validate, hooks, ctx, device)
    interrupt = _Interrupt()
    objective.train()
    try:
        with interrupt.installed():
            while t.pos["epoch"] < t.cfg.epochs and t.pos["step"] < t.total:
                if t.epoch(interrupt) != "epochs":
                    break
            if t.stop_reason == "interrupted":
                raise Interrupted(interrupt.signal or signal.SIGINT)
    except KeyboardInterrupt:
        t.interrupted(t.stop_reason == "interrupted")
        raise
    return t.finish()


class _Training:
    """One rank's live run: what :func:`fit` set up (runtime, weights and position restored,
    DDP, optimizer, memory plan, config.json, logger, progress bar) and its step, epoch end and
    finish."""

    def __init__(self, start: RunStart, objective, data, collate_fn, validate, hooks, ctx, device):
        cfg, ckpt = start.cfg, start.checkpoint
        self.cfg, self.ckpt, self.resumed_from = cfg, ckpt, start.resumed_from
        self.objective, self.data, self.collate_fn = objective, data, collate_fn
        self.validate, self.hooks, self.ctx, self.device = validate, hooks, ctx, device
        self.run_dir = Path(cfg.out)
        self.last_path, self.best_path = self.run_dir / "last.pt", self.run_dir / "best.pt"
        self.main_rank = ctx.is_main
        self._check_world()
        self._prepare_folder()
        self.rt = rt = Runtime.resolve(cfg, device)
        self.net = objective.enhancer  # the plain network: what checkpoints and validation use
        if ckpt is not None:
            self.net.load_state_dict(ckpt["model"])
            objective.load_extra_state(ckpt)
        objective.to(device=device, memory_format=rt.memory_format)
        self.bn_ranks = ctx.world if cfg.sync_bn else 1  # ranks whose samples one BatchNorm sees
        self.plan = _memory_plan(cfg, objective, data, collate_fn, rt, ctx, ckpt)
        self.step_module = self._step_module()
        self.params = objective.trainable_parameters()
        self.opt = opt = torch.optim.Adam(self.params, lr=cfg.lr)
        self.scaler = torch.amp.GradScaler(device.type, enabled=rt.amp_dtype == torch.float16)
        self.n_batches = batches_per_epoch(len(data), cfg.batch_size)
        self.pos = pos = {
            "step": 0,
            "epoch": 0,
            "batch_in_epoch": 0,
            "epoch_loss_sum": 0.0,
            "epoch_loss_n": 0,
            "best_metric": float("nan"),
            "best_epoch": -1,
            "best_step": -1,  # the step best.pt holds (-1: none yet)
            "elapsed_s": 0.0,
        }
        if ckpt is not None:
            opt.load_state_dict(ckpt["optimizer"])
            self.scaler.load_state_dict(ckpt["scaler"])
            set_rng_state(ckpt["rng"])
            for k in pos:
                pos[k] = ckpt.get(k, pos[k]) if k == "best_step" else ckpt[k]  # older runs: none
        self.described = objective.describe()
        self.resolved = self._resolved_config()
        if self.main_rank:
            text = json.dumps(self.resolved, indent=1, sort_keys=True) + "\n"
            atomic_write_text(self.run_dir / "config.json", text)
            upto = pos["step"] if ckpt is not None else None
            self.log: Logger = Logger(self.run_dir, upto_step=upto)
        else:
            self.log = NullLogger()
        self.total = cfg.epochs * self.n_batches
        if cfg.max_steps is not None:
            self.total = min(self.total, cfg.max_steps)
        self.higher_better = validate.higher_better if validate is not None else False
        self.title = self.described.get("title", f"{cfg.model} on {Path(cfg.shards).name}")
        self.run = RunState(cfg, objective, pos, ctx.rank, ctx.world)
        self.bar = self._progress_bar()
        self.t_start = self.last_plot = time.perf_counter()
        self.elapsed0 = pos["elapsed_s"]
        self.stop_reason = "epochs"  # why the run stopped ("epochs": it ran them all)

    def _check_world(self) -> None:
        cfg, ctx = self.cfg, self.ctx
        if ctx.distributed and cfg.batch_size % ctx.world:
            raise ValueError(
                f"--batch-size {cfg.batch_size} is the global batch and must be a multiple of "
                f"the {ctx.world} processes"
            )
        if ctx.distributed and len(self.data) < cfg.batch_size:
            raise ValueError(
                f"the {cfg.train_split} split holds {len(self.data)} samples, fewer than one "
                f"global batch of {cfg.batch_size}; lower --batch-size"
            )

    def _prepare_folder(self) -> None:
        """The run folder (main rank); on a resume without its stale temporary files, and a
        last.pt that did not load moved aside."""
        if not self.main_rank:
            return
        self.run_dir.mkdir(parents=True, exist_ok=True)
        if self.resumed_from is not None:
            remove_stale_temps(self.run_dir)
            if self.resumed_from != self.last_path and self.last_path.exists():
                # keep the bad file for inspection, out of the way of the next save's rotation
                os.replace(self.last_path, self.run_dir / "last.pt.corrupt")

    def _step_module(self) -> nn.Module:
        """What a step calls: the objective's loss, DDP-wrapped under a distributed launcher
        (BatchNorm first made global with ``sync_bn``)."""
        cfg, ctx, device = self.cfg, self.ctx, self.device
        step_module: nn.Module = _Step(self.objective)
        if not ctx.distributed:
            return step_module
        import inspect

        from torch.nn.parallel import DistributedDataParallel as DDP

        if cfg.sync_bn:
            self.objective.enhancer = self.net = ddp.convert_sync_batchnorm(self.net, ctx, device)
        # with synced statistics the buffers agree on every rank: no per-forward broadcast
        sync_kw = (
            "forward_sync_buffers"
            if "forward_sync_buffers" in inspect.signature(DDP.__init__).parameters
            else "broadcast_buffers"
        )
        return DDP(
            step_module,
            device_ids=[device.index] if device.type == "cuda" else None,
            **{sync_kw: not cfg.sync_bn},
        )

    def _resolved_config(self) -> dict:
        """config.json: the configuration, the objective's entries and what was resolved."""
        cfg, ctx, objective = self.cfg, self.ctx, self.objective
        resolved = json.loads(cfg.to_json())
        resolved.update(self.described.get("config", {}))
        resolved.update(
            objective=objective.kind,
            resolved_device=str(self.device),
            resolved_loss=objective.loss_name,
            resolved_channels_last=self.rt.channels_last,
            resolved_workers=self.rt.workers,
            train_samples=len(self.data),
            batches_per_epoch=self.n_batches,
            parameters=sum(p.numel() for p in self.net.parameters()),
            torch=torch.__version__,
            threads=torch.get_num_threads(),
            world_size=ctx.world,
            backend=ctx.backend,
            per_rank_batch=cfg.batch_size // ctx.world,
        )
        if self.resumed_from is not None:
            resolved["resumed_from"] = self.resumed_from.name
        if self.plan is not None:
            resolved["memory_plan"] = self.plan.to_json()
        return resolved

    def _progress_bar(self):
        from tqdm import tqdm

        ctx = self.ctx
        return tqdm(
            total=self.total,
            initial=self.pos["step"],
            unit="step",
            desc=self.described.get("desc", f"train {self.cfg.model}")
            + (f" x{ctx.world}" if ctx.distributed else ""),
            disable=not (self.cfg.progress and self.main_rank),
            dynamic_ncols=True,
            file=sys.stderr,
        )

    # -- checkpoints -------------------------------------------------------------------------
    def state(self) -> dict:
        extra = {OBJECTIVE_KEY: self.objective.kind, "world_size": self.ctx.world}
        plan = self.plan
        if plan is not None and plan.micro_batches > 1:
            extra[MICRO_BATCH_KEY] = plan.micro_batch * self.bn_ranks
        extra.update(self.objective.extra_state())
        return training_state(self.net, self.opt, self.scaler, self.cfg, self.pos, extra)

    def save_last(self) -> None:
        if self.main_rank:
            save_checkpoint(self.state(), self.last_path)

    def _score(self, metric: float, epoch: int, fallback: bool = False) -> None:
        """Record ``metric`` of the state now (of ``epoch``) as the best when it is (or
        ``fallback``), then save last.pt (the resume point first) and, when best, best.pt."""
        pos = self.pos
        best = pos["best_metric"]
        improved = math.isnan(best) or (metric > best if self.higher_better else metric < best)
        improved = improved or fallback
        if improved:
            pos["best_metric"], pos["best_epoch"] = float(metric), epoch
            pos["best_step"] = pos["step"]
        self.save_last()
        if improved and self.main_rank:
            atomic_torch_save(self.state(), self.best_path)

    def _validated(self, metric: float) -> tuple[float, dict]:
        """(the validation's metric, its row) on the main rank; (``metric``, {}) without one."""
        validate = self.validate
        if validate is None or not self.main_rank:
            return metric, {}
        self.objective.eval()
        row = validate.fn(self.net, self.rt)
        self.objective.train()
        return float(row[validate.metric]), row

    # -- the loop ----------------------------------------------------------------------------
    def epoch(self, interrupt: _Interrupt) -> str:
        """Steps of the current epoch from its next batch; its end when it ran out of batches
        or no stop came first.  The :attr:`stop_reason` ("epochs": none yet)."""
        cfg, ctx, pos = self.cfg, self.ctx, self.pos
        epoch = pos["epoch"]
        lr = lr_at(cfg, epoch, pos["step"], self.total)
        loader = train_loader(
            self.data,
            cfg.batch_size,
            epoch,
            cfg.seed,
            start_batch=pos["batch_in_epoch"],
            workers=self.rt.workers,
            pin_memory=self.device.type == "cuda",
            rank=ctx.rank,
            world=ctx.world,
            collate_fn=self.collate_fn,
        )
        self.t_last = time.perf_counter()
        for batch in loader:
            lr = lr_at(cfg, epoch, pos["step"], self.total)
            now = self.step(batch, epoch, lr)
            timed_out = cfg.max_time is not None and now - self.t_start >= cfg.max_time
            halt, timed_out, hooked = ddp.any_rank(
                ctx, [interrupt.requested, timed_out, self.run.stop], self.device
            )
            if halt:
                self.stop_reason = "interrupted"
            elif pos["step"] >= self.total:
                self.stop_reason = "max_steps"
            elif timed_out or hooked:
                self.stop_reason = "max_time" if timed_out else "hook"
            if self.stop_reason != "epochs":
                break
        if pos["batch_in_epoch"] >= self.n_batches or self.stop_reason == "epochs":
            self.end_epoch(epoch, lr)
        return self.stop_reason

    def step(self, batch, epoch: int, lr: float) -> float:
        """One optimizer step on ``batch`` (in the plan's micro-batches), logged; the time it
        ended (``time.perf_counter``)."""
        cfg, ctx, objective, opt, scaler = self.cfg, self.ctx, self.objective, self.opt, self.scaler
        pos, params, plan, bar = self.pos, self.params, self.plan, self.bar
        for g in opt.param_groups:
            g["lr"] = lr
        batch = objective.batch_to(batch, self.rt)
        chunks = [batch]
        if plan is not None and plan.micro_batches > 1:
            chunks = objective.split_batch(batch, plan.micro_batch)
        opt.zero_grad(set_to_none=True)
        value, parts = accumulate(
            chunks,
            lambda b: self.step_module(b, self.rt),
            lambda loss: scaler.scale(loss).backward(),
            objective.batch_len,
            objective,
            getattr(self.step_module, "no_sync", None),
            lambda i, n: bar.set_postfix_str(f"micro-batch {i}/{n} of this step"),
        )
        if ctx.distributed:
            # the global batch's loss (and parts): the mean of the ranks' slices
            names = list(parts)
            means = ddp.mean_over_ranks(ctx, [value] + [parts[k] for k in names], self.device)
            value, parts = means[0], dict(zip(names, means[1:], strict=True))
        if not math.isfinite(value):
            self._nonfinite(value, parts, epoch, lr)
        if cfg.grad_clip:
            scaler.unscale_(opt)
            nn.utils.clip_grad_norm_(params, cfg.grad_clip)
        scaler.step(opt)
        scaler.update()
        now = time.perf_counter()
        sps = objective.batch_len(batch) * ctx.world / max(now - self.t_last, 1e-9)
        self.t_last = now
        pos["step"] += 1
        pos["batch_in_epoch"] += 1
        pos["epoch_loss_sum"] += value
        pos["epoch_loss_n"] += 1
        pos["elapsed_s"] = self.elapsed0 + now - self.t_start
        record = {
            "step": pos["step"],
            "epoch": epoch,
            "batch": pos["batch_in_epoch"],
            "loss": value,
            "lr": lr,
            "samples_per_s": round(sps, 3),
            "elapsed_s": round(pos["elapsed_s"], 3),
            **{f"part_{k}": v for k, v in parts.items()},
        }
        self.log.step(record)
        for h in self.hooks:
            h.after_step(self.run, record)
        bar.update(1)
        bar.set_postfix(loss=f"{value:.4f}", samples_s=f"{sps:.1f}", **objective.postfix(parts))
        if cfg.save_every and pos["step"] % cfg.save_every == 0:
            self.save_last()
        return now

    def _nonfinite(self, value: float, parts: dict, epoch: int, lr: float) -> None:
        pos, last_path = self.pos, self.last_path
        where = f"{last_path} (step {pos['step']})" if last_path.is_file() else "none was written"
        raise NonFiniteLoss(
            f"training loss became {value} at step {pos['step'] + 1} "
            f"(epoch {epoch}, lr {lr:g}; parts {parts}); stopped without "
            f"saving this state. Last checkpoint: {where}. " + self.objective.nonfinite_hint
        )

    def end_epoch(self, epoch: int, lr: float) -> None:
        """The finished epoch: its mean loss and validation logged, the hooks told, the
        position moved to the next epoch, last.pt (and best.pt when best) saved, and now and
        then the log and the loss curve written."""
        pos = self.pos
        mean = pos["epoch_loss_sum"] / max(pos["epoch_loss_n"], 1)
        row = {"epoch": epoch, "last_step": pos["step"], "mean_loss": mean, "lr": lr}
        metric, scores = self._validated(mean)
        row.update(scores)
        row["elapsed_s"] = round(pos["elapsed_s"], 3)
        self.log.epoch(row)
        for h in self.hooks:
            h.after_epoch(self.run, row)
        pos.update(epoch=epoch + 1, batch_in_epoch=0, epoch_loss_sum=0.0, epoch_loss_n=0)
        self._score(metric, epoch)
        if self.main_rank and time.perf_counter() - self.last_plot >= PLOT_EVERY_S:
            self.log.dump({"config": self.resolved})
            self.log.plot(self.run_dir / "loss.png", self.title)
            self.last_plot = time.perf_counter()

    # -- the end -----------------------------------------------------------------------------
    def interrupted(self, between_steps: bool) -> None:
        """Ctrl-C / SIGTERM: a clean stop between steps saves last.pt (exact to resume)."""
        if between_steps:
            self.save_last()
        self.log.dump({"config": self.resolved, "stopped": "interrupted"})
        self.bar.close()
        self.log.close()

    def finish(self) -> dict:
        """The last save (steps since the last epoch end scored as an epoch end would, so
        best.pt is never older than a better last.pt), the logs, and the summary."""
        pos, cfg, ctx, validate = self.pos, self.cfg, self.ctx, self.validate
        stop_reason = self.stop_reason
        self.bar.close()
        if pos["epoch_loss_n"] > 0 or pos["best_step"] < 0:
            metric, _ = self._validated(pos["epoch_loss_sum"] / max(pos["epoch_loss_n"], 1))
            self._score(metric, pos["epoch"], fallback=not self.best_path.is_file())
        else:
            self.save_last()
        log = self.log
        log.dump({"config": self.resolved, "stopped": stop_reason})
        log.plot(self.run_dir / "loss.png", self.title)
        log.close()
        if ctx.distributed:
            import torch.distributed as dist

            dist.barrier()  # rank 0's files are complete when any rank returns
        recent = [r["loss"] for r in log.steps[-10:]]
        summary = {
            "run_dir": str(self.run_dir),
            "model": cfg.model,
            "steps": pos["step"],
            "epochs_done": pos["epoch"],
            "best_step": pos["best_step"],
            "best_metric": pos["best_metric"],
            "best_by": validate.metric if validate is not None else "mean training loss",
            "stopped": stop_reason,
            "final_loss": recent[-1] if recent else float("nan"),
            "first_loss": log.steps[0]["loss"] if log.steps else float("nan"),
            "recent_mean_loss": sum(recent) / len(recent) if recent else float("nan"),
            "seconds": time.perf_counter() - self.t_start,
            "loss": self.objective.loss_name,
            "device": str(self.device),
            "rank": ctx.rank,
            "world_size": ctx.world,
            "resumed_from": str(self.resumed_from) if self.resumed_from is not None else None,
            **self.described.get("summary", {}),
        }
        for h in self.hooks:
            h.after_run(self.run, summary)
        return summary
