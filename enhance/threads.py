"""CPU thread defaults that do not collapse on a shared machine.

PyTorch's OpenMP threads spin-wait for each other; on a small machine where another process holds
a core, a 2-thread step waits for a descheduled thread at every parallel region.  Measured on the
2-core CPU of this project with two other processes running: ours33 training at 8 x 64 x 64, bf16,
2.3 s/step on 1 thread, 12.1 s/step on 2 threads (7.6 s with ``OMP_WAIT_POLICY=PASSIVE``).

``auto_threads()`` gives the cores that are idle now: the usable CPUs minus the 1-minute load
average (rounded), at least 1.  The CLIs use it when ``--threads`` is not given; an explicit
``--threads N`` always wins.  ``OMP_WAIT_POLICY`` defaults to PASSIVE in the CLIs (set before
torch is imported; an explicit value in the environment wins).
"""

from __future__ import annotations

import os


def usable_cpus() -> int:
    """CPUs this process may run on (the affinity mask; os.cpu_count() where unsupported)."""
    try:
        return len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        return os.cpu_count() or 1


def auto_threads() -> int:
    """Idle cores now: usable CPUs minus the rounded 1-minute load average, at least 1."""
    try:
        busy = round(os.getloadavg()[0])
    except (AttributeError, OSError):
        busy = 0
    return max(1, usable_cpus() - busy)


def set_threads(threads: int | None) -> int:
    """``torch.set_num_threads(threads or auto_threads())``; returns the count used."""
    import torch

    n = threads if threads and threads > 0 else auto_threads()
    torch.set_num_threads(n)
    return n


def passive_wait_policy() -> None:
    """Let idle OpenMP threads sleep instead of spinning (only before torch is imported)."""
    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
