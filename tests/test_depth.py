"""Unit tests of the depth sources: KITTI calibration and LiDAR, stereo, flat-road prior."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from weathergen.camera import Camera
from weathergen.datasets.base import DatasetError
from weathergen.depth import ground, lidar, stereo

F, CX, CY = 50.0, 49.5, 24.5  # a 100 x 50 rectified camera
VELO_TO_CAM_R = "0 -1 0 0 0 -1 1 0 0"  # velodyne x fwd, y left, z up -> camera x right, y down


def write_calib(folder, p3=f"{F} 0 {CX} -25 0 {F} {CY} 0 0 0 1 0", drop=None):
    cam = {
        "calib_time": "09-Jan-2012 13:57:47",
        "P_rect_02": f"{F} 0 {CX} 0 0 {F} {CY} 0 0 0 1 0",
        "P_rect_03": p3,
        "R_rect_00": "1 0 0 0 1 0 0 0 1",
        "S_rect_02": "100 50",
    }
    cam.pop(drop, None)
    (folder / "calib_cam_to_cam.txt").write_text("".join(f"{k}: {v}\n" for k, v in cam.items()))
    (folder / "calib_velo_to_cam.txt").write_text(
        f"calib_time: 15-Mar-2012 11:37:16\nR: {VELO_TO_CAM_R}\nT: 0 0 0\n"
    )
    return folder / "calib_cam_to_cam.txt", folder / "calib_velo_to_cam.txt"


def test_read_calib_shapes(tmp_path):
    cam_file, velo_file = write_calib(tmp_path)
    cam = lidar.read_calib_file(cam_file)
    velo = lidar.read_calib_file(velo_file)
    assert cam["P_rect_02"].shape == (3, 4) and cam["R_rect_00"].shape == (3, 3)
    assert "calib_time" not in cam and cam["S_rect_02"].tolist() == [100, 50]
    assert velo["R"].shape == (3, 3) and velo["T"].shape == (3,)


def test_projection_lands_on_expected_pixel(tmp_path):
    cam, velo = (lidar.read_calib_file(p) for p in write_calib(tmp_path))
    proj = lidar.projection_matrix(cam, velo, cam=2)
    points = np.array(
        [
            [10.0, 0.0, 0.0, 1.0],  # straight ahead: principal point, z = 10
            [20.0, -2.2, 1.0, 1.0],  # 2.2 m right, 1 m up at 20 m: u = cx + 5.5, v = cy - 2.5
            [-10.0, 0.0, 0.0, 1.0],  # behind the LiDAR: dropped
            [0.05, 0.0, 0.0, 1.0],  # closer than 0.1 m: dropped
            [30.0, 0.0, 0.0, 1.0],  # behind the first point on the same pixel: hidden
        ],
        dtype=np.float32,
    )
    depth = lidar.project_to_depth(points, proj, (100, 50))
    assert depth.shape == (50, 100) and depth.dtype == np.float32
    assert depth[24, 49] == pytest.approx(10.0) or depth[25, 50] == pytest.approx(10.0)
    u, v = CX + 5.5, CY - 2.5  # pixel centres are integers: column floor(u + 0.5)
    assert depth[int(np.floor(v + 0.5)), int(np.floor(u + 0.5))] == pytest.approx(20.0)
    assert np.count_nonzero(depth) == 2

    big = lidar.project_to_depth(points, proj, (100, 50), out_size=(200, 100))
    assert big.shape == (100, 200)
    # u' = (u + 0.5) * 2 - 0.5: the principal point (49.5, 24.5) maps to (99.5, 49.5).
    assert big[49:51, 99:101].max() == pytest.approx(10.0)
    assert big[int(np.floor((v + 0.5) * 2)), int(np.floor((u + 0.5) * 2))] == pytest.approx(20.0)

    # different x and y scales (3 across, 2 down): the column scales by W / w, the row by H / h
    wide = lidar.project_to_depth(points, proj, (100, 50), out_size=(300, 100))
    assert wide.shape == (100, 300) and np.count_nonzero(wide) == 2
    assert wide[int(np.floor((v + 0.5) * 2)), int(np.floor((u + 0.5) * 3))] == pytest.approx(20.0)
    # the principal point (49.5, 24.5): column floor(50 * 3) = 150, row floor(25 * 2) = 50
    assert wide[50, 150] == pytest.approx(10.0)

    right = lidar.projection_matrix(cam, velo, cam=3)
    shifted = lidar.project_to_depth(points[:1], right, (100, 50))
    # P_rect_03 has -f*B = -25 px m: a 0.5 m baseline moves the point f B / z = 2.5 px left.
    assert shifted[:, 46:48].max() == pytest.approx(10.0)


def test_calib_missing_key_names_file_and_key(tmp_path):
    cam_file, _ = write_calib(tmp_path, drop="P_rect_03")
    with pytest.raises(DatasetError) as err:
        lidar.read_calib_file(cam_file)
    assert str(cam_file) in str(err.value) and "P_rect_03" in str(err.value)


def test_calib_malformed_key(tmp_path):
    cam_file, _ = write_calib(tmp_path, p3="1 2 3")
    with pytest.raises(DatasetError, match="P_rect_03.*3 values"):
        lidar.read_calib_file(cam_file)
    bad = tmp_path / "calib_velo_to_cam.txt"
    bad.write_text("R: 1 0 0 0 1 0 0 0 x\nT: 0 0 0\n")
    with pytest.raises(DatasetError, match="'R'.*non-numeric") as err:
        lidar.read_calib_file(bad)
    assert err.value.path == str(bad)
    with pytest.raises(DatasetError, match="not found"):
        lidar.read_calib_file(tmp_path / "missing.txt")


def test_velodyne_file_errors(tmp_path):
    good = tmp_path / "0000000000.bin"
    np.arange(32, dtype=np.float32).tofile(good)
    assert lidar.load_velodyne(good).shape == (8, 4)
    bad = tmp_path / "0000000001.bin"
    bad.write_bytes(b"\0" * 18)
    with pytest.raises(DatasetError, match="multiple of 16") as err:
        lidar.load_velodyne(bad)
    assert err.value.path == str(bad)
    with pytest.raises(DatasetError, match="not found"):
        lidar.load_velodyne(tmp_path / "0000000002.bin")


def scan_like(h=96, w=192, top_left=20, top_right=40, near=5.0, far=20.0, col_step=2):
    """Sparse map with beams every 3 rows and a point every ``col_step`` columns."""
    sparse = np.zeros((h, w), np.float32)
    rows = np.arange(0, h, 3)[:, None]
    cols = np.arange(0, w, col_step)[None, :]
    values = np.where(cols < w // 2, near, far).astype(np.float32)
    keep = np.where(cols < w // 2, rows >= top_left, rows >= top_right)
    sparse[rows.repeat(cols.size, 1)[keep], cols.repeat(rows.size, 0)[keep]] = np.broadcast_to(
        values, keep.shape
    )[keep]
    return sparse


def test_densify_fills_holes_and_keeps_far_above_top():
    sparse = scan_like()
    sparse[50:80, 60:130] = 0  # a 30 x 70 hole without returns
    dense = lidar.densify(sparse)
    assert dense.shape == sparse.shape and dense.dtype == np.float32
    assert np.isinf(dense[:18, :]).all()  # above the left top row (21)
    assert np.isinf(dense[:36, 110:]).all()  # above the right top row (42)
    below = dense[45:, :]
    assert np.isfinite(below).all()
    assert np.allclose(dense[45:, :80], 5.0, atol=0.01)
    # The hole takes the nearest surface (5 m) that borders it, as IP-Basic's dilation does.
    assert np.allclose(dense[45:, 135:], 20.0, atol=0.01)
    assert np.allclose(dense[84:, 110:], 20.0, atol=0.01)
    assert np.isfinite(dense[50:80, 60:130]).all()
    assert np.median(dense[sparse > 0] / sparse[sparse > 0]) == pytest.approx(1.0)
    assert np.isinf(lidar.densify(np.zeros((8, 8), np.float32))).all()


def test_densify_with_stereo_fills_above_top():
    sparse = scan_like()
    stereo_dense = np.full(sparse.shape, 60.0, np.float32)
    stereo_dense[:10] = np.inf  # sky without a valid disparity
    dense = lidar.densify(sparse, stereo=stereo_dense)
    assert np.isinf(dense[:10]).all()
    assert np.allclose(dense[10:18], 60.0)
    assert np.allclose(dense[45:, :80], 5.0, atol=0.01)


def test_top_return_rows_smooths_and_interpolates():
    sparse = scan_like(top_left=30, top_right=30, col_step=1)
    sparse[:30, 100] = 7.0  # one column with a stray high return
    sparse[:, 50] = 0  # a column the scan missed
    top = lidar.top_return_rows(sparse)
    assert top[100] == 30 and top[50] == 30 and top[0] == 30


def textured_pair(d, h=128, w=256, seed=0):
    rng = np.random.default_rng(seed)
    noise = rng.integers(0, 256, (h, w + d, 3), dtype=np.uint8)
    left_full = cv2.GaussianBlur(noise, (3, 3), 0)
    left = left_full[:, :w]
    right = left_full[:, d : d + w]  # right(x) = left(x + d): disparity d everywhere
    return np.ascontiguousarray(left), np.ascontiguousarray(right)


def test_stereo_recovers_depth_of_shifted_pair():
    d, fx, baseline = 8, 100.0, 0.5
    left, right = textured_pair(d)
    z = stereo.stereo_depth(left, right, fx, baseline_m=baseline, num_disparities=32)
    valid = z > 0
    assert valid.mean() > 0.7
    assert np.median(z[valid]) == pytest.approx(fx * baseline / d, rel=0.02)
    zr = stereo.stereo_depth(
        left, right, fx, baseline_m=baseline, num_disparities=32, reference="right"
    )
    assert np.median(zr[zr > 0]) == pytest.approx(fx * baseline / d, rel=0.02)
    flat = np.full_like(left, 128)
    assert not (stereo.stereo_depth(flat, flat, fx, num_disparities=32) > 0).any()


def test_densify_stereo_sky_and_holes():
    z = np.full((64, 128), 10.0, np.float32)
    z[:20] = 0  # sky: invalid from the top row down
    z[40:45, 60:70] = 0  # a small hole: filled
    z[60:, 100:] = 200.0  # beyond the far limit
    dense = stereo.densify_stereo(z, max_depth_m=120.0)
    assert np.isinf(dense[:20]).all()
    assert np.allclose(dense[40:45, 60:70], 10.0)
    assert np.isinf(dense[60:, 100:]).all()
    assert np.allclose(dense[20:60, :100], 10.0)


def test_fuse_depth():
    lid = np.array([[np.inf, np.inf, 5.0]], np.float32)
    st = np.array([[30.0, np.inf, 7.0]], np.float32)
    out = lidar.fuse_depth(lid, st)
    assert out.tolist() == [[30.0, np.inf, 5.0]]


def test_flat_road_prior():
    cam = Camera(fx=100.0, fy=100.0, cx=127.5, cy=63.5, width=256, height=128)
    z = ground.flat_road_depth(cam, horizon_v=40.0, camera_height_m=1.5, max_depth_m=100.0)
    assert z.shape == (128, 256) and z.dtype == np.float32
    assert np.isinf(z[:41]).all()
    col = z[41:, 0]
    assert np.isfinite(col).all() and (np.diff(col) < 0).all()
    assert z[90, 7] == pytest.approx(100.0 * 1.5 / 50.0)
    assert z[41, 0] == pytest.approx(100.0)
    assert (z == z[:, :1]).all()


def converging_lanes(vp=(640.0, 250.0), slopes=(-1.5, -0.4, 0.5, 1.6), rows=None):
    rows = np.arange(260, 720, 10) if rows is None else rows
    lanes = np.array([np.rint(a * (rows - vp[1]) + vp[0]) for a in slopes])
    lanes[(lanes < 0) | (lanes >= 1280)] = -2
    return lanes.astype(int), rows


def test_vanishing_point_of_converging_lanes():
    lanes, rows = converging_lanes()
    lanes[1, :5] = -2
    lanes = np.vstack([lanes, np.full(rows.size, -2)])  # an empty lane
    one_point = np.full(rows.size, -2)
    one_point[10] = 300
    lanes = np.vstack([lanes, one_point])  # a lane with a single point
    u, v = ground.vanishing_point(lanes, rows)
    assert u == pytest.approx(640.0, abs=1.0) and v == pytest.approx(250.0, abs=1.0)
    assert ground.vanishing_point(lanes[:1], rows) is None
    assert len(ground.fit_lanes(lanes, rows)) == 4


def test_camera_height_from_lane_spacing():
    h, vh, cx = 1.8, 250.0, 640.0
    rows = np.arange(260, 720, 10, dtype=float)
    # A lane line X metres to the side is at u = cx + X (v - v_h) / h on a flat road.
    xs = np.array([cx + x * (rows - vh) / h for x in (-5.55, -1.85, 1.85, 5.55)])
    lanes = np.where((xs >= 0) & (xs < 1280), np.rint(xs), -2).astype(int)
    assert ground.estimate_camera_height(lanes, rows, vh) == pytest.approx(h, rel=0.02)
    wide = np.rint(cx + np.array([-1.0, 1.0])[:, None] * (rows - vh) / 5.0).astype(int)
    assert ground.estimate_camera_height(wide, rows, vh) == 3.0
    assert ground.estimate_camera_height(lanes[:1], rows, vh) == ground.DEFAULT_CAMERA_HEIGHT_M
    assert ground.estimate_camera_height(lanes, rows, 800.0) == ground.DEFAULT_CAMERA_HEIGHT_M


def test_sky_mask_from_image_evidence():
    from weathergen.depth.sky import sky_mask

    img = np.full((64, 128, 3), 90, np.uint8)
    img[:24] = (200, 220, 250)  # smooth bright blue sky
    img[:40, 96:] = (150, 150, 150)  # a grey tanker reaching the top border
    img[30:34, 10:30] = (200, 220, 250)  # sky-coloured patch low in the frame: not open to the top
    img[50:60, 40:60] = (250, 250, 250)  # white marking on the road (lower half)
    measured = np.zeros((64, 128), np.float32)
    measured[10, 50] = 7.0  # a return inside the bright region: never sky
    sky = sky_mask(img, measured)
    assert sky[:20, 5:45].all() and sky[:20, 60:90].all()
    assert not sky[:, 96:].any()  # the tanker's colour is not the sky's
    assert not sky[9:, 50].any()  # at and below the return, in its column
    assert not sky[40:].any()


def test_sky_mask_keeps_a_detached_patch_only_in_the_upper_half():
    """A smooth patch of the sky's colour, not open to the top, large enough to be smooth inside:
    sky when it lies wholly in the upper half (sky under a wire or an overpass), not when it
    reaches below mid-height (a bright wall or a truck's side)."""
    from weathergen.depth.sky import sky_mask

    img = np.full((64, 128, 3), 90, np.uint8)
    img[:12] = (200, 220, 250)  # sky open to the top
    img[14:30, 8:40] = (200, 220, 250)  # detached, bottom row 29 < 32: sky
    img[22:46, 70:110] = (200, 220, 250)  # detached, straddles row 32: not sky
    sky = sky_mask(img)
    assert sky[:10].all()
    assert sky[17:27, 11:37].all()
    assert not sky[20:, 60:].any()
    assert not sky[30:].any()


def test_densify_with_sky_mask_extrapolates_structure_upward():
    sparse = np.zeros((60, 80), np.float32)
    sparse[30:, ::3] = 5.0  # a wall 5 m away, measured from row 30 down
    sparse[30:, 40:] = 0.0
    sparse[45:, 40::3] = 20.0  # farther structure on the right, measured lower
    sky = np.zeros((60, 80), bool)
    sky[:10, 40:] = True
    dense = lidar.densify(sparse, sky=sky)
    assert np.isinf(dense[sky]).all() and np.isfinite(dense[~sky]).all()
    assert np.allclose(dense[:25, :35], 5.0, rtol=0.05)  # the wall continues up
    assert np.median(dense[15:40, 50:75]) == pytest.approx(20.0, rel=0.1)
    no_mask = lidar.densify(sparse)
    assert np.isinf(no_mask[:25, :35]).all()  # without a mask: far above the top return


def test_extrapolate_up_carries_each_column_up_not_the_nearest_pixel():
    """A 3 m pole measured up to row 8 in front of a 30 m background measured from row 40 down:
    above the background's top return each background column carries its own 30 m up (upright
    scenery), though the pole is the nearest finite pixel for much of it; the pole's columns
    carry 3 m; the sky stays far."""
    h, w = 60, 96
    dense = np.full((h, w), np.inf, np.float32)
    dense[40:] = 30.0
    dense[8:, 46:50] = 3.0
    sky = np.zeros((h, w), bool)
    sky[:4] = True
    out = lidar.extrapolate_up(dense, sky)
    assert np.isinf(out[sky]).all() and np.isfinite(out[~sky]).all()
    assert np.median(out[4:40, 20:44]) == 30.0 and np.median(out[4:40, 52:76]) == 30.0
    assert (out[4:40, 20:44] == 30.0).mean() > 0.99
    assert (out[4:8, 47:49] == 3.0).all()
    known = np.isfinite(dense)
    np.testing.assert_array_equal(out[known], dense[known])  # finite depth is kept


def test_densify_stereo_with_sky_fills_the_invalid_border():
    z = np.full((40, 60), 8.0, np.float32)
    z[:, :12] = 0.0  # unmatched left border
    z[:8] = 0.0  # textureless sky
    sky = np.zeros((40, 60), bool)
    sky[:8] = True
    dense = stereo.densify_stereo(z, sky=sky)
    assert np.isinf(dense[:8]).all()
    assert np.allclose(dense[8:], 8.0)
