"""The parts of a task-driven run (paper section III-C; ``enhance train SHARDS --task T
--task-checkpoint T.pt [--alpha A] [--beta B] [--no-fie] [--init CKPT]``), which
``enhance.train.train`` builds when its configuration holds a task (``TrainConfig.task``) and
``enhance.engine.fit`` trains: the frozen task network, the objective
(:class:`enhance.objectives.TaskDrivenObjective`), the shards' frames with the task's labels
and the validation by the task's main metric.

The run folder, logs, loss curve, rotated SHA-256 checkpoints read with ``weights_only=True``,
exact resume, NaN stop, interrupt, progress bar and DDP are the plain training's; the
checkpoints are ``enhance.train``'s (``enhance eval`` and
``enhance.engine.checkpoint.load_enhancer`` read them) plus ``fie`` (the FIE state dict), and
their stored configuration holds the task (config.json: ``task``), so ``--resume`` needs no
``--task``.
"""

from __future__ import annotations

import json
from pathlib import Path

import torch
from torch import nn

from enhance.engine.checkpoint import read_enhancer
from enhance.engine.config import TaskOptions, TrainConfig
from enhance.engine.loop import RunParts, Validation
from enhance.engine.runtime import Runtime
from enhance.evaluate import psnr_validation
from enhance.losses import get_loss
from enhance.objectives import TaskDrivenObjective
from enhance.tasks.base import Task, collate
from enhance.tasks.evaluate import evaluate_task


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


def task_driven_run(cfg: TrainConfig, checkpoint: dict | None = None) -> RunParts:
    """The parts of the task-driven run ``cfg`` (its ``task`` set): the loss L_R (the model's
    recovery loss, ``cfg.loss``) + alpha L_HT + beta L_FI against the frozen task network of
    ``cfg.task``, with the task's labels: ``cfg.crop`` cuts random windows (lanes: N rows of the
    full width, ``LaneTask.crop_window``) and flips are horizontal, the labels moved with the
    image (``enhance.augment``); validation stays on full frames.
    ``checkpoint``: the one a resume continues from (then ``task.init`` is not read).

    ``best.pt``: the best finished epoch by the task's main metric on the first
    ``cfg.val_samples`` frames of ``cfg.val_split`` (enhanced, then the task), else by the
    lowest mean total loss.  The summary gets the task fields."""
    from enhance.losses import resolve_loss
    from enhance.models import build
    from enhance.tasks.base import TaskShardDataset, load_task

    opts = cfg.task
    if opts is None:
        raise ValueError("task-driven training needs TaskOptions (--task, --task-checkpoint)")
    task = load_task(opts.task_checkpoint, opts.task, **opts.task_kwargs)
    ctx = task_context(opts)
    torch.manual_seed(cfg.seed)
    model = build(cfg.model, **cfg.model_kwargs)
    if opts.init and checkpoint is None:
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
    objective.loss_name = f"{loss_name} + {objective.alpha:g} L_HT({opts.task})" + (
        f" + {objective.beta:g} L_FI" if objective.fie is not None else ", no FIE"
    )
    data = TaskShardDataset(
        cfg.shards, task, cfg.train_split, flip=cfg.flip, seed=cfg.seed, crop=cfg.crop, **ctx
    )
    objective.info = _describe(cfg, opts, objective)
    return RunParts(objective, data, collate, _task_validation(cfg, task, ctx))


def _task_validation(cfg: TrainConfig, task: Task, ctx: dict) -> Validation | None:
    """The task's metrics (and PSNR / SSIM) on the first ``cfg.val_samples`` frames of the
    validation split, best by the task's main metric; None without ``val_samples``."""
    from enhance.tasks.base import TaskShardDataset

    if cfg.val_samples <= 0:
        return None
    val = TaskShardDataset(cfg.shards, task, cfg.val_split, limit=cfg.val_samples, **ctx)
    metric = task.main_metric
    psnr = psnr_validation(cfg)

    def run_validation(net: nn.Module, rt: Runtime) -> dict:
        res = evaluate_task(task, val, enhancer=net, device=rt.device)
        row = {f"val_{k}": v for k, v in res.items() if k != "seconds"}
        row.update(psnr.fn(net, rt))
        return row

    higher = bool(task.metric_directions.get(metric, False))
    return Validation(run_validation, f"val_{metric}", higher_better=higher)


def _describe(cfg: TrainConfig, opts: TaskOptions, objective: TaskDrivenObjective) -> dict:
    """config.json's ``task`` entry, the loss curve's title, the progress bar's label and the
    summary's task fields (``Objective.describe``)."""
    task = objective.task
    task_doc = json.loads(opts.to_json())
    task_doc.update(
        resolved_alpha=objective.alpha,
        task_feature_channels=task.feature_channels,
        task_parameters=sum(p.numel() for p in task.network.parameters()),
        fie_parameters=(sum(p.numel() for p in objective.fie.parameters()) if objective.fie else 0),
        main_metric=task.main_metric,
    )
    return {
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
