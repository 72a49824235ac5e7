"""One run at a time in an output folder: an advisory lock held for the whole run.

``weathergen synth``, ``weathergen merge`` and ``enhance train`` hold ``.weathergen.lock`` in
their output folder exclusively (``fcntl.flock``). The holder writes its pid, host, command and
start time into the file, so a second run refuses with :class:`FolderBusy` naming it. The kernel
drops the lock when its holder exits, however it exits: a lock file a dead process left behind is
simply taken over (the file itself stays; deleting a lock file races with a run opening it).

The parts of an array job (``--num-shards N``) may share a folder: each holds the folder lock
*shared* and its own part lock ``.weathergen.lock-part-I-of-N`` exclusively. So parts run side
by side, while a whole run, a merge, the same part twice or a part of another ``--num-shards``
refuses. Whatever holds a folder's lock owns its temporary files: a run deletes stale ones only
once it holds the lock, when their writers are gone.

Workers write for the run that holds the lock, and only while it lives (:class:`ParentWatch`
for a local pool, :class:`LockGuard` for Dask): a worker checks before it renames a finished
shard into the folder, and a pool worker exits as soon as its run's process dies. A pool
worker also holds the run's lock files open (the same open file description, so the kernel
keeps the folder locked while any worker lives); a rerun started at once waits briefly for the
workers of a dead run to exit instead of refusing.
"""

from __future__ import annotations

import fcntl
import json
import os
import select
import socket
import sys
import threading
import time
import uuid
from dataclasses import dataclass
from pathlib import Path
from typing import IO

LOCK_NAME = ".weathergen.lock"
_PART_GLOB = f"{LOCK_NAME}-part-*-of-*"


class FolderBusy(RuntimeError):
    """Another run holds the output folder."""


class RunGone(RuntimeError):
    """The run a worker writes for has ended (its process died, or another run holds the folder
    now): the worker puts nothing more into the folder."""


# how long a run waits for a lock whose recorded holder (on this host) is dead: the pool workers
# of a killed run hold it until they have noticed (milliseconds)
ORPHAN_WAIT_S = 10.0
ORPHAN_EXIT = 70  # exit status of a pool worker whose run died (EX_SOFTWARE)


def part_lock_name(index: int, count: int) -> str:
    return f"{LOCK_NAME}-part-{index}-of-{count}"


def _holder_record(token: str) -> str:
    return json.dumps(
        {
            "pid": os.getpid(),
            "host": socket.gethostname(),
            "command": " ".join([Path(sys.argv[0]).name, *sys.argv[1:]])[:300],
            "since": time.strftime("%Y-%m-%d %H:%M:%S UTC", time.gmtime()),
            "token": token,
        }
    )


def _record(path: Path) -> dict:
    try:
        rec = json.loads(path.read_text())
    except (OSError, ValueError):
        return {}
    return rec if isinstance(rec, dict) else {}


def _dead_here(rec: dict) -> bool:
    """Whether the holder ``rec`` names is a process of this host that no longer runs."""
    if rec.get("host") != socket.gethostname() or not isinstance(rec.get("pid"), int):
        return False
    try:
        os.kill(rec["pid"], 0)
    except ProcessLookupError:
        return True
    except OSError:
        return False
    return False


def _holder(path: Path) -> str | None:
    """Who holds ``path`` by its record: ``pid P on host H (`command`, since T)``."""
    try:
        rec = json.loads(path.read_text())
        return f"pid {rec['pid']} on host {rec['host']} (`{rec['command']}`, since {rec['since']})"
    except (OSError, ValueError, KeyError, TypeError):
        return None


def _flock(f: IO, exclusive: bool) -> bool:
    """Take ``f``'s lock without waiting; False when another process holds it."""
    try:
        fcntl.flock(f.fileno(), (fcntl.LOCK_EX if exclusive else fcntl.LOCK_SH) | fcntl.LOCK_NB)
    except BlockingIOError:
        return False
    except OSError as e:
        raise OSError(
            e.errno, f"cannot lock it ({e.strerror}; the file system has no file locks?)", f.name
        ) from e
    return True


def _held(path: Path) -> bool:
    """Whether a process holds ``path`` exclusively (probed with a shared lock)."""
    try:
        with open(path, "rb") as f:
            return not _flock(f, exclusive=False)
    except OSError:
        return False


class FolderLock:
    """The lock of output folder ``directory`` (``part``: (index, count) of an array-job part).

    ``with FolderLock(out): ...`` or :meth:`acquire` / :meth:`release`; raises
    :class:`FolderBusy` naming the holder when another run has the folder.
    """

    def __init__(self, directory: str | os.PathLike, part: tuple[int, int] | None = None):
        self.directory = Path(directory)
        self.part = part
        self._files: list[IO] = []
        self.token = uuid.uuid4().hex  # in the holder's record: which run holds the folder

    def acquire(self) -> FolderLock:
        self.directory.mkdir(parents=True, exist_ok=True)
        try:
            self._take(self.directory / LOCK_NAME, exclusive=self.part is None)
            if self.part is not None:
                self._refuse_other_counts()
                self._take(self.directory / part_lock_name(*self.part), exclusive=True)
        except BaseException:
            self.release()
            raise
        return self

    def _take(self, path: Path, exclusive: bool) -> None:
        f = open(path, "a+")  # noqa: SIM115  (held until release)
        deadline = time.monotonic() + ORPHAN_WAIT_S
        while not _flock(f, exclusive):
            # the holder died here but its pool workers still hold the lock: they exit as soon
            # as they notice (ParentWatch), so wait for them rather than refuse
            if not (_dead_here(_record(path)) and time.monotonic() < deadline):
                f.close()
                raise FolderBusy(self._busy(path))
            time.sleep(0.05)
        # a record here under a shared lock is stale (its exclusive holder died): drop it
        f.truncate(0)
        if exclusive:
            f.write(_holder_record(self.token))
            f.flush()
        self._files.append(f)

    def fds(self) -> list[int]:
        """The file descriptors of the held lock files (handed to pool workers)."""
        return [f.fileno() for f in self._files]

    def guard(self) -> LockGuard:
        """A :class:`LockGuard` for this run's workers (held: the exclusive lock file)."""
        if not self._files:
            raise RuntimeError(f"{self.directory}: the folder lock is not held")
        name = LOCK_NAME if self.part is None else part_lock_name(*self.part)
        return LockGuard(str((self.directory / name).resolve()), self.token)

    def _refuse_other_counts(self) -> None:
        assert self.part is not None
        for path in sorted(self.directory.glob(_PART_GLOB)):
            if not path.name.endswith(f"-of-{self.part[1]}") and _held(path):
                raise FolderBusy(self._busy(path))

    def _busy(self, path: Path) -> str:
        who = _holder(path)
        if who is None and path.name == LOCK_NAME:  # held shared: by array-job parts
            parts = [
                f"{p.name[len(LOCK_NAME) + 1 :]} by {_holder(p) or 'a process'}"
                for p in sorted(self.directory.glob(_PART_GLOB))
                if _held(p)
            ]
            who = "array-job parts: " + "; ".join(parts) if parts else None
        return (
            f"{self.directory} is in use by another run ({who or 'holder unknown'}; lock file "
            f"{path.name}): wait for it to end, or choose another folder"
        )

    def release(self) -> None:
        """Clear this run's records and drop its locks (part lock first)."""
        for f in reversed(self._files):
            try:
                f.truncate(0)
                f.flush()
            except OSError:
                pass
            finally:
                f.close()
        self._files = []

    def __enter__(self) -> FolderLock:
        return self.acquire()

    def __exit__(self, *exc: object) -> None:
        self.release()


@dataclass(frozen=True)
class LockGuard:
    """What a worker elsewhere (a Dask worker) checks before it writes into the folder of the
    run it works for: that run still holds the lock file ``path`` (a probe with a shared lock
    fails) and its record still carries ``token``. Called (``guard(target)``) before each frame
    and before a shard is renamed into place; raises :class:`RunGone` when the run is over (its
    client died: the kernel dropped the lock; or another run took the folder)."""

    path: str
    token: str

    def __call__(self, target: str | os.PathLike | None = None) -> None:
        lock = Path(self.path)
        rec = _record(lock)
        if rec.get("token") == self.token and _held(lock):
            return
        what = f"{target}: " if target is not None else ""
        raise RunGone(
            f"{what}the run this worker writes for no longer holds {lock} (its client died, or "
            "another run took the folder): not writing into it"
        )


class ParentWatch:
    """A pool worker's tie to the run that started it.

    ``pipe_fd``: the read end of a pipe whose write end only the run's process holds, so the
    read returns (end of file) the moment that process dies, however it dies. ``lock_fds``: the
    run's lock files (:meth:`FolderLock.fds`), held open by the worker: the same open file
    descriptions, so the folder stays locked while the worker lives. Both go to a spawned worker
    as multiprocessing passes a pipe's descriptors (:meth:`__reduce__`).

    In the worker, :meth:`start` runs a thread that ends the process (``os._exit``, status
    :data:`ORPHAN_EXIT`) when the run's process dies, and calling the watch (before each frame
    and before the rename of a finished shard) raises :class:`RunGone` once it has died.
    """

    def __init__(self, pipe_fd: int, lock_fds: list[int]):
        self.pipe_fd = pipe_fd
        self.lock_fds = list(lock_fds)

    def __reduce__(self):
        from multiprocessing import reduction

        dup = reduction.DupFd
        return (_rebuild_watch, (dup(self.pipe_fd), [dup(fd) for fd in self.lock_fds]))

    def gone(self) -> bool:
        """Whether the run's process has died (its end of the pipe is closed)."""
        readable, _, _ = select.select([self.pipe_fd], [], [], 0)
        return bool(readable)

    def start(self) -> None:
        def watch() -> None:
            try:
                os.read(self.pipe_fd, 1)  # returns only at end of file: the run died
            finally:
                os._exit(ORPHAN_EXIT)

        threading.Thread(target=watch, name="weathergen-parent-watch", daemon=True).start()

    def __call__(self, target: str | os.PathLike | None = None) -> None:
        if self.gone():
            what = f"{target}: " if target is not None else ""
            raise RunGone(f"{what}the run that started this worker died: not writing into it")


def _rebuild_watch(pipe, locks) -> ParentWatch:
    return ParentWatch(pipe.detach(), [d.detach() for d in locks])
