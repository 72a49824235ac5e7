"""Atomic file writes and file digests: the one implementation both packages use.

``atomic_open(path)`` yields a binary file beside ``path`` under a temporary name
(``.NAME.tmp-PID``); on a clean exit it is flushed, fsynced, renamed over ``path`` with
``os.replace`` and the folder is fsynced, so a reader (or a run killed at any moment) sees either
the old file or the complete new one.  On any exception the temporary file is removed and
``path`` is untouched.

A write that fails for lack of room (a full disk, a quota, the file size limit of ``ulimit -f``)
is re-raised as :class:`OutOfSpace` naming the file: ``<path>: no space left on device (...)``.
"""

from __future__ import annotations

import contextlib
import errno
import hashlib
import os
import re
import resource
import shutil
from collections.abc import Iterator
from pathlib import Path
from typing import BinaryIO


class OutOfSpace(OSError):
    """A write that failed for lack of room; ``str`` names the file and the reason."""


# errno -> what ran out
_SPACE = {
    errno.ENOSPC: "the file system is full",
    errno.EDQUOT: "the disk quota is used up",
    errno.EFBIG: "the file reached the file size limit",
}
_HDF5_ERRNO = re.compile(r"errno = (\d+)")  # HDF5 reports a failed write(2) in its message only


def _errno_of(exc: BaseException) -> int | None:
    """The errno of the first space-related failure in ``exc``'s chain (HDF5 messages too)."""
    seen: set[int] = set()
    e: BaseException | None = exc
    while e is not None and id(e) not in seen:
        seen.add(id(e))
        if isinstance(e, OSError) and e.errno in _SPACE:
            return e.errno
        m = _HDF5_ERRNO.search(str(e))
        if m and int(m.group(1)) in _SPACE:
            return int(m.group(1))
        e = e.__cause__ or e.__context__
    return None


def _size(n: int) -> str:
    return f"{n / 1e9:.1f} GB" if n >= 1e9 else f"{n / 1e6:.1f} MB"


def out_of_space(path: str | os.PathLike, exc: BaseException) -> OutOfSpace | None:
    """:class:`OutOfSpace` naming ``path`` when ``exc`` is a write that found no room, else None."""
    code = _errno_of(exc)
    if code is None:
        return None
    detail = _SPACE[code]
    if code == errno.EFBIG:
        limit = resource.getrlimit(resource.RLIMIT_FSIZE)[0]
        if limit != resource.RLIM_INFINITY:
            detail += f" of {limit} bytes (ulimit -f)"
    else:
        with contextlib.suppress(OSError):
            free = shutil.disk_usage(Path(path).parent).free
            detail += f"; {_size(free)} free there"
    return OutOfSpace(code, f"no space left on device ({detail})", str(path))


@contextlib.contextmanager
def space_errors(path: str | os.PathLike) -> Iterator[None]:
    """Re-raise a failed write inside the block as :class:`OutOfSpace` naming ``path``."""
    try:
        yield
    except OutOfSpace:
        raise
    except Exception as e:
        space = out_of_space(path, e)
        if space is None:
            raise
        raise space from e


def temp_path(path: str | os.PathLike) -> Path:
    """The temporary name this process writes ``path`` under: ``.NAME.tmp-PID`` beside it."""
    path = Path(path)
    return path.with_name(f".{path.name}.tmp-{os.getpid()}")


def fsync_dir(directory: str | os.PathLike) -> None:
    """Make a rename in ``directory`` durable (no-op where folders cannot be opened)."""
    try:
        fd = os.open(directory, os.O_RDONLY)
    except OSError:  # pragma: no cover  (e.g. Windows)
        return
    try:
        os.fsync(fd)
    except OSError:  # pragma: no cover
        pass
    finally:
        os.close(fd)


@contextlib.contextmanager
def atomic_open(
    path: str | os.PathLike, keep_previous: str | os.PathLike | None = None
) -> Iterator[BinaryIO]:
    """A binary file that replaces ``path`` atomically when the ``with`` block succeeds.

    ``keep_previous``: first move the current ``path`` (if any) there, so a kill between the two
    renames leaves the previous file in place of a missing ``path``.
    """
    path = Path(path)
    tmp = temp_path(path)
    try:
        with space_errors(path):
            with open(tmp, "wb") as f:
                yield f
                f.flush()
                os.fsync(f.fileno())
            if keep_previous is not None and path.exists():
                os.replace(path, keep_previous)
            os.replace(tmp, path)
    finally:
        with contextlib.suppress(OSError):
            tmp.unlink()
    fsync_dir(path.parent)


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> None:
    """Write ``data`` to ``path`` atomically (see :func:`atomic_open`)."""
    with atomic_open(path) as f:
        f.write(data)


def atomic_write_text(path: str | os.PathLike, text: str) -> None:
    """Write UTF-8 ``text`` to ``path`` atomically (see :func:`atomic_open`)."""
    atomic_write_bytes(path, text.encode())


def sha256_file(path: str | os.PathLike, block: int = 1 << 22) -> str:
    """Hex SHA-256 of a file's bytes."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while chunk := f.read(block):
            h.update(chunk)
    return h.hexdigest()
