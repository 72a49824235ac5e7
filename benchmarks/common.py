"""Small helpers shared by the benchmark scripts (run as scripts: this folder is on sys.path)."""

from __future__ import annotations

import json
import os
import platform
import resource
import subprocess
import sys


def rss_mb() -> float:
    """This process's maximum resident set size so far, MiB (Linux reports KiB)."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def cpu_name() -> str:
    """The CPU model from /proc/cpuinfo (platform.processor() elsewhere)."""
    try:
        with open("/proc/cpuinfo") as f:
            return next(ln.split(":", 1)[1].strip() for ln in f if ln.startswith("model name"))
    except (OSError, StopIteration):
        return platform.processor()


def device_name(device: str) -> str:
    """'<GPU name>' for a CUDA device, else '<CPU model>, N cores'."""
    import torch

    if device.startswith("cuda"):
        return torch.cuda.get_device_name(0)
    return f"{cpu_name()}, {os.cpu_count()} cores"


def has_cuda() -> bool:
    try:
        import torch

        return torch.cuda.is_available()
    except ImportError:  # pragma: no cover
        return False


def fmt(v, spec: str) -> str:
    """format(v, spec), '-' for a missing value."""
    return "-" if v is None else format(v, spec)


def run_child(script: str, ns, **kw) -> dict:
    """Run ``script --child`` with ``kw`` as options (True: a bare flag; False / None: left out)
    plus the parent's --device / --threads, in its own process (so peak memory is its own); the
    JSON dict it prints last, or {"error": its last stderr line}."""
    cmd = [sys.executable, os.path.abspath(script), "--child"]
    for k, v in kw.items():
        if v is True:
            cmd.append(f"--{k.replace('_', '-')}")
        elif v is not False and v is not None:
            cmd += [f"--{k.replace('_', '-')}", str(v)]
    cmd += ["--device", ns.device, "--threads", str(ns.threads or 0)]
    res = subprocess.run(cmd, capture_output=True, text=True)
    if res.returncode != 0:
        lines = res.stderr.strip().splitlines()
        return {"error": lines[-1] if lines else f"exit {res.returncode}"}
    return json.loads(res.stdout.strip().splitlines()[-1])


def bench_model(name: str, device="cpu", **kw):
    """``build(name, **kw)`` seeded (0) and channels_last on ``device``; the ours nets, which
    start as the identity (a zero-initialised head), get a small random head so that every
    layer works as after training."""
    import torch

    from enhance.models import build

    torch.manual_seed(0)
    model = build(name, **kw).to(device, memory_format=torch.channels_last)
    if name in ("ours33", "ours71"):
        torch.nn.init.normal_(model.stage.head.weight, std=0.01)
    return model


def resolve_precision(precision: str, device: str) -> str:
    """'auto' -> 'bf16' where ``device`` computes bf16 natively
    (:func:`enhance.engine.runtime.native_bf16`), else 'fp32' (emulated bf16 on an AVX2 CPU is
    ~50x slower than float32); 'bf16' / 'fp32' are returned as given."""
    if precision != "auto":
        return precision
    import torch

    from enhance.engine.runtime import native_bf16

    return "bf16" if native_bf16(torch.device(device)) else "fp32"
