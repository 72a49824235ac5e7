"""Pre-training a task network on the CLEAN frames of a shard split (``enhance pretrain-task``):
the run :func:`enhance.train.train` builds for a configuration whose task has ``pretrain`` set
(:func:`pretrain_config`), trained by ``enhance.engine.fit`` like every other run.

So the run folder, config.json, log.csv / log.json / loss.png, rotated SHA-256 checkpoints,
exact ``--resume``, DDP (``--nproc``), the memory plan before the first step, the progress bar,
the NaN stop and the interrupt are the enhancers' ones.  The recipe: Adam, the learning rate
decaying to 0 along a cosine over the run's steps, each clean frame once per epoch (the (seed,
epoch) order, flips drawn from (seed, epoch, index) with the labels flipped), the task's own loss
(:class:`enhance.objectives.TaskPretrainObjective`).  :func:`trained_task` is the task network of
a finished run, what ``save_task`` writes as the run's ``task.pt``.
"""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path

import torch

from enhance.engine.checkpoint import load_resume_checkpoint
from enhance.engine.config import TaskOptions, TrainConfig
from enhance.engine.loop import Hook, RunParts, RunState, stored_config
from enhance.objectives import TaskPretrainObjective
from enhance.tasks.base import Task, TaskShardDataset, build_task, collate

LOG_EVERY = 10  # steps between the progress lines (and the rows of log.json's "log")


def pretrain_config(
    shards: str,
    task: str,
    out: str,
    steps: int,
    batch_size: int = 4,
    lr: float = 1e-3,
    task_kwargs: dict | None = None,
    boxes: str | None = None,
    boxes_image_size: tuple[int, int] | None = None,
    split: str = "train",
    limit: int | None = None,
    flip: bool = True,
    seed: int = 0,
    **train: object,
) -> TrainConfig:
    """The TrainConfig of pre-training ``task`` for ``steps`` optimizer steps of ``batch_size``
    clean frames (fp32, the cosine schedule from ``lr``); ``train``: further TrainConfig fields
    (device, progress, workers, max_time, explicit, ...)."""
    opts = TaskOptions(
        task,
        "",
        task_kwargs=dict(task_kwargs or {}),
        boxes=boxes,
        boxes_image_size=boxes_image_size,
        pretrain=True,
        limit=limit,
    )
    return TrainConfig(
        shards=str(shards),
        out=str(out),
        epochs=steps,  # at least one step an epoch: max_steps ends the run
        max_steps=steps,
        milestones=(),
        lr_schedule="cosine",
        lr=lr,
        batch_size=batch_size,
        flip=flip,
        seed=seed,
        train_split=split,
        channels_last=False,
        task=opts,
        **train,
    )


def task_pretrain_run(cfg: TrainConfig, checkpoint: dict | None = None) -> RunParts:
    """The parts of the pre-training run ``cfg``: the task network (seeded init; a resume loads
    the checkpoint's weights into it), its objective and the split's clean frames."""
    from enhance.taskdriven import task_context

    opts = cfg.task
    if opts is None or not opts.pretrain:
        raise ValueError("task pre-training needs TaskOptions(pretrain=True)")
    torch.manual_seed(cfg.seed)
    task = build_task(opts.task, **opts.task_kwargs)
    data = TaskShardDataset(
        cfg.shards,
        task,
        cfg.train_split,
        limit=opts.limit,
        flip=cfg.flip,
        seed=cfg.seed,
        clean_only=True,
        **task_context(opts),
    )
    hooks = (StepLines(),) if cfg.progress else ()
    return RunParts(TaskPretrainObjective(task), data, collate, hooks=hooks)


class StepLines(Hook):
    """``step     0  loss 0.1234  lr 1.00e-03  0.5s`` on stderr (above the progress bar) every
    :data:`LOG_EVERY` steps and at the last one (main rank)."""

    def after_step(self, run: RunState, record: dict) -> None:
        step, last = record["step"] - 1, run.cfg.max_steps
        if run.rank != 0 or (step % LOG_EVERY and record["step"] != last):
            return
        from tqdm import tqdm

        tqdm.write(
            f"step {step:5d}  loss {record['loss']:.4f}  lr {record['lr']:.2e}  "
            f"{record['elapsed_s']:.1f}s",
            file=sys.stderr,
        )


def trained_task(run_dir: str | os.PathLike) -> Task:
    """The task network a pre-training run in ``run_dir`` ended with (its last.pt; eval mode)."""
    ckpt, path = load_resume_checkpoint(run_dir)
    cfg = stored_config(ckpt)
    if cfg.task is None or not cfg.task.pretrain:
        raise ValueError(f"{path}: not a task pre-training run")
    task = build_task(cfg.task.task, **cfg.task.task_kwargs)
    task.load_state_dict(ckpt["model"])
    return task.eval()


def log_rows(run_dir: str | os.PathLike) -> list[dict]:
    """The steps :class:`StepLines` reports, from the run's log: step (0-based), epoch, loss,
    lr, elapsed_s."""
    steps = json.loads((Path(run_dir) / "log.json").read_text())["steps"]
    last = len(steps)
    return [
        {
            "step": r["step"] - 1,
            "epoch": r["epoch"],
            "loss": r["loss"],
            "lr": r["lr"],
            "elapsed_s": r["elapsed_s"],
        }
        for r in steps
        if (r["step"] - 1) % LOG_EVERY == 0 or r["step"] == last
    ]
