"""The KITTI 3D-object adapter (``--dataset kitti-object``).

There is no object-benchmark sample in ../shared/data, so the tests build the layout: a tiny
synthetic one (a 96 x 48 image, a few velodyne points, labels) for the unit tests, and one made
from the KITTI raw sample (a raw frame, its scan and the 2011_09_26 calibration rewritten as the
benchmark's per-frame calib file) to check that both layouts give the same numbers.
"""

from __future__ import annotations

import cv2
import h5py
import numpy as np
import pytest
from click.testing import CliRunner

from tests.conftest import shared_data
from weathergen.cli import main
from weathergen.datasets import build, default_splits
from weathergen.datasets.base import DatasetError
from weathergen.datasets.kitti import KittiDataset
from weathergen.datasets.kitti_object import KittiObjectDataset, parse_label_file
from weathergen.pipeline import SynthConfig, run
from weathergen.shards import open_shards, seal_file, verify

KITTI = shared_data() / "kitti_raw"
DATE = KITTI / "2011_09_26"
DRIVE_A = "2011_09_26/2011_09_26_drive_unknownA_sync"
DRIVE_B = "2011_09_26/2011_09_26_drive_unknownB_sync"
needs_kitti = pytest.mark.skipif(not KITTI.is_dir(), reason=f"KITTI sample not found at {KITTI}")

# velodyne (x forward, y left, z up) -> camera (x right, y down, z forward)
TR_SYNTH = "0 -1 0 0 0 0 -1 0 1 0 0 0"
P_SYNTH = "50 0 47.5 0 0 50 23.5 0 0 0 1 0"
CALIB_SYNTH = f"P0: {P_SYNTH}\nP1: {P_SYNTH}\nP2: {P_SYNTH}\nP3: {P_SYNTH}\n"
CALIB_SYNTH += (
    f"R0_rect: 1 0 0 0 1 0 0 0 1\nTr_velo_to_cam: {TR_SYNTH}\nTr_imu_to_velo: {TR_SYNTH}\n"
)
CAR = "Car 0.25 1 -1.57 10.50 12.00 60.25 40.00 1.52 1.63 3.88 -0.50 1.70 12.30 -1.60"
WALKER = "Pedestrian 0.00 0 0.30 70.00 5.00 80.00 30.00 1.80 0.60 0.80 4.10 1.65 20.00 0.12"
DONTCARE = "DontCare -1 -1 -10 1.00 2.00 3.00 4.00 -1 -1 -1 -1000 -1000 -1000 -10"


def write_frame(split_dir, frame_id, image, calib, label=None, scan=None):
    """One frame of the object layout under ``split_dir`` (training/ or testing/)."""
    for sub in ("image_2", "image_3", "calib", "velodyne") + (("label_2",) if label else ()):
        (split_dir / sub).mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(split_dir / "image_2" / f"{frame_id}.png"), image[..., ::-1])
    (split_dir / "calib" / f"{frame_id}.txt").write_text(calib)
    if label is not None:
        (split_dir / "label_2" / f"{frame_id}.txt").write_text("".join(f"{r}\n" for r in label))
    if scan is not None:
        np.asarray(scan, np.float32).tofile(split_dir / "velodyne" / f"{frame_id}.bin")


def synthetic_scan(rng):
    """A wall 8 m ahead across the view (velodyne x forward, y left, z up), float32 N x 4."""
    y, z = np.meshgrid(np.linspace(-6, 6, 80), np.linspace(-1.5, 2.5, 30))
    pts = np.stack([np.full(y.size, 8.0), y.ravel(), z.ravel(), rng.uniform(0, 1, y.size)], 1)
    return pts.astype(np.float32)


@pytest.fixture
def synthetic_root(tmp_path):
    """training/ with frames 000000 (car + walker + DontCare), 000001 (no object), 000002
    (car); testing/ with 000000; ImageSets/train.txt = 0, 1, 2 and val.txt = 2."""
    rng = np.random.default_rng(0)
    root = tmp_path / "kitti_object"
    labels = {"000000": [CAR, WALKER, DONTCARE], "000001": [], "000002": [CAR]}
    for frame_id, label in labels.items():
        image = rng.integers(0, 255, (48, 96, 3), dtype=np.uint8)
        write_frame(root / "training", frame_id, image, CALIB_SYNTH, label, synthetic_scan(rng))
    image = rng.integers(0, 255, (48, 96, 3), dtype=np.uint8)
    write_frame(root / "testing", "000000", image, CALIB_SYNTH, None, synthetic_scan(rng))
    (root / "ImageSets").mkdir()
    (root / "ImageSets" / "train.txt").write_text("000000\n000001\n000002\n")
    (root / "ImageSets" / "val.txt").write_text("000002\n")
    return root


def test_label_file_parses_the_official_fields(synthetic_root):
    boxes = parse_label_file(synthetic_root / "training/label_2/000000.txt")
    assert boxes["type"].tolist() == [b"Car", b"Pedestrian", b"DontCare"]
    car = boxes[0]
    assert car["truncated"] == pytest.approx(0.25) and car["occluded"] == 1
    assert car["alpha"] == pytest.approx(-1.57)
    np.testing.assert_allclose(car["bbox"], [10.5, 12.0, 60.25, 40.0])
    np.testing.assert_allclose(car["dimensions"], [1.52, 1.63, 3.88], rtol=1e-6)
    np.testing.assert_allclose(car["location"], [-0.5, 1.7, 12.3], rtol=1e-6)
    assert car["rotation_y"] == pytest.approx(-1.6)


def test_dataset_frames_boxes_scaled_with_the_image(synthetic_root):
    ds = build("kitti-object", str(synthetic_root), "train", (48, 24))
    assert len(ds) == 3 and ds.split == "train" and ds.name == "kitti-object"
    assert ds.sources()[:2] == ["training/image_2/000000.png", "training/image_2/000001.png"]
    f = ds.load(0)
    assert f.image.shape == (24, 48, 3) and f.source_size == (96, 48)
    assert f.camera.fx == pytest.approx(25.0) and f.camera.fy == pytest.approx(25.0)
    np.testing.assert_allclose(f.boxes["bbox"][0], [5.25, 6.0, 30.125, 20.0])
    np.testing.assert_allclose(f.boxes["location"][0], [-0.5, 1.7, 12.3], rtol=1e-6)
    hit = f.depth_gt > 0
    assert hit.mean() > 0.2 and np.allclose(f.depth_gt[hit], 8.0, atol=1e-4)
    assert len(ds.load(1).boxes) == 0
    test = KittiObjectDataset(synthetic_root, "testing", (48, 24))
    assert test.load(0).boxes is None and test.sources() == ["testing/image_2/000000.png"]


def test_frame_without_a_scan_takes_the_prior(synthetic_root):
    """The object benchmark without its velodyne download (or one frame's scan missing):
    under --depth lidar the frame falls back to the ground prior, as a raw drive does."""
    (synthetic_root / "training" / "velodyne" / "000001.bin").unlink()
    ds = build("kitti-object", str(synthetic_root), "train", (96, 48))
    f = ds.load(1)
    assert f.extra["depth_source"] == "prior" and not f.depth_gt.any()
    assert np.isfinite(f.depth[np.arange(48) > f.extra["horizon_v"]]).all()
    assert ds.load(0).extra["depth_source"] == "lidar"


def test_boxes_round_trip_into_shards(synthetic_root, tmp_path):
    cfg = SynthConfig(
        dataset="kitti-object",
        root=str(synthetic_root),
        splits=("train", "val"),
        size=(48, 24),
        shard_size=2,  # train: frames 0, 1 in one shard, 2 in the next
    )
    summary = run(cfg, tmp_path / "shards", progress=False)
    assert summary["shards"] == 3 and verify(tmp_path / "shards") == []
    shards = open_shards(tmp_path / "shards", "train")
    assert shards.has_boxes and shards.n_clean == 3
    groups = shards.clean_groups()
    first, empty = groups[0][0], groups[1][-1]
    got = shards.boxes(first)
    want = parse_label_file(synthetic_root / "training/label_2/000000.txt")
    assert got["type"].tolist() == want["type"].tolist()
    for name in ("truncated", "occluded", "alpha", "dimensions", "location", "rotation_y"):
        np.testing.assert_array_equal(got[name], want[name])
    np.testing.assert_allclose(got["bbox"], want["bbox"] * 0.5)
    assert len(shards.boxes(empty)) == 0 and len(shards.sample(empty)["boxes"]) == 0
    np.testing.assert_array_equal(shards.sample(groups[0][-1])["boxes"], got)
    assert shards.boxes(groups[2][0])["type"].tolist() == [b"Car"]
    val = open_shards(tmp_path / "shards", "val")
    assert val.boxes(len(val) - 1)["type"].tolist() == [b"Car"]
    shards.close()
    with h5py.File(tmp_path / "shards" / "train-00000.h5", "r+") as f:
        rows = f["boxes"][:]
        rows["clean_index"][0] = 1  # frame 0's objects: 1, 0, 0 (not ascending)
        f["boxes"][:] = rows
    assert any("content digest mismatch in dataset boxes" in p for p in verify(tmp_path / "shards"))
    seal_file(tmp_path / "shards" / "train-00000.h5")  # as a writer with this bug would have
    assert verify(tmp_path / "shards", checksums=False) == [
        f"{tmp_path / 'shards' / 'train-00000.h5'}: 'boxes' clean_index is not ascending "
        "within 'clean'"
    ]


def test_cli_synth_default_splits(synthetic_root, tmp_path):
    assert default_splits("kitti-object") == ("train", "val")
    out = tmp_path / "shards"
    args = ["synth", "--dataset", "kitti-object", "--root", str(synthetic_root), "--out", str(out)]
    r = CliRunner().invoke(main, [*args, "--size", "48x24", "--quiet"])
    assert r.exit_code == 0, r.output
    assert "4 clean, 16 degraded" in r.stdout
    assert {e["split"] for e in open_shards(out).entries} == {"train", "val"}
    r = CliRunner().invoke(main, ["verify", str(out)])
    assert r.exit_code == 0 and r.output.startswith("ok: 2 shards")
    help_text = CliRunner().invoke(main, ["synth", "--help"]).output
    assert "kitti-object" in help_text and "ImageSets" in help_text


def test_missing_calib_key_names_the_file(synthetic_root):
    calib = synthetic_root / "training/calib/000001.txt"
    calib.write_text(CALIB_SYNTH.replace("R0_rect", "R0_rectified"))
    ds = KittiObjectDataset(synthetic_root, "train", (48, 24))
    with pytest.raises(DatasetError) as e:
        ds.load(1)
    assert e.value.path == str(calib) and "missing calibration key 'R0_rect'" in str(e.value)


@pytest.mark.parametrize(
    ("bad", "problem"),
    [
        (CAR.rsplit(" ", 1)[0], "line 2: 14 fields, expected 15"),
        (CAR.replace("12.30", "twelve"), "line 2: non-numeric value"),
        (CAR.replace("Car 0.25 1", "Car 0.25 0.5"), "line 2: occluded must be an integer"),
    ],
)
def test_malformed_label_line_names_file_and_line(synthetic_root, bad, problem):
    label = synthetic_root / "training/label_2/000000.txt"
    label.write_text(f"{WALKER}\n{bad}\n")
    with pytest.raises(DatasetError) as e:
        KittiObjectDataset(synthetic_root, "train", (48, 24)).load(0)
    assert e.value.path == str(label) and problem in e.value.problem


def test_split_files_where_looked(synthetic_root, tmp_path, monkeypatch):
    with pytest.raises(DatasetError) as e:
        KittiObjectDataset(synthetic_root, "trainval")
    assert str(synthetic_root / "ImageSets" / "trainval.txt") in str(e.value)
    assert str(synthetic_root / "trainval.txt") in str(e.value)
    (synthetic_root / "trainval.txt").write_text("0\n2\n")  # in the root, unpadded ids
    ds = KittiObjectDataset(synthetic_root, "trainval")
    assert ds.ids == ["000000", "000002"] and ds.split == "trainval"
    assert len(KittiObjectDataset(synthetic_root, "training")) == 3
    (synthetic_root / "ImageSets" / "test.txt").write_text("000000\n")
    test = KittiObjectDataset(synthetic_root, "test")  # test.txt lists testing/
    assert test.sources() == ["testing/image_2/000000.png"] and not test.has_labels
    monkeypatch.chdir(tmp_path)
    ds = KittiObjectDataset(synthetic_root, "ImageSets/val.txt")  # relative to the root
    assert ds.ids == ["000002"] and ds.split == "val"
    (synthetic_root / "ImageSets" / "val.txt").write_text("000002\nnot-an-id\n")
    with pytest.raises(DatasetError, match=r"val\.txt: line 2: expected a frame id"):
        KittiObjectDataset(synthetic_root, "val")


def object_calib() -> str:
    """The per-frame calib file the object benchmark ships, from the shared date's raw files:
    P2 = P_rect_02, P3 = P_rect_03, R0_rect = R_rect_00, Tr_velo_to_cam = [R|T] (their
    numbers, as written there)."""

    def values(path):
        return {
            k.strip(): v.split()
            for k, _, v in (ln.partition(":") for ln in path.read_text().splitlines())
        }

    cam, velo = values(DATE / "calib_cam_to_cam.txt"), values(DATE / "calib_velo_to_cam.txt")
    r, t = velo["R"], velo["T"]
    tr = [*r[0:3], t[0], *r[3:6], t[1], *r[6:9], t[2]]
    return "".join(
        f"{key}: {' '.join(vals)}\n"
        for key, vals in (
            ("P2", cam["P_rect_02"]),
            ("P3", cam["P_rect_03"]),
            ("R0_rect", cam["R_rect_00"]),
            ("Tr_velo_to_cam", tr),
        )
    )


def raw_as_object(root, drive, frame, with_pair=False):
    """Frame ``frame`` of a raw drive as frame 000000 of an object layout at ``root``, with the
    per-frame calib of :func:`object_calib`."""
    calib = object_calib()
    training = root / "training"
    image = cv2.imread(str(KITTI / drive / f"image_02/data/{frame:010d}.png"))[..., ::-1]
    scan = KITTI / drive / f"velodyne_points/data/{frame:010d}.bin"
    points = np.fromfile(scan, np.float32).reshape(-1, 4) if scan.is_file() else None
    write_frame(training, "000000", image, calib, [CAR], points)
    if with_pair:
        pair = KITTI / drive / f"image_03/data/{frame:010d}.png"
        (training / "image_3" / "000000.png").write_bytes(pair.read_bytes())
    (root / "train.txt").write_text("000000\n")
    split = root / "raw_split.txt"
    split.write_text(f"{drive} {frame} l\n")
    return str(split)


@pytest.mark.integration
@needs_kitti
def test_object_layout_lidar_depth_equals_raw_layout(tmp_path):
    root = tmp_path / "object"
    raw_split = raw_as_object(root, DRIVE_A, 7)
    obj = KittiObjectDataset(root, "train", (256, 128)).load(0)
    raw = KittiDataset(KITTI, raw_split, (256, 128)).load(0)
    assert (obj.depth_gt > 0).mean() > 0.05
    np.testing.assert_array_equal(obj.depth_gt, raw.depth_gt)
    np.testing.assert_array_equal(obj.depth, raw.depth)
    np.testing.assert_array_equal(obj.image, raw.image)
    assert obj.camera == raw.camera
    np.testing.assert_allclose(
        obj.boxes["bbox"][0],
        [10.5 * 256 / 1242, 12 * 128 / 375, 60.25 * 256 / 1242, 40 * 128 / 375],
        rtol=1e-6,
    )


@pytest.mark.integration
@needs_kitti
def test_object_layout_stereo_depth_equals_raw_layout(tmp_path):
    root = tmp_path / "object"
    raw_split = raw_as_object(root, DRIVE_B, 0, with_pair=True)
    obj = KittiObjectDataset(root, "train", (256, 128), depth="stereo").load(0)
    raw = KittiDataset(KITTI, raw_split, (256, 128), depth="stereo").load(0)
    assert np.isfinite(obj.depth).mean() > 0.3
    np.testing.assert_array_equal(obj.depth, raw.depth)
