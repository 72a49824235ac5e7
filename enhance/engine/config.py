"""The configuration of a training run (``TrainConfig``) and its learning-rate schedule."""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field

AMP_MODES = ("none", "auto", "bf16", "fp16")  # auto: bf16 where the hardware has it
# fields a --resume may change (they set how long / where it runs, not what it computes)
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


def lr_at(cfg: TrainConfig, epoch: int) -> float:
    """Step schedule: lr * gamma^(number of milestones reached by ``epoch``, 0-based)."""
    return cfg.lr * cfg.lr_gamma ** sum(1 for m in cfg.milestones if epoch >= m)
