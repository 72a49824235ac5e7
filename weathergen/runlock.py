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
"""

from __future__ import annotations

import fcntl
import json
import os
import socket
import sys
import time
from pathlib import Path
from typing import IO

LOCK_NAME = ".weathergen.lock"
_PART_GLOB = f"{LOCK_NAME}-part-*-of-*"


class FolderBusy(RuntimeError):
    """Another run holds the output folder."""


def part_lock_name(index: int, count: int) -> str:
    return f"{LOCK_NAME}-part-{index}-of-{count}"


def _holder_record() -> str:
    return json.dumps(
        {
            "pid": os.getpid(),
            "host": socket.gethostname(),
            "command": " ".join([Path(sys.argv[0]).name, *sys.argv[1:]])[:300],
            "since": time.strftime("%Y-%m-%d %H:%M:%S UTC", time.gmtime()),
        }
    )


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
        if not _flock(f, exclusive):
            f.close()
            raise FolderBusy(self._busy(path))
        # a record here under a shared lock is stale (its exclusive holder died): drop it
        f.truncate(0)
        if exclusive:
            f.write(_holder_record())
            f.flush()
        self._files.append(f)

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
