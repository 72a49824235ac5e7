"""Where and how a run computes: the device, the autocast dtype, the memory format, the loader
workers (resolved once from a :class:`~enhance.engine.config.TrainConfig`)."""

from __future__ import annotations

import contextlib
import warnings
from dataclasses import dataclass

import torch

from enhance.engine.config import AMP_MODES, TrainConfig


def resolve_device(name: str) -> torch.device:
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    dev = torch.device(name)
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise ValueError("--device cuda requested but CUDA is not available on this machine")
    return dev


def native_bf16(device: torch.device) -> bool:
    """Whether ``device`` computes bfloat16 natively: a CUDA card that supports it, or a CPU
    with AVX512-BF16 or AMX.  Elsewhere oneDNN emulates bf16: on an AVX2-only CPU (AMD EPYC,
    this project's CI kind) a 1024^2 bf16 matmul ran at 0.3 GFLOP/s against 15.6 in float32."""
    if device.type == "cuda":
        return bool(torch.cuda.is_bf16_supported())
    if device.type != "cpu":
        return False
    cpu = torch.cpu
    return bool(cpu._is_avx512_bf16_supported() or cpu._is_amx_tile_supported())


def autocast_dtype(amp: str, device: torch.device) -> torch.dtype | None:
    """The autocast dtype of --amp (None = fp32).  ``auto``: bf16 where :func:`native_bf16`,
    else fp32.  An explicit ``bf16`` on hardware that only emulates it runs, with a warning."""
    if amp not in AMP_MODES:
        raise ValueError(f"--amp must be one of {', '.join(AMP_MODES)}, got {amp!r}")
    if amp == "auto":
        return torch.bfloat16 if native_bf16(device) else None
    if amp == "none":
        return None
    if amp == "fp16" and device.type != "cuda":
        raise ValueError("--amp fp16 needs CUDA; on CPU use --amp bf16")
    if amp == "bf16" and not native_bf16(device):
        warnings.warn(
            f"--amp bf16: this {device.type} has no native bfloat16 (CPU capability "
            f"{torch.backends.cpu.get_cpu_capability()}), so it is emulated, ~10-50x slower "
            "than float32; --amp auto picks bf16 only where it is native",
            RuntimeWarning,
            stacklevel=2,
        )
    return torch.bfloat16 if amp == "bf16" else torch.float16


@dataclass(frozen=True)
class Runtime:
    """The resolved device, autocast dtype (None = fp32), memory format and loader workers."""

    device: torch.device
    amp_dtype: torch.dtype | None
    channels_last: bool
    workers: int

    @classmethod
    def resolve(cls, cfg: TrainConfig, device: torch.device) -> Runtime:
        # channels_last by default: with NCHW the ours nets' depthwise convs run ~10x slower on
        # CPU
        channels_last = cfg.channels_last if cfg.channels_last is not None else True
        workers = cfg.workers if cfg.workers >= 0 else (4 if device.type == "cuda" else 0)
        if device.type == "cuda":
            torch.backends.cudnn.benchmark = True
        return cls(device, autocast_dtype(cfg.amp, device), channels_last, workers)

    @property
    def memory_format(self) -> torch.memory_format:
        return torch.channels_last if self.channels_last else torch.contiguous_format

    def autocast(self) -> contextlib.AbstractContextManager:
        """``torch.autocast`` at the run's dtype (a no-op context for fp32)."""
        return torch.autocast(
            self.device.type,
            dtype=self.amp_dtype or torch.float32,
            enabled=self.amp_dtype is not None,
        )

    def to_device(self, x: torch.Tensor) -> torch.Tensor:
        """An image batch on the run's device, in its memory format."""
        x = x.to(self.device, non_blocking=True)
        return x.contiguous(memory_format=self.memory_format) if x.dim() == 4 else x
