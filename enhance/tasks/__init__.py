"""Perception tasks for task-driven enhancement: depth (Monodepth2-style), lane (TuSimple metric,
row-wise lane net), detection (RetinaNet, COCO mAP).  See ``enhance.tasks.base`` for the interface.
"""

from . import depth, detection, lane  # noqa: F401  (register the tasks)
from .base import (
    Task,
    TaskShardDataset,
    batch_to,
    build_task,
    collate,
    freeze,
    list_tasks,
    load_task,
    register_task,
    save_task,
)
from .boxes import BoxFolderDataset, BoxLabelIndex, ClassMap
from .depth import DepthTask
from .detection import DetectionTask
from .lane import LaneTask

__all__ = [
    "BoxFolderDataset",
    "BoxLabelIndex",
    "ClassMap",
    "DepthTask",
    "DetectionTask",
    "LaneTask",
    "Task",
    "TaskShardDataset",
    "batch_to",
    "build_task",
    "collate",
    "freeze",
    "list_tasks",
    "load_task",
    "register_task",
    "save_task",
]
