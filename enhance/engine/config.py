"""The configuration of a training run (``TrainConfig``, its task: ``TaskOptions``) and its
learning-rate schedule."""

from __future__ import annotations

import dataclasses
import json
import math
from dataclasses import MISSING, dataclass, field
from pathlib import Path

AMP_MODES = ("none", "auto", "bf16", "fp16")  # auto: bf16 where the hardware has it
# fields a --resume may change (they set how long / where it runs, not what it computes)
RESUME_OVERRIDES = (
    "epochs",
    "max_steps",
    "max_time",
    "workers",
    "save_every",
    "progress",
    "device",
    "memory_budget",
    "auto_fit",
)


# the command-line option of a field, where it is not --field-name
OPTION_NAMES = {
    "shards": "SHARDS",
    "model_kwargs": "--model-arg",
    "flip": "--no-flip",
    "train_split": "--split",
    "progress": "--quiet",
    "auto_fit": "--no-auto-fit",
}


DEFAULT_BETA = 0.01  # L_FI weight of task-driven training (the paper gives none)
LEGACY_TASK_KEY = "task_config"  # where checkpoints before TrainConfig.task held the task


class NonFiniteLoss(RuntimeError):
    """The training loss became NaN or infinite."""


class ResumeConflict(ValueError):
    """A --resume given settings that differ from the run's stored configuration."""


def option_name(name: str) -> str:
    """The ``enhance train`` option that sets TrainConfig field ``name``."""
    return OPTION_NAMES.get(name, "--" + name.replace("_", "-"))


def _known_fields(cls: type, d: dict) -> dict:
    """The entries of a stored ``d`` that are fields of dataclass ``cls`` (a newer or older
    version's extra keys dropped)."""
    names = {f.name for f in dataclasses.fields(cls)}
    return {k: v for k, v in d.items() if k in names}


@dataclass
class TaskOptions:
    """The task of a task-driven run (``enhance train --task``; ``TrainConfig.task``).

    task / task_checkpoint: the frozen task network (``load_task``: a task checkpoint or a plain
        state dict of the architecture, built with ``task_kwargs``).
    alpha: weight of L_HT (None = the paper's per-task value); beta: weight of L_FI.
    use_fie: False drops L_FI and the FIE (``--no-fie``).
    boxes / boxes_image_size: detection labels (``enhance.tasks.boxes.BoxLabelIndex``).
    init: an enhancer checkpoint to start from (task-driven fine-tuning), else random init.
    pretrain: True trains the task network itself on the clean frames (``enhance
        pretrain-task``, ``enhance.taskpretrain``; no enhancer, no task_checkpoint), on the
        first ``limit`` of them (None: all).
    """

    task: str
    task_checkpoint: str
    alpha: float | None = None
    beta: float = DEFAULT_BETA
    use_fie: bool = True
    task_kwargs: dict = field(default_factory=dict)
    boxes: str | None = None
    boxes_image_size: tuple[int, int] | None = None
    init: str | None = None
    pretrain: bool = False
    limit: int | None = None

    def to_json(self) -> str:
        return json.dumps(dataclasses.asdict(self), sort_keys=True)

    @classmethod
    def from_dict(cls, d: dict) -> TaskOptions:
        d = _known_fields(cls, d)
        if d.get("boxes_image_size") is not None:
            d["boxes_image_size"] = tuple(d["boxes_image_size"])
        return cls(**d)

    @classmethod
    def from_json(cls, text: str) -> TaskOptions:
        return cls.from_dict(json.loads(text))


@dataclass
class TrainConfig:
    """Everything that determines a training run (stored in config.json and every checkpoint)."""

    shards: str
    model: str = "ours71"
    model_kwargs: dict = field(default_factory=dict)
    out: str = "runs/train"
    epochs: int = 100
    milestones: tuple[int, ...] = (30, 50, 80)
    # "epoch": milestones are epochs; "percent": percent of the run's planned steps
    # (min(epochs x batches per epoch, max_steps)), the paper's 30 / 50 / 80 of 100 epochs
    # carried over to a run stopped by max_steps
    milestone_unit: str = "epoch"
    lr_gamma: float = 0.2
    # "step": lr x lr_gamma at each milestone; "cosine": from lr down to 0 over the run's steps
    lr_schedule: str = "step"
    lr: float | None = None  # None = the model's registered default (ModelInfo.default_lr)
    batch_size: int = 8
    crop: int | None = 0  # 0 (older runs: None) = full frames (the paper trains at 1024 x 512)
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
    # GiB one process's peak may reach (None: what it holds + 90 % of the memory available)
    memory_budget: float | None = None
    auto_fit: bool = True  # a step over the budget trains in micro-batches / checkpointed
    # new weather rendered on the fly from the shards' clean frames + depth (weathergen.transforms)
    # instead of their stored degraded images: every epoch other draws, none written
    online: bool = False
    # task-driven training against this frozen task network (None: plain recovery training)
    task: TaskOptions | None = None
    # fields the caller set on purpose (the CLI: the options typed); not stored.  A --resume
    # refuses those outside RESUME_OVERRIDES that differ from the stored run (resume_conflicts)
    explicit: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        if self.lr is None:
            from enhance.models import model_info

            self.lr = model_info(self.model).default_lr

    @property
    def kind(self) -> str:
        """The ``Objective.kind`` this configuration trains."""
        if self.task is None:
            return "recovery"
        return "task-pretrain" if self.task.pretrain else "task-driven"

    def to_json(self) -> str:
        """The stored form; a plain run's has no ``task`` entry (as before the field)."""
        d = dataclasses.asdict(self)
        d["milestones"] = list(self.milestones)
        del d["explicit"]
        if self.task is None:
            del d["task"]
        return json.dumps(d, sort_keys=True)

    @classmethod
    def from_json(cls, text: str) -> TrainConfig:
        d = _known_fields(cls, json.loads(text))
        d["milestones"] = tuple(d.get("milestones", ()))
        if d.get("task") is not None:
            d["task"] = TaskOptions.from_dict(d["task"])
        return cls(**d)


def defaults() -> dict:
    """TrainConfig's field defaults by name (the command line's option defaults; fields with a
    default factory or none are left out)."""
    return {f.name: f.default for f in dataclasses.fields(TrainConfig) if f.default is not MISSING}


def _same(name: str, stored, given) -> bool:
    if name == "shards":
        return Path(stored).resolve() == Path(given).resolve()
    if name == "model_kwargs":  # the stored ones hold the pinned defaults too
        return all(k in stored and stored[k] == v for k, v in given.items())
    if name == "crop":  # 0 and None both mean full frames (older runs stored None)
        return (stored or None) == (given or None)
    return stored == given


def resume_conflicts(stored: TrainConfig, given: TrainConfig) -> list[str]:
    """``--crop 32 (stored: 64)`` for each field of ``given.explicit`` that a resume may not
    change (all but RESUME_OVERRIDES and ``out``) and whose value differs from ``stored``'s."""
    out = []
    for name in given.explicit:
        if name in RESUME_OVERRIDES or name in ("out", "milestone_unit"):
            continue
        mine, theirs = getattr(given, name), getattr(stored, name)
        if name == "milestones":  # one option, two fields: as typed
            mine, theirs = milestones_text(given), milestones_text(stored)
        if name == "task":  # the stored task's options stand; the task itself may not change
            mine, theirs = task_label(mine), task_label(theirs)
        if not _same(name, theirs, mine):
            out.append(f"{option_name(name)} {mine!r} (stored: {theirs!r})")
    return out


def task_label(opts: TaskOptions | None) -> str | None:
    """What a --resume compares of a task: its name, and whether the run pre-trains it."""
    if opts is None:
        return None
    return f"{opts.task} (pretrain-task)" if opts.pretrain else opts.task


def milestones_text(cfg: TrainConfig) -> str:
    """The ``--milestones`` text of ``cfg``: "30,50,80" (epochs) or "70%,90%" (percent)."""
    mark = "%" if cfg.milestone_unit == "percent" else ""
    return ",".join(f"{m}{mark}" for m in cfg.milestones)


MILESTONE_UNITS = ("epoch", "percent")


def lr_at(cfg: TrainConfig, epoch: int, step: int = 0, total_steps: int | None = None) -> float:
    """Step schedule: lr * gamma^(number of milestones reached).

    ``milestone_unit`` "epoch": reached by ``epoch`` (0-based).  "percent": reached by ``step``
    (steps done, 0-based) of a run of ``total_steps``: milestone m at step ceil(m / 100 x
    total_steps).  ``lr_schedule`` "cosine" instead: lr x (1 + cos(pi x step / total_steps)) / 2
    (lr at the first step, 0 after the last)."""
    if cfg.lr_schedule == "cosine":
        if total_steps is None:
            raise ValueError("lr_schedule 'cosine' needs the run's total_steps")
        return cfg.lr * 0.5 * (1 + math.cos(math.pi * min(step, total_steps) / max(total_steps, 1)))
    if cfg.lr_schedule != "step":
        raise ValueError(f"lr_schedule {cfg.lr_schedule!r}; known: step, cosine")
    if cfg.milestone_unit == "epoch":
        reached = sum(1 for m in cfg.milestones if epoch >= m)
    elif cfg.milestone_unit == "percent":
        if total_steps is None:
            raise ValueError("milestone_unit 'percent' needs the run's total_steps")
        reached = sum(1 for m in cfg.milestones if 100 * step >= m * total_steps)
    else:
        raise ValueError(
            f"milestone_unit {cfg.milestone_unit!r}; known: {', '.join(MILESTONE_UNITS)}"
        )
    return cfg.lr * cfg.lr_gamma**reached
