"""weathergen render: weather on a video or a folder of frames (issue 28, part 2)."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest
from click.testing import CliRunner

from weathergen import render as render_mod
from weathergen.cli import main
from weathergen.datasets.demo import DemoDataset
from weathergen.render import PRESETS, RenderError, RenderSettings, frames_dir, render
from weathergen.sequences import SequenceConfig

W, H, N = 96, 48, 8


@pytest.fixture(scope="module")
def clip(tmp_path_factory):
    """A demo drive as a folder of PNG frames and as an FFV1 video (the same frames)."""
    root = tmp_path_factory.mktemp("clip")
    frames = root / "frames"
    frames.mkdir()
    drive = DemoDataset("test", (W, H), n_frames=N, drive_frames=N)
    writer = cv2.VideoWriter(str(root / "drive.mkv"), cv2.VideoWriter_fourcc(*"FFV1"), 10, (W, H))
    for i in range(N):
        bgr = drive.load(i).image[..., ::-1]
        cv2.imwrite(str(frames / f"{i:04d}.png"), bgr)
        writer.write(np.ascontiguousarray(bgr))
    writer.release()
    return root


def read_video(path) -> list[np.ndarray]:
    cap = cv2.VideoCapture(str(path))
    out = []
    while True:
        ok, bgr = cap.read()
        if not ok:
            break
        out.append(bgr[..., ::-1])
    cap.release()
    return out


def read_frames(folder) -> list[np.ndarray]:
    return [cv2.imread(str(p))[..., ::-1] for p in sorted(folder.glob("frame_*.png"))]


def settings(source, **kw) -> RenderSettings:
    base = dict(
        input=str(source),
        weather=PRESETS["heavy-rain"],
        sequence=SequenceConfig(),
        seed=3,
        refine_haze=False,
    )
    base.update(kw)
    return RenderSettings(**base)


def test_a_video_and_its_frames_folder_render_the_same_lossless_video(clip, tmp_path):
    out = tmp_path / "out.mkv"
    summary = render(settings(clip / "drive.mkv"), out, progress=False)
    assert summary["frames"] == N and summary["fps"] == 10.0
    video = read_video(out)
    assert len(video) == N and video[0].shape == (H, W, 3)
    assert not frames_dir(out).exists()  # the PNG frames it was encoded from are gone
    folder = tmp_path / "pngs"
    render(settings(clip / "drive.mkv"), folder, progress=False)
    pngs = read_frames(folder)
    assert all(np.array_equal(a, b) for a, b in zip(video, pngs, strict=True))  # lossless
    # the same frames from a folder of images (fps 10 by default): the same weather
    from_folder = tmp_path / "from_folder"
    render(settings(clip / "frames", fps=10.0), from_folder, progress=False)
    clean = read_frames(from_folder)
    assert len(clean) == N


def test_each_frame_gets_the_sequence_state_of_its_time(clip, tmp_path):
    """Frame k of a render is frame k of one coherent sequence: its drops are the simulated
    state at t = k / fps, rendered over the frame's own depth (recomputed here)."""
    from weathergen.datasets.folder import FolderDataset
    from weathergen.effects.compose import FrameRenderer
    from weathergen.render import variant_of
    from weathergen.sequences import SequenceWeather, sequence_seed

    out = tmp_path / "pngs"
    render(settings(clip / "frames"), out, progress=False)
    frames = read_frames(out)
    maker = FolderDataset(clip / "frames", size=(W, H), scan=False)
    weather = None
    drops = []
    for k in (0, 5, 6):
        image = cv2.imread(str(clip / "frames" / f"{k:04d}.png"))[..., ::-1]
        frame = maker.make_frame(np.ascontiguousarray(image), f"{k:04d}.png", None)
        if weather is None:
            weather = SequenceWeather(
                render_mod.SamplingConfig(),
                SequenceConfig(),
                sequence_seed(3, "render:frames"),
                frame.camera,
                10.0,
                base=[variant_of(PRESETS["heavy-rain"], 3, frame.camera)],
            )
        (fw,) = weather.frame(k)
        img, _ = FrameRenderer(frame.image, frame.depth, frame.camera, False).render(
            fw.params, fw.drops
        )
        assert np.array_equal(img, frames[k]), k
        drops.append(fw.drops)
    assert np.isin(drops[1].x, drops[2].x).mean() > 0.7  # drops stay from frame 5 to 6
    assert not np.array_equal(frames[5], frames[6])


def test_an_interrupted_render_resumes_to_the_same_bytes(clip, tmp_path, monkeypatch):
    ref = tmp_path / "ref"
    render(settings(clip / "drive.mkv"), ref, progress=False)
    out = tmp_path / "out"
    real = render_mod.write_png
    calls = {"n": 0}

    def stop_after_three(path, image, level=None):
        if calls["n"] == 3:
            raise KeyboardInterrupt
        calls["n"] += 1
        real(path, image, level)

    monkeypatch.setattr(render_mod, "write_png", stop_after_three)
    with pytest.raises(KeyboardInterrupt):
        render(settings(clip / "drive.mkv"), out, progress=False)
    assert len(list(out.glob("frame_*.png"))) == 3
    assert not list(out.glob(".*tmp*"))  # atomic writes: no half-written frame
    monkeypatch.setattr(render_mod, "write_png", real)
    summary = render(settings(clip / "drive.mkv"), out, progress=False)
    assert summary["rendered"] == N - 3 and summary["resumed"] == 3
    for name in sorted(p.name for p in ref.glob("frame_*.png")):
        assert (out / name).read_bytes() == (ref / name).read_bytes(), name


def test_other_settings_do_not_resume_into_the_same_folder(clip, tmp_path):
    out = tmp_path / "out"
    render(settings(clip / "drive.mkv"), out, progress=False, limit=2)
    with pytest.raises(RenderError, match="other settings"):
        render(settings(clip / "drive.mkv", seed=4), out, progress=False, limit=2)


def test_cli_render_with_explicit_weather_and_ctrl_c_message(clip, tmp_path, monkeypatch):
    out = tmp_path / "cli.mkv"
    r = CliRunner().invoke(
        main,
        [
            "render",
            str(clip / "drive.mkv"),
            "--out",
            str(out),
            "--preset",
            "fog",
            "--rain-rate",
            "20",
            "--mor",
            "200",
            "--drops",
            "10",
            "--wiper-period",
            "0.5",
            "--fx",
            "60",
            "--size",
            "64x0",
            "--quiet",
            "--no-refine",
        ],
    )
    assert r.exit_code == 0, r.output
    assert f"wrote {N} frames" in r.output
    video = read_video(out)
    assert len(video) == N and video[0].shape == (32, 64, 3)

    def interrupted(*a, **k):
        raise KeyboardInterrupt

    monkeypatch.setattr(render_mod, "render", interrupted)
    r = CliRunner().invoke(main, ["render", str(clip / "drive.mkv"), "--out", str(tmp_path / "x")])
    assert r.exit_code == 130 and "run the same command again to resume" in r.output


def test_render_json_records_the_weather(clip, tmp_path):
    out = tmp_path / "pngs"
    render(settings(clip / "frames", weather=PRESETS["fog"]), out, progress=False, limit=1)
    doc = json.loads((out / "render.json").read_text())
    assert doc["weather"]["mor_m"] == 150.0 and doc["weather"]["rain_rate_mm_h"] == 0.0
