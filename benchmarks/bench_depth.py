"""Monocular depth against LiDAR: the depth paths of frames without a scan, on frames with one.

Each KITTI frame with a Velodyne scan is run through the paths that synthesis uses when there
is no scan, the scan left unused, and scored against its projected returns (1-80 m):

- ``flat``: the flat-road prior (:func:`weathergen.depth.ground.flat_road_depth`, far above
  the horizon), what a scan-less frame had before the obstacle-aware prior;
- ``prior``: the obstacle-aware ground prior (:func:`weathergen.depth.monocular.monocular_depth`),
  what ``synth`` stores for TuSimple, folders and KITTI without a scan;
- ``model``: ``--depth-model FILE.onnx`` (``--depth-model-kind``), fitted on the prior's road;
- ``model check``: the alignment alone: the LiDAR completion distorted by a known affine map in
  inverse depth (7 / z + 0.2) fed as a relative model's output, fitted on the prior's road, so
  what it misses is what the prior's road and horizon cost a perfect relative model (its
  ms / frame: the fit alone).

Metrics (Eigen et al.): AbsRel, RMSE (m), delta < 1.25, and the shares of returns given more
than twice their depth or sky (+inf) and under half of it, overall, per image band (top 40 %
of the rows, middle, bottom third: the road), per true distance (1-10-20-40-80 m) and, for
KITTI object frames (``--kitti-object ROOT``), per labelled class (returns inside the 2D
boxes). Writes ``benchmarks/bench_depth.md`` and ``.json``, and a
PNG per frame (image | prior | LiDAR completion | error at the returns) into ``--png-dir``
(``bench_depth_out/``, git-ignored: the KITTI licence does not allow its images in the
repository).

    python benchmarks/bench_depth.py                      # the shared KITTI drive(s)
    python benchmarks/bench_depth.py --size 1024x512      # as synth resizes them
    python benchmarks/bench_depth.py --kitti-object ROOT --split val --limit 200
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections import defaultdict
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from common import cpu_name
from tqdm import tqdm

from runkit.atomicio import atomic_write_text
from weathergen.camera import Camera
from weathergen.datasets.kitti import CAMERA_HEIGHT_M, projection_camera
from weathergen.depth.ground import flat_road_depth, horizon_from_image
from weathergen.depth.learned import AlignmentError, align_to_ground, load_depth_model
from weathergen.depth.lidar import (
    densify,
    load_velodyne,
    project_to_depth,
    projection_matrix,
    read_calib_file,
)
from weathergen.depth.monocular import monocular_depth
from weathergen.depth.sky import sky_mask
from weathergen.depth.stixels import image_prior
from weathergen.imageio import read_rgb, resize_rgb
from weathergen.preview import depth_colour

HERE = Path(__file__).resolve().parent
DEFAULT_RAW = HERE.parent.parent / "shared" / "data" / "kitti_raw"
BANDS = (("top", 0.0, 0.4), ("middle", 0.4, 2 / 3), ("road", 2 / 3, 1.0))
RANGE_M = (1.0, 80.0)
DISTANCES_M = ((1.0, 10.0), (10.0, 20.0), (20.0, 40.0), (40.0, 80.01))
CHECK_AFFINE = (7.0, 0.2)  # pred = a / z + b for the alignment check


@dataclass
class Sample:
    """One frame with its scan: image (uint8 RGB), camera, sparse LiDAR z-depth (0 = none)
    and labelled 2D boxes (name, x0, y0, x1, y1) at the image's size, or None."""

    name: str
    image: np.ndarray
    camera: Camera
    lidar: np.ndarray
    boxes: list[tuple[str, float, float, float, float]] | None = None


def raw_samples(root: Path, size: tuple[int, int] | None) -> Iterator[Sample]:
    """Every KITTI raw frame under ``root`` whose image_02 has a velodyne scan."""
    for scan in sorted(root.glob("*/*/velodyne_points/data/*.bin")):
        drive = scan.parents[2]
        image_path = drive / "image_02" / "data" / f"{scan.stem}.png"
        if not image_path.is_file():
            continue
        date = drive.parent
        cam_calib = read_calib_file(date / "calib_cam_to_cam.txt")
        velo_calib = read_calib_file(date / "calib_velo_to_cam.txt")
        image = read_rgb(image_path)
        h0, w0 = image.shape[:2]
        out = size or (w0, h0)
        camera = projection_camera(cam_calib["P_rect_02"], w0, h0).resized(*out)
        proj = projection_matrix(cam_calib, velo_calib, 2)
        lidar = project_to_depth(load_velodyne(scan), proj, (w0, h0), out)
        yield Sample(f"{drive.name}/{scan.stem}", resize_rgb(image, out), camera, lidar)


def object_samples(root: Path, split: str, size: tuple[int, int], limit: int | None):
    """KITTI object frames of ``split`` with their label_2 boxes (DontCare left out)."""
    from weathergen.datasets.kitti_object import KittiObjectDataset

    ds = KittiObjectDataset(root, split=split, size=size)
    for i in range(len(ds) if limit is None else min(limit, len(ds))):
        f = ds.load(i)
        boxes = None
        if f.boxes is not None:
            boxes = [
                (b["type"].decode(), *(float(b["bbox"][k]) for k in range(4)))
                for b in f.boxes
                if b["type"].decode() != "DontCare"
            ]
        yield Sample(ds.sources()[i], f.image, f.camera, f.depth_gt, boxes)


def depth_paths(sample: Sample, model) -> tuple[dict[str, tuple[np.ndarray, float]], np.ndarray]:
    """Depth (metres, +inf sky) and seconds of each path for ``sample``'s image, and the
    prior's free road (bool H x W)."""
    image, cam = sample.image, sample.camera
    out: dict[str, tuple[np.ndarray, float]] = {}
    t = time.perf_counter()
    horizon, _ = horizon_from_image(image, cam.cy)
    flat = flat_road_depth(cam, horizon, CAMERA_HEIGHT_M)
    out["flat"] = (flat, time.perf_counter() - t)
    t = time.perf_counter()
    p = image_prior(image, cam, CAMERA_HEIGHT_M, sky=sky_mask(image))  # as monocular_depth
    out["prior"] = (p.depth, time.perf_counter() - t)
    if model is not None:
        t = time.perf_counter()
        z, _ = monocular_depth(image, cam, CAMERA_HEIGHT_M, model=model)
        out["model"] = (z, time.perf_counter() - t)
    dense = densify(sample.lidar, max_depth_m=200.0)
    a, b = CHECK_AFFINE
    z_check = np.where(sample.lidar > 0, sample.lidar, np.where(np.isfinite(dense), dense, np.inf))
    pred = a / np.maximum(z_check, 0.1) + b  # the returns themselves where there are some
    t = time.perf_counter()
    try:
        z, _ = align_to_ground(pred, "relative", p.depth, p.road, ~np.isfinite(p.depth))
    except AlignmentError as err:  # as synth does: the frame keeps the prior's depth
        print(f"{sample.name}: model check: {err}", file=sys.stderr)
        z = p.depth
    out["model check"] = (z, time.perf_counter() - t)
    return out, p.free


def scores(pred: np.ndarray, truth: np.ndarray) -> dict[str, float]:
    """AbsRel, RMSE (m) and delta < 1.25 over the finite predictions, and the shares of all
    returns predicted more than twice their depth or +inf (``far``) and under half of it
    (``near``)."""
    finite = np.isfinite(pred)
    far = ~finite | (pred > 2.0 * truth)
    p, g = pred[finite], truth[finite]
    if not len(truth):
        return {"n": 0}
    if not len(g):
        return {"n": int(len(truth)), "far": float(far.mean())}
    ratio = np.maximum(p / g, g / p)
    return {
        "n": int(len(truth)),
        "far": float(far.mean()),
        "near": float(np.mean(finite & (pred < 0.5 * truth))),
        "absrel": float(np.mean(np.abs(p - g) / g)),
        "rmse": float(np.sqrt(np.mean((p - g) ** 2))),
        "delta1": float(np.mean(ratio < 1.25)),
    }


GROUND_TOLERANCE_M = 0.2  # a return at most this high above the road plane is the road


def error_budget(
    pred: np.ndarray, truth: np.ndarray, free: np.ndarray, camera: Camera
) -> dict[str, np.ndarray]:
    """Where the prior's AbsRel comes from, per kind of return: what the prior read it as
    (``free``: the road below its free-space boundary, else standing) against what the
    LiDAR says it is (on the road plane, the camera ``CAMERA_HEIGHT_M`` above it, within
    ``GROUND_TOLERANCE_M``; else standing), for the finite predictions among the returns
    (``truth`` > 0). Per kind: [returns, sum of |pred - truth| / truth where pred > truth,
    the same where pred <= truth], to be summed over frames."""
    rows = np.arange(truth.shape[0], dtype=np.float64)[:, None]
    height = CAMERA_HEIGHT_M - (rows - camera.cy) * truth / camera.fy
    valid = (truth > 0) & np.isfinite(pred)
    ground = height <= GROUND_TOLERANCE_M
    with np.errstate(divide="ignore", invalid="ignore"):
        rel = np.where(valid, np.abs(pred - truth) / truth, 0.0)
    over = pred > truth
    out = {}
    for said, m_said in (("road", free), ("standing", ~free)):
        for truly, m_truly in (("road", ground), ("standing", ~ground)):
            m = valid & m_said & m_truly
            out[f"{said} / {truly}"] = np.array(
                [m.sum(), rel[m & over].sum(), rel[m & ~over].sum()], dtype=np.float64
            )
    return out


def budget_markdown(budget: dict[str, np.ndarray]) -> list[str]:
    """The error budget as a Markdown table: each kind's share of the returns and of the
    AbsRel (too far / too near), and its own mean relative error."""
    n = sum(v[0] for v in budget.values())
    lines = [
        "",
        "Where the prior's AbsRel comes from: each return by what the prior read it as "
        "against what the LiDAR says it is (road = within "
        f"{GROUND_TOLERANCE_M:g} m of the road plane). AbsRel = the sum of the last two "
        "columns over the rows.",
        "",
        "| prior says / LiDAR says | returns | own AbsRel | AbsRel, too far | AbsRel, too near |",
        "|---|---:|---:|---:|---:|",
    ]
    for kind, (count, over, under) in budget.items():
        own = (over + under) / count if count else float("nan")
        lines.append(f"| {kind} | {count / n:.1%} | {own:.3f} | {over / n:.3f} | {under / n:.3f} |")
    return lines


def column_seams(depth: np.ndarray, ratio: float = 1.5, share: float = 0.3) -> int:
    """Adjacent column pairs whose depth differs more than ``ratio`` times on at least
    ``share`` of the top half's rows where both are finite (the haze turns each into a
    vertical band): the seam count the issue measured, up to 108 per TuSimple frame."""
    top = depth[: depth.shape[0] // 2].astype(np.float64)
    a, b = top[:, :-1], top[:, 1:]
    both = np.isfinite(a) & np.isfinite(b)
    with np.errstate(divide="ignore", invalid="ignore"):
        jump = both & (np.maximum(a / b, b / a) > ratio)
    rows = np.maximum(both.sum(axis=0), 1)
    return int(((jump.sum(axis=0) / rows >= share) & (both.sum(axis=0) > 0)).sum())


def groups(sample: Sample, valid: np.ndarray) -> dict[str, np.ndarray]:
    """Masks of the returns: all, each band, and each labelled class."""
    h = valid.shape[0]
    rows = np.arange(h)[:, None]
    out = {"all": valid}
    for name, lo, hi in BANDS:
        out[f"band {name}"] = valid & (rows >= lo * h) & (rows < hi * h)
    for lo, hi in DISTANCES_M:
        out[f"range {lo:g}-{hi:g} m"] = valid & (sample.lidar >= lo) & (sample.lidar < hi)
    for label, x0, y0, x1, y1 in sample.boxes or []:
        box = np.zeros_like(valid)
        box[int(y0) : int(np.ceil(y1)) + 1, int(x0) : int(np.ceil(x1)) + 1] = True
        key = f"class {label}"
        out[key] = out.get(key, np.zeros_like(valid)) | (valid & box)
    return out


def sheet(sample: Sample, prior: np.ndarray, dense: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """image | prior depth | LiDAR completion | log2(prior / LiDAR) at the returns (red: too
    far, blue: too near, white at 2x either way), RGB uint8 stacked vertically."""
    err = np.full(sample.image.shape, 40, np.uint8)
    ratio = np.where(np.isfinite(prior), prior, 1e4)[valid] / sample.lidar[valid]
    x = np.clip(np.log2(ratio), -1.0, 1.0)
    colour = np.stack(
        [255 * np.clip(x, 0, 1), 255 * (1 - np.abs(x)), 255 * np.clip(-x, 0, 1)], axis=1
    )
    err[valid] = colour.astype(np.uint8)
    return np.vstack([sample.image, depth_colour(prior), depth_colour(dense), err])


def markdown(summary: dict, size_note: str) -> str:
    lines = [
        "# Monocular depth against LiDAR",
        "",
        f"`python benchmarks/bench_depth.py {summary['args']}`: {summary['frames']} frames "
        f"({size_note}), the scan left unused; returns {RANGE_M[0]:g}-{RANGE_M[1]:g} m. "
        "far = share of the returns given more than twice their depth or sky, near = under "
        "half of it. "
        f"{cpu_name()}, one process.",
        "",
        "seams = adjacent column pairs whose depth jumps > 1.5x on >= 30 % of the top half's "
        "rows (median / most per frame).",
        "",
        "| path | group | returns | far | near | AbsRel | RMSE m | delta<1.25 | ms / frame "
        "| seams |",
        "|---|---|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for path, by_group in summary["paths"].items():
        for group, s in by_group.items():
            ms, seams = "", ""
            if group == "all":
                ms = f"{summary['ms'][path]:.0f}"
                seams = "{} / {}".format(*summary["seams"][path])
            if "absrel" not in s:
                far = f"{s['far']:.1%}" if "far" in s else ""
                lines.append(f"| {path} | {group} | {s['n']} | {far} | | | | | {ms} | {seams} |")
                continue
            lines.append(
                f"| {path} | {group} | {s['n']} | {s['far']:.1%} | {s['near']:.1%} | "
                f"{s['absrel']:.3f} | "
                f"{s['rmse']:.2f} | {s['delta1']:.3f} | {ms} | {seams} |"
            )
    lines += [
        "",
        "Per frame (all returns): far / AbsRel of `prior`.",
        "",
        "| frame | far | AbsRel |",
        "|---|---:|---:|",
    ]
    for name, s in summary["per_frame"].items():
        absrel = f"{s['absrel']:.3f}" if "absrel" in s else "(all sky)"
        lines.append(f"| {name} | {s['far']:.1%} | {absrel} |")
    lines += budget_markdown({k: np.array(v) for k, v in summary["budget"].items()})
    return "\n".join(lines) + "\n"


def group_key(group: str, order: tuple[str, ...]) -> tuple[int, str]:
    """Sort key: the groups of ``order`` in that order, then the classes by name."""
    return (order.index(group) if group in order else len(order), group)


def parse_size(text: str | None) -> tuple[int, int] | None:
    if text is None:
        return None
    w, h = (int(v) for v in text.lower().split("x"))
    return w, h


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--kitti-raw", type=Path, default=DEFAULT_RAW, help="KITTI raw root")
    ap.add_argument("--kitti-object", type=Path, help="KITTI object root (per-class scores)")
    ap.add_argument("--split", default="val", help="KITTI object split")
    ap.add_argument("--limit", type=int, help="at most this many frames")
    ap.add_argument(
        "--size", help="WxH to resize to (default: raw frames their own size, object 1242x375)"
    )
    ap.add_argument("--depth-model", type=Path, help="an ONNX monocular depth network")
    ap.add_argument("--depth-model-kind", default="relative", choices=("relative", "metric"))
    ap.add_argument("--png-dir", type=Path, default=Path("bench_depth_out"))
    ap.add_argument("--out", type=Path, default=HERE / "bench_depth.md")
    args = ap.parse_args(argv)
    size = parse_size(args.size)
    if args.kitti_object is not None:
        if not args.kitti_object.is_dir():
            print(f"error: {args.kitti_object}: KITTI object root not found", file=sys.stderr)
            return 1
        samples = object_samples(args.kitti_object, args.split, size or (1242, 375), args.limit)
    else:
        if not args.kitti_raw.is_dir():
            print(f"error: {args.kitti_raw}: KITTI raw root not found", file=sys.stderr)
            return 1
        samples = raw_samples(args.kitti_raw, size)
    model = None
    if args.depth_model is not None:
        model = load_depth_model(args.depth_model, args.depth_model_kind)
    args.png_dir.mkdir(parents=True, exist_ok=True)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    pooled: dict[str, dict[str, list]] = defaultdict(lambda: defaultdict(lambda: [[], []]))
    seconds: dict[str, list[float]] = defaultdict(list)
    seams: dict[str, list[int]] = defaultdict(list)
    per_frame: dict[str, dict] = {}
    budget: dict[str, np.ndarray] = {}
    n = 0
    for sample in tqdm(samples, desc="bench-depth", unit="frame"):
        valid = (sample.lidar >= RANGE_M[0]) & (sample.lidar <= RANGE_M[1])
        if not valid.any():
            continue
        n += 1
        paths, free = depth_paths(sample, model)
        for kind, v in error_budget(
            paths["prior"][0], np.where(valid, sample.lidar, 0.0), free, sample.camera
        ).items():
            budget[kind] = budget.get(kind, 0.0) + v
        masks = groups(sample, valid)
        for path, (z, dt) in paths.items():
            seconds[path].append(dt)
            seams[path].append(column_seams(z))
            for group, m in masks.items():
                pooled[path][group][0].append(z[m])
                pooled[path][group][1].append(sample.lidar[m])
        per_frame[sample.name] = scores(paths["prior"][0][valid], sample.lidar[valid])
        dense = densify(sample.lidar, max_depth_m=200.0)
        png = sheet(sample, paths["prior"][0], dense, valid)
        name = sample.name.replace("/", "_").replace(".png", "")
        cv2.imwrite(str(args.png_dir / f"{name}.png"), cv2.cvtColor(png, cv2.COLOR_RGB2BGR))
        if args.limit is not None and n >= args.limit:
            break
    if n == 0:
        print("error: no frame with a scan found", file=sys.stderr)
        return 1
    order = (
        "all",
        *(f"band {b[0]}" for b in BANDS),
        *(f"range {lo:g}-{hi:g} m" for lo, hi in DISTANCES_M),
    )
    summary = {
        "args": " ".join(argv if argv is not None else sys.argv[1:]),
        "frames": n,
        "paths": {
            path: {
                g: scores(np.concatenate(v[0]), np.concatenate(v[1]))
                for g, v in sorted(by.items(), key=lambda kv: group_key(kv[0], order))
            }
            for path, by in pooled.items()
        },
        "ms": {path: 1000 * float(np.median(s)) for path, s in seconds.items()},
        "seams": {path: [int(np.median(v)), int(np.max(v))] for path, v in seams.items()},
        "per_frame": per_frame,
        "budget": {k: v.tolist() for k, v in budget.items()},
    }
    size_note = f"size {args.size or 'as recorded'}, {next(iter(per_frame))} first"
    atomic_write_text(args.out, markdown(summary, size_note))
    atomic_write_text(args.out.with_suffix(".json"), json.dumps(summary, indent=1) + "\n")
    print(args.out.read_text())
    print(f"PNG per frame in {args.png_dir}/")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
