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
"""

from enhance.engine.checkpoint import (
    CKPT_FORMAT,
    atomic_torch_save,
    load_checkpoint,
    load_enhancer,
    load_resume_checkpoint,
    model_from_checkpoint,
    previous_path,
    read_checkpoint,
    read_enhancer,
    save_checkpoint,
)
from enhance.engine.config import AMP_MODES, NonFiniteLoss, TaskOptions, TrainConfig, lr_at
from enhance.engine.launch import free_port, launch
from enhance.engine.loop import Hook, Objective, RunStart, RunState, Validation, fit, prepare_run
from enhance.engine.memplan import MemoryPlan, StepDoesNotFit
from enhance.engine.runtime import Runtime, autocast_dtype, resolve_device
from runkit.interrupt import Interrupted

__all__ = [
    "AMP_MODES",
    "CKPT_FORMAT",
    "Hook",
    "Interrupted",
    "MemoryPlan",
    "NonFiniteLoss",
    "Objective",
    "RunStart",
    "RunState",
    "Runtime",
    "StepDoesNotFit",
    "TaskOptions",
    "TrainConfig",
    "Validation",
    "atomic_torch_save",
    "autocast_dtype",
    "fit",
    "free_port",
    "launch",
    "load_checkpoint",
    "load_enhancer",
    "load_resume_checkpoint",
    "lr_at",
    "model_from_checkpoint",
    "prepare_run",
    "previous_path",
    "read_checkpoint",
    "read_enhancer",
    "resolve_device",
    "save_checkpoint",
]
