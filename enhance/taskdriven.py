"""Task-driven training (paper section III-C) and the task evaluation / pre-training loops.

``TaskDrivenObjective(enhancer, task, alpha, beta, use_fie)``::

    out = enhancer.forward_features(degraded)          # image, stage_outputs, features = f_en_last
    L_R  = Charbonnier(out.image, clean, eps = 5e-3)    # or any enhance.losses LossFn
    task_out, f_ht = task.last_features(out.image)      # frozen task net, gradient flows through
    L_HT = task.loss(task_out, batch)                   # the task's own loss against its labels
    L_FI = || n(FIE_en(f_en)) - n(FIE_ht(f_ht)) ||^2    # enhance.fie
    total = L_R + alpha L_HT + beta L_FI

``alpha`` defaults to the paper's per-task value (lane 0.01, depth 0.05, detection 0.002).  The
paper gives no beta; the default here is 0.01 (L_FI lies in [0, 4]; at that weight it is of the
order of the Charbonnier term).  ``use_fie=False`` drops the FIE (Table 5 (c)).  The task network
is frozen (``enhance.tasks.freeze``): eval mode, no parameter gradients, and ``train()`` on the
objective leaves it in eval mode.  ``trainable_parameters()`` = enhancer + FIE parameters.
The task sees the raw enhancer output (no clamping: clamping would zero the task gradient wherever
the young enhancer leaves [0, 1]); evaluation clamps to [0, 1] as saved images would be.

Checkpoint the enhancer and ``objective.fie`` (its state dict holds the fixed projections);
``objective.state_dict()`` also contains the frozen task net under ``task_net.``.

``train_task_driven(cfg, TaskOptions(...))`` (``enhance train SHARDS --task T --task-checkpoint
T.pt [--alpha A] [--beta B] [--no-fie] [--init CKPT]``) is the training harness of
``enhance.train`` (run folder, config.json, log.csv / log.json / loss.png, rotated SHA-256
checkpoints read with ``weights_only=True``, exact resume, NaN stop, tqdm) around this
objective; its checkpoints are ``enhance.train``'s (``enhance eval`` and :func:`load_enhancer`
read them) plus ``fie`` (the FIE state dict) and ``task_config`` (the TaskOptions JSON).
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import sys
import time
from collections.abc import Callable, Iterable
from pathlib import Path

import torch
from torch import Tensor, nn

from enhance.fie import FeatureIdentityLoss
from enhance.tasks.base import Task, batch_to, collate, freeze, read_checkpoint

CHARBONNIER_EPS = 5e-3
DEFAULT_BETA = 0.01


def charbonnier(pred: Tensor, target: Tensor, eps: float = CHARBONNIER_EPS) -> Tensor:
    """mean(sqrt((pred - target)^2 + eps^2)) in float32."""
    d = pred.float() - target.float()
    return torch.sqrt(d * d + eps * eps).mean()


def _default_recovery(out, degraded: Tensor, clean: Tensor):
    loss = charbonnier(out.image, clean)
    return loss, {"charbonnier": float(loss.detach())}


def feature_channels(enhancer: nn.Module, size: int = 32) -> int:
    """Channels of ``enhancer.forward_features(x).features`` from a tiny dry run (eval mode,
    no grad; every module's train flag is restored)."""
    modes = {m: m.training for m in enhancer.modules()}
    enhancer.eval()
    try:
        p = next(enhancer.parameters(), None)
        dev = p.device if p is not None else torch.device("cpu")
        with torch.no_grad():
            f = enhancer.forward_features(torch.zeros(1, 3, size, size, device=dev)).features
    finally:
        for m, t in modes.items():
            m.training = t
    return int(f.shape[1])


class TaskDrivenObjective(nn.Module):
    """L_R + alpha L_HT + beta L_FI for one batch.  ``forward(batch)`` -> dict of loss tensors
    ``total``, ``recovery``, ``task``, ``fi`` (zero without FIE) plus float ``parts``.

    batch: ``degraded`` / ``clean`` (N x 3 x H x W in [0, 1]) and the task's label keys.
    recovery_loss: an ``enhance.losses`` LossFn ``(out, degraded, clean) -> (loss, parts)``
        (default: Charbonnier on the final image, eps 5e-3).
    """

    def __init__(
        self,
        enhancer: nn.Module,
        task: Task,
        alpha: float | None = None,
        beta: float = DEFAULT_BETA,
        use_fie: bool = True,
        recovery_loss: Callable | None = None,
        fie_kwargs: dict | None = None,
        en_channels: int | None = None,
    ):
        super().__init__()
        self.enhancer = enhancer
        self.task = freeze(task)
        self.task_net = task.network  # a submodule so .to(device) moves it
        self.alpha = float(task.default_alpha if alpha is None else alpha)
        self.beta = float(beta)
        self.use_fie = bool(use_fie)
        self.recovery_loss = recovery_loss or _default_recovery
        self.fie = None
        if self.use_fie:
            c_en = en_channels or feature_channels(enhancer)
            self.fie = FeatureIdentityLoss(c_en, task.feature_channels, **(fie_kwargs or {}))

    def train(self, mode: bool = True):
        super().train(mode)
        self.task_net.eval()  # frozen: BatchNorm statistics stay those of pre-training
        return self

    def trainable_parameters(self) -> list[nn.Parameter]:
        params = list(self.enhancer.parameters())
        if self.fie is not None:
            params += list(self.fie.parameters())
        return params

    def forward(self, batch: dict) -> dict:
        degraded, clean = batch["degraded"], batch["clean"]
        out = self.enhancer.forward_features(degraded)
        rec = self.recovery_loss(out, degraded, clean)
        rec, parts = rec if isinstance(rec, tuple) else (rec, {})
        task_out, f_ht = self.task.last_features(out.image)
        l_ht = self.task.loss(task_out, batch).float()
        if self.fie is not None:
            l_fi = self.fie(out.features, f_ht)
        else:
            l_fi = torch.zeros((), device=rec.device)
        total = rec + self.alpha * l_ht + self.beta * l_fi
        parts = dict(parts)
        parts.update(
            recovery=float(rec.detach()), task=float(l_ht.detach()), fi=float(l_fi.detach())
        )
        return {"total": total, "recovery": rec, "task": l_ht, "fi": l_fi, "parts": parts}


def fit_task_driven(
    objective: TaskDrivenObjective,
    batches: Iterable[dict],
    lr: float = 1e-4,
    steps: int | None = None,
    device: str | torch.device = "cpu",
    optimizer: torch.optim.Optimizer | None = None,
) -> list[dict]:
    """A plain Adam loop over ``batches`` (the harness has its own; this one serves tests and
    smoke runs).  Returns the per-step loss parts."""
    objective.to(device).train()
    opt = optimizer or torch.optim.Adam(objective.trainable_parameters(), lr=lr)
    log = []
    for step, batch in enumerate(batches):
        if steps is not None and step >= steps:
            break
        terms = objective(batch_to(batch, device))
        opt.zero_grad(set_to_none=True)
        terms["total"].backward()
        opt.step()
        log.append({"step": step, "total": float(terms["total"].detach()), **terms["parts"]})
    return log


# --------------------------------------------------------------------------------------------
# enhancer checkpoints
# --------------------------------------------------------------------------------------------


def load_enhancer(path: str | os.PathLike, device="cpu") -> tuple[nn.Module, str]:
    """(enhancer in eval mode, its registry name) from a weights-only checkpoint.

    Accepted: the training harness's format ({"model_name", "model_kwargs" (JSON), "model":
    state dict}) or {"model": registry name, "state_dict": ..., optional "model_kwargs"}.
    """
    from enhance.models import build, stored_kwargs

    ck = read_checkpoint(path)
    if not isinstance(ck, dict):
        raise ValueError(f"{path}: not an enhancer checkpoint")
    if isinstance(ck.get("model_name"), str) and isinstance(ck.get("model"), dict):
        name, sd, kw = ck["model_name"], ck["model"], ck.get("model_kwargs", {})
    elif isinstance(ck.get("model"), str) and isinstance(ck.get("state_dict"), dict):
        name, sd, kw = ck["model"], ck["state_dict"], ck.get("model_kwargs", {})
    else:
        raise ValueError(
            f"{path}: expected {{'model_name', 'model'}} or {{'model', 'state_dict'}} entries"
        )
    kw = stored_kwargs(name, json.loads(kw) if isinstance(kw, str) else dict(kw or {}))
    model = build(name, **kw)
    model.load_state_dict(sd)
    return model.to(device).eval(), name


# --------------------------------------------------------------------------------------------
# evaluation and pre-training of task networks
# --------------------------------------------------------------------------------------------


def _pad_to(x: Tensor, m: int) -> tuple[Tensor, tuple[int, int]]:
    h, w = x.shape[-2:]
    ph, pw = (-h) % m, (-w) % m
    if ph or pw:
        x = torch.nn.functional.pad(x, (0, pw, 0, ph), mode="replicate")
    return x, (h, w)


@torch.no_grad()
def evaluate_task(
    task: Task,
    dataset,
    enhancer: nn.Module | None = None,
    input: str = "degraded",
    batch_size: int = 1,
    device: str | torch.device = "cpu",
    limit: int | None = None,
    pad_multiple: int = 32,
    keep_predictions: bool = False,
) -> dict:
    """Task metrics over ``dataset`` for ``input`` ('degraded' | 'clean'), optionally passed
    through ``enhancer`` first (outputs clamped to [0, 1]; inputs padded to a multiple of
    ``pad_multiple`` by edge replication and cropped back).  Streaming: per batch only the
    task's compact records are kept (``Task.records``).  Adds ``n``, ``seconds`` and, with
    ``keep_predictions``, the per-batch predictions and labels under ``_predictions`` /
    ``_labels``."""
    task.to(device).eval()
    if enhancer is not None:
        enhancer.to(device).eval()
    n = len(dataset) if limit is None else min(len(dataset), int(limit))
    records, preds, labels = [], [], []
    t0 = time.perf_counter()
    for start in range(0, n, batch_size):
        batch = collate([dataset[i] for i in range(start, min(n, start + batch_size))])
        if input not in batch:
            raise ValueError(f"the dataset has no {input!r} images")
        batch = batch_to(batch, device)
        x = batch[input]
        if enhancer is not None:
            xp, (h, w) = _pad_to(x, pad_multiple)
            x = enhancer(xp)[..., :h, :w].clamp(0, 1)
        p = task.predict(task(x), batch)
        lab = batch_to(task.labels_only(batch), "cpu")
        records += task.batch_records(p, lab)
        if keep_predictions:
            preds.append(p)
            labels.append(lab)
    res = task.reduce(records)
    res.update(n=n, seconds=round(time.perf_counter() - t0, 3))
    if keep_predictions:
        res["_predictions"], res["_labels"] = preds, labels
    return res


def pretrain_task(
    task: Task,
    dataset,
    steps: int = 200,
    batch_size: int = 4,
    lr: float = 1e-3,
    device: str | torch.device = "cpu",
    seed: int = 0,
    log_every: int = 10,
    progress: Callable[[dict], None] | None = None,
) -> list[dict]:
    """Train ``task.network`` on the CLEAN images of ``dataset`` (Adam, cosine decay to 0).

    The dataset's ``epoch`` attribute advances each pass (new flips).  Returns the logged steps.
    """
    gen = torch.Generator().manual_seed(seed)
    task.to(device).train()
    net = task.network
    opt = torch.optim.Adam([p for p in net.parameters() if p.requires_grad], lr=lr)
    sched = torch.optim.lr_scheduler.LambdaLR(
        opt, lambda s: 0.5 * (1 + math.cos(math.pi * min(s, steps) / max(steps, 1)))
    )
    n = len(dataset)
    log, step, epoch = [], 0, 0
    t0 = time.perf_counter()
    while step < steps:
        if hasattr(dataset, "epoch"):
            dataset.epoch = epoch
        order = torch.randperm(n, generator=gen).tolist()
        bs = min(batch_size, n)
        for s in range(0, n - bs + 1, bs):
            if step >= steps:
                break
            batch = batch_to(collate([dataset[i] for i in order[s : s + bs]]), device)
            out = task(batch["clean"])
            loss = task.loss(out, batch)
            if not torch.isfinite(loss):
                raise FloatingPointError(f"non-finite task loss at step {step}")
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            sched.step()
            if step % log_every == 0 or step == steps - 1:
                row = {
                    "step": step,
                    "epoch": epoch,
                    "loss": float(loss.detach()),
                    "lr": sched.get_last_lr()[0],
                    "elapsed_s": round(time.perf_counter() - t0, 2),
                }
                log.append(row)
                if progress is not None:
                    progress(row)
            step += 1
        epoch += 1
    task.eval()
    return log


# --------------------------------------------------------------------------------------------
# the task-driven training harness (``enhance train --task ...``)
# --------------------------------------------------------------------------------------------

TASK_CONFIG_KEY = "task_config"  # checkpoint entry: TaskOptions as JSON
FIE_KEY = "fie"  # checkpoint entry: objective.fie.state_dict() (weights + fixed projections)


@dataclasses.dataclass
class TaskOptions:
    """What ``--task`` adds to a :class:`enhance.train.TrainConfig` (stored in every checkpoint
    under ``task_config`` and in config.json under ``task``).

    task / task_checkpoint: the frozen task network (``load_task``: a task checkpoint or a plain
        state dict of the architecture, built with ``task_kwargs``).
    alpha: weight of L_HT (None = the paper's per-task value); beta: weight of L_FI.
    use_fie: False drops L_FI and the FIE (``--no-fie``).
    boxes / boxes_image_size: detection labels (``enhance.tasks.boxes.BoxLabelIndex``).
    init: an enhancer checkpoint to start from (task-driven fine-tuning), else random init.
    """

    task: str
    task_checkpoint: str
    alpha: float | None = None
    beta: float = DEFAULT_BETA
    use_fie: bool = True
    task_kwargs: dict = dataclasses.field(default_factory=dict)
    boxes: str | None = None
    boxes_image_size: tuple[int, int] | None = None
    init: str | None = None

    def to_json(self) -> str:
        return json.dumps(dataclasses.asdict(self), sort_keys=True)

    @classmethod
    def from_json(cls, text: str) -> TaskOptions:
        d = json.loads(text)
        names = {f.name for f in dataclasses.fields(cls)}
        d = {k: v for k, v in d.items() if k in names}
        if d.get("boxes_image_size") is not None:
            d["boxes_image_size"] = tuple(d["boxes_image_size"])
        return cls(**d)


def task_context(opts: TaskOptions) -> dict:
    """``TaskShardDataset`` context of the task (detection: the box label index)."""
    if opts.task != "detection":
        return {}
    from enhance.tasks.boxes import KITTI_SIZE, BoxLabelIndex

    if opts.boxes is None:
        raise ValueError(
            "the detection task needs box labels: --boxes DIR|FILE.json (KITTI label_2, Pascal "
            "VOC XML or COCO JSON); the shards hold none"
        )
    size = tuple(opts.boxes_image_size) if opts.boxes_image_size else KITTI_SIZE
    return {"boxes": BoxLabelIndex(opts.boxes, size)}


def is_task_driven_run(run_dir: str | os.PathLike) -> bool:
    """Whether ``run_dir``'s last checkpoint comes from :func:`train_task_driven`."""
    from enhance.train import load_resume_checkpoint

    try:
        ckpt, _ = load_resume_checkpoint(run_dir)
    except (FileNotFoundError, ValueError):
        return False
    return TASK_CONFIG_KEY in ckpt


class _EpochItems(torch.utils.data.Dataset):
    """A :class:`TaskShardDataset` addressed by ``(epoch, index)`` keys (``EpochSampler``): the
    flip of an item is drawn from (seed, epoch, index), in any DataLoader worker."""

    def __init__(self, base):
        self.base = base

    def __len__(self) -> int:
        return len(self.base)

    def __getitem__(self, key):
        epoch, index = key
        self.base.epoch = int(epoch)
        return self.base[int(index)]


def task_train_loader(
    dataset,
    batch_size: int,
    epoch: int,
    seed: int,
    start_batch: int = 0,
    workers: int = 0,
    pin_memory: bool = False,
):
    """``enhance.data.train_loader`` for task batches: the same (seed, epoch) order and
    mid-epoch start, items collated with :func:`enhance.tasks.collate`."""
    from torch.utils.data import DataLoader

    from enhance.data import EpochSampler, _worker_init

    sampler = EpochSampler(len(dataset), seed, epoch, start=start_batch * batch_size)
    gen = torch.Generator()
    gen.manual_seed(int(seed) * 1_000_003 + int(epoch))
    return DataLoader(
        _EpochItems(dataset),
        batch_size=batch_size,
        sampler=sampler,
        drop_last=len(dataset) >= batch_size,
        num_workers=workers,
        worker_init_fn=_worker_init if workers > 0 else None,
        generator=gen,
        pin_memory=pin_memory,
        collate_fn=collate,
        persistent_workers=False,
    )


def _init_weights(model: nn.Module, path: str, name: str) -> None:
    ck = read_checkpoint(path)
    if isinstance(ck.get("model_name"), str) and isinstance(ck.get("model"), dict):
        src, sd = ck["model_name"], ck["model"]
    elif isinstance(ck.get("model"), str) and isinstance(ck.get("state_dict"), dict):
        src, sd = ck["model"], ck["state_dict"]
    else:
        raise ValueError(f"{path}: not an enhancer checkpoint")
    if src != name:
        raise ValueError(f"--init {path} holds a {src!r} model, not {name!r}")
    model.load_state_dict(sd)


def train_task_driven(cfg, opts: TaskOptions, resume: bool = False) -> dict:
    """Task-driven training: ``cfg`` (an ``enhance.train.TrainConfig``) with the loss
    L_R (the model's recovery loss, ``cfg.loss``) + alpha L_HT + beta L_FI against the frozen
    task network of ``opts``.  The run folder, logs, loss curve, checkpoints (rotated
    ``last.pt`` / ``best.pt``, SHA-256, ``weights_only``), exact resume, NaN stop and progress
    bar are ``enhance.train``'s; the checkpoints are that harness's (``enhance eval`` and
    :func:`load_enhancer` read them) plus ``fie`` (the FIE state dict, fixed projections
    included) and ``task_config``.  Full frames only (the lane and box labels live on the
    frame); flips are horizontal with the labels flipped.  One process (no DDP).

    ``best.pt``: the best finished epoch by the task's main metric on the first
    ``cfg.val_samples`` test frames (enhanced, then the task), else by the lowest mean total
    loss.  Returns the summary of ``enhance.train.train`` plus the task fields.
    """
    from tqdm import tqdm

    from enhance import train as T
    from enhance.data import batches_per_epoch
    from enhance.losses import get_loss, resolve_loss
    from enhance.models import build, pin_kwargs, stored_kwargs
    from enhance.tasks.base import TaskShardDataset, load_task

    if int(os.environ.get("WORLD_SIZE", "1")) > 1:
        raise ValueError("task-driven training runs in one process (no DDP / --nproc)")
    run_dir = Path(cfg.out)
    last_path, best_path = run_dir / "last.pt", run_dir / "best.pt"
    ckpt = resumed_from = None
    if resume:
        ckpt, resumed_from = T.load_resume_checkpoint(run_dir)
        if TASK_CONFIG_KEY not in ckpt:
            raise ValueError(f"{run_dir}: not a task-driven run (resume it without --task)")
        stored = T.TrainConfig.from_json(ckpt["config"])
        for name in T.RESUME_OVERRIDES:
            setattr(stored, name, getattr(cfg, name))
        stored.out = cfg.out
        cfg = stored
        opts = TaskOptions.from_json(ckpt[TASK_CONFIG_KEY])
    elif last_path.exists() or T.previous_path(last_path).exists():
        raise FileExistsError(
            f"{run_dir} already holds a run (last.pt); pass --resume or choose another --out"
        )
    if cfg.crop:
        raise ValueError(
            "task-driven training uses full frames (--crop 0): the task labels (lanes at the "
            "h_samples rows, boxes, depth) are defined on the whole frame"
        )
    run_dir.mkdir(parents=True, exist_ok=True)
    if resume:
        T.remove_stale_temps(run_dir)
        if resumed_from != last_path and last_path.exists():
            os.replace(last_path, run_dir / "last.pt.corrupt")

    device = T.resolve_device(cfg.device)
    amp_dtype = T.autocast_dtype(cfg.amp, device)
    channels_last = cfg.channels_last if cfg.channels_last is not None else True
    mem = torch.channels_last if channels_last else torch.contiguous_format
    workers = cfg.workers if cfg.workers >= 0 else (4 if device.type == "cuda" else 0)
    loss_name = resolve_loss(cfg.loss, cfg.model)
    if device.type == "cuda":
        torch.backends.cudnn.benchmark = True

    task = load_task(opts.task_checkpoint, opts.task, **opts.task_kwargs)
    ctx = task_context(opts)
    torch.manual_seed(cfg.seed)
    fill = stored_kwargs if ckpt is not None else pin_kwargs
    cfg = dataclasses.replace(cfg, model_kwargs=fill(cfg.model, cfg.model_kwargs))
    model = build(cfg.model, **cfg.model_kwargs)
    if opts.init and ckpt is None:
        _init_weights(model, opts.init, cfg.model)
    objective = TaskDrivenObjective(
        model,
        task,
        alpha=opts.alpha,
        beta=opts.beta,
        use_fie=opts.use_fie,
        recovery_loss=get_loss(loss_name),
    )
    objective.to(device=device, memory_format=mem)
    if ckpt is not None:
        model.load_state_dict(ckpt["model"])
        if objective.fie is not None:
            objective.fie.load_state_dict(ckpt[FIE_KEY])
            objective.fie.to(device)
    opt = torch.optim.Adam(objective.trainable_parameters(), lr=cfg.lr)
    scaler = torch.amp.GradScaler(device.type, enabled=amp_dtype == torch.float16)
    data = TaskShardDataset(cfg.shards, task, cfg.train_split, flip=cfg.flip, seed=cfg.seed, **ctx)
    n_batches = batches_per_epoch(len(data), cfg.batch_size)
    val = None
    if cfg.val_samples > 0:
        val = TaskShardDataset(cfg.shards, task, cfg.val_split, limit=cfg.val_samples, **ctx)
    metric_name = task.main_metric
    higher_better = bool(task.metric_directions.get(metric_name, False)) if val else False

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
        T._set_rng_state(ckpt["rng"])
        for k in pos:
            pos[k] = ckpt[k]
    task_doc = json.loads(opts.to_json())
    task_doc.update(
        resolved_alpha=objective.alpha,
        task_feature_channels=task.feature_channels,
        task_parameters=sum(p.numel() for p in task.network.parameters()),
        fie_parameters=(sum(p.numel() for p in objective.fie.parameters()) if objective.fie else 0),
        main_metric=metric_name,
    )
    resolved = json.loads(cfg.to_json())
    resolved.update(
        task=task_doc,
        resolved_device=str(device),
        resolved_loss=f"{loss_name} + alpha L_HT + beta L_FI",
        resolved_channels_last=channels_last,
        resolved_workers=workers,
        train_samples=len(data),
        batches_per_epoch=n_batches,
        parameters=sum(p.numel() for p in model.parameters()),
        torch=torch.__version__,
        threads=torch.get_num_threads(),
        world_size=1,
    )
    if resumed_from is not None:
        resolved["resumed_from"] = resumed_from.name
    T.atomic_text(run_dir / "config.json", json.dumps(resolved, indent=1, sort_keys=True) + "\n")
    log = T.Logger(run_dir, upto_step=pos["step"] if ckpt is not None else None)
    total = cfg.epochs * n_batches
    if cfg.max_steps is not None:
        total = min(total, cfg.max_steps)
    title = f"{cfg.model} + {opts.task} task on {Path(cfg.shards).name}"

    def state() -> dict:
        extra = {TASK_CONFIG_KEY: opts.to_json(), "world_size": 1}
        if objective.fie is not None:
            extra[FIE_KEY] = objective.fie.state_dict()
        return T._checkpoint(model, opt, scaler, cfg, pos, extra)

    def save_last() -> None:
        T.save_checkpoint(state(), last_path)

    def better(metric: float) -> bool:
        best = pos["best_metric"]
        if math.isnan(best):
            return True
        return metric > best if higher_better else metric < best

    bar = tqdm(
        total=total,
        initial=pos["step"],
        unit="step",
        desc=f"train {cfg.model} + {opts.task}",
        disable=not cfg.progress,
        dynamic_ncols=True,
        file=sys.stderr,
    )
    t_start = time.perf_counter()
    last_plot = t_start
    elapsed0 = pos["elapsed_s"]
    stop_reason = "epochs"
    objective.train()
    try:
        while pos["epoch"] < cfg.epochs and pos["step"] < total:
            epoch = pos["epoch"]
            lr = T.lr_at(cfg, epoch)
            for g in opt.param_groups:
                g["lr"] = lr
            loader = task_train_loader(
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
            for batch in loader:
                batch = batch_to(batch, device)
                for k in ("degraded", "clean"):
                    batch[k] = batch[k].contiguous(memory_format=mem)
                with torch.autocast(
                    device.type, dtype=amp_dtype or torch.float32, enabled=amp_dtype is not None
                ):
                    terms = objective(batch)
                loss, parts = terms["total"], terms["parts"]
                value = float(loss.detach())
                if not math.isfinite(value):
                    where = (
                        f"{last_path} (step {pos['step']})"
                        if last_path.is_file()
                        else "none was written"
                    )
                    raise T.NonFiniteLoss(
                        f"training loss became {value} at step {pos['step'] + 1} "
                        f"(epoch {epoch}, lr {lr:g}; parts {parts}); stopped without saving "
                        f"this state. Last checkpoint: {where}. Try a lower --lr, --alpha or "
                        f"--beta, --amp none, or --grad-clip."
                    )
                opt.zero_grad(set_to_none=True)
                scaler.scale(loss).backward()
                if cfg.grad_clip:
                    scaler.unscale_(opt)
                    nn.utils.clip_grad_norm_(objective.trainable_parameters(), cfg.grad_clip)
                scaler.step(opt)
                scaler.update()
                now = time.perf_counter()
                n_img = batch["degraded"].shape[0]
                sps = n_img / max(now - t_last, 1e-9)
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
                bar.set_postfix(
                    loss=f"{value:.4f}", task=f"{parts['task']:.3f}", fi=f"{parts['fi']:.3f}"
                )
                if cfg.save_every and pos["step"] % cfg.save_every == 0:
                    save_last()
                if pos["step"] >= total:
                    stopped, stop_reason = True, "max_steps"
                    break
                if cfg.max_time is not None and now - t_start >= cfg.max_time:
                    stopped, stop_reason = True, "max_time"
                    break
            if pos["batch_in_epoch"] >= n_batches or not stopped:
                mean = pos["epoch_loss_sum"] / max(pos["epoch_loss_n"], 1)
                row = {"epoch": epoch, "last_step": pos["step"], "mean_loss": mean, "lr": lr}
                metric = mean
                if val is not None:
                    res = evaluate_task(task, val, enhancer=model, device=device)
                    row.update({f"val_{k}": v for k, v in res.items() if k != "seconds"})
                    row.update(T.validate(model, cfg, device, amp_dtype, channels_last))
                    objective.train()
                    metric = float(res[metric_name])
                row["elapsed_s"] = round(pos["elapsed_s"], 3)
                log.epoch(row)
                pos.update(epoch=epoch + 1, batch_in_epoch=0, epoch_loss_sum=0.0, epoch_loss_n=0)
                improved = better(metric)
                if improved:
                    pos["best_metric"], pos["best_epoch"] = float(metric), epoch
                save_last()
                if improved:
                    T.atomic_torch_save(state(), best_path)
                if time.perf_counter() - last_plot >= T.PLOT_EVERY_S:
                    log.dump({"config": resolved})
                    log.plot(run_dir / "loss.png", title)
                    last_plot = time.perf_counter()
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
    if not best_path.is_file():
        T.atomic_torch_save(state(), best_path)
    log.dump({"config": resolved, "stopped": stop_reason})
    log.plot(run_dir / "loss.png", title)
    log.close()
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
        "loss": f"{loss_name} + {objective.alpha:g} L_HT({opts.task})"
        + (f" + {objective.beta:g} L_FI" if objective.fie is not None else ", no FIE"),
        "device": str(device),
        "rank": 0,
        "world_size": 1,
        "resumed_from": str(resumed_from) if resumed_from is not None else None,
        "task": opts.task,
        "alpha": objective.alpha,
        "beta": objective.beta,
        "use_fie": objective.fie is not None,
    }
