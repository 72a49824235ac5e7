"""SIGTERM handled as Ctrl-C by the long commands (``weathergen synth``, ``enhance train``).

A batch scheduler, ``kill``, ``timeout`` or ``docker stop`` ends a job with SIGTERM, whose default
action kills the process on the spot: no ``finally`` runs, a worker pool is left writing into a
closed pipe (a traceback per worker), and a training run loses the steps since its last save.
While :func:`sigterm_interrupts` is installed, SIGTERM raises :class:`Interrupted` instead, so the
same clean-up as for Ctrl-C runs: context managers close pools and release folder locks, files
already written stay, and the command exits with ``128 + signal`` as a shell reports it.
"""

from __future__ import annotations

import contextlib
import signal
import threading
from collections.abc import Iterator


class Interrupted(KeyboardInterrupt):
    """A command stopped by ``signal`` (SIGINT or SIGTERM); callers exit with ``128 + signal``."""

    def __init__(self, signum: int = signal.SIGINT):
        self.signal = int(signum)
        super().__init__(signal.Signals(self.signal).name)


def signal_of(e: KeyboardInterrupt) -> int:
    """The signal behind ``e``: its own for :class:`Interrupted`, SIGINT for a plain Ctrl-C."""
    return getattr(e, "signal", int(signal.SIGINT))


@contextlib.contextmanager
def sigterm_interrupts() -> Iterator[None]:
    """While installed, SIGTERM raises :class:`Interrupted` in the main thread (a no-op
    elsewhere: only the main thread may set handlers)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def raise_(signum, frame):
        raise Interrupted(signum)

    previous = signal.signal(signal.SIGTERM, raise_)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)
