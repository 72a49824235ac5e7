"""Camera intrinsics from a file: a KITTI ``calib_cam_to_cam.txt`` or a 3 x 3 matrix K.

Accepted (pixels at the size of the images the file describes):

* KITTI calibration text, ``P_rect_02: fx 0 cx tx 0 fy cy ty 0 0 1 0`` (the left colour
  camera's rectified projection; other keys are ignored);
* JSON, ``{"K": [[fx, 0, cx], [0, fy, cy], [0, 0, 1]]}`` or ``{"fx": .., "fy": .., "cx": ..,
  "cy": ..}`` or the bare nested list;
* plain text with the 9 numbers of K (rows in order, separated by spaces, commas or newlines).
"""

from __future__ import annotations

import json
import os
import re
from pathlib import Path

import numpy as np

from weathergen.datasets.base import DatasetError

KITTI_KEY = "P_rect_02"


def _from_matrix(path: Path, values) -> tuple[float, float, float, float]:
    try:
        k = np.asarray(values, dtype=np.float64).reshape(3, 3)
    except (TypeError, ValueError):
        raise DatasetError(str(path), "expected a 3 x 3 matrix K (9 numbers)") from None
    return float(k[0, 0]), float(k[1, 1]), float(k[0, 2]), float(k[1, 2])


def _from_json(path: Path, doc) -> tuple[float, float, float, float]:
    if isinstance(doc, dict) and "K" in doc:
        return _from_matrix(path, doc["K"])
    if isinstance(doc, dict):
        missing = [k for k in ("fx", "fy", "cx", "cy") if k not in doc]
        if missing:
            raise DatasetError(str(path), f"JSON needs 'K' or fx, fy, cx, cy (missing {missing})")
        try:
            return tuple(float(doc[k]) for k in ("fx", "fy", "cx", "cy"))  # type: ignore[return-value]
        except (TypeError, ValueError):
            raise DatasetError(str(path), "fx, fy, cx, cy must be numbers") from None
    return _from_matrix(path, doc)


def read_intrinsics(path: str | os.PathLike) -> tuple[float, float, float, float]:
    """(fx, fy, cx, cy) in pixels from ``path`` (formats in the module docstring).

    Raises DatasetError naming the file when it is missing, unreadable or has no intrinsics,
    or when a focal length is not positive.
    """
    path = Path(path)
    if not path.is_file():
        raise DatasetError(str(path), "calibration file not found")
    text = path.read_text(errors="replace")
    kitti = re.search(rf"^\s*{KITTI_KEY}\s*:(.*)$", text, re.M)
    if kitti is not None:
        try:
            p = np.array(kitti.group(1).split(), dtype=np.float64).reshape(3, 4)
        except ValueError:
            raise DatasetError(str(path), f"{KITTI_KEY} must have 12 numbers") from None
        fx, fy, cx, cy = float(p[0, 0]), float(p[1, 1]), float(p[0, 2]), float(p[1, 2])
    elif text.lstrip().startswith(("{", "[")):
        try:
            doc = json.loads(text)
        except json.JSONDecodeError as err:
            raise DatasetError(str(path), f"not valid JSON ({err.msg})") from None
        fx, fy, cx, cy = _from_json(path, doc)
    else:
        try:
            values = [float(x) for x in re.split(r"[\s,]+", text.strip())]
        except ValueError:
            raise DatasetError(
                str(path), f"expected {KITTI_KEY}, JSON or the 9 numbers of K"
            ) from None
        fx, fy, cx, cy = _from_matrix(path, values)
    if not (fx > 0 and fy > 0):
        raise DatasetError(str(path), f"focal lengths must be positive, got fx={fx}, fy={fy}")
    return fx, fy, cx, cy
