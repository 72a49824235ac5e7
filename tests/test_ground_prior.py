"""The obstacle-aware ground prior (weathergen.depth.stixels), the image horizon
(weathergen.depth.ground) and the folder camera options, on rendered scenes with known depth
and on the shared TuSimple / KITTI samples (``integration``, skipped when absent).

Measured on the TuSimple frame 0601/1494453509599288720 at 512 x 256 (boxes checked by eye):
the white SUV ~15 m ahead reads 15.2 m (flat prior: 30 m median, 72 m at the 90th
percentile), mean transmission under MOR 150 m 0.73 against the flat prior's 0.49; the
pickup to the right reads 10.6 m, 0.73 against 0.44.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import cv2
import numpy as np
import pytest
from click.testing import CliRunner

from weathergen.camera import Camera
from weathergen.cli import main
from weathergen.datasets.base import DatasetError
from weathergen.datasets.calib import read_intrinsics
from weathergen.datasets.folder import FolderDataset
from weathergen.datasets.kitti import KittiDataset
from weathergen.datasets.tusimple import TusimpleDataset
from weathergen.depth import freespace, ground, stixels
from weathergen.effects.haze import beta_from_visibility, transmission
from weathergen.shards import open_shards

DATA = Path(
    os.environ.get(
        "WEATHERGEN_TEST_DATA", Path(__file__).resolve().parent.parent.parent / "shared" / "data"
    )
)
KITTI = DATA / "kitti_raw"
TUSIMPLE = DATA / "tusimple"
needs_kitti = pytest.mark.skipif(not KITTI.is_dir(), reason=f"KITTI sample not found at {KITTI}")
needs_tusimple = pytest.mark.skipif(
    not TUSIMPLE.is_dir(), reason=f"TuSimple sample not found at {TUSIMPLE}"
)
FOG = beta_from_visibility(150.0)  # MOR 150 m


def road_scene(
    box_z_m: float | None = 15.0, box_size_m: tuple[float, float] = (2.5, 2.5), size=(256, 128)
) -> tuple[np.ndarray, Camera, np.ndarray, np.ndarray]:
    """A level camera 1.5 m above a flat road with lane lines and a seam, bright sky above
    the horizon, and a box (width, height in metres) standing on the road ``box_z_m`` ahead
    (None: no box).

    Returns (uint8 RGB image, camera, true z-depth with +inf sky, box mask)."""
    w, h = size
    cam = Camera(
        fx=200.0, fy=200.0, cx=(w - 1) / 2, cy=(h - 1) / 2, width=w, height=h, height_m=1.5
    )
    rng = np.random.default_rng(0)
    v = np.arange(h, dtype=np.float64)[:, None] - cam.cy
    u = np.arange(w, dtype=np.float64)[None, :] - cam.cx
    below = np.broadcast_to(v > 0.5, (h, w))
    z_road = np.where(v > 0.5, cam.fy * cam.height_m / np.maximum(v, 0.5), np.inf)
    x_m = u * z_road / cam.fx  # lateral position on the road, metres
    image = np.empty((h, w, 3), np.float64)
    image[:] = (205.0, 215.0, 230.0)  # sky
    shade = 100.0 + 50.0 * np.clip(z_road / 60.0, 0.0, 1.0)  # the road lightens far away
    road = np.broadcast_to(shade, (h, w))[..., None] + rng.normal(0, 3, (h, w, 3))
    image[below] = road[below]
    paint = below & (np.abs(np.abs(x_m) - 1.8) < 0.08)
    seam = below & (np.abs(z_road - 8.0) < 0.15)
    image[paint] = 235.0
    image[seam] = 30.0
    if box_z_m is None:
        return np.clip(image, 0, 255).astype(np.uint8), cam, z_road.astype(np.float32), ~below
    bottom_v = cam.cy + cam.fy * cam.height_m / box_z_m
    top_v = cam.cy + cam.fy * (cam.height_m - box_size_m[1]) / box_z_m
    half_u = box_size_m[0] / 2 * cam.fx / box_z_m
    rows = np.arange(h)[:, None]
    box = (rows >= np.ceil(top_v)) & (rows <= np.floor(bottom_v)) & (np.abs(u) <= half_u)
    image[box] = np.array([90.0, 35.0, 30.0]) + rng.normal(0, 8, (int(box.sum()), 3))
    depth = np.where(box, box_z_m, z_road).astype(np.float32)
    return np.clip(image, 0, 255).astype(np.uint8), cam, depth, box


@pytest.mark.parametrize("size", [(256, 128), (1024, 512)])  # 1024: masks found at 512
def test_box_takes_the_depth_of_its_ground_contact(size):
    image, cam, truth, box = road_scene(size=size)
    z = stixels.obstacle_aware_depth(image, cam, cam.cy, cam.height_m)
    assert z.shape == truth.shape and z.dtype == np.float32
    assert np.median(z[box]) == pytest.approx(15.0, rel=0.2)
    # one depth up the box's height (to 5 %: the edge-aware smoothing along the rows averages
    # each row's columns, whose contacts differ by a row or two)
    for col in np.flatnonzero(box.any(axis=0))[2:-2]:
        values = z[box[:, col], col]
        assert np.ptp(values) <= 0.05 * values.mean(), col
    flat = ground.flat_road_depth(cam, cam.cy, cam.height_m)
    assert np.isinf(flat[box]).mean() > 0.3  # the flat prior: the top half is "sky"...
    assert np.median(flat[box & np.isfinite(flat)]) > 25.0  # ... the rest road beyond the box


def test_road_paint_and_seams_stay_road():
    """Lane paint is opened away before the road is read, and a dark tar seam, an edge with
    road above it, does not end the road: the free space runs through both to the box."""
    image, cam, truth, box = road_scene()
    rows = np.arange(cam.height)[:, None]
    cost = freespace.non_road_cost(image, cam, cam.cy, cam.height_m)
    near_box = cv2.dilate(box.astype(np.uint8), np.ones((15, 15), np.uint8)).astype(bool)
    below = (rows > cam.cy + 3) & ~near_box
    seam = below & (image.max(axis=2) < 50)
    # paint away from the seam (where the two cross, a small blob survives)
    paint = below & (image.min(axis=2) > 200) & (np.abs(truth - 8.0) > 1.5)
    assert paint.sum() > 200 and seam.sum() > 100
    # the paint is gone before the road is read, and so is the tar seam, a dark band 0.3 m
    # deep along the road (a box 0.3 m tall would span z / h = 5 times more rows)...
    clean = freespace.remove_road_marks(image, cam, cam.cy, cam.height_m)
    asphalt = below & ~seam & ~paint & (np.abs(truth - 8.0) < 2.0)
    assert abs(clean[seam].mean() - clean[asphalt].mean()) < 10.0
    border = cv2.dilate(seam.astype(np.uint8), np.ones((5, 1), np.uint8)).astype(bool)
    assert cost[paint].mean() < 0.2 and cost[border].mean() < 0.2
    bound = freespace.free_space(image, cam, cam.cy, cam.height_m)
    box_cols = box.any(axis=0)
    box_bottom = np.flatnonzero(box.any(axis=1)).max()
    assert np.abs(bound[box_cols][2:-2] - box_bottom).max() <= 2  # ...and the road reaches the box
    assert (bound[~box_cols] <= cam.cy + 2).all()  # elsewhere it reaches the horizon
    z = stixels.obstacle_aware_depth(image, cam, cam.cy, cam.height_m)
    road = np.isfinite(truth) & ~box & (rows > cam.cy + 3)
    rel = np.abs(z[road] - truth[road]) / truth[road]
    assert np.mean(rel < 0.02) > 0.97, np.mean(rel < 0.02)
    halo = cv2.dilate(box.astype(np.uint8), np.ones((5, 5), np.uint8)).astype(bool)  # blur
    sky = ~halo & (rows < cam.cy)
    assert np.isinf(z[sky]).mean() > 0.9  # far: the sky (found in the image)


def test_box_keeps_contrast_in_fog():
    """Under MOR 150 m a box 15 m ahead keeps most of its contrast (t = 0.74); the flat prior
    hazes it as if it were the road behind it and the sky."""
    image, cam, truth, box = road_scene()
    t_true = transmission(cam.ray_distance(truth), FOG)[box].mean()
    z_new = stixels.obstacle_aware_depth(image, cam, cam.cy, cam.height_m)
    z_flat = ground.flat_road_depth(cam, cam.cy, cam.height_m)
    t_new = transmission(cam.ray_distance(z_new), FOG)[box].mean()
    t_flat = transmission(cam.ray_distance(z_flat), FOG)[box].mean()
    assert t_true == pytest.approx(0.74, abs=0.02)
    assert t_new == pytest.approx(t_true, abs=0.05)
    assert t_flat < 0.5 * t_true


def test_tall_structure_stands_and_only_the_sky_is_far():
    """A wall 6 m tall 20 m ahead: at its contact's depth up to 1 m, and above that at or
    behind it (the scenery bound of its columns is the wall itself), never far; a sky band
    across it is far and the rest of the wall keeps its depth."""
    image, cam, truth, wall = road_scene(box_z_m=20.0, box_size_m=(6.0, 6.0))
    z = stixels.obstacle_aware_depth(image, cam, cam.cy, cam.height_m, max_height_m=4.0)
    rows = np.arange(cam.height)[:, None]
    ground_row = cam.cy + cam.fy * cam.height_m / 20.0
    height_m = (ground_row - rows) * 20.0 / cam.fy
    low, high = wall & (height_m < 1.0), wall & (height_m > 4.2)
    assert np.median(z[low]) == pytest.approx(20.0, rel=0.1)
    assert np.isfinite(z[wall]).all() and np.median(z[high]) == pytest.approx(20.0, rel=0.2)
    sky = np.zeros_like(wall)
    sky[50:54] = True  # a sky mask across the wall ~2.6-3 m up: far there only
    z = stixels.obstacle_aware_depth(image, cam, cam.cy, cam.height_m, sky=sky)
    assert np.isinf(z[sky]).all() and np.isfinite(z[wall & ~sky]).all()
    assert np.median(z[low]) == pytest.approx(20.0, rel=0.1)


def test_scenery_stands_behind_the_structure_below_it():
    """A barrier 40 m ahead across the frame, a car 10 m ahead hiding part of it: the scenery
    above the car is behind the barrier, not on the car."""
    w, fx = 200, 500.0
    contacts = np.full(w, 40.0)
    contacts[90:110] = 10.0  # the car hides the barrier's foot in these columns
    z = stixels.scenery_depth(contacts, fx, max_depth_m=200.0, width_m=2.0)
    assert z.shape == (w,)
    np.testing.assert_allclose(z, 40.0, rtol=0.02)
    # nothing upright in the frame: the far bound; a contact beyond it: capped
    assert (stixels.scenery_depth(np.full(w, np.nan), fx, 200.0) == 200.0).all()
    assert stixels.scenery_depth(np.full(w, 500.0), fx, 200.0) == pytest.approx(200.0)


def test_scenery_depth_has_no_seams():
    """A row of trees behind a barrier 20 m ahead on the left, 80 m on the right, nothing in
    between: the depth passes from one to the other smoothly, no step in the haze."""
    w, fx = 400, 500.0
    contacts = np.full(w, np.nan)
    contacts[:150] = 20.0
    contacts[250:] = 80.0
    z = stixels.scenery_depth(contacts, fx, max_depth_m=200.0, width_m=2.0)
    assert z[:80] == pytest.approx(20.0, rel=0.05) and z[-80:] == pytest.approx(80.0, rel=0.05)
    inv = 1.0 / z
    assert np.all(np.diff(inv) <= 1e-9)  # monotone: farther to the right
    assert np.abs(np.diff(inv)).max() < 0.1 * (1 / 20.0 - 1 / 80.0)  # no step


def test_horizon_from_the_image_of_a_pitched_camera():
    # A camera pitched down puts the horizon above the principal point: lanes say where.
    image, cam, _, _ = road_scene(box_z_m=40.0, box_size_m=(0.5, 0.5), size=(320, 160))
    shifted = np.vstack([image[25:], np.repeat(image[-1:], 25, axis=0)])  # horizon at cy - 25
    v, found = ground.horizon_from_image(shifted, default_v=99.0)
    assert found and v == pytest.approx(cam.cy - 25, abs=2.0)
    blank = np.full_like(image, 128)
    assert ground.horizon_from_image(blank, default_v=99.0) == (99.0, False)


# Real samples.


@pytest.mark.integration
@needs_tusimple
def test_image_horizon_on_tusimple_frames():
    """Without lanes the horizon of all six frames comes from the image: 0.30-0.33 H
    measured, the lanes' vanishing points say 0.30-0.34 H."""
    ds = FolderDataset(TUSIMPLE / "clips", size=(512, 256))
    tu = TusimpleDataset(TUSIMPLE, split=str(TUSIMPLE / "label_data_sample.json"))
    lanes = {label.raw_file: label for label in tu.labels}
    assert len(ds) == 6
    for i, rel in enumerate(ds.sources()):
        f = ds.load(i)
        fraction = f.extra["horizon_v"] / 256
        assert f.extra["horizon_source"] == "image" and 0.30 <= fraction <= 0.38, (rel, fraction)
        label = lanes[f"clips/{rel}"]
        _, v_lanes = ground.vanishing_point(label.lanes, label.h_samples)
        assert fraction == pytest.approx(v_lanes / 720, abs=0.03), rel


@pytest.mark.integration
@needs_tusimple
def test_tusimple_scenery_keeps_contrast_in_fog():
    """The trees and poles above the barrier (20-60 m away) are scenery, not 200 m background:
    under MOR 350 m fog they keep contrast (before: t(200 m) = 0.18 on all of them, the upper
    third of every frame washed out), while the sky stays at the atmospheric light."""
    ds = TusimpleDataset(TUSIMPLE, split=str(TUSIMPLE / "label_data_sample.json"), size=(512, 256))
    fog = beta_from_visibility(350.0)
    for i in range(len(ds)):
        f = ds.load(i)
        above = np.broadcast_to(np.arange(256)[:, None] < f.extra["horizon_v"], f.depth.shape)
        scenery = above & np.isfinite(f.depth)
        assert scenery.mean() > 0.1 and np.isinf(f.depth[above]).mean() > 0.1, i
        t = transmission(f.camera.ray_distance(f.depth), fog)[scenery]
        assert np.median(t) > 0.4, (i, float(np.median(t)))


@pytest.mark.integration
@needs_tusimple
def test_tusimple_vehicles_keep_contrast_in_fog():
    ds = TusimpleDataset(TUSIMPLE, split=str(TUSIMPLE / "label_data_sample.json"), size=(512, 256))
    index = next(i for i, s in enumerate(ds.sources()) if "1494453509599288720" in s)
    f = ds.load(index)
    cam = f.camera
    flat = ground.flat_road_depth(cam, f.extra["horizon_v"], cam.height_m)
    sx, sy = 512 / 1280, 256 / 720
    # boxes on the 1280 x 720 frame, drawn and checked by eye: a white SUV in the next lane
    # ~15 m ahead, a pickup with a ladder rack in the lane to the right
    for x0, y0, x1, y1 in ((850, 232, 970, 325), (1085, 200, 1275, 365)):
        sl = np.s_[int(y0 * sy) : int(y1 * sy), int(x0 * sx) : int(x1 * sx)]
        z = f.depth[sl]
        assert 5.0 < np.median(z) < 30.0
        t_new = transmission(cam.ray_distance(f.depth), FOG)[sl].mean()
        t_flat = transmission(cam.ray_distance(flat), FOG)[sl].mean()
        assert t_new > 0.6 and t_new - t_flat > 0.15, (t_new, t_flat)
    suv = f.depth[int(232 * sy) : int(325 * sy), int(850 * sx) : int(970 * sx)]
    assert np.percentile(suv, 90) < 1.3 * np.percentile(suv, 10)  # one depth up its height


@pytest.mark.integration
@needs_kitti
def test_kitti_prior_without_velodyne_against_lidar(tmp_path):
    """A drive with image_02 and the calibration only: the prior, with KITTI's intrinsics and
    camera height; checked against the LiDAR of the same frame."""
    drive = "2011_09_26/2011_09_26_drive_unknownA_sync"
    date = tmp_path / "2011_09_26"
    (tmp_path / drive / "image_02" / "data").mkdir(parents=True)
    (date / "calib_cam_to_cam.txt").symlink_to(KITTI / "2011_09_26" / "calib_cam_to_cam.txt")
    (date / "calib_velo_to_cam.txt").symlink_to(KITTI / "2011_09_26" / "calib_velo_to_cam.txt")
    image = f"{drive}/image_02/data/0000000010.png"
    (tmp_path / image).symlink_to(KITTI / image)
    split = tmp_path / "split.txt"
    split.write_text(f"{drive} 10 l\n")
    f = KittiDataset(tmp_path, str(split), size=(512, 256)).load(0)
    lidar = KittiDataset(KITTI, str(split), size=(512, 256)).load(0)
    assert f.extra["depth_source"] == "prior" and lidar.extra["depth_source"] == "lidar"
    assert not f.depth_gt.any() and f.camera == lidar.camera
    assert f.camera.fx == pytest.approx(721.5377 * 512 / 1242)
    assert 0.40 < f.extra["horizon_v"] / 256 < 0.55
    gt = lidar.depth_gt
    road = (gt > 0) & (np.arange(256)[:, None] > 0.75 * 256)  # the bottom quarter: road, cars
    rel = np.abs(f.depth[road] - gt[road]) / gt[road]
    assert np.median(rel) < 0.25, np.median(rel)


@pytest.mark.integration
@needs_kitti
def test_read_intrinsics_of_a_kitti_calibration():
    fx, fy, cx, cy = read_intrinsics(KITTI / "2011_09_26" / "calib_cam_to_cam.txt")
    assert (fx, fy, cx, cy) == pytest.approx((721.5377, 721.5377, 609.5593, 172.854))


def test_read_intrinsics_formats(tmp_path):
    k = [[700.0, 0, 320.0], [0, 710.0, 240.0], [0, 0, 1]]
    cases = {
        "k.json": json.dumps({"K": k}),
        "keys.json": json.dumps({"fx": 700, "fy": 710, "cx": 320, "cy": 240}),
        "k.txt": "700 0 320\n0 710 240\n0 0 1\n",
        "calib.txt": "calib_time: 09-Jan-2012\nP_rect_02: 700 0 320 45 0 710 240 0.2 0 0 1 0.003\n",
    }
    for name, text in cases.items():
        (tmp_path / name).write_text(text)
        assert read_intrinsics(tmp_path / name) == (700.0, 710.0, 320.0, 240.0), name
    for text, problem in (
        ("1 2 3", "3 x 3"),
        ('{"fx": 1}', "missing"),
        ("0 0 3\n0 1 2\n0 0 1", "positive"),
        ("P_rect_02: 1 2", "12 numbers"),
    ):
        (tmp_path / "bad.txt").write_text(text)
        with pytest.raises(DatasetError, match=problem):
            read_intrinsics(tmp_path / "bad.txt")
    with pytest.raises(DatasetError, match="not found"):
        read_intrinsics(tmp_path / "missing.txt")


# The folder camera options, through the command line.


@pytest.fixture
def kitti_sized_images(tmp_path):
    """Two road scenes of KITTI's size (1242 x 375)."""
    root = tmp_path / "images"
    root.mkdir()
    image, *_ = road_scene(box_z_m=None, size=(1242, 375))
    for i in range(2):
        cv2.imwrite(str(root / f"{i}.png"), image[:, :, ::-1])
    return root


def synth_folder(root, out, *options):
    args = ["synth", "--dataset", "folder", "--root", str(root), "--out", str(out)]
    return CliRunner().invoke(main, [*args, "--size", "64x32", "--quiet", *options])


def test_folder_intrinsics_reach_the_stored_camera(kitti_sized_images, tmp_path):
    r = synth_folder(
        kitti_sized_images,
        tmp_path / "a",
        *("--fx", "721", "--fy", "700", "--cx", "600", "--cy", "170"),
        *("--camera-height", "2.0", "--horizon", "0.5"),
    )
    assert r.exit_code == 0, r.output
    shards = open_shards(tmp_path / "a", split="all")
    cam = shards.camera(0)
    sx, sy = 64 / 1242, 32 / 375
    assert (cam.fx, cam.fy) == pytest.approx((721 * sx, 700 * sy))
    assert (cam.cx, cam.cy) == pytest.approx(((600 + 0.5) * sx - 0.5, (170 + 0.5) * sy - 0.5))
    assert cam.height_m == 2.0
    depth = shards.sample(0)["depth"]
    assert np.isinf(depth[:12]).all()  # --horizon 0.5: the sky above it is far
    assert depth[31].max() == pytest.approx(cam.fy * 2.0 / (31 - 16), rel=1e-4)  # road
    calib = tmp_path / "K.json"
    calib.write_text(json.dumps({"fx": 500, "fy": 500, "cx": 621, "cy": 187}))
    r = synth_folder(kitti_sized_images, tmp_path / "b", "--calib", str(calib))
    assert r.exit_code == 0, r.output
    assert open_shards(tmp_path / "b", split="all").camera(0).fx == pytest.approx(500 * sx)


def test_folder_depth_dir_option(kitti_sized_images, tmp_path):
    depth_dir = tmp_path / "maps"
    depth_dir.mkdir()
    cv2.imwrite(str(depth_dir / "0.png"), np.full((375, 1242), 12 * 256, np.uint16))
    r = synth_folder(kitti_sized_images, tmp_path / "out", "--depth-dir", str(depth_dir))
    assert r.exit_code == 0, r.output
    shards = open_shards(tmp_path / "out", split="all")
    assert np.allclose(shards.sample(0)["depth"], 12.0)  # from the map
    frame1 = int(np.flatnonzero(shards.clean_ids() == 1)[0])
    assert np.isinf(shards.sample(frame1)["depth"]).any()  # no map: the prior (sky far)


@pytest.mark.parametrize(
    ("options", "message"),
    [
        (["--fx", "-3"], "--fx"),
        (["--fy", "0"], "--fy"),
        (["--camera-height", "0"], "--camera-height"),
        (["--horizon", "1.5"], "--horizon"),
        (["--horizon", "high"], "--horizon"),
        (["--calib", "K.json", "--fx", "700"], "--calib gives the intrinsics; drop --fx"),
        (["--depth-dir", "nowhere"], "--depth-dir"),
    ],
)
def test_folder_camera_options_are_checked(kitti_sized_images, tmp_path, options, message):
    (tmp_path / "K.json").write_text(json.dumps({"fx": 500, "fy": 500, "cx": 621, "cy": 187}))
    options = [str(tmp_path / o) if o in ("K.json", "nowhere") else o for o in options]
    r = synth_folder(kitti_sized_images, tmp_path / "out", *options)
    assert r.exit_code == 2 and message in r.output, r.output


def test_principal_point_outside_the_image_names_the_file(kitti_sized_images, tmp_path):
    r = synth_folder(kitti_sized_images, tmp_path / "out", "--cx", "1500")
    assert r.exit_code == 1 and "0.png: principal point (1500, 187)" in r.output, r.output


def test_camera_options_are_for_folder_only(tmp_path):
    r = CliRunner().invoke(main, ["synth", "--out", str(tmp_path), "--fx", "700"])
    assert r.exit_code == 2 and "--fx: for --dataset folder only" in r.output
