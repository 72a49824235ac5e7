"""The training engine: one loop for every objective, and what it stands on.

Layers (each imports only those above it)::

    config      TrainConfig (and its TaskOptions), the learning-rate schedule, NonFiniteLoss
    runtime     device, autocast dtype, memory format, loader workers
    checkpoint  writing / verifying / reading checkpoints (every file: runs, enhancers, tasks)
    logging     log.csv, log.json, loss.png
    ddp         process group, global BatchNorm, agreeing across ranks
    memplan     the memory plan of a step: probe, estimate, budget, micro-batches / checkpointing
    microbatch  one step's gradient accumulated over micro-batches (BatchNorm statistics combined)
    loop        fit(cfg, objective, data, validate=..., hooks=...), Objective, Hook, Validation
    launch      N local DDP processes

``enhance.objectives`` holds the objectives :func:`fit` runs; ``enhance.train.train`` is the one
entry of a run (plain, or task-driven when ``TrainConfig.task`` is set: ``enhance.taskdriven``).

The names below are loaded on first use (PEP 562), so that ``enhance.engine.config`` imports
without torch: the command line reads TrainConfig's defaults for its options at import time.
"""

from __future__ import annotations

import importlib
from typing import Any

# name -> the module of this package (or runkit.interrupt) that defines it
_EXPORTS = {
    **dict.fromkeys(
        (
            "CKPT_FORMAT",
            "atomic_torch_save",
            "load_checkpoint",
            "load_enhancer",
            "load_resume_checkpoint",
            "model_from_checkpoint",
            "previous_path",
            "read_checkpoint",
            "read_enhancer",
            "save_checkpoint",
        ),
        "enhance.engine.checkpoint",
    ),
    **dict.fromkeys(
        ("AMP_MODES", "NonFiniteLoss", "TaskOptions", "TrainConfig", "lr_at"),
        "enhance.engine.config",
    ),
    **dict.fromkeys(("free_port", "launch"), "enhance.engine.launch"),
    **dict.fromkeys(
        ("Hook", "Objective", "RunStart", "RunState", "Validation", "fit", "prepare_run"),
        "enhance.engine.loop",
    ),
    **dict.fromkeys(("MemoryPlan", "StepDoesNotFit"), "enhance.engine.memplan"),
    **dict.fromkeys(("Runtime", "autocast_dtype", "resolve_device"), "enhance.engine.runtime"),
    "Interrupted": "runkit.interrupt",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str) -> Any:
    if name not in _EXPORTS:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    return getattr(importlib.import_module(_EXPORTS[name]), name)


def __dir__() -> list[str]:
    return __all__
