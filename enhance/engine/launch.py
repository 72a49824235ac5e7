"""Local DDP launcher: ``enhance train --nproc N`` starts N processes on this machine."""

from __future__ import annotations

import contextlib
import json
import os
import signal
import socket
import tempfile
import threading
from collections.abc import Callable
from pathlib import Path

import torch

from enhance.engine.config import NonFiniteLoss
from enhance.engine.ddp import env_world
from runkit.interrupt import Interrupted


def free_port(host: str = "127.0.0.1") -> int:
    """A TCP port free on ``host`` right now."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        return s.getsockname()[1]


def _loopback_interface() -> str | None:
    with contextlib.suppress(OSError, AttributeError):
        for _, name in socket.if_nameindex():
            if name in ("lo", "lo0"):
                return name
    return None


def _spawned(local_rank, world, port, target, args, threads, result_dir) -> None:
    """One process of :func:`launch` (module level: the start method pickles it)."""
    os.environ.update(
        MASTER_ADDR="127.0.0.1",
        MASTER_PORT=str(port),
        RANK=str(local_rank),
        LOCAL_RANK=str(local_rank),
        WORLD_SIZE=str(world),
        LOCAL_WORLD_SIZE=str(world),
    )
    if threads:
        torch.set_num_threads(threads)
    result = Path(result_dir)
    try:
        summary = target(*args)
    except BaseException as e:
        (result / f"error-{local_rank}.json").write_text(
            json.dumps({"type": type(e).__name__, "message": str(e)})
        )
        raise
    if local_rank == 0:
        (result / "summary.json").write_text(json.dumps(summary))


_ERRORS = {
    "NonFiniteLoss": NonFiniteLoss,
    "FileExistsError": FileExistsError,
    "FileNotFoundError": FileNotFoundError,
    "ValueError": ValueError,
    "KeyError": KeyError,
}


def launch(
    target: Callable[..., dict], args: tuple, nproc: int = 1, threads: int | None = None
) -> dict:
    """``target(*args)`` (a module-level training entry such as ``enhance.train.train``; the
    start method pickles it and ``args``) as a DDP run of ``nproc`` processes on this machine
    (loopback, a free port; gloo on CPU, nccl with one GPU per process on CUDA); rank 0's
    summary.

    ``threads``: torch threads per process (default: this machine's cores / nproc).  Inside a
    launcher that already set ``WORLD_SIZE`` (torchrun), or with ``nproc`` <= 1, it is a plain
    call.  An error of any rank is raised here as the same exception class (NonFiniteLoss,
    FileExistsError, ValueError, ...).
    """
    if nproc <= 1 or env_world() > 1:
        if threads:
            torch.set_num_threads(threads)
        return target(*args)
    import multiprocessing

    import torch.multiprocessing as mp

    # forkserver: torch is imported once, in the server, and the ranks fork from it (spawn
    # would import it in every rank: ~2x the start-up on a busy 2-core machine)
    method = "forkserver" if "forkserver" in multiprocessing.get_all_start_methods() else "spawn"
    if method == "forkserver":
        multiprocessing.set_forkserver_preload([target.__module__])
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    threads = threads or max(1, (cores or 1) // nproc)
    iface = _loopback_interface()
    saved = {k: os.environ.get(k) for k in ("GLOO_SOCKET_IFNAME",)}
    if iface and not os.environ.get("GLOO_SOCKET_IFNAME"):
        os.environ["GLOO_SOCKET_IFNAME"] = iface  # inherited by the spawned processes
    try:
        with tempfile.TemporaryDirectory(prefix="enhance-launch-") as tmp:
            spawn_args = (nproc, free_port(), target, tuple(args), threads, tmp)
            pc = mp.start_processes(
                _spawned, args=spawn_args, nprocs=nproc, join=False, start_method=method
            )
            terminated: list[int] = []

            def forward(signum, frame):  # SIGTERM to this process only (kill, docker stop):
                terminated.append(signum)  # the ranks save last.pt and stop at the same step
                for proc in pc.processes:
                    if proc.is_alive():
                        os.kill(proc.pid, signum)

            main = threading.current_thread() is threading.main_thread()
            previous = signal.signal(signal.SIGTERM, forward) if main else None
            try:
                while not pc.join():
                    pass
            except KeyboardInterrupt:
                # the processes got the same SIGINT: let rank 0 finish writing last.pt
                for proc in pc.processes:
                    proc.join(timeout=120)
                raise
            except (mp.ProcessRaisedException, mp.ProcessExitedException) as e:
                if terminated:
                    for proc in pc.processes:
                        proc.join(timeout=120)
                    raise Interrupted(terminated[0]) from e
                # the rank that failed first, then any other that left a report
                first = Path(tmp) / f"error-{getattr(e, 'error_index', 0)}.json"
                errors = [first] if first.is_file() else sorted(Path(tmp).glob("error-*.json"))
                if errors:
                    doc = json.loads(errors[0].read_text())
                    cls = _ERRORS.get(doc["type"], RuntimeError)
                    raise cls(doc["message"]) from e
                raise RuntimeError(f"a training process failed: {e}") from e
            finally:
                if main:
                    signal.signal(signal.SIGTERM, previous)
            if terminated:  # every rank had finished its last step before the signal came
                raise Interrupted(terminated[0])
            return json.loads((Path(tmp) / "summary.json").read_text())
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v
