"""Box labels for the detection task: KITTI object labels, Pascal VOC XML, COCO JSON, and an
evaluation-only folder of real bad-weather images with VOC boxes (RID style).

Every reader returns :class:`BoxLabels`: float boxes (n x 4, x1 y1 x2 y2 in continuous pixel
coordinates of the labelled image), lower-case class names, an ``ignore`` flag per box and the
labelled image's (W, H) when the format states it.

* KITTI ``label_2`` txt: ``type truncated occluded alpha x1 y1 x2 y2 h w l x y z ry [score]``;
  ``DontCare`` rows are dropped (they have no class).  The files do not give the image size:
  :class:`BoxLabelIndex` assumes ``default_size`` (1242 x 375, KITTI's usual geometry) unless told.
* VOC XML: ``object/name``, ``object/bndbox`` (1-based inclusive pixels: x1 = xmin - 1,
  y1 = ymin - 1, x2 = xmax, y2 = ymax, as Detectron2 reads them), ``difficult`` -> ignore,
  ``size/width|height``.
* COCO JSON: ``bbox`` = [x, y, w, h] -> xyxy, ``iscrowd`` -> ignore, category names from
  ``categories``, image sizes from ``images``.

Ignored boxes (VOC difficult, COCO crowd) are left out of training and are COCO "crowd" regions in
the mAP (detections on them count neither way).  :class:`ClassMap` maps names to the task's
classes through aliases (KITTI Van -> car, Pedestrian / Person_sitting -> person, Cyclist ->
bicycle; VOC motorbike -> motorcycle); names it does not know are dropped.
"""

from __future__ import annotations

import json
import os
import xml.etree.ElementTree as ET
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from torch.utils.data import Dataset

# RID's five classes (Li et al. 2019) plus truck
DEFAULT_CLASSES = ("car", "person", "bus", "bicycle", "motorcycle", "truck")
ALIASES = {
    "van": "car",
    "pedestrian": "person",
    "person_sitting": "person",
    "cyclist": "bicycle",
    "motorbike": "motorcycle",
    "people": "person",
}
# torchvision's COCO label ids (91-way head, 0 = background)
TORCHVISION_COCO_IDS = {"person": 1, "bicycle": 2, "car": 3, "motorcycle": 4, "bus": 6, "truck": 8}
KITTI_SIZE = (1242, 375)
IMAGE_EXTS = (".png", ".jpg", ".jpeg", ".bmp", ".ppm", ".tif", ".tiff")


@dataclass
class BoxLabels:
    """Boxes of one image: xyxy float32 (n x 4), names, ignore flags, image (W, H) or None."""

    boxes: np.ndarray
    names: list[str]
    ignore: np.ndarray
    size: tuple[int, int] | None = None
    meta: dict = field(default_factory=dict)

    def __len__(self) -> int:
        return len(self.names)

    def scaled(self, size: tuple[int, int], from_size: tuple[int, int] | None = None) -> BoxLabels:
        """The boxes in an image resized to ``size`` (W, H) from ``from_size`` (default: own)."""
        src = from_size or self.size
        if src is None:
            raise ValueError("the labelled image size is unknown; pass from_size")
        sx, sy = size[0] / src[0], size[1] / src[1]
        b = self.boxes * np.array([sx, sy, sx, sy], np.float32)
        return BoxLabels(b.astype(np.float32), list(self.names), self.ignore.copy(), tuple(size))

    def flipped(self, width: int) -> BoxLabels:
        b = self.boxes.copy()
        b[:, [0, 2]] = width - self.boxes[:, [2, 0]]
        return BoxLabels(b, list(self.names), self.ignore.copy(), self.size)


def _labels(rows: list[tuple], size=None) -> BoxLabels:
    boxes = np.array([r[1] for r in rows], np.float32).reshape(-1, 4)
    return BoxLabels(
        boxes,
        [r[0] for r in rows],
        np.array([bool(r[2]) for r in rows], bool),
        None if size is None else (int(size[0]), int(size[1])),
    )


def read_kitti_labels(path: str | os.PathLike) -> BoxLabels:
    """A KITTI object ``label_2`` file (no image size: the format does not store it)."""
    rows = []
    for n, line in enumerate(Path(path).read_text().splitlines(), 1):
        parts = line.split()
        if not parts:
            continue
        if len(parts) < 15:
            raise ValueError(f"{path}:{n}: a KITTI label row has 15 or 16 fields, got {len(parts)}")
        name = parts[0].lower()
        if name == "dontcare":
            continue
        x1, y1, x2, y2 = (float(v) for v in parts[4:8])
        rows.append((name, (x1, y1, x2, y2), False))
    return _labels(rows)


def read_voc_xml(path: str | os.PathLike) -> BoxLabels:
    """A Pascal VOC annotation file."""
    try:
        root = ET.parse(path).getroot()
    except ET.ParseError as e:
        raise ValueError(f"{path}: not a readable VOC XML file ({e})") from e
    size = None
    s = root.find("size")
    if s is not None and s.findtext("width") and s.findtext("height"):
        size = (int(float(s.findtext("width"))), int(float(s.findtext("height"))))
    rows = []
    for obj in root.iter("object"):
        name = (obj.findtext("name") or "").strip().lower()
        bb = obj.find("bndbox")
        if bb is None or not name:
            continue
        xmin, ymin, xmax, ymax = (float(bb.findtext(k)) for k in ("xmin", "ymin", "xmax", "ymax"))
        difficult = (obj.findtext("difficult") or "0").strip() in ("1", "true")
        rows.append((name, (xmin - 1, ymin - 1, xmax, ymax), difficult))
    labels = _labels(rows, size)
    labels.meta["filename"] = root.findtext("filename")
    return labels


def read_coco_json(path: str | os.PathLike) -> dict[str, BoxLabels]:
    """A COCO instances file -> {image file_name: BoxLabels}."""
    doc = json.loads(Path(path).read_text())
    cats = {c["id"]: c["name"].lower() for c in doc.get("categories", [])}
    images = {im["id"]: im for im in doc["images"]}
    rows: dict[int, list] = {i: [] for i in images}
    for a in doc.get("annotations", []):
        x, y, w, h = (float(v) for v in a["bbox"])
        rows.setdefault(a["image_id"], []).append(
            (
                cats.get(a["category_id"], str(a["category_id"])),
                (x, y, x + w, y + h),
                bool(a.get("iscrowd", 0)),
            )
        )
    out = {}
    for i, im in images.items():
        size = (im["width"], im["height"]) if "width" in im and "height" in im else None
        out[im["file_name"]] = _labels(rows.get(i, []), size)
    return out


class ClassMap:
    """Class names -> indices 0..K-1 (aliases applied, unknown names -> -1)."""

    def __init__(self, classes: Sequence[str] = DEFAULT_CLASSES, aliases: dict | None = None):
        self.classes = tuple(c.lower() for c in classes)
        self.aliases = dict(ALIASES if aliases is None else aliases)
        self.index = {c: i for i, c in enumerate(self.classes)}

    def __len__(self) -> int:
        return len(self.classes)

    def encode(self, name: str) -> int:
        name = name.lower()
        name = name if name in self.index else self.aliases.get(name, name)
        return self.index.get(name, -1)

    def target(self, labels: BoxLabels) -> dict:
        """Tensors for the detection task: known classes only."""
        idx = np.array([self.encode(n) for n in labels.names], np.int64)
        keep = idx >= 0
        return {
            "boxes": torch.from_numpy(labels.boxes[keep].astype(np.float32)).reshape(-1, 4),
            "labels": torch.from_numpy(idx[keep]),
            "iscrowd": torch.from_numpy(labels.ignore[keep].astype(bool)),
        }


def _strip_ext(p: str) -> str:
    root, ext = os.path.splitext(p)
    return root if ext else p


class BoxLabelIndex:
    """Box labels for shard samples, found by each sample's ``source`` path.

    ``path``: a folder of KITTI ``.txt`` / VOC ``.xml`` files (searched recursively) or a COCO
    ``.json`` file.  A sample's labels are the file whose relative path without extension is a
    suffix of the source path without extension (``<drive>/image_02/data/0000000005.txt`` for
    source ``2011_09_26/<drive>/image_02/data/0000000005.png``); in a flat folder
    (all files at the top, like KITTI's ``label_2/000123.txt`` for ``image_2/000123.png``) the
    file stem alone matches.  Boxes are scaled from the labelled size (VOC / COCO: stated; KITTI:
    ``default_size``) to the shard frame size.
    """

    def __init__(self, path: str | os.PathLike, default_size: tuple[int, int] = KITTI_SIZE):
        self.path = Path(path)
        self.default_size = tuple(default_size)
        self._files: dict[str, object] = {}
        if self.path.is_file() and self.path.suffix == ".json":
            for name, lab in read_coco_json(self.path).items():
                self._files[_strip_ext(name.replace("\\", "/"))] = lab
        elif self.path.is_dir():
            for p in sorted(self.path.rglob("*")):
                if p.suffix.lower() in (".txt", ".xml") and p.is_file():
                    self._files[_strip_ext(p.relative_to(self.path).as_posix())] = p
        else:
            raise FileNotFoundError(f"{path}: neither a label folder nor a COCO .json file")
        if not self._files:
            raise ValueError(f"{path}: no KITTI .txt, VOC .xml or COCO images found")
        # a flat folder (KITTI label_2, VOC Annotations) matches by file stem; a nested tree
        # (or COCO file names with folders) only by relative path
        self._flat = all("/" not in k for k in self._files)
        self._by_stem: dict[str, list[str]] = {}
        for k in self._files:
            self._by_stem.setdefault(k.rsplit("/", 1)[-1], []).append(k)

    def __len__(self) -> int:
        return len(self._files)

    def _key(self, source: str) -> str | None:
        src = _strip_ext(source.replace("\\", "/"))
        best = None
        for k in self._by_stem.get(src.rsplit("/", 1)[-1], []):
            if src == k or src.endswith("/" + k):
                if best is None or len(k) > len(best):
                    best = k
        if best is None and self._flat:
            cands = self._by_stem.get(src.rsplit("/", 1)[-1], [])
            best = cands[0] if len(cands) == 1 else None
        return best

    def read(self, key: str) -> BoxLabels:
        item = self._files[key]
        if isinstance(item, BoxLabels):
            return item
        p = Path(item)
        return read_voc_xml(p) if p.suffix.lower() == ".xml" else read_kitti_labels(p)

    def lookup(self, source: str, size: tuple[int, int] | None = None) -> BoxLabels | None:
        """Labels of the image at ``source``, scaled to ``size`` (W, H); None if unlabelled."""
        key = self._key(source)
        if key is None:
            return None
        lab = self.read(key)
        if size is not None:
            lab = lab.scaled(size, lab.size or self.default_size)
        return lab


def find_images(root: Path) -> list[Path]:
    base = root / "JPEGImages" if (root / "JPEGImages").is_dir() else root
    return sorted(p for p in base.rglob("*") if p.suffix.lower() in IMAGE_EXTS and p.is_file())


class BoxFolderDataset(Dataset):
    """Real bad-weather images with VOC boxes and no clean pair (RID): evaluation only.

    Layout: ``root/JPEGImages/*.jpg`` + ``root/Annotations/*.xml`` (VOC), or images with a
    same-stem ``.xml`` beside them (or under ``root/Annotations``).  Images without an XML are
    skipped.  Items: ``degraded`` (the real image, 3 x H x W in [0, 1]), ``boxes`` (the
    detection target), ``source``, ``index``; ``size`` (W, H) resizes image and boxes.
    """

    def __init__(
        self,
        root: str | os.PathLike,
        class_map: ClassMap | None = None,
        size: tuple[int, int] | None = None,
        limit: int | None = None,
    ):
        self.root = Path(root)
        self.class_map = class_map or ClassMap()
        self.size = None if size is None else (int(size[0]), int(size[1]))
        items = []
        for img in find_images(self.root):
            for xml in (img.with_suffix(".xml"), self.root / "Annotations" / (img.stem + ".xml")):
                if xml.is_file():
                    items.append((img, xml))
                    break
        if limit is not None:
            items = items[: int(limit)]
        if not items:
            raise ValueError(f"{root}: no images with VOC .xml annotations")
        self.items = items

    def __len__(self) -> int:
        return len(self.items)

    def __getitem__(self, i: int) -> dict:
        from enhance.data import to_tensor
        from weathergen.imageio import read_rgb, resize_rgb

        img_path, xml = self.items[int(i)]
        img = read_rgb(img_path)
        h, w = img.shape[:2]
        lab = read_voc_xml(xml)
        src_size = lab.size or (w, h)
        if (w, h) != src_size:
            lab = lab.scaled((w, h), src_size)
        if self.size is not None and self.size != (w, h):
            img = resize_rgb(img, self.size)
            lab = lab.scaled(self.size, (w, h))
        return {
            "degraded": to_tensor(img),
            "boxes": self.class_map.target(lab),
            "source": str(img_path.relative_to(self.root)),
            "index": int(i),
        }


def write_voc_xml(path: str | os.PathLike, filename: str, size: tuple[int, int], objects) -> None:
    """Write a minimal VOC file; ``objects`` = [(name, (x1, y1, x2, y2) continuous, difficult)]."""
    w, h = size
    parts = [
        "<annotation>",
        f"  <filename>{filename}</filename>",
        f"  <size><width>{w}</width><height>{h}</height><depth>3</depth></size>",
    ]
    for name, (x1, y1, x2, y2), difficult in objects:
        parts.append(
            f"  <object><name>{name}</name><difficult>{int(difficult)}</difficult>"
            f"<bndbox><xmin>{x1 + 1:g}</xmin><ymin>{y1 + 1:g}</ymin>"
            f"<xmax>{x2:g}</xmax><ymax>{y2:g}</ymax></bndbox></object>"
        )
    parts.append("</annotation>")
    Path(path).write_text("\n".join(parts) + "\n")
