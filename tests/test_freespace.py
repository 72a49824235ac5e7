"""The free-space boundary (weathergen.depth.freespace), the edge-aware row filter
(weathergen.depth.rowfilter) and the prior scored against the LiDAR of the shared KITTI drive
with the scan left unused (``integration``, skipped when the sample is absent)."""

from __future__ import annotations

import numpy as np
import pytest

from tests.conftest import shared_data
from weathergen.datasets.folder import FolderDataset
from weathergen.depth import freespace
from weathergen.depth.lidar import (
    load_velodyne,
    project_to_depth,
    projection_matrix,
    read_calib_file,
)
from weathergen.depth.rowfilter import smooth_rows

DATA = shared_data()
DATE = DATA / "kitti_raw" / "2011_09_26"
DRIVE = DATE / "2011_09_26_drive_unknownA_sync"
needs_kitti = pytest.mark.skipif(not DRIVE.is_dir(), reason=f"KITTI sample not found at {DRIVE}")


def test_boundary_follows_an_object_and_ignores_a_one_column_spike():
    """Cost 1 on a block standing on the road (rows 30-39 of columns 40-59) and on a single
    column of noise further down: the boundary is the block's lowest row in its columns, the
    horizon row elsewhere; the spike, one column wide, costs less to cross than two jumps."""
    h, w, horizon = 60, 100, 20.0
    cost = np.zeros((h, w), np.float32)
    cost[30:40, 40:60] = 1.0
    cost[45:48, 80] = 1.0
    bound = freespace.boundary_dp(cost, horizon, camera_height_m=1.5)
    assert (bound[42:58] == 39).all()
    assert (bound[:35] == 21).all() and (bound[65:] == 21).all()  # road to the horizon


def test_boundary_reaches_the_horizon_on_an_empty_road_and_stops_at_a_wall():
    h, w = 40, 30
    empty = freespace.boundary_dp(np.zeros((h, w), np.float32), 10.0, 1.5)
    assert (empty == 11).all()
    wall = np.zeros((h, w), np.float32)
    wall[11:36] = 1.0  # everything above row 35 stands
    assert (freespace.boundary_dp(wall, 10.0, 1.5) == 35).all()


def test_row_filter_spreads_inside_a_region_and_stops_at_its_edge():
    """Two regions of one row each, split by a colour step: the known values of each spread
    over it, hardly across the step, and every output lies within the known values (positive
    weights)."""
    h, w = 4, 200
    guide = np.zeros((h, w, 3), np.uint8)
    guide[:, 100:] = 255
    values = np.zeros((h, w))
    weight = np.zeros((h, w))
    values[:, 10], weight[:, 10] = 1.0, 1.0  # known on the left
    values[:, 190], weight[:, 190] = 5.0, 1.0  # known on the right
    out = smooth_rows(values, weight, guide, sigma_s=60.0, sigma_r=0.1)
    assert np.allclose(out[:, :95], 1.0, atol=0.02) and np.allclose(out[:, 105:], 5.0, atol=0.02)
    assert (out >= 1.0 - 1e-9).all() and (out <= 5.0 + 1e-9).all()
    flat = smooth_rows(values, weight, np.zeros_like(guide), sigma_s=60.0, sigma_r=0.1)
    assert 1.5 < flat[0, 100] < 4.5  # without the edge the two meet in the middle


@pytest.mark.integration
@needs_kitti
def test_prior_against_the_lidar_of_the_shared_drive():
    """The shared KITTI drive as a plain folder with its own calibration (the scan unused),
    scored against its projected Velodyne returns between 1 and 80 m, frames 0, 9 and 18:
    3.4 / 7.7 / 11.5 % of the returns more than twice their depth or sky, AbsRel 0.38 / 0.35
    / 0.51 measured (the colour-run prior before it: 39 / 47 / 43 %, AbsRel 2.1 / 3.2 / 2.4).
    The bounds leave room for noise, not for the old failure."""
    ds = FolderDataset(
        DRIVE / "image_02" / "data",
        size=(1242, 375),
        calib=DATE / "calib_cam_to_cam.txt",
        camera_height_m=1.65,
    )
    proj = projection_matrix(
        read_calib_file(DATE / "calib_cam_to_cam.txt"),
        read_calib_file(DATE / "calib_velo_to_cam.txt"),
        2,
    )
    bad, absrel = [], []
    for i in (0, 9, 18):
        f = ds.load(i)
        assert f.extra["depth_source"] == "prior"
        scan = load_velodyne(DRIVE / "velodyne_points" / "data" / f"{i:010d}.bin")
        gt = project_to_depth(scan, proj, (1242, 375))
        m = (gt >= 1.0) & (gt <= 80.0)
        z, g = f.depth[m], gt[m]
        bad.append(np.mean(~np.isfinite(z) | (z > 2 * g)))
        finite = np.isfinite(z)
        absrel.append(np.mean(np.abs(z[finite] - g[finite]) / g[finite]))
    assert max(bad) < 0.16 and np.mean(bad) < 0.10, bad
    assert np.mean(absrel) < 0.55, absrel


TUSIMPLE = DATA / "tusimple"


@pytest.mark.integration
@pytest.mark.skipif(not TUSIMPLE.is_dir(), reason=f"TuSimple sample not found at {TUSIMPLE}")
def test_no_column_seams_on_tusimple_frames():
    """Adjacent columns whose depth jumps more than 1.5x over 30 % of the top half's rows (the
    haze draws a vertical band there): at 512 x 256 0 or 1 per frame measured (0 on all six
    at 1024 x 512), where the colour-run prior had 4-27 (0-51)."""
    from weathergen.datasets.tusimple import TusimpleDataset

    ds = TusimpleDataset(TUSIMPLE, split=str(TUSIMPLE / "label_data_sample.json"), size=(512, 256))
    for i in range(len(ds)):
        top = ds.load(i).depth[:128].astype(np.float64)
        left, right = top[:, :-1], top[:, 1:]
        both = np.isfinite(left) & np.isfinite(right)
        with np.errstate(divide="ignore", invalid="ignore"):
            jump = both & (np.maximum(left / right, right / left) > 1.5)
        seams = (jump.sum(axis=0) >= 0.3 * np.maximum(both.sum(axis=0), 1)) & both.any(axis=0)
        assert seams.sum() <= 2, (i, np.flatnonzero(seams))
