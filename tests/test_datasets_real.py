"""Dataset adapters on the real KITTI / TuSimple samples (integration) and on synthetic folders.

The sample folder is ``$WEATHERGEN_TEST_DATA`` or ``<repo>/../shared/data``; tests that need it
are marked ``integration`` and skip when it is absent. Observed on the samples: the sparse
LiDAR map covers ~3.1% of the pixels at 1024 x 512 and ~12% at 512 x 256 (fewer collisions).
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import cv2
import numpy as np
import pytest

from weathergen.datasets import build
from weathergen.datasets.base import DatasetError
from weathergen.datasets.folder import FolderDataset
from weathergen.datasets.kitti import KittiDataset
from weathergen.datasets.tusimple import TusimpleDataset
from weathergen.depth.ground import vanishing_point
from weathergen.depth.lidar import densify

DATA = Path(
    os.environ.get(
        "WEATHERGEN_TEST_DATA", Path(__file__).resolve().parent.parent.parent / "shared" / "data"
    )
)
KITTI = DATA / "kitti_raw"
TUSIMPLE = DATA / "tusimple"
DRIVE_A = "2011_09_26/2011_09_26_drive_unknownA_sync"
DRIVE_B = "2011_09_26/2011_09_26_drive_unknownB_sync"

needs_kitti = pytest.mark.skipif(not KITTI.is_dir(), reason=f"KITTI sample not found at {KITTI}")
needs_tusimple = pytest.mark.skipif(
    not TUSIMPLE.is_dir(), reason=f"TuSimple sample not found at {TUSIMPLE}"
)


def split_file(tmp_path, lines, name="split.txt"):
    path = tmp_path / name
    path.write_text("".join(f"{line}\n" for line in lines))
    return str(path)


@pytest.mark.integration
@needs_kitti
def test_kitti_lidar_frames(tmp_path):
    lines = [f"{DRIVE_A} {i} l" for i in (0, 7, 19)]
    ds = build("kitti", str(KITTI), split_file(tmp_path, lines), (512, 256))
    assert len(ds) == 3 and ds.name == "kitti" and ds.split == "split"
    assert ds.sources()[0] == f"{DRIVE_A}/image_02/data/0000000000.png"
    for i in range(len(ds)):
        f = ds.load(i)
        assert f.image.shape == (256, 512, 3) and f.image.dtype == np.uint8
        assert f.depth.shape == (256, 512) and f.depth.dtype == np.float32
        assert f.depth_gt.shape == (256, 512) and f.depth_gt.dtype == np.float32
        coverage = (f.depth_gt > 0).mean()
        assert 0.05 < coverage < 0.2, coverage  # ~12% at 512 x 256
        assert np.isfinite(f.depth[-20:]).all() and (f.depth > 0).all()
        assert np.median(f.depth[-20:]) < 20.0
        sky = np.isinf(f.depth)
        assert 0.03 < sky.mean() < 0.25  # the image's sky only, not all above the top beam
        assert not (sky & (f.depth_gt > 0)).any()  # a measured return is never far
        assert not sky[128:].any()
        gt = f.depth_gt > 0
        rel = np.abs(f.depth[gt] - f.depth_gt[gt]) / f.depth_gt[gt]
        assert np.median(rel) < 0.02
        assert f.camera.size == (512, 256)
        assert f.camera.fx == pytest.approx(721.5377 * 512 / 1242)
        assert f.camera.fy == pytest.approx(721.5377 * 256 / 375)
        assert f.source == ds.sources()[i] and f.split == "split"


@pytest.mark.integration
@needs_kitti
def test_kitti_lidar_full_size_coverage(tmp_path):
    ds = KittiDataset(KITTI, split_file(tmp_path, [f"{DRIVE_A} 3 l"]), size=(1024, 512))
    f = ds.load(0)
    assert 0.02 < (f.depth_gt > 0).mean() < 0.06  # ~3.1%
    assert 0.75 < np.isfinite(f.depth).mean() < 0.97  # the sky is about 10-15 %


@pytest.mark.integration
@needs_kitti
def test_kitti_near_objects_above_the_top_beam_are_not_sky(tmp_path):
    # Frame 0 of drive A: a truck cab ~3-5 m away and a tanker on the right reach above the
    # LiDAR's top beam; the sky is the saturated white band at the top middle.
    ds = KittiDataset(KITTI, split_file(tmp_path, [f"{DRIVE_A} 0 l"]), size=(1242, 375))
    f = ds.load(0)
    assert np.isfinite(f.depth[0:60, 1100:1242]).all()  # tanker, top right corner
    assert np.isfinite(f.depth[60:110, 850:1000]).all()  # truck cab
    assert np.median(f.depth[60:110, 850:1000]) < 12.0
    assert np.isinf(f.depth[0:30, 350:650]).mean() > 0.9  # sky
    assert not (np.isinf(f.depth) & (f.depth_gt > 0)).any()


@pytest.mark.integration
@needs_kitti
@pytest.mark.parametrize("mode", ["stereo", "lidar+stereo"])
def test_kitti_stereo_without_velodyne(tmp_path, mode):
    lines = [f"{DRIVE_B} 0 l", f"{DRIVE_B} 5 r"]
    ds = KittiDataset(KITTI, split_file(tmp_path, lines), size=(256, 128), depth=mode)
    for i, cam in enumerate((2, 3)):
        f = ds.load(i)
        assert f.depth.shape == (128, 256) and f.depth.dtype == np.float32
        finite = np.isfinite(f.depth)
        assert finite.mean() > 0.5 and (f.depth > 0).all()
        assert 3.0 < np.median(f.depth[finite]) < 80.0
        assert np.isfinite(f.depth[-20:]).all() and np.median(f.depth[-10:]) < 15.0
        assert not f.depth_gt.any()  # no velodyne scan: no ground truth
        assert f"image_0{cam}" in f.source


@pytest.mark.integration
@needs_kitti
def test_kitti_lidar_plus_stereo_fills_above_top_beam(tmp_path):
    # A drive with both colour cameras and a scan, linked from the sample (scenes differ, so
    # only the fusion rule is checked): stereo fills above the top beam, LiDAR below.
    date = tmp_path / "2011_09_26"
    data = date / "2011_09_26_drive_mix_sync"
    for name in ("calib_cam_to_cam.txt", "calib_velo_to_cam.txt"):
        date.mkdir(exist_ok=True)
        (date / name).symlink_to(KITTI / "2011_09_26" / name)
    for sub, src in (
        ("image_02/data/0000000000.png", f"{DRIVE_B}/image_02/data/0000000000.png"),
        ("image_03/data/0000000000.png", f"{DRIVE_B}/image_03/data/0000000000.png"),
        ("velodyne_points/data/0000000000.bin", f"{DRIVE_A}/velodyne_points/data/0000000000.bin"),
    ):
        (data / sub).parent.mkdir(parents=True, exist_ok=True)
        (data / sub).symlink_to(KITTI / src)
    split = split_file(tmp_path, ["2011_09_26/2011_09_26_drive_mix_sync 0 l"])
    lidar_only = KittiDataset(tmp_path, split, size=(256, 128)).load(0)
    fused = KittiDataset(tmp_path, split, size=(256, 128), depth="lidar+stereo").load(0)
    covered = np.isfinite(densify(lidar_only.depth_gt)) & np.isfinite(lidar_only.depth)
    assert np.array_equal(fused.depth[covered], lidar_only.depth[covered])
    assert np.array_equal(fused.depth_gt, lidar_only.depth_gt) and fused.depth_gt.any()
    filled = ~covered & np.isfinite(fused.depth)
    assert filled[:40].mean() > 0.2  # above the top beam, stereo gives depth
    assert np.isinf(fused.depth[:40]).any()  # the sky stays far


@pytest.mark.integration
@needs_kitti
def test_kitti_lidar_mode_without_velodyne_uses_the_prior(tmp_path):
    # drive B has image_02/03 and the calibration but no scans: the ground prior, with
    # P_rect_02's intrinsics (tests/test_ground_prior.py checks it against LiDAR)
    ds = KittiDataset(KITTI, split_file(tmp_path, [f"{DRIVE_B} 0 l"]), size=(256, 128))
    f = ds.load(0)
    assert f.extra["depth_source"] == "prior" and not f.depth_gt.any()
    assert f.camera.fx == pytest.approx(721.5377 * 256 / 1242)
    assert 0.4 < f.extra["horizon_v"] / 128 < 0.55
    assert np.isfinite(f.depth[-20:]).all() and np.median(f.depth[-10:]) < 15.0


@pytest.mark.integration
@needs_kitti
def test_kitti_missing_frame_names_file(tmp_path):
    ds = KittiDataset(KITTI, split_file(tmp_path, [f"{DRIVE_A} 999 l"]), size=(256, 128))
    with pytest.raises(DatasetError) as err:
        ds.load(0)
    assert err.value.path.endswith(f"{DRIVE_A}/image_02/data/0000000999.png")


@pytest.mark.integration
@needs_kitti
def test_kitti_eigen_zhou_lists_without_touching_images(monkeypatch):
    def no_io(path, *args, **kwargs):
        raise AssertionError(f"constructing a dataset read {path}")

    monkeypatch.setattr("weathergen.datasets.kitti.read_rgb", no_io)
    monkeypatch.setattr("weathergen.datasets.kitti.load_velodyne", no_io)
    monkeypatch.setattr("weathergen.datasets.kitti.read_calib_file", no_io)
    train = KittiDataset(KITTI, "train")
    test = KittiDataset(KITTI, "test", size=(256, 128))
    assert len(train) == 39810 and len(test) == 4424
    assert (
        train.sources()[0] == "2011_09_26/2011_09_26_drive_0022_sync/image_03/data/0000000473.png"
    )
    # The listed drives are not in the sample: construction only parsed the lists.
    assert not (KITTI / train.sources()[0]).exists()
    assert test.split == "test" and train.split == "train"


@pytest.mark.integration
@needs_kitti
def test_kitti_split_dir_option_and_env(tmp_path, monkeypatch):
    folder = tmp_path / "mysplits"
    folder.mkdir()
    split_file(folder, [f"{DRIVE_A} 1 l"], name="val_files.txt")
    assert len(KittiDataset(KITTI, "test", split_dir=folder)) == 1
    monkeypatch.setenv("WEATHERGEN_KITTI_SPLITS", str(folder))
    assert len(KittiDataset(KITTI, "test")) == 1
    with pytest.raises(DatasetError, match="train_files.txt"):
        KittiDataset(KITTI, "train")


@pytest.mark.integration
@needs_kitti
def test_kitti_malformed_split_line(tmp_path):
    path = split_file(tmp_path, [f"{DRIVE_A} 0 l", f"{DRIVE_A} zero l"])
    with pytest.raises(DatasetError, match="line 2") as err:
        KittiDataset(KITTI, path)
    assert err.value.path == path
    with pytest.raises(ValueError, match="depth"):
        KittiDataset(KITTI, path, depth="radar")


def assert_sky_and_scenery(top: np.ndarray, min_sky: float) -> None:
    """The top rows of a prior depth map: the image's sky only is +inf (a share above
    ``min_sky``), the rest (trees, poles) stands behind the road, 5-200 m (over a car 5 m
    away at the edge of a TuSimple frame the least measured is 6.8 m), at least 10 m at the
    median (10.7 m the least measured on the six TuSimple frames)."""
    assert min_sky < np.isinf(top).mean() < 0.95
    scenery = top[np.isfinite(top)]
    assert (scenery >= 5.0).all() and (scenery <= 200.0).all()
    assert np.median(scenery) >= 10.0


@pytest.mark.integration
@needs_tusimple
def test_tusimple_sample_frames():
    label_file = TUSIMPLE / "label_data_sample.json"
    size = (512, 256)
    ds = TusimpleDataset(TUSIMPLE, split=str(label_file), size=size)
    records = [json.loads(line) for line in label_file.read_text().splitlines()]
    assert len(ds) == 6 and ds.split == "label_data_sample" and ds.name == "tusimple"
    assert ds.sources() == [r["raw_file"] for r in records]
    for i, rec in enumerate(records):
        f = ds.load(i)
        assert f.image.shape == (256, 512, 3)
        assert f.lanes.shape == (6, 56) and f.lanes.dtype == np.int32
        assert f.h_samples.shape == (56,) and f.h_samples.dtype == np.int32
        lanes = np.array(rec["lanes"], dtype=float)
        rows = np.array(rec["h_samples"], dtype=float)
        n, r = lanes.shape
        got = f.lanes[:n, :r]
        valid = lanes >= 0
        assert (got[~valid] == -2).all()
        assert np.abs(got[valid] - lanes[valid] * 512 / 1280).max() <= 0.5
        assert (f.lanes[n:] == -2).all() and (f.lanes[:, r:] == -2).all()
        assert np.abs(f.h_samples[:r] - rows * 256 / 720).max() <= 0.5
        assert (f.h_samples[r:] == -2).all()
        u, v = vanishing_point(lanes, rows)
        assert 0 <= u < 1280 and 0 <= v < 720
        horizon = f.extra["horizon_v"]
        assert 0 < horizon < 256
        below = np.arange(256) > horizon
        assert np.isfinite(f.depth[below]).all()
        assert_sky_and_scenery(f.depth[:10], min_sky=0.3)
        assert f.depth[-1, 256] < 10.0 and f.extra["depth_source"] == "prior"
        assert f.extra["horizon_source"] == "lanes"  # the labelled lanes' vanishing point
        assert f.camera.fx == pytest.approx(1000.0 * 512 / 1280)
        assert f.camera.fy == pytest.approx(1000.0 * 256 / 720)
        assert 1.0 <= f.camera.height_m <= 3.0


@pytest.mark.integration
@needs_tusimple
def test_tusimple_with_classes_files_parse():
    counts = {}
    for name in ("label_data_0531_with_classes.json", "label_data_0601_with_classes.json"):
        ds = TusimpleDataset(TUSIMPLE, split=str(TUSIMPLE / "labels" / name))
        counts[name] = len(ds)
    assert counts == {
        "label_data_0531_with_classes.json": 358,
        "label_data_0601_with_classes.json": 410,
    }
    train = TusimpleDataset(TUSIMPLE, "train")  # the two parts present under labels/
    assert len(train) == 768 and train.split == "train"
    with pytest.raises(DatasetError, match="test_label.json"):
        TusimpleDataset(TUSIMPLE, "test")


@pytest.mark.integration
@needs_tusimple
def test_folder_of_real_images():
    ds = FolderDataset(TUSIMPLE / "clips", size=(256, 128))
    assert len(ds) == 6 and ds.sources() == sorted(ds.sources())
    f = ds.load(0)
    assert f.image.shape == (128, 256, 3) and f.extra["depth_source"] == "prior"
    assert f.camera.fx == pytest.approx(0.8 * 1280 * 256 / 1280)
    assert f.extra["horizon_source"] == "image"  # tests/test_ground_prior.py: where it is
    horizon = f.extra["horizon_v"]
    assert np.isfinite(f.depth[int(horizon) + 1 :]).all()
    assert_sky_and_scenery(f.depth[:10], min_sky=0.2)


# Synthetic inputs (no sample data needed).


def test_tusimple_malformed_line(tmp_path):
    path = tmp_path / "labels.json"
    good = json.dumps({"lanes": [[-2, 5]], "h_samples": [10, 20], "raw_file": "a.jpg"})
    path.write_text(good + "\n" + '{"lanes": [[1, 2, 3]], "h_samples": [1, 2], "raw_file": "b"}\n')
    with pytest.raises(DatasetError, match="line 2") as err:
        TusimpleDataset(tmp_path, split=str(path))
    assert err.value.path == str(path)
    path.write_text(good + "\n{not json\n")
    with pytest.raises(DatasetError, match="line 2: not valid JSON"):
        TusimpleDataset(tmp_path, split=str(path))
    with pytest.raises(DatasetError, match="no TuSimple train labels"):
        TusimpleDataset(tmp_path, "train")


def test_tusimple_synthetic_frame_without_lanes(tmp_path):
    cv2.imwrite(str(tmp_path / "a.jpg"), np.full((720, 1280, 3), 90, np.uint8))
    path = tmp_path / "labels.json"
    path.write_text(json.dumps({"lanes": [], "h_samples": [700, 710], "raw_file": "a.jpg"}))
    f = TusimpleDataset(tmp_path, split=str(path), size=(256, 128)).load(0)
    assert f.extra["horizon_v"] == pytest.approx((0.4 * 720 + 0.5) * 128 / 720 - 0.5)
    assert f.camera.height_m == 1.65 and (f.lanes == -2).all()


def test_folder_with_depth_maps(tmp_path):
    (tmp_path / "seq").mkdir()
    (tmp_path / "depth" / "seq").mkdir(parents=True)
    cv2.imwrite(str(tmp_path / "seq" / "b.jpg"), np.zeros((60, 80, 3), np.uint8))
    cv2.imwrite(str(tmp_path / "a.PNG"), np.zeros((60, 80, 3), np.uint8))
    depth = np.full((60, 80), 10 * 256, np.uint16)
    depth[:20] = 0
    cv2.imwrite(str(tmp_path / "depth" / "seq" / "b.png"), depth)
    ds = FolderDataset(tmp_path, size=(40, 30), fx=100.0)
    assert ds.sources() == ["a.PNG", "seq/b.jpg"]  # depth/ is not a frame
    a, b = ds.load(0), ds.load(1)
    assert a.extra["depth_source"] == "prior" and b.extra["depth_source"] == "file"
    assert b.depth.shape == (30, 40)
    assert np.isinf(b.depth[:10]).all() and np.allclose(b.depth[10:], 10.0)
    assert a.camera.fx == pytest.approx(50.0) and a.camera.fy == pytest.approx(50.0)
    with pytest.raises(ValueError, match="only the split 'all'"):
        FolderDataset(tmp_path, split="train")
    (tmp_path / "empty").mkdir()
    with pytest.raises(DatasetError, match="no .png"):
        FolderDataset(tmp_path / "empty")
    with pytest.raises(DatasetError, match="not found"):
        FolderDataset(tmp_path / "missing")
