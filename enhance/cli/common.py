"""Options and helpers shared by the ``enhance`` commands.

Nothing here imports torch at import time: choices that come from a registry (models, losses,
tasks) are :class:`LazyChoice` and read it when a command line is parsed or its help shown.
"""

from __future__ import annotations

import json
from collections.abc import Callable, Iterable
from pathlib import Path

import click

from runkit.clitypes import SIZE, RuntimeFailure

DEVICE_NAMES = ("auto", "cpu", "cuda", *(f"cuda:{i}" for i in range(8)))
AMP_MODES = ("none", "auto", "bf16", "fp16")  # = enhance.engine.config.AMP_MODES


class LazyChoice(click.Choice):
    """A :class:`click.Choice` whose choices come from ``load()`` when first needed (a
    registry: ``enhance.models.list_models``, ``enhance.tasks.list_tasks``)."""

    def __init__(self, load: Callable[[], Iterable[str]], case_sensitive: bool = True):
        self._load = load
        super().__init__((), case_sensitive)

    @property  # type: ignore[override]
    def choices(self) -> tuple[str, ...]:
        return tuple(self._load())

    @choices.setter
    def choices(self, value) -> None:  # click's __init__ assigns it; the registry wins
        pass

    def __repr__(self) -> str:
        return f"LazyChoice({self._load.__module__}.{self._load.__qualname__})"


def _models() -> list[str]:
    from enhance.models import list_models

    return list_models()


def _tasks() -> list[str]:
    from enhance.tasks import list_tasks

    return list_tasks()


def _losses() -> list[str]:
    from enhance.losses import LOSSES

    return ["auto", *LOSSES]


MODEL = LazyChoice(_models)
TASK = LazyChoice(_tasks)
LOSS = LazyChoice(_losses)
DEVICE = click.Choice(DEVICE_NAMES)
AMP = click.Choice(AMP_MODES)


def device_option(help_text: str = "torch device; auto = cuda if available, else cpu"):
    return click.option("--device", type=DEVICE, default="auto", help=help_text)


def amp_option(
    help_text: str = "autocast precision; auto = bf16 where the hardware has it natively "
    "(CUDA, AVX512-BF16 / AMX CPUs), else fp32; bf16 on other CPUs is emulated (slow); "
    "fp16 needs CUDA",
):
    return click.option("--amp", type=AMP, default="none", help=help_text)


THREADS = click.option(
    "--threads",
    type=click.IntRange(min=1),
    default=None,
    help="torch CPU threads (default: the idle cores now, see enhance/threads.py)",
)
QUIET = click.option("--quiet", is_flag=True, help="no progress output")
NPROC = click.option(
    "--nproc",
    type=click.IntRange(min=1),
    default=1,
    help="DDP processes on this machine (loopback; gloo on CPU, nccl on CUDA); --batch-size "
    "stays the global batch (each process takes batch-size / nproc). Under torchrun, leave it.",
)


def resolve_device(name: str) -> str:
    """``auto`` -> ``cuda`` when available, else ``cpu``; an unavailable CUDA device is a
    runtime failure (``enhance.engine.runtime.resolve_device``, for the commands whose library
    functions take a concrete device name)."""
    from enhance.engine.runtime import resolve_device as resolve

    try:
        return str(resolve(name))
    except ValueError as e:
        raise RuntimeFailure(str(e)) from e


def json_object(text: str | None, option: str) -> dict:
    """A JSON object option (``--task-kwargs``); None / empty = {}."""
    if not text:
        return {}
    try:
        value = json.loads(text)
    except json.JSONDecodeError as e:
        raise click.BadParameter(f"not JSON: {e}", param_hint=option) from e
    if not isinstance(value, dict):
        raise click.BadParameter("must be a JSON object", param_hint=option)
    return value


def model_args(items: tuple[str, ...]) -> dict:
    """``--model-arg KEY=VALUE`` items (VALUE as JSON, else as a string)."""
    out = {}
    for item in items:
        if "=" not in item:
            raise click.BadParameter(f"expects KEY=VALUE, got {item!r}", param_hint="--model-arg")
        k, v = item.split("=", 1)
        try:
            out[k] = json.loads(v)
        except json.JSONDecodeError:
            out[k] = v
    return out


def check_split(shards: str | Path, split: str, option: str = "--split") -> None:
    """Fail early (exit 1) when shard folder ``shards`` has no shards of ``split``:
    ``error: <dir>: no shards for split 'x' (have [...]); choose one with --split``."""
    from weathergen.shards import read_manifest

    directory = Path(shards)
    have = sorted({e["split"] for e in read_manifest(directory)["shards"]})
    if split not in have:
        raise RuntimeFailure(
            f"{directory}: no shards for split {split!r} (have {have}); choose one with {option}"
        )


__all__ = [
    "AMP",
    "DEVICE",
    "LOSS",
    "MODEL",
    "QUIET",
    "SIZE",
    "TASK",
    "THREADS",
    "LazyChoice",
    "amp_option",
    "check_split",
    "device_option",
    "json_object",
    "model_args",
    "resolve_device",
]
