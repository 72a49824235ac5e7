"""Task-driven training (paper section III-C) and the task pre-training loop.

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
objective; its checkpoints are ``enhance.train``'s (``enhance eval`` and
``enhance.engine.checkpoint.load_enhancer`` read them) plus ``fie`` (the FIE state dict) and
``task_config`` (the TaskOptions JSON).
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import time
from collections.abc import Callable
from pathlib import Path

import torch
from torch import Tensor, nn

from enhance.engine.checkpoint import load_resume_checkpoint, read_enhancer
from enhance.engine.loop import Objective, Validation, checkpoint_kind, fit, prepare_run
from enhance.engine.runtime import Runtime
from enhance.fie import FeatureIdentityLoss
from enhance.losses import get_loss
from enhance.tasks.base import Task, batch_to, collate, freeze
from enhance.tasks.evaluate import evaluate_task
from enhance.train import psnr_validation

DEFAULT_BETA = 0.01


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


class TaskDrivenObjective(Objective):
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
        self.recovery_loss = recovery_loss or get_loss("charbonnier")
        self.loss_name = getattr(recovery_loss, "__name__", "charbonnier")
        self.task_config: str | None = None  # TaskOptions JSON, stored in checkpoints
        self.info: dict = {}  # config.json / summary entries (Objective.describe)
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

    kind = "task-driven"
    nonfinite_hint = "Try a lower --lr, --alpha or --beta, --amp none, or --grad-clip."

    def training_loss(self, batch: dict, runtime: Runtime) -> tuple[Tensor, dict[str, float]]:
        with runtime.autocast():
            terms = self(batch)
        return terms["total"], terms["parts"]

    def batch_to(self, batch: dict, runtime: Runtime) -> dict:
        batch = batch_to(batch, runtime.device)
        for k in ("degraded", "clean"):
            batch[k] = runtime.to_device(batch[k])
        return batch

    def batch_len(self, batch: dict) -> int:
        return int(batch["degraded"].shape[0])

    # the memory plan (enhance.engine.memplan): every term is a mean over the batch's images
    # (lane: cross-entropy over equally many rows and lanes per image; detection and depth: per
    # image, then averaged; FIE: per image), so micro-batches weighted by their share of the
    # images give the whole batch's loss and gradient, BatchNorm aside (per micro-batch)
    plannable = True

    def sample_size(self, batch: dict) -> tuple[int, int]:
        h, w = batch["degraded"].shape[-2:]
        return int(h), int(w)

    def probe_batch(self, batch: dict, height: int, width: int) -> dict:
        """The first frame's images cropped to height x width, without labels (the task's
        labels live on the whole frame; :meth:`probe_loss` needs none)."""
        return {k: batch[k][:1, ..., :height, :width] for k in ("degraded", "clean")}

    def probe_loss(self, batch: dict, runtime: Runtime) -> Tensor:
        """The step's computation on a label-free probe: the enhancer, its recovery loss, the
        frozen task network on the enhanced image (every output it returns summed, in place of
        the task loss) and the FIE term, forward and backward."""
        with runtime.autocast():
            degraded, clean = batch["degraded"], batch["clean"]
            out = self.enhancer.forward_features(degraded)
            rec = self.recovery_loss(out, degraded, clean)
            rec = rec[0] if isinstance(rec, tuple) else rec
            task_out, f_ht = self.task.last_features(out.image)
            stand_in = sum(t.float().mean() for t in _tensors(task_out))
            total = rec + self.alpha * stand_in
            if self.fie is not None:
                total = total + self.beta * self.fie(out.features, f_ht)
        return total

    def split_batch(self, batch: dict, size: int) -> list[dict]:
        """The batch in micro-batches of at most ``size`` frames: each tensor and list of one
        entry per frame is cut along the frames, anything else (constants of the batch) kept."""
        n = self.batch_len(batch)
        out = []
        for i in range(0, n, size):
            chunk = {}
            for k, v in batch.items():
                per_frame = (isinstance(v, Tensor) and v.dim() > 0 and v.shape[0] == n) or (
                    isinstance(v, list) and len(v) == n
                )
                chunk[k] = v[i : i + size] if per_frame else v
            out.append(chunk)
        return out

    def extra_state(self) -> dict:
        extra = {TASK_CONFIG_KEY: self.task_config} if self.task_config is not None else {}
        if self.fie is not None:
            extra[FIE_KEY] = self.fie.state_dict()
        return extra

    def load_extra_state(self, ckpt: dict) -> None:
        if self.fie is not None:
            self.fie.load_state_dict(ckpt[FIE_KEY])

    def postfix(self, parts: dict[str, float]) -> dict[str, str]:
        return {"task": f"{parts['task']:.3f}", "fi": f"{parts['fi']:.3f}"}

    def describe(self) -> dict:
        return self.info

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


def _tensors(value) -> list[Tensor]:
    """The floating-point tensors inside a network's output (dicts, lists, tuples)."""
    if isinstance(value, Tensor):
        return [value] if value.is_floating_point() else []
    if isinstance(value, dict):
        value = list(value.values())
    if isinstance(value, list | tuple):
        return [t for v in value for t in _tensors(v)]
    return []


# --------------------------------------------------------------------------------------------
# pre-training of task networks
# --------------------------------------------------------------------------------------------


def pad_to(x: Tensor, m: int) -> tuple[Tensor, tuple[int, int]]:
    """Pad N x C x H x W at the bottom / right to multiples of ``m`` by edge replication;
    (padded, original (H, W))."""
    h, w = x.shape[-2:]
    ph, pw = (-h) % m, (-w) % m
    if ph or pw:
        x = torch.nn.functional.pad(x, (0, pw, 0, ph), mode="replicate")
    return x, (h, w)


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
    report: Callable[[str], None] | None = None,
) -> list[dict]:
    """Train ``task.network`` on the CLEAN images of ``dataset`` (Adam, cosine decay to 0).

    The dataset's ``epoch`` attribute advances each pass (new flips).  Before the first step
    the step's memory is checked (:func:`enhance.engine.memplan.check_step_fits`: a probe on
    small crops of the first frame, scaled to the batch): a step over the memory available
    raises :class:`~enhance.engine.memplan.StepDoesNotFit` naming the need and a
    ``--batch-size`` that fits; ``report`` gets the plan's line.  Returns the logged steps.
    """
    from enhance.engine.memplan import check_step_fits

    gen = torch.Generator().manual_seed(seed)
    task.to(device).train()
    net = task.network
    device = torch.device(device)
    first = batch_to(collate([dataset[0]]), device)["clean"]
    h, w = first.shape[-2:]

    def probe(ph: int, pw: int) -> None:
        out = task(first[..., :ph, :pw])
        sum(t.float().mean() for t in _tensors(out)).backward()  # the labels need whole frames
        net.zero_grad(set_to_none=True)

    bs = min(batch_size, len(dataset))
    what = f"{bs} x {w}x{h} ({task.name} task network, fp32 on {device.type})"
    plan = check_step_fits(net, probe, bs, (int(h), int(w)), device, what, flags=("--batch-size",))
    if report is not None:
        report(plan.line(what))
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
    try:
        ckpt, _ = load_resume_checkpoint(run_dir)
    except (FileNotFoundError, ValueError):
        return False
    return checkpoint_kind(ckpt) == TaskDrivenObjective.kind


def train_task_driven(cfg, opts: TaskOptions | None, resume: bool = False) -> dict:
    """Task-driven training: ``cfg`` (an ``enhance.train.TrainConfig``) with the loss
    L_R (the model's recovery loss, ``cfg.loss``) + alpha L_HT + beta L_FI against the frozen
    task network of ``opts`` (on ``resume``: the run's own, stored in its checkpoint).  Run by
    ``enhance.engine.fit``: the run folder, logs, loss curve, rotated SHA-256 checkpoints, exact
    resume, NaN stop, interrupt, progress bar and DDP are the plain training's; the checkpoints
    additionally hold ``fie`` (the FIE state dict, fixed projections included) and
    ``task_config``.  Full frames only (the lane and box labels live on the frame); flips are
    horizontal with the labels flipped.

    ``best.pt``: the best finished epoch by the task's main metric on the first
    ``cfg.val_samples`` test frames (enhanced, then the task), else by the lowest mean total
    loss.  Returns the engine's summary plus the task fields.
    """
    from enhance.losses import resolve_loss
    from enhance.models import build
    from enhance.tasks.base import TaskShardDataset, load_task

    start = prepare_run(cfg, resume, TaskDrivenObjective.kind)
    with start:  # the run folder's lock, released however this ends
        cfg = start.cfg
        if start.checkpoint is not None:
            opts = TaskOptions.from_json(start.checkpoint[TASK_CONFIG_KEY])
        if opts is None:
            raise ValueError("task-driven training needs TaskOptions (--task, --task-checkpoint)")
        if cfg.crop:
            raise ValueError(
                "task-driven training uses full frames (--crop 0): the task labels (lanes at the "
                "h_samples rows, boxes, depth) are defined on the whole frame"
            )
        task = load_task(opts.task_checkpoint, opts.task, **opts.task_kwargs)
        ctx = task_context(opts)
        torch.manual_seed(cfg.seed)
        model = build(cfg.model, **cfg.model_kwargs)
        if opts.init and start.checkpoint is None:
            name, _, sd, _ = read_enhancer(opts.init)
            if name != cfg.model:
                raise ValueError(f"--init {opts.init} holds a {name!r} model, not {cfg.model!r}")
            model.load_state_dict(sd)
        loss_name = resolve_loss(cfg.loss, cfg.model)
        objective = TaskDrivenObjective(
            model,
            task,
            alpha=opts.alpha,
            beta=opts.beta,
            use_fie=opts.use_fie,
            recovery_loss=get_loss(loss_name),
        )
        objective.task_config = opts.to_json()
        objective.loss_name = f"{loss_name} + {objective.alpha:g} L_HT({opts.task})" + (
            f" + {objective.beta:g} L_FI" if objective.fie is not None else ", no FIE"
        )
        data = TaskShardDataset(
            cfg.shards, task, cfg.train_split, flip=cfg.flip, seed=cfg.seed, **ctx
        )
        validate = None
        if cfg.val_samples > 0:
            val = TaskShardDataset(cfg.shards, task, cfg.val_split, limit=cfg.val_samples, **ctx)
            metric = task.main_metric
            psnr = psnr_validation(cfg)

            def run_validation(net: nn.Module, rt: Runtime) -> dict:
                res = evaluate_task(task, val, enhancer=net, device=rt.device)
                row = {f"val_{k}": v for k, v in res.items() if k != "seconds"}
                row.update(psnr.fn(net, rt))
                return row

            higher = bool(task.metric_directions.get(metric, False))
            validate = Validation(run_validation, f"val_{metric}", higher_better=higher)
        task_doc = json.loads(opts.to_json())
        task_doc.update(
            resolved_alpha=objective.alpha,
            task_feature_channels=task.feature_channels,
            task_parameters=sum(p.numel() for p in task.network.parameters()),
            fie_parameters=(
                sum(p.numel() for p in objective.fie.parameters()) if objective.fie else 0
            ),
            main_metric=task.main_metric,
        )
        objective.info = {
            "config": {"task": task_doc},
            "title": f"{cfg.model} + {opts.task} task on {Path(cfg.shards).name}",
            "desc": f"train {cfg.model} + {opts.task}",
            "summary": {
                "task": opts.task,
                "alpha": objective.alpha,
                "beta": objective.beta,
                "use_fie": objective.fie is not None,
            },
        }
        return fit(start, objective, data, collate_fn=collate, validate=validate)


def launch_task_driven(
    cfg, opts: TaskOptions | None, resume: bool = False, nproc: int = 1, threads: int | None = None
) -> dict:
    """:func:`train_task_driven` as a DDP run of ``nproc`` local processes."""
    from enhance.engine.launch import launch

    return launch(train_task_driven, (cfg, opts, resume), nproc=nproc, threads=threads)
