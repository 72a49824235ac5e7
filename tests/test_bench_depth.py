"""benchmarks/bench_depth.py: the scan-less depth paths scored against the LiDAR.

The script is run as a script (``benchmarks/`` is not a package, it imports ``common`` from its
own folder), so that folder goes on ``sys.path``. ``scores``, ``column_seams`` and a missing root
are unit tests; ``main`` on the shared KITTI raw drive and on a KITTI object layout built from it
(``integration``, skipped when the sample is absent) is checked against numbers counted here from
the scans and the calibration, not read back from the script.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from tests.conftest import shared_data
from tests.test_kitti_object import object_calib
from weathergen.camera import Camera
from weathergen.datasets.kitti import CAMERA_HEIGHT_M
from weathergen.depth.ground import horizon_from_image
from weathergen.depth.lidar import (
    load_velodyne,
    project_to_depth,
    projection_matrix,
    read_calib_file,
)
from weathergen.imageio import read_rgb

BENCH = Path(__file__).resolve().parents[1] / "benchmarks"
sys.path.insert(0, str(BENCH))
import bench_depth  # noqa: E402  (benchmarks/ is a folder of scripts, not a package)

KITTI = shared_data() / "kitti_raw"
DATE = KITTI / "2011_09_26"
DRIVE_A = DATE / "2011_09_26_drive_unknownA_sync"  # the one drive of the sample with scans
needs_kitti = pytest.mark.skipif(
    not (DRIVE_A / "velodyne_points").is_dir(), reason=f"KITTI sample not found at {DRIVE_A}"
)
PATHS = ("flat", "prior", "model check")
BANDS = {"band top": (0.0, 0.4), "band middle": (0.4, 2 / 3), "band road": (2 / 3, 1.0)}
RANGES = {
    "range 1-10 m": (1.0, 10.0),
    "range 10-20 m": (10.0, 20.0),
    "range 20-40 m": (20.0, 40.0),
    "range 40-80.01 m": (40.0, 80.01),
}


def lidar(frame: int) -> np.ndarray:
    """Sparse z-depth (0 = none) of raw frame ``frame`` of drive A at its own size."""
    cam = read_calib_file(DATE / "calib_cam_to_cam.txt")
    velo = read_calib_file(DATE / "calib_velo_to_cam.txt")
    scan = load_velodyne(DRIVE_A / f"velodyne_points/data/{frame:010d}.bin")
    return project_to_depth(scan, projection_matrix(cam, velo, 2), (1242, 375))


def in_range(sparse: np.ndarray) -> np.ndarray:
    return (sparse >= 1.0) & (sparse <= 80.0)


def table_rows(md: str) -> dict[tuple[str, str], list[str]]:
    """(path, group) -> the cells of each row of the Markdown's main table."""
    rows = {}
    for line in md.splitlines():
        cells = [c.strip() for c in line.strip("|").split("|")]
        if len(cells) == 10 and cells[0] in PATHS:
            rows[(cells[0], cells[1])] = cells
    return rows


def test_scores_by_hand():
    """5 returns: 2.2 (x1.1), 5 (x1.25 exactly: not within delta < 1.25), +inf (sky: far, out
    of AbsRel), 25 (x2.5: far) and 16 (exactly x2: not far)."""
    truth = np.array([2.0, 4.0, 5.0, 10.0, 8.0])
    pred = np.array([2.2, 5.0, np.inf, 25.0, 16.0])
    s = bench_depth.scores(pred, truth)
    assert s["n"] == 5
    assert s["far"] == pytest.approx(2 / 5) and s["near"] == 0.0
    assert s["absrel"] == pytest.approx((0.1 + 0.25 + 1.5 + 1.0) / 4)
    assert s["rmse"] == pytest.approx(np.sqrt((0.2**2 + 1.0**2 + 15.0**2 + 8.0**2) / 4))
    assert s["delta1"] == pytest.approx(1 / 4)  # only 2.2
    sky = bench_depth.scores(np.full(3, np.inf), np.array([1.0, 2.0, 3.0]))
    assert sky == {"n": 3, "far": 1.0}  # no finite prediction: no AbsRel, RMSE, delta


def test_error_budget_by_hand():
    """A level camera (fy 100, cy 50) CAMERA_HEIGHT_M above the road: at row 60 the road is
    16.5 m away, so a return of 16.5 m there is road and one of 10 m stands 0.65 m high. Each
    kind's count and its too-far / too-near relative errors are the ones written here."""
    cam = Camera(fx=100.0, fy=100.0, cx=50.0, cy=50.0, width=100, height=100)
    truth = np.zeros((100, 100))
    pred = np.full((100, 100), np.inf)
    free = np.zeros((100, 100), bool)
    z_road = 100.0 * CAMERA_HEIGHT_M / 10.0
    truth[60, 0], pred[60, 0], free[60, 0] = z_road, 1.1 * z_road, True  # road read as road
    truth[60, 1], pred[60, 1], free[60, 1] = 10.0, z_road, True  # a car's sill read as road
    truth[60, 2], pred[60, 2] = z_road, 0.5 * z_road  # road read as standing, too near
    truth[20, 3], pred[20, 3] = 8.0, 12.0  # a tree, too far
    truth[20, 4], pred[20, 4] = 8.0, 6.0  # a tree, too near
    truth[20, 5] = 30.0  # sky: out of the budget
    b = bench_depth.error_budget(pred, truth, free, cam)
    assert b["road / road"] == pytest.approx([1, 0.1, 0.0])
    assert b["road / standing"] == pytest.approx([1, (z_road - 10.0) / 10.0, 0.0])
    assert b["standing / road"] == pytest.approx([1, 0.0, 0.5])
    assert b["standing / standing"] == pytest.approx([2, 0.5, 0.25])
    md = "\n".join(bench_depth.budget_markdown(b))
    assert "| standing / standing | 40.0% | 0.375 | 0.100 | 0.050 |" in md


def test_column_seams_counts_a_2x_step_across_the_top_half():
    depth = np.full((40, 20), 10.0, np.float32)
    depth[:20, 10:] = 20.0  # 2x between columns 9 and 10 on every row of the top half
    assert bench_depth.column_seams(depth) == 1
    weak = np.full((40, 20), 10.0, np.float32)
    weak[:20, 10:] = 14.0  # 1.4x: under the 1.5x ratio
    assert bench_depth.column_seams(weak) == 0
    few = np.full((40, 20), 10.0, np.float32)
    few[:4, 10:] = 20.0  # 2x on 4 of the 20 top rows: 20 % < 30 %
    assert bench_depth.column_seams(few) == 0
    low = np.full((40, 20), 10.0, np.float32)
    low[20:, 10:] = 20.0  # a step in the bottom half only is not looked at
    assert bench_depth.column_seams(low) == 0
    sky = few.copy()
    sky[4:20, 9:11] = np.inf  # the share is of the rows where both columns are finite
    assert bench_depth.column_seams(sky) == 1


def synthetic(name: str, depths: list[float]) -> bench_depth.Sample:
    """A 96 x 64 noise frame whose LiDAR has ``depths`` in turn on every 3rd pixel of every
    2nd row of its lower third (0 = no return)."""
    rng = np.random.default_rng(0)
    image = rng.integers(0, 255, (64, 96, 3), dtype=np.uint8)
    camera = Camera(fx=80.0, fy=80.0, cx=47.5, cy=31.5, width=96, height=64)
    sparse = np.zeros((64, 96), np.float32)
    spots = sparse[44::2, ::3]
    spots[...] = np.resize(np.asarray(depths, np.float32), spots.shape)
    return bench_depth.Sample(name, image, camera, sparse)


def test_main_scores_returns_of_1_to_80_m_and_skips_frames_without(tmp_path, monkeypatch, capsys):
    """Returns at 0.5 and 90 m are out of range (so a frame with only those is skipped), 1 and
    80 m are in; with no frame left main fails."""
    depths = [0.5, 1.0, 5.0, 80.0, 90.0, 0.0]
    frames = [synthetic("synthetic/0", [0.5, 90.0]), synthetic("synthetic/1", depths)]
    monkeypatch.setattr(bench_depth, "raw_samples", lambda root, size: iter(frames))
    out = tmp_path / "x.md"
    argv = ["--kitti-raw", str(tmp_path), "--out", str(out), "--png-dir", str(tmp_path / "png")]
    assert bench_depth.main(argv) == 0
    summary = json.loads(out.with_suffix(".json").read_text())
    sparse = frames[1].lidar
    assert summary["frames"] == 1 and list(summary["per_frame"]) == ["synthetic/1"]
    n = int(((sparse >= 1.0) & (sparse <= 80.0)).sum())
    assert n == int(np.isin(sparse, [1.0, 5.0, 80.0]).sum()) > 0
    assert {summary["paths"][p]["all"]["n"] for p in PATHS} == {n}

    frames.pop()
    capsys.readouterr()
    assert bench_depth.main(argv) == 1
    assert "error: no frame with a scan found" in capsys.readouterr().err


def test_missing_raw_root_is_an_error(tmp_path, capsys):
    out = tmp_path / "x.md"
    argv = ["--kitti-raw", str(tmp_path / "nowhere"), "--out", str(out)]
    assert bench_depth.main([*argv, "--png-dir", str(tmp_path / "png")]) == 1
    err = capsys.readouterr().err
    assert any(ln.startswith("error:") and "nowhere" in ln for ln in err.splitlines()), err
    assert not out.exists() and not (tmp_path / "png").exists()


@pytest.mark.integration
@needs_kitti
def test_main_on_the_raw_drive(tmp_path):
    """Two frames: a row per path and group, the flat road's pooled scores recomputed here
    (z = f_y h / (v - v_h), capped at 200 m, +inf on and above the horizon), the returns per
    band counted from the scans, and one 4-panel PNG per frame."""
    out, png = tmp_path / "x.md", tmp_path / "png"
    argv = ["--kitti-raw", str(KITTI), "--limit", "2", "--out", str(out), "--png-dir", str(png)]
    assert bench_depth.main(argv) == 0

    summary = json.loads(out.with_suffix(".json").read_text())
    names = [f"{DRIVE_A.name}/{i:010d}" for i in range(2)]
    assert summary["frames"] == 2 and list(summary["per_frame"]) == names
    assert list(summary["paths"]) == list(PATHS)  # no --depth-model: no "model"
    rows = table_rows(out.read_text())
    for path in PATHS:
        assert list(summary["paths"][path]) == ["all", *BANDS, *RANGES]
        for group, s in summary["paths"][path].items():
            assert rows[(path, group)][2] == str(s["n"])

    p_rect = read_calib_file(DATE / "calib_cam_to_cam.txt")["P_rect_02"]
    fy, cy = float(p_rect[1, 1]), float(p_rect[1, 2])
    preds, truths, bands = [], [], dict.fromkeys(BANDS, 0)
    for i in range(2):
        sparse = lidar(i)
        valid = in_range(sparse)
        image = read_rgb(DRIVE_A / f"image_02/data/{i:010d}.png")
        horizon, _ = horizon_from_image(image, cy)  # the principal row when none is seen
        dv = np.arange(375) - horizon
        with np.errstate(divide="ignore"):
            z = np.where(dv > 0, np.minimum(fy * CAMERA_HEIGHT_M / dv, 200.0), np.inf)
        flat = np.repeat(z.astype(np.float32)[:, None], 1242, axis=1)
        preds.append(flat[valid])
        truths.append(sparse[valid])
        rows_of = np.nonzero(valid)[0]
        for band, (lo, hi) in BANDS.items():
            bands[band] += int(((rows_of >= lo * 375) & (rows_of < hi * 375)).sum())
    pred, truth = np.concatenate(preds).astype(np.float64), np.concatenate(truths)
    finite = np.isfinite(pred)
    p, g = pred[finite], truth[finite]
    flat_all = summary["paths"]["flat"]["all"]
    assert flat_all["n"] == len(truth) > 10000
    assert flat_all["far"] == pytest.approx(np.mean(~finite | (pred > 2 * truth)), rel=1e-6)
    assert flat_all["absrel"] == pytest.approx(np.mean(np.abs(p - g) / g), rel=1e-4)
    assert flat_all["rmse"] == pytest.approx(np.sqrt(np.mean((p - g) ** 2)), rel=1e-4)
    assert flat_all["delta1"] == pytest.approx(np.mean(np.maximum(p / g, g / p) < 1.25), rel=1e-6)
    assert flat_all["near"] == pytest.approx(np.mean(finite & (pred < 0.5 * truth)), rel=1e-6)
    assert 0 < flat_all["far"] < 1 and flat_all["absrel"] > 0
    for path in PATHS:
        assert summary["paths"][path]["all"]["n"] == len(truth)
        for band, n in bands.items():
            assert summary["paths"][path][band]["n"] == n > 0
        for group, (lo, hi) in RANGES.items():
            n = int(((truth >= lo) & (truth < hi)).sum())
            assert summary["paths"][path][group]["n"] == n

    sheets = sorted(png.glob("*.png"))
    assert [p.name for p in sheets] == [n.replace("/", "_") + ".png" for n in names]
    for i, sheet in enumerate(sheets):
        got = cv2.imread(str(sheet))
        assert got.shape == (4 * 375, 1242, 3)
        original = cv2.imread(str(DRIVE_A / f"image_02/data/{i:010d}.png"))
        np.testing.assert_array_equal(got[:375], original)  # the image on top


def label(kind: str, x0: int, y0: int, x1: int, y1: int) -> str:
    """A label_2 line (15 fields); DontCare with the benchmark's -1 / -1000 fillers."""
    if kind == "DontCare":
        return f"DontCare -1 -1 -10 {x0} {y0} {x1} {y1} -1 -1 -1 -1000 -1000 -1000 -10"
    return f"{kind} 0.00 0 0.00 {x0} {y0} {x1} {y1} 1.50 1.60 3.90 0.00 1.65 20.00 0.00"


def raw_as_object(root: Path, frames: dict[str, tuple[int, list[tuple]]], split: str) -> None:
    """Raw frames of drive A as object frames (id -> (raw frame, boxes)), with the per-frame
    calib the object benchmark ships (:func:`tests.test_kitti_object.object_calib`); ``split``
    lists them."""
    calib = object_calib()
    training = root / "training"
    for sub in ("image_2", "calib", "velodyne", "label_2"):
        (training / sub).mkdir(parents=True)
    for frame_id, (raw, boxes) in frames.items():
        src = f"{raw:010d}"
        image = (DRIVE_A / "image_02/data" / f"{src}.png").read_bytes()
        (training / "image_2" / f"{frame_id}.png").write_bytes(image)
        scan = (DRIVE_A / "velodyne_points/data" / f"{src}.bin").read_bytes()
        (training / "velodyne" / f"{frame_id}.bin").write_bytes(scan)
        (training / "calib" / f"{frame_id}.txt").write_text(calib)
        lines = "".join(label(*b) + "\n" for b in boxes)
        (training / "label_2" / f"{frame_id}.txt").write_text(lines)
    (root / "ImageSets").mkdir()
    (root / "ImageSets" / f"{split}.txt").write_text("".join(f"{i}\n" for i in frames))


# id -> (raw frame of drive A, boxes (type, x0, y0, x1, y1) over LiDAR returns, integer pixels)
OBJECTS = {
    "000000": (
        0,
        [
            ("Car", 500, 150, 700, 220),
            ("Car", 640, 170, 760, 240),  # overlaps the first: its returns count once
            ("Pedestrian", 800, 160, 860, 260),
            ("DontCare", 100, 180, 300, 300),
        ],
    ),
    "000001": (
        10,
        [
            ("Car", 100, 180, 300, 300),
            ("Pedestrian", 900, 170, 940, 260),
            ("DontCare", 500, 150, 700, 220),
        ],
    ),
}


@pytest.mark.integration
@needs_kitti
def test_main_per_class_on_an_object_layout(tmp_path):
    """Two object frames with Car / Pedestrian / DontCare boxes: a ``class`` group per labelled
    class whose returns are those inside its boxes (x0..x1, y0..y1 inclusive, overlaps once),
    counted here from the raw scans; DontCare regions are no class."""
    root = tmp_path / "object"
    raw_as_object(root, OBJECTS, "mini")
    out, png = tmp_path / "x.md", tmp_path / "png"
    argv = ["--kitti-object", str(root), "--split", "mini", "--out", str(out)]
    assert bench_depth.main([*argv, "--png-dir", str(png)]) == 0

    want = {"class Car": 0, "class Pedestrian": 0}
    total = 0
    for raw, boxes in OBJECTS.values():
        valid = in_range(lidar(raw))
        total += int(valid.sum())
        for kind in ("Car", "Pedestrian"):
            inside = np.zeros_like(valid)
            for name, x0, y0, x1, y1 in boxes:
                if name == kind:
                    inside[y0 : y1 + 1, x0 : x1 + 1] = True
            want[f"class {kind}"] += int((valid & inside).sum())
    assert min(want.values()) > 500

    summary = json.loads(out.with_suffix(".json").read_text())
    assert summary["frames"] == 2
    assert list(summary["per_frame"]) == [f"training/image_2/{i}.png" for i in OBJECTS]
    md = out.read_text()
    rows = table_rows(md)
    for path in PATHS:
        groups = summary["paths"][path]
        assert groups["all"]["n"] == total
        assert sorted(g for g in groups if g.startswith("class")) == sorted(want)
        for group, n in want.items():
            assert groups[group]["n"] == n
            assert rows[(path, group)][2] == str(n)
    assert "DontCare" not in md
    assert sorted(p.name for p in png.glob("*.png")) == [
        f"training_image_2_{i}.png" for i in OBJECTS
    ]
