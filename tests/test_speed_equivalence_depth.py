"""The depth speed-ups of issue 30 (sky mask, LiDAR densification, the TuSimple prior's free
space and row filter) compute the same bits.

Each test keeps the replaced functions as they were before (``_*_before``) and checks that the
new ones give exactly the same array on the shared KITTI and TuSimple frames at the synthesis
size (1024 x 512) and on synthetic edge cases: odd sizes, no LiDAR point, all sky, pixels to
fill far from any source. Equality, not closeness: synthesis promises the same bytes. The sky
mask's and the row filter's references are the ones ``tests/test_speed_equivalence.py`` keeps
(before issue 30): round two's forms were asserted equal to them, so one reference of each
serves both rounds.
"""

from __future__ import annotations

from functools import cache

import cv2
import numpy as np
import pytest
from scipy import ndimage

from tests.conftest import shared_data
from tests.test_speed_equivalence import _sky_mask_before, _smooth_rows_before
from weathergen.depth import freespace, lidar, rowfilter, stixels
from weathergen.depth.lidar import DIAMOND_KERNEL_5, _coarse_dilate, fuse_depth
from weathergen.depth.sky import sky_mask

KITTI_DRIVE = "2011_09_26/2011_09_26_drive_unknownA_sync"
SIZE = (1024, 512)
ODD = [(1, 1), (2, 3), (61, 97), (130, 257)]


# -- the replaced functions -----------------------------------------------------------------


def _fill_nearest_before(values, invalid, targets=None):
    """weathergen.depth.lidar.fill_nearest before (the distance transform of the whole frame)."""
    targets = invalid if targets is None else targets
    if not targets.any() or invalid.all():
        return values
    _, labels = cv2.distanceTransformWithLabels(
        invalid.astype(np.uint8), cv2.DIST_L2, 5, labelType=cv2.DIST_LABEL_PIXEL
    )
    sources = values[~invalid]
    out = values.copy()
    out[targets] = sources[labels[targets] - 1]
    return out


def _top_return_rows_before(sparse, smooth_px=None):
    """weathergen.depth.lidar.top_return_rows before (argmax down the transposed columns)."""
    valid = sparse > 0
    h, w = valid.shape
    has = valid.any(axis=0)
    if not has.any():
        return np.full(w, h, dtype=np.int64)
    top = np.ascontiguousarray(valid.T).argmax(axis=1).astype(np.float64)
    if not has.all():
        cols = np.arange(w)
        top = np.interp(cols, cols[has], top[has])
    size = smooth_px if smooth_px is not None else max(3, (w // 64) | 1)
    if size > 1:
        top = ndimage.median_filter(top, size=size, mode="nearest")
    return np.rint(top).astype(np.int64)


def _fill_before(sparse, top, max_depth_m, extra_passes):
    """weathergen.depth.lidar._fill before (boolean masks, np.copyto into the empty pixels)."""
    h, _ = sparse.shape
    above = np.arange(h)[:, None] < top[None, :]
    invert = np.float32(max_depth_m + 1.0)
    inv = invert - cv2.min(sparse, float(max_depth_m))
    inv = cv2.threshold(inv, float(invert) - 0.05, 0.0, cv2.THRESH_TOZERO_INV)[1]
    inv = cv2.dilate(inv, DIAMOND_KERNEL_5)
    inv = cv2.morphologyEx(inv, cv2.MORPH_CLOSE, np.ones((5, 5), np.uint8))
    empty = inv < 0.1
    np.copyto(inv, cv2.dilate(inv, np.ones((7, 7), np.uint8)), where=empty)
    empty = inv < 0.1
    np.copyto(inv, cv2.dilate(inv, np.ones((31, 31), np.uint8)), where=empty)
    for _ in range(extra_passes):
        empty = inv < 0.1
        if not (empty & ~above).any():
            break
        np.copyto(inv, _coarse_dilate(inv), where=empty)
    inv = cv2.medianBlur(inv, 5)
    np.copyto(inv, cv2.GaussianBlur(inv, (5, 5), 0), where=inv > 0.1)
    empty = inv < 0.1
    holes = empty & ~above
    if holes.any():
        inv = _fill_nearest_before(inv, empty, holes)
        empty = inv < 0.1
    dense = invert - inv
    np.copyto(dense, np.float32(np.inf), where=empty | above)
    return dense


def _extrapolate_up_before(dense, sky):
    """weathergen.depth.lidar.extrapolate_up before (boolean-indexed assignments)."""
    out = np.array(dense, dtype=np.float32)
    finite = np.isfinite(out)
    h, w = out.shape
    todo = ~finite & ~sky
    if not todo.any() or not finite.any():
        out[sky] = np.inf
        return out
    has = finite.any(axis=0)
    first = finite.argmax(axis=0)
    profile = np.where(has, out[first, np.arange(w)], np.nan)
    cols = np.arange(w)
    profile = np.interp(cols, cols[has], profile[has])
    profile = ndimage.median_filter(profile, size=max(3, (w // 64) | 1), mode="nearest")
    above = np.arange(h)[:, None] < np.where(has, first, h)[None, :]
    fill = todo & above
    out[fill] = np.broadcast_to(profile.astype(np.float32)[None, :], (h, w))[fill]
    rest = ~np.isfinite(out) & ~sky
    if rest.any():
        out = _fill_nearest_before(out, ~np.isfinite(out), rest)
    out[sky] = np.inf
    return out


def _densify_before(sparse, stereo=None, max_depth_m=120.0, extra_passes=2, sky=None):
    """weathergen.depth.lidar.densify before, from the replaced parts above."""
    sparse = np.asarray(sparse, dtype=np.float32)
    h, w = sparse.shape
    dense = np.full((h, w), np.inf, dtype=np.float32)
    rows_with_points = np.flatnonzero((sparse > 0).any(axis=1))
    if rows_with_points.size:
        r0 = int(rows_with_points[0])
        top = _top_return_rows_before(sparse)
        dense[r0:] = _fill_before(sparse[r0:], top - r0, max_depth_m, extra_passes)
    if stereo is not None:
        dense = fuse_depth(dense, stereo, max_depth_m=max_depth_m)
    if sky is None:
        return dense
    points = (sparse > 0) & ~np.isfinite(dense)
    dense[points] = np.minimum(sparse[points], max_depth_m)
    return _extrapolate_up_before(dense, sky)


def _filter_rows_before(image, sizes_px, op="open", vertical=False):
    """weathergen.depth.freespace.filter_rows before (each size's band padded by the size
    above and below, for lines along the rows too)."""
    out = image.copy()
    k = np.maximum(1, np.rint(sizes_px)).astype(int) | 1
    morph = {"open": cv2.MORPH_OPEN, "close": cv2.MORPH_CLOSE}
    for size in np.unique(k):
        if size <= 1:
            continue
        rows = np.flatnonzero(k == size)
        lo, hi = int(rows[0]), int(rows[-1]) + 1
        pad = min(lo, int(size))
        band = image[lo - pad : hi + pad]
        shape = (1, int(size)) if vertical else (int(size), 1)
        if op == "mean":
            done = cv2.blur(band, shape, borderType=cv2.BORDER_REPLICATE)
        else:
            line = cv2.getStructuringElement(cv2.MORPH_RECT, shape)
            done = cv2.morphologyEx(band, morph[op], line, borderType=cv2.BORDER_REPLICATE)
        out[rows] = done[rows - lo + pad]
    return out


def _remove_road_marks_before(image, camera, horizon_v, camera_height_m, paint_width_m):
    """weathergen.depth.freespace.remove_road_marks with :func:`_filter_rows_before`."""
    f = freespace
    rows = np.arange(image.shape[0], dtype=np.float64)
    up = f.px_per_metre_up(rows, horizon_v, camera_height_m)
    across = up * camera.fx / camera.fy
    along = np.where(up > 0, f.MARK_DEPTH_M * up * up * camera_height_m / camera.fy + 1.0, 0.0)
    clean = _filter_rows_before(image, paint_width_m * across, "open")
    clean = _filter_rows_before(clean, along, "open", vertical=True)
    return _filter_rows_before(clean, along, "close", vertical=True)


def _road_features_before(image):
    """weathergen.depth.freespace.road_features before (the float32 LAB image, its chroma
    copied out of the last axis)."""
    smooth = cv2.GaussianBlur(image, (3, 3), 0.8)
    lab = cv2.cvtColor(smooth, cv2.COLOR_RGB2LAB).astype(np.float32)
    log_lum = np.log(lab[..., 0] + 8.0)
    step = np.zeros_like(log_lum)
    step[:-1] = np.abs(log_lum[:-1] - log_lum[1:])
    dv = cv2.filter2D(step, -1, np.array([[0.25, 0.5, 0.25]], np.float32))
    edge = np.clip(dv / freespace.EDGE_SCALE - 0.5, 0.0, 1.0)
    return np.ascontiguousarray(lab[..., 1:]), edge


def _non_road_cost_before(
    image,
    camera,
    horizon_v,
    camera_height_m,
    tolerance=freespace.TOLERANCE,
    paint_width_m=freespace.PAINT_WIDTH_M,
    edge_width_m=freespace.EDGE_WIDTH_M,
    corridor_m=freespace.CORRIDOR_M,
):
    """weathergen.depth.freespace.non_road_cost before (the chroma distance as a max over the
    last axis of the H x W x 2 features, :func:`_filter_rows_before`,
    :func:`_road_features_before`)."""
    f = freespace
    h, w = image.shape[:2]
    rows = np.arange(h, dtype=np.float64)
    px_per_m_across = f.px_per_metre_up(rows, horizon_v, camera_height_m) * camera.fx / camera.fy
    clean = _remove_road_marks_before(image, camera, horizon_v, camera_height_m, paint_width_m)
    features, edge = _road_features_before(clean)
    edge = _filter_rows_before(edge, edge_width_m * px_per_m_across, "mean")
    dv = rows[:, None] - horizon_v
    u = np.arange(w, dtype=np.float64)[None, :]
    corridor = np.abs(u - camera.cx) <= corridor_m * px_per_m_across[:, None]
    sample = corridor & (dv > 2) & (dv > (1.0 - f.ROAD_SAMPLE_ROWS) * (h - 1 - horizon_v))
    modes = f.road_modes(features, sample)
    if not modes:
        return np.ones((h, w), np.float32)
    distance = np.full((h, w), np.inf, np.float32)
    for centre, spread in modes:
        np.minimum(distance, np.max(np.abs(features - centre) / spread, axis=-1), out=distance)
    colour = np.clip((distance - tolerance) / tolerance, 0.0, 1.0)
    return np.maximum(colour, edge).astype(np.float32)


# -- inputs -----------------------------------------------------------------------------------


@cache
def _kitti_frames() -> tuple[tuple[np.ndarray, np.ndarray], ...]:
    """(image, sparse LiDAR map) of shared KITTI frames at the synthesis size; () if absent."""
    root = shared_data() / "kitti_raw"
    if not (root / KITTI_DRIVE / "velodyne_points").is_dir():
        return ()
    import tempfile
    from pathlib import Path

    from weathergen.datasets.kitti import KittiDataset

    split = Path(tempfile.mkdtemp()) / "depth_split.txt"
    split.write_text("".join(f"{KITTI_DRIVE} {i} l\n" for i in (0, 5, 11, 19)))
    ds = KittiDataset(str(root), split=str(split), size=SIZE)
    return tuple((f.image, f.depth_gt) for f in (ds.load(i) for i in range(len(ds))))


@cache
def _tusimple_frames() -> tuple:
    """The shared TuSimple frames (monocular prior) at the synthesis size; () if absent."""
    root = shared_data() / "tusimple"
    if not (root / "label_data_sample.json").is_file():
        return ()
    from weathergen.datasets.tusimple import TusimpleDataset

    ds = TusimpleDataset(str(root), split="label_data_sample.json", size=SIZE)
    return tuple(ds.load(i) for i in range(min(3, len(ds))))


def _tusimple_images() -> tuple[np.ndarray, ...]:
    return tuple(f.image for f in _tusimple_frames())


def _synthetic_image(rng, h, w, sky_rows=None):
    """A noisy uint8 frame with a smooth bright sky over its top ``sky_rows`` (default h / 3),
    a smooth blue patch detached below it and a second one in the lower half."""
    img = rng.integers(0, 255, (h, w, 3), dtype=np.uint8)
    s = max(1, h // 3) if sky_rows is None else sky_rows
    img[:s] = (235, 238, 245)
    img[h // 3 + 2 : h // 3 + 2 + max(1, h // 8), : max(1, w // 4)] = (90, 120, 200)
    img[h // 2 + 2 : h // 2 + 2 + max(1, h // 8), w // 2 :] = (92, 121, 199)
    return img


def _synthetic_sparse(rng, h, w, density=0.05, first_row=None):
    """A sparse depth map (metres, 0 = none) with points below ``first_row`` (default h / 4)."""
    r0 = h // 4 if first_row is None else first_row
    sparse = np.zeros((h, w), np.float32)
    pts = rng.random((h - r0, w)) < density
    sparse[r0:][pts] = rng.uniform(2.0, 150.0, int(pts.sum())).astype(np.float32)
    return sparse


def _same(new, old):
    return new.dtype == old.dtype and new.shape == old.shape and new.tobytes() == old.tobytes()


def _same_outcome(new, old, *args, **kw) -> bool:
    """``new(*args, **kw)`` and ``old(...)`` give the same array, or raise the same error (a
    1 x 1 map with a point: OpenCV's float medianBlur refuses it, before and after)."""
    try:
        expected = old(*args, **kw)
    except cv2.error as err:
        with pytest.raises(cv2.error) as got:
            new(*args, **kw)
        return str(got.value) == str(err)
    return _same(new(*args, **kw), expected)


# -- the sky mask -----------------------------------------------------------------------------


def test_sky_mask_on_real_frames_is_bit_identical():
    frames = _kitti_frames()
    tus = _tusimple_images()
    if not frames and not tus:
        pytest.skip("shared KITTI / TuSimple frames not found")
    for image, sparse in frames:
        for measured in (sparse, None):
            assert _same(sky_mask(image, measured), _sky_mask_before(image, measured))
    for image in tus:
        assert _same(sky_mask(image), _sky_mask_before(image))


@pytest.mark.parametrize("h, w", ODD + [(512, 1024)])
def test_sky_mask_on_synthetic_frames_is_bit_identical(h, w):
    rng = np.random.default_rng(h * 1000 + w)
    img = _synthetic_image(rng, h, w)
    cases = [
        None,
        np.zeros((h, w), np.float32),  # no LiDAR point
        _synthetic_sparse(rng, h, w),
        _synthetic_sparse(rng, h, w, density=0.5, first_row=0),  # points up to the top row
    ]
    for measured in cases:
        assert _same(sky_mask(img, measured), _sky_mask_before(img, measured))
        fimg = img.astype(np.float32) / 255.0  # the float path
        assert _same(sky_mask(fimg, measured), _sky_mask_before(fimg, measured))
    for bright, blue in ((0.5, 0.2), (0.0, 0.9), (1.01, 1.01)):
        new = sky_mask(img, cases[2], min_brightness=bright, min_blue_brightness=blue)
        old = _sky_mask_before(img, cases[2], min_brightness=bright, min_blue_brightness=blue)
        assert _same(new, old)


@pytest.mark.parametrize("h, w", [(61, 97), (512, 1024)])
def test_sky_mask_of_an_all_sky_and_a_skyless_frame_is_bit_identical(h, w):
    rng = np.random.default_rng(7)
    all_sky = np.full((h, w, 3), (120, 160, 230), np.uint8)
    no_sky = rng.integers(0, 255, (h, w, 3), dtype=np.uint8)
    low_sky = _synthetic_image(rng, h, w, sky_rows=h)  # the sky reaches the bottom row
    for img in (all_sky, no_sky, low_sky):
        for measured in (None, np.zeros((h, w), np.float32), _synthetic_sparse(rng, h, w)):
            assert _same(sky_mask(img, measured), _sky_mask_before(img, measured))
    assert sky_mask(all_sky).all()


def test_sky_mask_with_many_components_is_bit_identical():
    """Random smooth blobs all over the frame: hundreds of components open to the top or
    detached, in both halves, so the block labelling's order and the areas are exercised."""
    rng = np.random.default_rng(11)
    for h, w in ((97, 131), (256, 512)):
        noise = cv2.GaussianBlur(rng.random((h, w)).astype(np.float32), (0, 0), 2.0)
        img = np.where((noise > np.median(noise))[..., None], (230, 232, 240), (40, 60, 50))
        img = img.astype(np.uint8)
        for measured in (None, _synthetic_sparse(rng, h, w, density=0.01)):
            assert _same(sky_mask(img, measured), _sky_mask_before(img, measured))


# -- the densification ----------------------------------------------------------------------


def test_densify_on_real_frames_is_bit_identical():
    frames = _kitti_frames()
    if not frames:
        pytest.skip("shared KITTI frames not found")
    for image, sparse in frames:
        sky = _sky_mask_before(image, sparse)
        for kw in ({"sky": sky}, {}, {"sky": np.zeros_like(sky)}):
            assert _same(lidar.densify(sparse, **kw), _densify_before(sparse, **kw))
        assert _same(lidar.top_return_rows(sparse), _top_return_rows_before(sparse))


@pytest.mark.parametrize("h, w", ODD)
def test_densify_on_synthetic_maps_is_bit_identical(h, w):
    rng = np.random.default_rng(h + 7 * w)
    sky = np.zeros((h, w), bool)
    sky[: max(1, h // 5)] = True
    maps = [
        np.zeros((h, w), np.float32),  # no LiDAR point
        _synthetic_sparse(rng, h, w),
        _synthetic_sparse(rng, h, w, density=0.002),  # holes far from any point
        _synthetic_sparse(rng, h, w, density=0.3, first_row=0),
    ]
    single = np.zeros((h, w), np.float32)
    single[h - 1, w // 2] = 12.5  # one point: every other column interpolated
    maps.append(single)
    stereo = np.where(rng.random((h, w)) < 0.5, rng.uniform(1, 130, (h, w)), np.inf)
    for sparse in maps:
        for kw in ({}, {"sky": sky}, {"sky": np.ones((h, w), bool)}, {"sky": ~sky}):
            assert _same_outcome(lidar.densify, _densify_before, sparse, **kw)
        kw = {"stereo": stereo.astype(np.float32), "sky": sky}
        assert _same_outcome(lidar.densify, _densify_before, sparse, **kw)
        assert _same(lidar.top_return_rows(sparse), _top_return_rows_before(sparse))
        assert _same(lidar.top_return_rows(sparse, smooth_px=1), _top_return_rows_before(sparse, 1))


@pytest.mark.parametrize("extra_passes", [0, 1, 2])
def test_ip_basic_fill_with_holes_left_is_bit_identical(extra_passes):
    """Few points and few passes: holes stay below the top return, next to filled pixels, so
    every mask (empty, smoothed, holes) meets pixels on both sides of its threshold."""
    rng = np.random.default_rng(extra_passes)
    for h, w in ((61, 97), (130, 257), (409, 1024)):
        for density in (0.0005, 0.003, 0.05):
            sparse = _synthetic_sparse(rng, h, w, density=density, first_row=0)
            top = _top_return_rows_before(sparse)
            new = lidar._fill(sparse, top, 120.0, extra_passes)
            assert _same(new, _fill_before(sparse, top, 120.0, extra_passes))
            kw = {"extra_passes": extra_passes, "sky": np.zeros((h, w), bool)}
            assert _same(lidar.densify(sparse, **kw), _densify_before(sparse, **kw))


def test_fill_nearest_in_a_window_or_the_whole_frame_is_bit_identical():
    """Targets near their sources (the window), far from them (beyond half the margin: the
    whole frame), at the borders, and a frame without any source."""
    rng = np.random.default_rng(30)
    for trial in range(400):
        h, w = (int(v) for v in rng.integers(1, 120, 2))
        values = rng.random((h, w)).astype(np.float32)
        invalid = rng.random((h, w)) < rng.choice([0.3, 0.9, 0.995, 1.0])
        if trial % 3 == 0:  # a small cluster of targets
            targets = np.zeros((h, w), bool)
            y, x = int(rng.integers(0, h)), int(rng.integers(0, w))
            targets[y : y + 3, x : x + 5] = True
            targets &= invalid
        else:
            targets = invalid & (rng.random((h, w)) < rng.choice([0.01, 0.3, 1.0]))
        new = lidar.fill_nearest(values, invalid, targets)
        assert _same(new, _fill_nearest_before(values, invalid, targets)), trial
        assert _same(lidar.fill_nearest(values, invalid), _fill_nearest_before(values, invalid))
    # one source 40 px from the targets: farther than the window reaches
    values = rng.random((100, 100)).astype(np.float32)
    invalid = np.ones((100, 100), bool)
    invalid[5, 90] = invalid[95, 2] = False
    targets = np.zeros((100, 100), bool)
    targets[45:50, 45:50] = True
    assert _same(
        lidar.fill_nearest(values, invalid, targets),
        _fill_nearest_before(values, invalid, targets),
    )


def test_extrapolate_up_is_bit_identical():
    rng = np.random.default_rng(5)
    for h, w in ODD + [(96, 160)]:
        dense = np.where(rng.random((h, w)) < 0.6, rng.uniform(1, 100, (h, w)), np.inf)
        dense[: h // 3] = np.inf
        dense[:, : w // 5] = np.inf  # columns with no finite depth
        dense = dense.astype(np.float32)
        sky = np.zeros((h, w), bool)
        sky[: max(1, h // 6), w // 2 :] = True
        for s in (sky, np.zeros_like(sky), np.ones_like(sky)):
            assert _same(lidar.extrapolate_up(dense, s), _extrapolate_up_before(dense, s))
        far = np.full((h, w), np.inf, np.float32)
        assert _same(lidar.extrapolate_up(far, sky), _extrapolate_up_before(far, sky))


# -- the monocular prior: free space and row filter ------------------------------------------


def test_ground_prior_on_real_frames_is_bit_identical(monkeypatch):
    """The TuSimple frames' free-space cost, boundary and the whole prior's depth, new against
    the prior with the replaced functions put back where it looks them up."""
    frames = _tusimple_frames()
    if not frames:
        pytest.skip("shared TuSimple frames not found")
    for f in frames:
        args = (f.image, f.camera, f.extra["horizon_v"], f.camera.height_m)
        new_prior = stixels.image_prior(*args)
        with monkeypatch.context() as m:
            m.setattr(freespace, "non_road_cost", _non_road_cost_before)
            m.setattr(stixels, "smooth_rows", _smooth_rows_before)
            old_prior = stixels.image_prior(*args)
        assert _same(new_prior.depth, old_prior.depth)
        small = cv2.resize(f.image, (512, 288), interpolation=cv2.INTER_AREA)
        cam = f.camera.resized(512, 288)
        horizon = (f.extra["horizon_v"] + 0.5) / (512 / 288) - 0.5
        for h_m in (f.camera.height_m, 3.0):
            new = freespace.non_road_cost(small, cam, horizon, h_m)
            assert _same(new, _non_road_cost_before(small, cam, horizon, h_m))


@pytest.mark.parametrize("h, w", [(1, 1), (2, 3), (40, 57), (96, 160)])
def test_non_road_cost_on_synthetic_frames_is_bit_identical(h, w, square_camera):
    rng = np.random.default_rng(h * w)
    cam = square_camera.resized(w, h)
    img = rng.integers(0, 255, (h, w, 3), dtype=np.uint8)
    img[h // 2 :] = (rng.normal(110, 6, (h - h // 2, w, 3))).clip(0, 255).astype(np.uint8)
    for horizon in (h * 0.3, -2.0, h + 1.0):  # the last: no road sample, all 1
        new = freespace.non_road_cost(img, cam, horizon, 1.5)
        assert _same(new, _non_road_cost_before(img, cam, horizon, 1.5))


@pytest.mark.parametrize("h, w", [(1, 1), (1, 2), (3, 17), (13, 101), (64, 257)])
def test_smooth_rows_is_bit_identical(h, w):
    rng = np.random.default_rng(h + w)
    values = rng.random((h, w)).astype(np.float32)
    weight = (rng.random((h, w)) < 0.4).astype(np.float32) * rng.random((h, w), np.float32)
    guides = (
        rng.integers(0, 255, (h, w, 3), dtype=np.uint8),
        rng.random((h, w, 3)),
        rng.random((h, w)),
    )
    for guide in guides:
        for sigma_s, sigma_r in ((38.0, 0.3), (2.0, 0.05)):
            new = rowfilter.smooth_rows(values, weight, guide, sigma_s, sigma_r)
            old = _smooth_rows_before(values, weight, guide, sigma_s, sigma_r)
            assert new.dtype == old.dtype and new.shape == old.shape
            assert np.array_equal(new, old, equal_nan=True)


@pytest.mark.parametrize("op", ["open", "close", "mean"])
@pytest.mark.parametrize("vertical", [False, True])
def test_filter_rows_is_bit_identical(op, vertical):
    """Line lengths growing down the frame (as on a road), random ones, and a frame of one
    row; uint8 RGB and float32 planes."""
    rng = np.random.default_rng(3)
    for h, w in ((1, 9), (7, 13), (61, 97), (288, 512)):
        images = (
            rng.integers(0, 255, (h, w, 3), dtype=np.uint8),
            rng.random((h, w), dtype=np.float32),
        )
        profiles = (
            np.linspace(0.0, 40.0, h),
            rng.uniform(0.0, 25.0, h),
            np.full(h, 7.2),
        )
        for img in images:
            for sizes in profiles:
                new = freespace.filter_rows(img, sizes, op, vertical)
                assert _same(new, _filter_rows_before(img, sizes, op, vertical))


@pytest.mark.parametrize("h, w", [(1, 1), (2, 3), (61, 97), (288, 512)])
def test_road_features_are_bit_identical(h, w):
    rng = np.random.default_rng(w)
    img = rng.integers(0, 255, (h, w, 3), dtype=np.uint8)
    new, old = freespace.road_features(img), _road_features_before(img)
    assert all(_same(a, b) for a, b in zip(new, old, strict=True))
    assert new[0].shape == (h, w, 2)
