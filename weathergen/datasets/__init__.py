"""Dataset adapters. Each reads one dataset's native layout and yields :class:`Frame` objects."""

from __future__ import annotations

from weathergen.datasets.base import Dataset, DatasetError, Frame

DATASETS = ("kitti", "kitti-object", "tusimple", "folder", "demo")


def default_splits(name: str) -> tuple[str, ...]:
    """The split names synthesised when ``--split all`` is given."""
    return {
        "kitti": ("train", "test"),
        "kitti-object": ("train", "val"),
        "tusimple": ("train", "test"),
        "demo": ("train", "test"),
    }.get(name, ("all",))


def build(
    name: str,
    root: str | None,
    split: str,
    size: tuple[int, int],
    on_error: str = "raise",
    **options,
) -> Dataset:
    """Open dataset ``name`` at ``root`` for ``split`` with frames resized to ``size`` (W, H).

    ``on_error="skip"``: the adapters that read split or label lines (kitti, tusimple) record a
    bad line in their ``skipped_lines`` instead of raising."""
    if name == "demo":
        from weathergen.datasets.demo import DemoDataset

        return DemoDataset(split=split, size=size, **options)
    if root is None:
        raise DatasetError(f"--root for {name}", "a dataset root folder is required")
    if name == "kitti":
        from weathergen.datasets.kitti import KittiDataset

        return KittiDataset(root, split=split, size=size, on_error=on_error, **options)
    if name == "kitti-object":
        from weathergen.datasets.kitti_object import KittiObjectDataset

        return KittiObjectDataset(root, split=split, size=size, **options)
    if name == "tusimple":
        from weathergen.datasets.tusimple import TusimpleDataset

        return TusimpleDataset(root, split=split, size=size, on_error=on_error, **options)
    if name == "folder":
        from weathergen.datasets.folder import FolderDataset

        return FolderDataset(root, split=split, size=size, **options)
    raise ValueError(f"unknown dataset {name!r}; choose from {', '.join(DATASETS)}")


__all__ = ["DATASETS", "Dataset", "DatasetError", "Frame", "build", "default_splits"]
