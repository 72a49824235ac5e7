"""Sequence-coherent weather (issue 28): drop dynamics, coherence along a sequence, replay of one
frame alone, byte-identical shards whatever the workers, and the shard format 1.4."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import h5py
import numpy as np
import pytest

from weathergen import sequences as seqmod
from weathergen.datasets.demo import DemoDataset, demo_camera
from weathergen.effects import drop_dynamics as dd
from weathergen.effects.compose import FrameRenderer
from weathergen.effects.drops import sample_geometry, visible_glass
from weathergen.pipeline import SynthConfig, run
from weathergen.sampling import SamplingConfig
from weathergen.sequences import SequenceConfig, replay
from weathergen.shards import FORMAT_VERSION, open_shards, verify

SIZE = (96, 48)


def glass(camera, m=0.25, tilt=0.0) -> dd.Glass:
    x0, x1, y0, y1 = visible_glass(camera, m, tilt)
    return dd.Glass((x0, x1), (y0, y1), tilt)


def simulate(state, dyn, g, steps, dt=0.1, seed=7):
    states = [state]
    for k in range(steps):
        state = dd.step(state, dyn, g, dt, np.random.default_rng([seed, k]))
        states.append(state)
    return states


# --- the drop model, written out here independently of the module -------------------------


def expected_slide_speed(radius_m, theta, incline_rad, hysteresis=0.2):
    """Furmidge retention vs weight; de Gennes wedge friction: U in m/s."""
    c = np.cos(theta)
    volume = np.pi * radius_m**3 * (2 - 3 * c + c**3) / (3 * np.sin(theta) ** 3)
    excess = 1000.0 * 9.81 * volume * np.sin(incline_rad) - 0.072 * 2 * radius_m * hysteresis
    return np.maximum(excess, 0.0) / (3 * 10.0 / theta * 1e-3 * 2 * radius_m)


def expected_flux(rate_mm_h, d_min=0.5, d_max=6.0):
    """Drops per m^2 per s: the integral of N(D) v(D), numerically."""
    d = np.linspace(d_min, d_max, 200001)
    lam = 4.1 * rate_mm_h**-0.21
    f = 8000 * np.exp(-lam * d) * (9.65 - 10.3 * np.exp(-0.6 * d))
    return float(np.sum((f[1:] + f[:-1]) / 2 * np.diff(d)))


def test_a_drop_moves_at_most_its_slide_distance_between_frames():
    cam = demo_camera(*SIZE)
    g = glass(cam)
    geom = sample_geometry(cam, np.random.default_rng(1), 80, 0.25, (1.5, 4.0))
    dyn = dd.DropDynamics(rain_rate_mm_h=80.0, exposure=0.05)
    states = simulate(dd.initial_state(geom), dyn, g, 40)
    dt, slid, still = 0.1, 0, 0
    for a, b in zip(states[:-1], states[1:], strict=True):
        speed = expected_slide_speed(a.radius_m, a.contact_angle_rad, np.pi / 2)
        common, ia, ib = np.intersect1d(a.ids, b.ids, return_indices=True)
        same = np.isclose(a.volume_m3[ia], b.volume_m3[ib], rtol=1e-12, atol=0)  # not merged
        ia, ib = ia[same], ib[same]
        move = np.hypot(b.x[ib] - a.x[ia], b.y[ib] - a.y[ia])
        limit = speed[ia] * dt
        assert np.all(move <= limit * (1 + 1e-9) + 1e-15), (move - limit).max()
        assert np.all(b.x[ib] == a.x[ia])  # straight down the glass
        slid += int((move > 0).sum())
        still += int((move == 0).sum())
    assert slid > 0 and still > 0  # both regimes were exercised


def test_the_critical_radius_matches_the_furmidge_criterion():
    theta = np.radians(35.0)
    r = np.linspace(1e-3, 4e-3, 301)
    state = dd.initial_state(dd.DropGeometry(r * 0, r * 0, r, np.full(r.size, theta)))
    cam = demo_camera(*SIZE)
    speed = dd.sliding_speed(state, dd.DropDynamics(10.0), glass(cam))
    r_crit = r[np.argmax(speed > 0)]
    assert 2.3e-3 < r_crit < 2.5e-3  # ~2.4 mm on a vertical glass (module docstring)
    flatter = dd.sliding_speed(state, dd.DropDynamics(10.0), glass(cam, tilt=60.0))
    assert r[np.argmax(flatter > 0)] > r_crit  # an inclined glass holds bigger drops


@pytest.mark.parametrize("rate", [5.0, 60.0])
def test_the_impact_count_follows_the_impact_rate(rate):
    cam = demo_camera(*SIZE)
    g = glass(cam, 0.3)
    dyn = dd.DropDynamics(rain_rate_mm_h=rate, exposure=0.05)
    empty = dd.initial_state(sample_geometry(cam, np.random.default_rng(0), 0, 0.3))
    seconds, dt = 20.0, 0.1
    states = simulate(empty, dyn, g, int(seconds / dt), dt)
    expected = expected_flux(rate) * 0.05 * g.area_m2 * seconds
    assert abs(dd.impact_flux(rate) - expected_flux(rate)) < 1e-6 * expected_flux(rate)
    got = states[-1].impacts
    assert abs(got - expected) < 4 * np.sqrt(expected) + 1, (got, expected)
    # every impact is on the glass until it merges or leaves: the count is impacts less those
    merges = sum(s.stats["merges"] for s in states[1:])
    left = sum(s.stats["left"] for s in states[1:])
    assert len(states[-1]) == got - merges - left


def test_merging_conserves_water_and_the_wiper_clears_the_glass():
    cam = demo_camera(*SIZE)
    g = glass(cam)
    geom = sample_geometry(cam, np.random.default_rng(3), 150, 0.25, (1.5, 4.0))
    state = dd.initial_state(geom)
    merged, n = dd.merge_touching(state)
    assert n > 0 and len(merged) == len(state) - n
    assert np.isclose(merged.volume_m3.sum(), state.volume_m3.sum(), rtol=1e-12)
    dx = merged.x[:, None] - merged.x[None, :]
    dy = merged.y[:, None] - merged.y[None, :]
    reach = merged.radius_m[:, None] + merged.radius_m[None, :]
    assert not np.triu(np.hypot(dx, dy) < reach, 1).any()
    stepped = dd.step(state, dd.DropDynamics(10.0), g, 0.1, np.random.default_rng(0))
    dx = stepped.x[:, None] - stepped.x[None, :]
    dy = stepped.y[:, None] - stepped.y[None, :]
    reach = stepped.radius_m[:, None] + stepped.radius_m[None, :]
    assert not np.triu(np.hypot(dx, dy) < reach, 1).any()  # a step merges what touches
    dyn = dd.DropDynamics(rain_rate_mm_h=0.0, wiper_period_s=1.0)
    states = simulate(state, dyn, g, 12)
    assert len(states[9]) > 0 and len(states[10]) == 0 and states[10].wipes == 1


# --- sequences through the pipeline ------------------------------------------------------


def seq_cfg(**kw) -> SynthConfig:
    base = dict(
        dataset="demo",
        splits=("test",),
        size=SIZE,
        seed=5,
        shard_size=3,
        compression="lz4",
        refine_haze=False,
        dataset_options={"n_frames": 8, "drive_frames": 8},
        sampling=SamplingConfig(protocol="paper"),
        sequences=SequenceConfig(),
    )
    base.update(kw)
    return SynthConfig(**base)


def digests(folder) -> dict[str, str]:
    return {p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(folder.glob("*.h5"))}


@pytest.fixture(scope="module")
def seq_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("seq")
    run(seq_cfg(), out, workers=1, progress=False)
    return out


def test_haze_and_rain_are_constant_along_a_sequence_and_streaks_are_new(seq_run):
    s = open_shards(seq_run)
    p, rows = s.params(), s.sequence_rows()
    assert rows is not None
    assert list(rows["sequence_frame"][::4]) == list(range(8))
    assert np.allclose(rows["time_s"][::4], np.arange(8) / 10.0)
    for v in range(4):
        mine = p[p["variant"] == v]
        for name in ("beta", "airlight_r", "airlight_g", "airlight_b", "rain_rate_mm_h"):
            assert np.all(mine[name] == mine[name][0]), name
        for name in ("rain_angle_deg", "rain_exposure_s", "n_drops", "drops_seed"):
            assert np.all(mine[name] == mine[name][0]), name
        assert len(set(mine["rain_seed"].tolist())) == 8  # a new drop population each frame
    # the frames of one sequence share one sequence seed, stored with each frame
    assert len(set(rows["sequence_seed"].tolist())) == 1
    assert s.sequence(5)["id"] == "demo/test/drive0000"


def test_one_camera_films_a_sequence(seq_run):
    """One lens (f-number, focus) per sequence: every frame and every variant of the drive is
    seen through it, drawn from the sequence seed in the dash-camera range."""
    s = open_shards(seq_run)
    p = s.params()
    assert len(set(zip(p["f_number"].tolist(), p["focus_m"].tolist(), strict=True))) == 1
    assert 1.6 <= p["f_number"][0] <= 2.8
    cam = demo_camera(*SIZE)
    a = seqmod.SequenceWeather(SamplingConfig(), SequenceConfig(), 99, cam, 10.0)
    b = seqmod.SequenceWeather(SamplingConfig(), SequenceConfig(), 98, cam, 10.0)
    lens = {fw.params.optics for k in (0, 7) for fw in a.frame(k)}
    assert len(lens) == 1 and lens != {fw.params.optics for fw in b.frame(0)}


def test_haze_drift_is_an_ornstein_uhlenbeck_process_in_seconds():
    tau, sd, dt = 2.0, 0.3, 0.1
    betas = np.array([seqmod._ou_beta(0.01, 11, k, dt, tau, sd) for k in range(0, 400)])
    assert betas[0] == 0.01 and np.all(betas > 0) and np.ptp(betas) > 0
    x = np.log(betas) - np.log(0.01)
    lag1 = np.corrcoef(x[1:], x[:-1])[0, 1]
    assert lag1 > 0.9  # exp(-0.05) = 0.95: slow, not a new draw per frame
    assert seqmod._ou_beta(0.01, 11, 50, dt, 0.0, sd) == 0.01  # no drift: constant


def test_drops_persist_between_frames_of_a_sequence():
    cam = demo_camera(*SIZE)
    weather = seqmod.SequenceWeather(SamplingConfig(), SequenceConfig(), 99, cam, 10.0)
    a, b = weather.frame(3)[0].drops, weather.frame(4)[0].drops
    assert a is not None and b is not None
    kept = np.isin(np.round(b.x, 12), np.round(a.x, 12)).mean()
    assert kept > 0.8  # most drops stay where they were (the rest slid, merged or arrived)


def test_replay_of_frame_k_alone_is_bit_identical(seq_run):
    s = open_shards(seq_run)
    for index in (2 * 4 + 1, 6 * 4 + 3, 7 * 4):  # frames 2, 6, 7: in the 1st and 3rd shards
        seqmod._RUNS.clear()  # nothing simulated before: from the sequence's start
        seqmod._WEATHER.clear()
        sample = s.sample(index)
        info = s.sequence(index)
        camera = s.camera(index)
        fw = replay(sample["params"], info["row"], camera)
        assert fw.drops is not None and len(fw.drops) == int(info["row"]["n_drops_now"])
        img, _ = FrameRenderer(sample["clean"], sample["depth"], camera, False).render(
            fw.params, fw.drops
        )
        assert np.array_equal(img, sample["degraded"]), index


def test_sequence_shards_are_format_1_5_and_verify(seq_run):
    assert verify(seq_run) == []
    for path in sorted(seq_run.glob("*.h5")):
        with h5py.File(path, "r") as f:
            assert f.attrs["format_version"] == FORMAT_VERSION == "1.5"
            assert f["sequence"].shape[0] == f["degraded"].shape[0]
            assert f["sequence_id"].shape[0] == f["clean"].shape[0]
            assert json.loads(f.attrs["config"])["sequences"]["glass_exposure"] == 0.02


def test_shards_without_sequences_are_format_1_5_without_the_sequence_tables(tmp_path):
    cfg = seq_cfg(sequences=None, dataset_options={"n_frames": 2})
    assert "sequences" not in json.loads(cfg.to_json())  # the configuration as before
    run(cfg, tmp_path, progress=False)
    s = open_shards(tmp_path)
    assert not s.has_sequences and s.sequence(0) is None and s.sequence_rows() is None
    with h5py.File(next(tmp_path.glob("*.h5")), "r") as f:
        assert f.attrs["format_version"] == FORMAT_VERSION == "1.5"
        assert "sequence" not in f and "sequence_id" not in f


def test_workers_1_and_2_give_byte_identical_sequence_shards(seq_run, tmp_path):
    run(seq_cfg(), tmp_path, workers=2, progress=False)
    assert digests(tmp_path) == digests(seq_run) and len(digests(seq_run)) == 3


def test_a_dataset_of_single_images_refuses_sequences():
    from weathergen.datasets.base import NoSequences, sequence_of

    class Single:
        name = "kitti-object"

    with pytest.raises(NoSequences, match="belong to no sequence"):
        sequence_of(Single(), 0)


def test_demo_drive_frames_move_and_still_scenes_are_unchanged():
    still = DemoDataset("test", SIZE, n_frames=2)
    drive = DemoDataset("test", SIZE, n_frames=4, drive_frames=2)
    a, b = drive.load(0), drive.load(1)
    assert drive.sequence(1).frame == 1 and drive.sequence(2).id.endswith("drive0001")
    assert not np.array_equal(a.image, b.image)
    assert np.mean(a.image != b.image) < 0.9  # the same scene, a little further down the road
    assert still.sequence(1).frame == 0  # still scenes: each a sequence of its own


def test_a_rerun_resumes_and_array_job_parts_merge_to_the_same_shards(seq_run, tmp_path):
    from weathergen.shards import merge

    again = tmp_path / "again"
    run(seq_cfg(), again, progress=False, num_shards=1)
    summary = run(seq_cfg(), again, progress=False)  # everything finished: nothing redone
    assert summary["resumed_frames"] == 8 and digests(again) == digests(seq_run)
    parts = [tmp_path / f"part{k}" for k in range(2)]
    for k, part in enumerate(parts):
        run(seq_cfg(), part, progress=False, num_shards=2, shard_index=k)
    merge([str(p) for p in parts], str(tmp_path / "merged"))
    assert digests(tmp_path / "merged") == digests(seq_run)
    assert verify(tmp_path / "merged") == []


def test_dask_local_cluster_gives_the_same_sequence_shards(seq_run, tmp_path):
    pytest.importorskip("distributed")
    from click.testing import CliRunner

    from weathergen.cli import main

    flags = ["--size", "96x48", "--shard-size", "3", "--demo-frames", "8", "--split", "test"]
    flags += ["--seed", "5", "--compression", "lz4", "--no-refine", "--quiet"]
    flags += ["--sequences", "--demo-drive", "8"]
    out = tmp_path / "dask"
    r = CliRunner().invoke(
        main, ["synth", *flags, "--out", str(out), "--scheduler", "local", "--workers", "2"]
    )
    assert r.exit_code == 0, r.output
    assert digests(out) == digests(seq_run)


def test_cli_sequences_refuses_kitti_object_and_timed_options_without_it(tmp_path):
    from click.testing import CliRunner

    from weathergen.cli import main

    r = CliRunner().invoke(
        main,
        [
            "synth",
            "--dataset",
            "kitti-object",
            "--root",
            str(tmp_path),
            "--out",
            str(tmp_path / "o"),
            "--sequences",
        ],
    )
    assert r.exit_code == 2 and "single images" in r.output
    r = CliRunner().invoke(main, ["synth", "--out", str(tmp_path / "o"), "--wiper-period", "2"])
    assert r.exit_code == 2 and "needs --sequences" in r.output


# --- the shared real samples (skipped where absent) --------------------------------------

DATA = Path(__file__).resolve().parent.parent.parent / "shared" / "data"
DRIVE_A = "2011_09_26/2011_09_26_drive_unknownA_sync"


@pytest.mark.integration
@pytest.mark.skipif(not (DATA / "kitti_raw").is_dir(), reason="KITTI sample not found")
def test_a_kitti_drive_is_one_sequence_at_10_hz_and_replays(tmp_path):
    split = tmp_path / "drive.txt"
    split.write_text("".join(f"{DRIVE_A} {i} l\n" for i in (3, 4, 5, 9)))
    cfg = seq_cfg(
        dataset="kitti",
        root=str(DATA / "kitti_raw"),
        splits=(str(split),),
        size=(128, 40),
        dataset_options={},
        shard_size=2,
    )
    run(cfg, tmp_path / "out", progress=False)
    s = open_shards(tmp_path / "out")
    rows = s.sequence_rows()
    assert rows is not None
    assert list(rows["sequence_frame"][::4]) == [3, 4, 5, 9]  # the drive's own frame numbers
    assert np.allclose(rows["time_s"][::4], [0.3, 0.4, 0.5, 0.9])
    assert {s.sequence(i)["id"] for i in range(len(s))} == {DRIVE_A}
    seqmod._RUNS.clear()
    i = 3 * 4 + 2  # frame 9, in the second shard
    sample, info, camera = s.sample(i), s.sequence(i), s.camera(i)
    fw = replay(sample["params"], info["row"], camera)
    img, _ = FrameRenderer(sample["clean"], sample["depth"], camera, False).render(
        fw.params, fw.drops
    )
    assert np.array_equal(img, sample["degraded"])


@pytest.mark.integration
@pytest.mark.skipif(not (DATA / "tusimple").is_dir(), reason="TuSimple sample not found")
def test_a_tusimple_clip_is_a_sequence_at_20_hz():
    from weathergen.datasets.tusimple import TusimpleDataset

    ds = TusimpleDataset(
        DATA / "tusimple", split=str(DATA / "tusimple" / "label_data_sample.json"), size=(64, 32)
    )
    ref = ds.sequence(0)
    assert ref.frame == 19 and ref.fps == 20.0 and ref.time_s == pytest.approx(0.95)
    assert ref.id == str(Path(ds.sources()[0]).parent)
    assert len({ds.sequence(i).id for i in range(len(ds))}) == len(ds)  # one frame per clip


def test_a_folder_sequence_is_a_sub_folder_in_sorted_order(tmp_path):
    import cv2

    from weathergen.datasets.folder import FolderDataset

    for sub, n in (("run_a", 3), ("run_b", 2)):
        (tmp_path / sub).mkdir()
        for i in range(n):
            cv2.imwrite(str(tmp_path / sub / f"{i:03d}.png"), np.full((16, 32, 3), 9 * i, np.uint8))
    cv2.imwrite(str(tmp_path / "top.png"), np.zeros((16, 32, 3), np.uint8))
    ds = FolderDataset(tmp_path, size=(32, 16), fps=25.0)
    refs = [ds.sequence(i) for i in range(len(ds))]
    assert [(r.id, r.frame) for r in refs] == [
        ("run_a", 0),
        ("run_a", 1),
        ("run_a", 2),
        ("run_b", 0),
        ("run_b", 1),
        (".", 0),
    ]
    assert refs[2].time_s == pytest.approx(0.08)
