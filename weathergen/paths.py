"""Path containment: names read from files (manifests, label and split lines) stay in their folder.

A manifest entry, a part manifest's shard name, a TuSimple ``raw_file`` or a KITTI split line is
joined to a folder the user chose (the shard folder, ``--out``, ``--root``).  One that is
absolute or climbs out with ``..`` would make a reader open, or a merge write, a file elsewhere;
:func:`leaves_folder` is the one test for it.  The test is on the name alone, so a folder that
holds symbolic links to other disks (a common dataset layout) still works.
"""

from __future__ import annotations

from pathlib import PurePosixPath, PureWindowsPath


def leaves_folder(name: str) -> bool:
    """Whether the relative path ``name`` would leave the folder it is joined to: empty,
    absolute (POSIX or Windows style) or with a ``..`` component."""
    if not isinstance(name, str) or not name.strip():
        return True
    posix, windows = PurePosixPath(name), PureWindowsPath(name)
    if posix.is_absolute() or windows.is_absolute() or windows.drive or windows.root:
        return True
    return ".." in posix.parts or ".." in windows.parts


__all__ = ["leaves_folder"]
