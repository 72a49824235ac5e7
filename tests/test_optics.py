"""The camera that sees the drops (issue 28): a dash camera's lens per frame (or per variant),
its focus at the hyperfocal distance, the drops' and streaks' blur following it, replay and
older shards."""

from __future__ import annotations

import json
from dataclasses import replace

import h5py
import numpy as np
import pytest

from weathergen.camera import kitti_like
from weathergen.datasets.demo import DemoDataset
from weathergen.effects.compose import FrameRenderer, render_variant
from weathergen.pipeline import SynthConfig, run
from weathergen.sampling import (
    OPTICS_FIELDS,
    OpticsParams,
    SamplingConfig,
    from_row,
    sample_variants,
    to_row,
)
from weathergen.sequences import SequenceConfig, replay
from weathergen.shards import ShardError, check_schema, open_shards, seal_file, verify

CAMERA = kitti_like(1024, 512)
SEEDS = range(400)


def pitch_m(cam) -> float:
    """The pixel pitch (m) the camera's intrinsics imply: focal length over focal length in px."""
    return cam.focal_length_mm * 1e-3 / np.sqrt(cam.fx * cam.fy)


def thin_lens_coc_m(f: float, n: float, focus: float, z: float) -> float:
    """Blur-circle diameter on the sensor (m) of a point at z (m), thin lens f (m) at f/n
    focused at ``focus`` (m): the image of z lies at v = f z / (z - f), that of the focus at
    v_f = f focus / (focus - f); the aperture f / n spreads it over c = (f / n) |v - v_f| / v."""
    v = f * z / (z - f)
    v_f = f * focus / (focus - f)
    return (f / n) * abs(v - v_f) / v


@pytest.mark.parametrize("lens", ["frame", "variant"])
def test_f_numbers_are_drawn_in_the_dash_camera_range_log_uniformly(lens):
    cfg = SamplingConfig(lens=lens)
    n = np.array([[vp.optics.f_number for vp in sample_variants(cfg, s, CAMERA)] for s in SEEDS])
    assert n.min() >= 1.6 and n.max() <= 2.8
    assert n.min() < 1.65 and n.max() > 2.75  # the whole range is used
    # log-uniform: the median is the geometric mean sqrt(1.6 * 2.8) = 2.117 (uniform: 2.2)
    assert abs(np.median(n) - np.sqrt(1.6 * 2.8)) < 0.05
    differ = (n[:, None, :] != n[:, :, None]).sum()
    assert differ == (0 if lens == "frame" else n.shape[0] * 12)  # 1 or 4 lenses per frame
    flat = SamplingConfig(f_number_log=False)
    u = np.array([vp.optics.f_number for s in SEEDS for vp in sample_variants(flat, s, CAMERA)])
    assert abs(np.median(u) - 2.2) < 0.05 and u.min() >= 1.6 and u.max() <= 2.8
    with pytest.raises(ValueError, match="f_number"):
        SamplingConfig(f_number=(2.8, 1.6))


def test_the_optics_do_not_change_the_other_draws():
    for seed in (0, 7):
        new = sample_variants(SamplingConfig(), seed, CAMERA)
        old = sample_variants(SamplingConfig(optics="camera"), seed, CAMERA)
        assert [replace(v, optics=None) for v in new] == [replace(v, optics=None) for v in old]
        assert {v.optics for v in old} == {OpticsParams(6.0, 6.0)}  # the camera's own lens


@pytest.mark.parametrize("protocol", ["paper", "all", "drops"])
def test_one_lens_per_frame_is_the_first_per_variant_lens_and_changes_no_other_draw(protocol):
    for seed in (0, 7, 123):
        cfg = SamplingConfig(protocol=protocol, n_variants=3)
        frame = sample_variants(cfg, seed, CAMERA)
        variant = sample_variants(replace(cfg, lens="variant"), seed, CAMERA)
        assert {v.optics for v in frame} == {variant[0].optics}  # one camera takes the frame
        assert len({v.optics for v in variant}) == len(variant)
        assert [replace(v, optics=None) for v in frame] == [
            replace(v, optics=None) for v in variant
        ]
    with pytest.raises(ValueError, match="lens"):
        SamplingConfig(lens="per-pixel")


def test_the_variants_of_a_frame_share_its_lens_layers(frame):
    """One lens per frame: the paper's 4 variants blur 2 rain layers (one per rain draw) and
    defocus one drop layer, not 4 of each; the renders equal a per-variant renderer's."""
    renderer = FrameRenderer(frame.image, frame.depth, frame.camera, refine_haze=False)
    variants = sample_variants(SamplingConfig(), 5, frame.camera)
    images = [renderer.render(vp)[0] for vp in variants]
    assert len(renderer._rain) == 2 and len(renderer._focused) == 1
    for vp, img in zip(variants, images, strict=True):
        alone = FrameRenderer(frame.image, frame.depth, frame.camera, refine_haze=False)
        assert np.array_equal(alone.render(vp)[0], img)


def test_a_per_variant_lens_run_stores_its_config_as_runs_before_the_setting(tmp_path):
    old = SynthConfig(dataset="demo", sampling=SamplingConfig(lens="variant"))
    assert "lens" not in json.loads(old.to_json())["sampling"]  # what those runs stored
    new = json.loads(SynthConfig(dataset="demo").to_json())["sampling"]
    assert new["lens"] == "frame"
    out = synth(tmp_path / "run", lens="variant")
    assert synth(out, lens="variant") == out  # resumes: the same configuration
    with pytest.raises(ShardError, match="different configuration"):
        synth(out)  # a per-frame-lens run does not mix into it


def test_focus_is_the_hyperfocal_distance_of_a_two_pixel_circle_of_confusion():
    f = CAMERA.focal_length_mm * 1e-3
    # the acceptable circle of confusion: 2 pixel pitches of a 1920 px wide sensor that sees
    # the frame's field of view: the sensor is 1024 px x f / fx wide
    c = 2.0 * (1024 * f / CAMERA.fx) / 1920
    exact = SamplingConfig(focus_jitter=(1.0, 1.0))
    for seed in range(20):
        for vp in sample_variants(exact, seed, CAMERA):
            n = vp.optics.f_number
            assert vp.optics.focus_m == pytest.approx(f * f / (n * c) + f, rel=1e-12)
    ratios = [
        vp.optics.focus_m / (f * f / (vp.optics.f_number * c) + f)
        for seed in SEEDS
        for vp in sample_variants(SamplingConfig(), seed, CAMERA)
    ]
    assert 0.8 <= min(ratios) < 0.82 and 1.23 < max(ratios) <= 1.25  # the default jitter
    # the same lens whatever size the frame is rendered at (the sensor does not change)
    small = sample_variants(SamplingConfig(), 5, kitti_like(256, 128))
    for a, b in zip(small, sample_variants(SamplingConfig(), 5, CAMERA), strict=True):
        assert a.optics.f_number == b.optics.f_number
        assert a.optics.focus_m == pytest.approx(b.optics.focus_m, rel=1e-12)


@pytest.fixture(scope="module")
def frame():
    return DemoDataset("test", (256, 128), n_frames=1).load(0)


def test_the_drop_blur_is_the_thin_lens_circle_of_confusion_at_the_glass(frame):
    cam = frame.camera
    renderer = FrameRenderer(frame.image, frame.depth, cam, refine_haze=False)
    f = cam.focal_length_mm * 1e-3
    ratios = []
    for seed in range(6):
        for vp in sample_variants(SamplingConfig(), seed, cam):
            layer = renderer.drop_layer(vp.drops, vp.optics)
            o, m = vp.optics, vp.drops.glass_distance_m
            coc_px = thin_lens_coc_m(f, o.f_number, o.focus_m, m) / pitch_m(cam)
            # a uniform disc of diameter c has per-axis standard deviation c / 4
            assert layer.blur_sigma_px == pytest.approx(coc_px / 4.0, rel=1e-9)
            old = renderer.drop_layer(vp.drops, OpticsParams(6.0, 6.0)).blur_sigma_px
            f6 = thin_lens_coc_m(f, 6.0, 6.0, m) / pitch_m(cam) / 4.0
            assert old == pytest.approx(f6, rel=1e-9)
            ratios.append(layer.blur_sigma_px / old)
    # the dash camera's drops are softer than the f/6, 6 m camera's: 6 / N (1/M - 1/H) /
    # (1/M - 1/6) is 1.5 at the least (f/2.8, M = 0.4 m, H = 1.2 m) and ~3 for near glass
    assert min(ratios) > 1.4 and np.median(ratios) > 2.0, ratios


def test_the_renderer_sees_through_the_sampled_lens(frame):
    cam = frame.camera  # f/6 focused at 6 m
    # heavy rain, drops, haze through a fast sampled lens (at 256 x 128 an f/2.4 drop blur is
    # a third of a pixel, too little to tell from f/6 by eye)
    fast = (sample_variants(SamplingConfig(), s, cam)[3] for s in range(100))
    vp = next(v for v in fast if v.optics.f_number < 2.0)
    renderer = FrameRenderer(frame.image, frame.depth, cam, refine_haze=False)
    img = renderer.render(vp)[0]
    lens = cam.with_optics(vp.optics.f_number, vp.optics.focus_m)
    same = FrameRenderer(frame.image, frame.depth, lens, refine_haze=False)
    # the variant's lens applied to the frame camera = a camera built with that lens
    assert np.array_equal(img, same.render(replace(vp, optics=None))[0])
    crisp = renderer.render(replace(vp, optics=OpticsParams(6.0, 6.0)))[0]
    assert np.array_equal(crisp, renderer.render(replace(vp, optics=None))[0])
    changed = np.abs(img.astype(int) - crisp.astype(int)).max(axis=2) > 8
    assert changed.mean() > 0.005, changed.mean()  # the drops (and streaks) look different
    # both layers follow the lens: the streaks' blur and the drops' defocus
    rain_dash, rain_f6 = renderer.rain(vp.rain, vp.optics)[0], renderer.rain(vp.rain)[0]
    assert not np.array_equal(rain_dash, rain_f6)
    drops_dash = renderer.drop_layer(vp.drops, vp.optics)
    assert drops_dash.blur_sigma_px > 2 * renderer.drop_layer(vp.drops).blur_sigma_px


def test_rows_record_the_lens_and_replay_bit_for_bit(frame):
    renderer = FrameRenderer(frame.image, frame.depth, frame.camera)
    for vp in sample_variants(SamplingConfig(protocol="all", n_variants=3), 11, frame.camera):
        img, stats = renderer.render(vp)
        row = to_row(vp, 0, stats["n_streaks"])
        assert (row["f_number"], row["focus_m"]) == (vp.optics.f_number, vp.optics.focus_m)
        back = from_row(row)
        assert back == vp
        assert np.array_equal(render_variant(frame.image, frame.depth, frame.camera, back), img)


def synth(out, sequences=None, **sampling):
    cfg = SynthConfig(
        dataset="demo",
        size=(128, 64),
        shard_size=2,
        compression="lz4",
        refine_haze=False,
        splits=("test",),
        dataset_options={"n_frames": 2, "drive_frames": 2},
        sampling=SamplingConfig(**sampling),
        sequences=sequences,
    )
    run(cfg, out, progress=False)
    return out


def test_shards_replay_every_variant_through_its_stored_lens(tmp_path):
    s = open_shards(synth(tmp_path / "new"))
    p = s.params()
    assert np.all((p["f_number"] >= 1.6) & (p["f_number"] <= 2.8))
    lenses = p[["clean_index", "f_number", "focus_m"]].tolist()
    assert len(set(lenses)) == len(set(p["clean_index"].tolist())) > 1  # a lens per frame
    for i in range(len(s)):
        sample, camera = s.sample(i), s.camera(i)
        assert (camera.f_number, camera.focus_m) == (p["f_number"][i], p["focus_m"][i])
        vp = from_row(sample["params"])
        # the shard's own camera (f/6, 6 m) with the row's lens, as a user would replay it
        plain = replace(camera, f_number=6.0, focus_m=6.0)
        img = FrameRenderer(sample["clean"], sample["depth"], plain, False).render(vp)[0]
        assert np.array_equal(img, sample["degraded"]), i


def strip_optics(folder, version: str) -> None:
    """Make the shards of ``folder`` look as written before the optics: params without them."""
    for path in sorted(folder.glob("*.h5")):
        with h5py.File(path, "r+") as f:
            rows = f["params"][:]
            names = [n for n in rows.dtype.names if n not in OPTICS_FIELDS]
            old = np.zeros(rows.shape, np.dtype([(n, rows.dtype[n]) for n in names]))
            for n in names:
                old[n] = rows[n]
            del f["params"]
            f.create_dataset("params", data=old, maxshape=(None,), chunks=(256,), fletcher32=True)
            f.attrs["format_version"] = version
        seal_file(path)


@pytest.mark.parametrize("version", ["1.3", "1.4"])
def test_older_shards_without_the_lens_read_and_replay_with_f6_at_6m(tmp_path, version):
    """1.3: a run without sequences; 1.4: one with (as those versions were written)."""
    sequences = SequenceConfig() if version == "1.4" else None
    # rendered as before: f/6 focused at 6 m
    out = synth(tmp_path / "old", sequences, optics="camera")
    strip_optics(out, version)
    assert verify(out) == []
    s = open_shards(out)
    p = s.params()
    assert p.dtype.names[-2:] == OPTICS_FIELDS
    assert set(p["f_number"].tolist()) == {6.0} and set(p["focus_m"].tolist()) == {6.0}
    with h5py.File(next(out.glob("*.h5")), "r") as f:
        raw = f["params"][0]
    assert from_row(raw).optics is None  # the camera's own lens
    for i in range(len(s)):
        sample, camera = s.sample(i), s.camera(i)
        assert (camera.f_number, camera.focus_m) == (6.0, 6.0)
        if sequences is None:
            vp, drops = from_row(sample["params"]), None
        else:
            fw = replay(sample["params"], s.sequence(i)["row"], camera)
            vp, drops = fw.params, fw.drops
        assert vp.optics == OpticsParams(6.0, 6.0)
        img = FrameRenderer(sample["clean"], sample["depth"], camera, False).render(vp, drops)[0]
        assert np.array_equal(img, sample["degraded"]), i
    s.close()
    # a shard that says 1.5 must have the fields
    path = next(out.glob("*.h5"))
    with h5py.File(path, "r+") as f:
        f.attrs["format_version"] = "1.5"
    seal_file(path)
    assert check_schema(path) == [f"{path}: 'params' lacks fields of the parameter table"]


def test_a_render_sees_through_f2_at_the_hyperfocal_distance_unless_told():
    from weathergen.render import PRESETS, RenderError, variant_of
    from weathergen.sampling import acceptable_coc_m

    f = CAMERA.focal_length_mm * 1e-3
    c = 2.0 * (1024 * f / CAMERA.fx) / 1920
    vp = variant_of(PRESETS["rain"], 0, CAMERA)
    assert vp.optics == OpticsParams(2.0, pytest.approx(f * f / (2.0 * c) + f, rel=1e-12))
    assert acceptable_coc_m(SamplingConfig(), CAMERA) == pytest.approx(c, rel=1e-12)
    given = replace(PRESETS["rain"], f_number=2.8, focus_m=3.0)
    assert variant_of(given, 0, CAMERA).optics == OpticsParams(2.8, 3.0)
    with pytest.raises(RenderError, match="--focus 0.004 m"):
        variant_of(replace(given, focus_m=0.004), 0, CAMERA)
