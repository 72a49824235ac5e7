"""A learned monocular depth model (weathergen/depth/learned.py, ``synth --depth-model``).

The networks are tiny ONNX graphs built here with ``onnx.helper``: their output is a ramp down
the rows of the input they were fed (0, 1, 2, ... at the model's size, for any image), which is
affine in the flat road's inverse depth, so a ``relative`` fit to the prior's road is exact.
The alignment is checked on a real KITTI frame against its LiDAR returns (integration).

Measured (512 x 256, drive unknownA, frame 0; ground = the flat road at the prior's horizon on
the LiDAR's ground points): relative, pred = 7 / z + 0.2 -> 1.6 % median error over the
returns; metric, pred = 1.3 z -> 1.7 %. Frames 10, 15, 19: 0.9-1.1 % and 0.8-2.1 %; frame 5,
whose image horizon is ~4 rows off the LiDAR ground's, 4.3 % and 6.5 %.
"""

from __future__ import annotations

import pickle
import shutil
from pathlib import Path

import numpy as np
import onnx
import pytest
from click.testing import CliRunner
from onnx import TensorProto, helper

from tests.conftest import shared_data
from weathergen.cli import main
from weathergen.datasets.base import DatasetError
from weathergen.datasets.demo import DemoDataset
from weathergen.datasets.folder import FolderDataset
from weathergen.depth import learned
from weathergen.depth.ground import road_depth_rows
from weathergen.depth.learned import (
    AlignmentError,
    DepthModel,
    align_to_ground,
    load_depth_model,
    model_input_size,
    output_to_map,
    preprocess,
    row_weights,
)
from weathergen.depth.monocular import monocular_depth
from weathergen.depth.sky import sky_mask
from weathergen.depth.stixels import image_prior
from weathergen.imageio import write_png
from weathergen.shards import depth_record_row, open_shards

KITTI = shared_data() / "kitti_raw"
DRIVE_A = "2011_09_26/2011_09_26_drive_unknownA_sync"
needs_kitti = pytest.mark.skipif(not KITTI.is_dir(), reason=f"KITTI sample not found at {KITTI}")


def tiny_depth_onnx(
    path: Path, shape: tuple = ("N", 3, "H", "W"), squeeze: bool = False, channels: int = 3
) -> str:
    """Save an ONNX network whose output (N, 1, H, W), or (N, H, W) with ``squeeze``, is the
    row index of its input (0 .. H - 1 in every column) plus 0 x the input's channel mean."""
    shape = (shape[0], channels, *shape[2:])
    x = helper.make_tensor_value_info("image", TensorProto.FLOAT, list(shape))
    out = [shape[0], shape[2], shape[3]] if squeeze else [shape[0], 1, shape[2], shape[3]]
    y = helper.make_tensor_value_info("depth", TensorProto.FLOAT, out)
    nodes = [
        helper.make_node("Shape", ["image"], ["shp"]),
        helper.make_node("Gather", ["shp", "two"], ["h"], axis=0),
        helper.make_node("Cast", ["h"], ["hf"], to=TensorProto.FLOAT),
        helper.make_node("Range", ["zero", "hf", "one"], ["rows"]),
        helper.make_node("Reshape", ["rows", "col"], ["ramp"]),
        helper.make_node("ReduceMean", ["image", "axes1"], ["m"], keepdims=1),
        helper.make_node("Mul", ["m", "zero"], ["m0"]),
        helper.make_node("Add", ["m0", "ramp"], ["d4"]),
        helper.make_node(
            "Squeeze" if squeeze else "Identity", ["d4", "axes1"][: 1 + squeeze], ["depth"]
        ),
    ]
    inits = [
        helper.make_tensor("two", TensorProto.INT64, [], [2]),
        helper.make_tensor("zero", TensorProto.FLOAT, [], [0.0]),
        helper.make_tensor("one", TensorProto.FLOAT, [], [1.0]),
        helper.make_tensor("col", TensorProto.INT64, [4], [1, 1, -1, 1]),
        helper.make_tensor("axes1", TensorProto.INT64, [1], [1]),
    ]
    graph = helper.make_graph(nodes, "tiny_depth", [x], [y], inits)
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 18)])
    onnx.checker.check_model(model)
    onnx.save(model, str(path))
    return str(path)


@pytest.fixture(scope="module")
def dynamic_model(tmp_path_factory) -> str:
    return tiny_depth_onnx(tmp_path_factory.mktemp("onnx") / "dynamic.onnx")


@pytest.fixture(scope="module")
def static_model(tmp_path_factory) -> str:
    path = tmp_path_factory.mktemp("onnx") / "static.onnx"
    return tiny_depth_onnx(path, (1, 3, 32, 48), squeeze=True)


@pytest.fixture(scope="module")
def demo_frame():
    return DemoDataset("test", size=(160, 96)).load(0)


# Loading and resizing.


def test_input_size_static_and_dynamic():
    assert model_input_size([1, 3, 32, 48], 96, 160) == (32, 48)
    assert model_input_size(["N", 3, "H", "W"], 96, 160) == (98, 154)  # multiples of 14
    assert model_input_size([None, 3, None, None], 5, 700) == (14, 700)  # at least one patch
    assert model_input_size([1, 3, 518, "W"], 96, 160) == (518, 154)


def test_preprocess_is_imagenet_normalised_rgb():
    mean = np.array([0.485, 0.456, 0.406]) * 255
    image = np.broadcast_to(np.round(mean).astype(np.uint8), (20, 30, 3)).copy()
    image[0, 0] = 255
    x = preprocess(image, (28, 42))
    assert x.shape == (1, 3, 28, 42) and x.dtype == np.float32
    assert np.abs(x[0, :, 10:, 10:]).max() < 0.01  # the mean maps to 0
    y = preprocess(image, (20, 30))
    np.testing.assert_allclose(
        y[0, :, 0, 0], (1 - np.array([0.485, 0.456, 0.406])) / [0.229, 0.224, 0.225], rtol=1e-5
    )


def test_output_to_map_shapes():
    ramp = np.arange(4 * 6, dtype=np.float32).reshape(4, 6)
    np.testing.assert_array_equal(output_to_map(ramp[None], (4, 6)), ramp)
    np.testing.assert_array_equal(output_to_map(ramp[None, None], (4, 6)), ramp)
    assert output_to_map(ramp[None], (8, 12)).shape == (8, 12)
    with pytest.raises(ValueError, match="expected"):
        output_to_map(np.zeros((1, 2, 4, 6), np.float32), (4, 6))


@pytest.mark.parametrize("which", ["dynamic", "static"])
def test_predict_resizes_to_the_model_and_back(which, dynamic_model, static_model, demo_frame):
    model = load_depth_model(dynamic_model if which == "dynamic" else static_model)
    h_model = {"dynamic": 98, "static": 32}[which]
    assert model.input_size(96, 160)[0] == h_model
    out = model.predict(demo_frame.image)
    assert out.shape == (96, 160) and out.dtype == np.float32
    # the ramp 0 .. h_model - 1, bilinear with half-pixel centres back to 96 rows
    v = np.arange(5, 90)
    np.testing.assert_allclose(out[v, 7], (v + 0.5) * h_model / 96 - 0.5, atol=1e-3)
    assert np.ptp(out, axis=1).max() < 1e-4  # the same in every column


def test_pool_workers_open_sessions_with_one_thread(static_model, tmp_path):
    """synth's pool workers set one intra-op thread (as for OpenCV): N workers with a model do
    not each run onnxruntime on every core."""
    import weathergen.pipeline as pipeline

    fresh = tmp_path / "fresh.onnx"  # not yet opened in this process
    shutil.copyfile(static_model, fresh)
    saved = list(learned._THREADS)
    try:
        pipeline._init_worker(None)
        session = DepthModel(fresh).session()
        assert session.get_session_options().intra_op_num_threads == 1
    finally:
        learned._THREADS[:] = saved


def test_broken_files_name_the_file(tmp_path, static_model):
    bad = tmp_path / "broken.onnx"
    bad.write_bytes(b"this is not a protobuf")
    with pytest.raises(DatasetError, match="broken.onnx: not a loadable ONNX model"):
        load_depth_model(bad)
    grey = tiny_depth_onnx(tmp_path / "grey.onnx", (1, 1, 32, 48), channels=1)
    with pytest.raises(DatasetError, match="grey.onnx: expected one N x 3 x H x W image"):
        load_depth_model(grey)
    with pytest.raises(DatasetError, match="missing.onnx: depth model file not found"):
        load_depth_model(tmp_path / "missing.onnx")
    with pytest.raises(ValueError, match="kind must be one of relative, metric"):
        DepthModel(static_model, "disparity")


def test_model_and_dataset_pickle_without_the_session(tmp_path, static_model, demo_frame):
    model = load_depth_model(static_model, "metric")
    blob = pickle.dumps(model)
    assert len(blob) < 500  # the path and kind, not the session
    again = pickle.loads(blob)
    assert again.kind == "metric" and again.path == str(Path(static_model).resolve())
    np.testing.assert_array_equal(again.predict(demo_frame.image), model.predict(demo_frame.image))
    write_png(tmp_path / "a.png", demo_frame.image)
    ds = FolderDataset(tmp_path, size=(160, 96), depth_model=static_model)
    assert pickle.loads(pickle.dumps(ds)).load(0).extra["depth_source"] == "model"


# Alignment, with the prior (demo frame) and on a synthetic flat road.


def test_model_depth_keeps_the_sky_and_the_road(demo_frame, static_model, dynamic_model):
    f = demo_frame
    prior_depth, prior_rec = monocular_depth(f.image, f.camera, f.camera.height_m)
    prior = image_prior(f.image, f.camera, f.camera.height_m, sky=sky_mask(f.image))
    for path in (static_model, dynamic_model):
        depth, rec = monocular_depth(f.image, f.camera, f.camera.height_m, model=DepthModel(path))
        assert rec["depth_source"] == "model" and rec["depth_model_kind"] == "relative"
        assert rec["horizon_v"] == prior_rec["horizon_v"]
        assert depth.dtype == np.float32 and depth.shape == (96, 160)
        sky = np.isinf(prior_depth)
        assert sky.mean() > 0.05
        np.testing.assert_array_equal(np.isinf(depth), sky)  # the sky stays far, only it
        assert np.isfinite(depth[~sky]).all() and (depth[~sky] > 0).all()
        # the ramp is affine in the flat road's inverse depth: the road is the prior's
        assert rec["depth_model_residual"] < 1e-3 and rec["depth_model_scale"] > 0
        road = prior.road & ~sky
        road[-2:] = False  # the bottom rows: bilinear resizing clamps the ramp there
        assert road.sum() > 1000
        np.testing.assert_allclose(depth[road], prior_depth[road], rtol=1e-3)


def test_model_depth_is_far_only_on_the_prior_sky(demo_frame, static_model):
    """A sky mask that reaches below the horizon (the shiny back of a car) does not make the
    model's depth far there: the prior keeps the sky above the horizon, and so does the model."""
    f = demo_frame
    sky = sky_mask(f.image)
    horizon = image_prior(f.image, f.camera, f.camera.height_m, sky=sky).horizon_v
    below = np.zeros_like(sky)
    below[int(horizon) + 10 : int(horizon) + 20, 40:60] = True
    depth, rec = monocular_depth(
        f.image, f.camera, f.camera.height_m, sky=sky | below, model=DepthModel(static_model)
    )
    assert rec["depth_source"] == "model"
    assert np.isfinite(depth[below]).all()
    rows = np.arange(depth.shape[0])[:, None]
    assert np.isfinite(depth[np.broadcast_to(rows > horizon, depth.shape)]).all()


def test_a_fit_that_explains_nothing_of_the_road_is_refused(monkeypatch):
    """The share of the road's row-to-row change of log depth a fit explains: 1 for the
    right depth, ~0 for one that came out flat (on the shared KITTI drive a near car taken for
    road pulled the robust line level: the whole frame at ~7 m, explaining -7 %); below half,
    align_to_ground refuses the fit."""
    z, road, sky = flat_road()
    rows = np.nonzero(road)[0]
    logz = np.log(z[road])
    assert learned.explained_share(logz, logz, rows) == pytest.approx(1.0)
    flat = np.full_like(logz, np.log(7.0))
    assert learned.explained_share(flat, logz, rows) < 0.0  # worse than the rows' mean
    _, fit = align_to_ground(3.0 / z + 0.5, "relative", z, road, sky)
    assert fit["depth_model_scale"] == pytest.approx(1 / 3, rel=1e-3)
    monkeypatch.setattr(learned, "explained_share", lambda *a: 0.2)
    with pytest.raises(AlignmentError, match="explains 20% of the road's change of log depth"):
        align_to_ground(3.0 / z + 0.5, "relative", z, road, sky)


def flat_road(h: int = 120, w: int = 200, fy: float = 150.0, horizon: float = 40.0):
    """Flat-road depth (metres, camera 1.5 m up), its road mask (every pixel below the
    horizon) and a sky mask (the rows above it)."""
    z = np.repeat(road_depth_rows(fy, h, horizon, 1.5, np.inf)[:, None], w, axis=1)
    road = np.isfinite(z)
    return z, road, ~road


def test_relative_fit_recovers_scale_and_shift_despite_outliers():
    z, road, sky = flat_road()
    s, t = 0.02, -0.004  # 1/z = s pred + t
    pred = (1.0 / z - t) / s
    pred[sky] = 1e6  # whatever the network says there, the sky stays far
    rng = np.random.default_rng(0)
    bad = road & (rng.random(z.shape) < 0.3)  # 30 % of the road: a car, a shadow
    pred[bad] *= rng.uniform(0.3, 3.0, bad.sum())
    depth, fit = align_to_ground(pred, "relative", z, road, sky)
    assert fit["depth_model_scale"] == pytest.approx(s, rel=1e-3)
    assert fit["depth_model_shift"] == pytest.approx(t, rel=1e-2)
    assert fit["depth_model_residual"] < 1e-3
    good = road & ~bad
    np.testing.assert_allclose(depth[good], np.minimum(z[good], 200.0), rtol=1e-3)
    assert np.isinf(depth[sky]).all() and np.isfinite(depth[road]).all()
    assert depth[road].max() <= 200.0


def test_relative_fit_weights_rows_not_pixels():
    # a road 6 px wide on the far rows and 200 px on the 20 nearest, which the network reads
    # twice as far: per pixel the near rows win 8:1, per row the far 59:20
    z, road, sky = flat_road()
    rows = np.arange(z.shape[0])[:, None]
    near = rows >= 100
    road &= near | (np.abs(np.arange(z.shape[1]) - 100) < 3)[None, :]
    assert (road & near).sum() > 8 * (road & ~near).sum()
    pred = np.where(near, 0.5 / z, 1.0 / z)
    _, fit = align_to_ground(pred, "relative", z, road, sky)
    assert fit["depth_model_scale"] == pytest.approx(1.0, rel=1e-3)  # per pixel: 2
    assert abs(fit["depth_model_shift"]) < 1e-4
    w = row_weights(road)
    assert w.sum() == pytest.approx(road.any(axis=1).sum())


def test_metric_fit_is_a_scale():
    z, road, sky = flat_road()
    pred = np.where(road, z / 2.5, -1.0)
    pred[60, :50] = np.nan  # a broken output pixel: far, finite
    depth, fit = align_to_ground(pred, "metric", z, road, sky)
    assert fit["depth_model_scale"] == pytest.approx(2.5, rel=1e-6)
    assert fit["depth_model_shift"] == 0.0 and fit["depth_model_kind"] == "metric"
    ok = road & np.isfinite(pred)
    np.testing.assert_allclose(depth[ok], np.minimum(z[ok], 200.0), rtol=1e-5)
    assert (depth[60, :50] == 200.0).all() and np.isinf(depth[sky]).all()


def test_too_little_road_raises_and_monocular_depth_falls_back(demo_frame, static_model):
    z, road, sky = flat_road()
    few = road & (np.arange(z.shape[1]) < 1)[None, :]  # one column: 79 pixels
    with pytest.raises(AlignmentError, match="too few road pixels .*79 on 79 rows"):
        align_to_ground(1.0 / z, "relative", z, few, sky)
    with pytest.raises(AlignmentError, match="scale .* is not positive"):
        align_to_ground(-1.0 / z, "relative", z, road, sky)  # decreasing with nearness

    class Upside(DepthModel):  # a network that reads far as near: no positive fit
        def predict(self, image):
            return -super().predict(image)

    f = demo_frame
    prior_depth, _ = monocular_depth(f.image, f.camera, f.camera.height_m)
    depth, rec = monocular_depth(f.image, f.camera, f.camera.height_m, model=Upside(static_model))
    assert rec["depth_source"] == "prior" and "not positive" in rec["depth_model_error"]
    assert rec["depth_model_fallback"] == "scale"  # the word the shards keep
    assert depth_record_row(rec)["depth_model_fallback"][0] == b"scale"
    assert np.isnan(rec["depth_model_scale"]) and rec["depth_model_kind"] == "relative"
    np.testing.assert_array_equal(depth, prior_depth)


# The alignment on real KITTI: the LiDAR-completed depth as a model's output.


def lidar_ground(sparse: np.ndarray, fx: float, fy: float, cx: float, cy: float) -> np.ndarray:
    """The LiDAR returns within 0.2 m of the ground plane (fitted to the returns 1.25-2.05 m
    below the camera and nearer than 40 m, twice refitted on the inliers within 0.1 m)."""
    h, w = sparse.shape
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    z = sparse.astype(np.float64)
    xyz1 = np.stack([(u - cx) * z / fx, z, np.ones_like(z)], axis=-1)
    y = (v - cy) * z / fy  # down
    cand = (sparse > 0) & (np.abs(y - 1.65) < 0.4) & (sparse < 40)
    a, b = xyz1[cand], y[cand]
    coef = np.linalg.lstsq(a, b, rcond=None)[0]
    for _ in range(2):
        keep = np.abs(a @ coef - b) < 0.1
        coef = np.linalg.lstsq(a[keep], b[keep], rcond=None)[0]
    return (sparse > 0) & (np.abs(xyz1 @ coef - y) < 0.2)


@pytest.fixture(scope="module")
def kitti_frame(tmp_path_factory):
    from weathergen.datasets.kitti import KittiDataset
    from weathergen.depth.lidar import densify

    split = tmp_path_factory.mktemp("kitti") / "split.txt"
    split.write_text(f"{DRIVE_A} 0 l\n")
    f = KittiDataset(KITTI, str(split), size=(512, 256)).load(0)
    sky = sky_mask(f.image, f.depth_gt)
    dense = densify(f.depth_gt, max_depth_m=120.0, sky=sky)
    prior = image_prior(f.image, f.camera, 1.65, sky=sky)
    c = f.camera
    road = lidar_ground(f.depth_gt, c.fx, c.fy, c.cx, c.cy) & (
        np.arange(256)[:, None] > prior.horizon_v
    )
    flat = road_depth_rows(c.fy, 256, prior.horizon_v, 1.65, np.inf)
    ground = np.repeat(flat[:, None], 512, axis=1)
    return f.depth_gt, dense, road, ground, np.isinf(dense)


def median_error(depth: np.ndarray, sparse: np.ndarray) -> float:
    gt = sparse > 0
    return float(np.median(np.abs(depth[gt] - sparse[gt]) / sparse[gt]))


@pytest.mark.integration
@needs_kitti
def test_kitti_relative_alignment_recovers_metres(kitti_frame):
    sparse, dense, road, ground, sky = kitti_frame
    assert road.sum() > 2000  # ground returns, on ~70 rows
    a, b = 7.0, 0.2  # pred = a / z + b: affine-invariant inverse depth
    pred = np.where(sky, 0.0, a / dense + b)
    depth, fit = align_to_ground(pred, "relative", ground, road, sky)
    assert median_error(depth, sparse) < 0.05  # measured 1.6 %
    assert fit["depth_model_scale"] == pytest.approx(1 / a, rel=0.05)
    # 1/m: the flat road's horizon is ~1 row off the LiDAR ground's (1 row = 1 / (f_y h))
    assert fit["depth_model_shift"] == pytest.approx(-b / a, abs=0.005)
    assert fit["depth_model_residual"] < 0.05
    assert np.isinf(depth[sky]).all() and np.isfinite(depth[~sky]).all()


@pytest.mark.integration
@needs_kitti
def test_kitti_metric_alignment_recovers_metres(kitti_frame):
    sparse, dense, road, ground, sky = kitti_frame
    pred = np.where(sky, 1e4, 1.3 * dense)  # a metric model on a camera 1.3 x off
    depth, fit = align_to_ground(pred, "metric", ground, road, sky)
    assert median_error(depth, sparse) < 0.05  # measured 1.7 %
    assert fit["depth_model_scale"] == pytest.approx(1 / 1.3, rel=0.05)
    assert fit["depth_model_shift"] == 0.0
    assert np.isinf(depth[sky]).all() and np.isfinite(depth[~sky]).all()


# The command line.


@pytest.fixture
def image_folder(tmp_path):
    root = tmp_path / "images"
    root.mkdir()
    for i in range(2):
        write_png(root / f"frame{i}.png", DemoDataset("test", size=(160, 96)).load(i).image)
    return root


def test_cli_folder_with_a_depth_model(tmp_path, image_folder, dynamic_model):
    out = tmp_path / "shards"
    args = ["synth", "--dataset", "folder", "--root", str(image_folder), "--out", str(out)]
    args += ["--depth-model", dynamic_model, "--size", "160x96", "--quiet", "--horizon", "0.42"]
    r = CliRunner().invoke(main, args)
    assert r.exit_code == 0, r.output
    assert "wrote 1 shards" in r.output
    records = open_shards(out).depth_records()
    assert len(records) == 2
    for rec in records:  # what the shards hold, not what an adapter would say
        assert rec["depth_source"] == b"model" and rec["depth_model_kind"] == b"relative"
        assert rec["depth_model_residual"] < 1e-3 and rec["depth_model_scale"] > 0


def test_a_swapped_model_file_cannot_resume_a_run(tmp_path, image_folder, dynamic_model):
    """The model file's SHA-256 is part of the run's configuration: the same command after the
    file under that name changed refuses to add to shards made with the old network."""
    model = tmp_path / "depth.onnx"
    shutil.copyfile(dynamic_model, model)
    out = tmp_path / "shards"
    args = ["synth", "--dataset", "folder", "--root", str(image_folder), "--out", str(out)]
    args += ["--depth-model", str(model), "--size", "160x96", "--quiet"]
    assert CliRunner().invoke(main, args).exit_code == 0
    tiny_depth_onnx(model, ("N", 3, 96, 160))  # another network under the same name
    r = CliRunner().invoke(main, args)
    assert r.exit_code == 1 and "written with a different configuration" in r.stderr
    with pytest.raises(DatasetError, match="depth model file changed"):
        load_depth_model(model, "relative", sha256="0" * 64)


def test_cli_depth_model_errors(tmp_path, image_folder, static_model):
    bad = tmp_path / "bad.onnx"
    bad.write_bytes(b"\x00garbage")
    base = ["synth", "--root", str(image_folder), "--out", str(tmp_path / "o"), "--quiet"]
    r = CliRunner().invoke(main, [*base, "--dataset", "folder", "--depth-model", str(bad)])
    assert r.exit_code == 1
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and "bad.onnx" in lines[0]
    r = CliRunner().invoke(
        main, ["synth", "--out", str(tmp_path / "d"), "--depth-model", static_model]
    )
    assert r.exit_code == 2 and "--depth-model applies to --dataset" in r.output
    r = CliRunner().invoke(main, [*base, "--dataset", "folder", "--depth-model-kind", "metric"])
    assert r.exit_code == 2 and "--depth-model-kind needs --depth-model" in r.output
    for mode in ("stereo", "lidar+stereo"):  # every frame has the pair's depth there
        r = CliRunner().invoke(
            main, [*base, "--dataset", "kitti", "--depth", mode, "--depth-model", static_model]
        )
        assert r.exit_code == 2 and f"--depth {mode} gives every frame" in r.output
    r = CliRunner().invoke(
        main, [*base, "--dataset", "folder", "--depth-model", str(tmp_path / "no.onnx")]
    )
    assert r.exit_code == 2  # click: the file must exist
