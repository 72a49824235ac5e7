"""Weather on a video: ``weathergen render INPUT --out OUT`` (issue 28, part 2).

INPUT is a video file (anything OpenCV's ``VideoCapture`` decodes) or a folder of frames (its
images in sorted order, :mod:`weathergen.datasets.folder`). The whole input is one sequence:
one weather state (:class:`Weather`: a preset or explicit rain rate, MOR, drops ...) evolving
in time at the input's frame rate (:mod:`weathergen.sequences`), so the fog holds, the rain
keeps its direction and the lens drops stay, arrive, merge, slide and are wiped.

OUT is a lossless video (``.mkv``: FFV1 through ``cv2.VideoWriter``, which this OpenCV build
has when its FFmpeg backend is on; checked before any work) or a folder of PNG frames. Frames
are streamed: one decoded, degraded and written at a time, so memory stays flat however long
the video. Every frame is first written as ``frame_NNNNNN.png`` (atomically) into the frames
folder (OUT itself, or ``OUT.frames/`` beside an ``.mkv``), so an interrupted render resumes
where it stopped (a finished frame is not rendered again: the weather of frame k depends only
on the seed and k); an ``.mkv`` is encoded from those frames at the end under a temporary name
and renamed into place, then the frames folder is removed. ``render.json`` in the frames folder
records the settings; a resume with other settings is refused.
"""

from __future__ import annotations

import json
import math
import os
import shutil
from collections.abc import Callable, Iterator
from dataclasses import asdict, dataclass, field
from pathlib import Path

import cv2
import numpy as np

from runkit.atomicio import atomic_write_text
from runkit.runlock import FolderLock
from weathergen.camera import Camera
from weathergen.datasets.folder import IMAGE_SUFFIXES, FolderDataset
from weathergen.effects.compose import FrameRenderer
from weathergen.effects.haze import visibility_m
from weathergen.effects.util import keep_freed_memory
from weathergen.imageio import read_rgb, write_png
from weathergen.sampling import (
    DropParams,
    HazeParams,
    OpticsParams,
    RainParams,
    SamplingConfig,
    VariantParams,
    acceptable_coc_m,
)
from weathergen.sequences import SequenceConfig, SequenceWeather, sequence_seed

VIDEO_SUFFIXES = (".mkv",)  # lossless video out: FFV1 in Matroska
FRAME_NAME = "frame_{:06d}.png"
SETTINGS = "render.json"
PNG_LEVEL = 1  # the frames are lossless either way; level 1 encodes ~3x faster than the default
LN20 = math.log(20.0)  # MOR = ln(20) / beta


class RenderError(RuntimeError):
    """A render that cannot start or go on (unreadable input, no FFV1, other settings)."""


@dataclass(frozen=True)
class Weather:
    """The weather of a render: rain ``rain_rate_mm_h`` (0 = none) falling ``rain_angle_deg``
    from vertical, seen with ``exposure_s``; haze of meteorological optical range ``mor_m``
    metres (0 = none) and atmospheric light ``airlight``; ``drops`` lens drops at the start
    (0 and no rain = none) on glass ``glass_distance_m`` from the lens, footprint radii
    ``drop_radius_mm``; the lens that sees it all: f-number ``f_number``, focused at
    ``focus_m`` metres (0 = the hyperfocal distance at that f-number for the acceptable circle
    of confusion synth's dash cameras use, :func:`~weathergen.sampling.acceptable_coc_m`: 2
    pixels of a 1920-pixel-wide sensor, as a fixed-focus dash camera is set)."""

    rain_rate_mm_h: float = 0.0
    rain_angle_deg: float = 0.0
    exposure_s: float = 0.004
    mor_m: float = 0.0
    airlight: float = 0.85
    drops: int = 0
    glass_distance_m: float = 0.25
    background_m: float = 6.0
    drop_radius_mm: tuple[float, float] = (1.5, 4.0)
    contact_angle_deg: tuple[float, float] = (30.0, 45.0)
    f_number: float = 2.0
    focus_m: float = 0.0


PRESETS: dict[str, Weather] = {
    "drizzle": Weather(rain_rate_mm_h=3.0, drops=15),
    "rain": Weather(rain_rate_mm_h=15.0, rain_angle_deg=8.0, mor_m=1500.0, drops=40),
    "heavy-rain": Weather(rain_rate_mm_h=75.0, rain_angle_deg=12.0, mor_m=400.0, drops=80),
    "storm": Weather(rain_rate_mm_h=150.0, rain_angle_deg=25.0, mor_m=250.0, drops=120),
    "fog": Weather(mor_m=150.0, airlight=0.8),
    "dense-fog": Weather(mor_m=60.0, airlight=0.8),
}


def variant_of(weather: Weather, seed: int, camera: Camera) -> VariantParams:
    """The one variant a render draws: the weather's parameters, seeds from ``seed``, the lens
    on ``camera`` (the frames' camera at the output size, for the hyperfocal distance)."""
    ss = np.random.SeedSequence([int(seed), 0x0E2D])
    rain_seed, drops_seed = (int(s.generate_state(1, np.uint64)[0] >> 1) for s in ss.spawn(2))
    haze = None
    if weather.mor_m > 0:
        a = float(weather.airlight)
        haze = HazeParams(beta=LN20 / weather.mor_m, airlight=(a, a, a))
    rain = None
    if weather.rain_rate_mm_h > 0:
        preset = "heavy" if weather.rain_rate_mm_h >= 30 else "light"
        rain = RainParams(
            preset, weather.rain_rate_mm_h, weather.rain_angle_deg, weather.exposure_s, rain_seed
        )
    drops = None
    if weather.drops > 0 or rain is not None:
        drops = DropParams(
            n_drops=int(weather.drops),
            glass_distance_m=weather.glass_distance_m,
            background_m=weather.background_m,
            tilt_deg=0.0,
            radius_mm=weather.drop_radius_mm,
            contact_angle_deg=weather.contact_angle_deg,
            seed=drops_seed,
        )
    f_m = camera.focal_length_mm * 1e-3
    if weather.focus_m and weather.focus_m <= f_m:
        raise RenderError(
            f"--focus {weather.focus_m} m: a lens of {camera.focal_length_mm} mm focuses only "
            f"beyond its focal length ({f_m} m); 0 = the hyperfocal distance"
        )
    coc_m = acceptable_coc_m(SamplingConfig(), camera)
    focus = weather.focus_m or camera.hyperfocal_m(coc_m, weather.f_number)
    optics = OpticsParams(float(weather.f_number), float(focus))
    return VariantParams(0, int(seed), 0, 0, haze, rain, drops, optics)


@dataclass(frozen=True)
class RenderSettings:
    """Everything that determines a render's frames (stored in ``render.json``)."""

    input: str
    weather: Weather
    sequence: SequenceConfig
    seed: int = 0
    size: tuple[int, int] | None = None  # (W, H); None = the input's size
    fps: float | None = None  # None = the video's own rate (10 for a folder)
    refine_haze: bool = True
    camera: dict = field(default_factory=dict)  # FolderDataset options: intrinsics, depth

    def to_json(self) -> str:
        return json.dumps(asdict(self), sort_keys=True, indent=1)


class FrameSource:
    """The frames of INPUT, streamed: a video through ``cv2.VideoCapture`` or a folder of
    images in sorted order. ``fps``: the video's rate (``fps`` given overrides it; 10 for a
    folder without it); ``count``: the number of frames (a video's reported count)."""

    def __init__(self, path: str | Path, fps: float | None = None):
        self.path = Path(path)
        self.files: list[Path] | None = None
        if self.path.is_dir():
            depth = self.path / "depth"  # the default --depth-dir: maps, not frames
            self.files = sorted(
                p
                for p in self.path.rglob("*")
                if p.suffix.lower() in IMAGE_SUFFIXES and p.is_file() and depth not in p.parents
            )
            if not self.files:
                raise RenderError(f"{self.path}: no .png/.jpg/.jpeg frames in the folder")
            self.count = len(self.files)
            self.fps = float(fps) if fps else 10.0
            self.names = [p.relative_to(self.path).as_posix() for p in self.files]
            return
        if not self.path.is_file():
            raise RenderError(f"{self.path}: no such video file or folder of frames")
        cap = cv2.VideoCapture(str(self.path))
        try:
            if not cap.isOpened():
                raise RenderError(f"{self.path}: OpenCV cannot open it as a video")
            self.count = int(cap.get(cv2.CAP_PROP_FRAME_COUNT))
            rate = float(cap.get(cv2.CAP_PROP_FPS) or 0.0)
        finally:
            cap.release()
        if fps:
            rate = float(fps)
        if not rate > 0:
            raise RenderError(f"{self.path}: the video does not say its frame rate; give --fps")
        self.fps = rate
        self.names = []

    def frames(
        self, wanted: Callable[[int], bool], stop: int
    ) -> Iterator[tuple[int, str, np.ndarray]]:
        """(index, name, RGB) of every frame before ``stop`` that ``wanted(index)`` asks for,
        in order; the others are skipped without decoding where the source allows (a video's
        ``grab``)."""
        if self.files is not None:
            for i, p in enumerate(self.files[:stop]):
                if wanted(i):
                    yield i, self.names[i], read_rgb(p)
            return
        cap = cv2.VideoCapture(str(self.path))
        try:
            i = 0
            while i < stop:
                if not wanted(i):
                    if not cap.grab():
                        break
                    i += 1
                    continue
                ok, bgr = cap.read()
                if not ok:
                    break
                yield i, f"{self.path.name}#{i}", cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
                i += 1
        finally:
            cap.release()


def _temp_video(out: Path) -> Path:
    """A temporary name beside ``out`` that keeps its suffix (OpenCV picks the container by it)."""
    return out.with_name(f".{out.stem}.tmp-{os.getpid()}{out.suffix}")


def output_size(size: tuple[int, int] | None, source: tuple[int, int]) -> tuple[int, int]:
    """The frame size of a render: ``size``, the input's own (None), or for a height of 0 the
    height that keeps the input's aspect (rounded as ``synth --size WIDTHx0`` rounds it)."""
    from weathergen.pipeline import keep_aspect_height

    if size is None:
        return source
    if size[1] == 0:
        return size[0], keep_aspect_height(size[0], source)
    return size


def check_ffv1(out: Path) -> None:
    """RenderError unless this OpenCV writes FFV1 into Matroska (probed beside ``out``)."""
    out.parent.mkdir(parents=True, exist_ok=True)
    probe = _temp_video(out.with_name(out.stem + "-probe.mkv"))
    try:
        w = cv2.VideoWriter(str(probe), cv2.VideoWriter.fourcc(*"FFV1"), 10.0, (16, 16))
        ok = w.isOpened()
        if ok:
            w.write(np.zeros((16, 16, 3), np.uint8))
        w.release()
    finally:
        probe.unlink(missing_ok=True)
    if not ok:
        raise RenderError(
            "this OpenCV build cannot write FFV1 video (no FFmpeg backend); give --out a "
            "folder to get PNG frames instead"
        )


def frames_dir(out: Path) -> Path:
    """Where the frames of ``out`` are written: ``out`` itself, or ``OUT.frames`` for a video."""
    return out.with_name(out.name + ".frames") if out.suffix.lower() in VIDEO_SUFFIXES else out


def encode_ffv1(frames: Path, out: Path, count: int, fps: float) -> None:
    """Encode ``frame_000000.png`` .. of ``frames`` into the FFV1 video ``out`` (atomically:
    a temporary name, then a rename)."""
    tmp = _temp_video(out)
    first = cv2.imread(str(frames / FRAME_NAME.format(0)))
    if first is None:
        raise RenderError(f"{frames}: no first frame to encode")
    h, w = first.shape[:2]
    writer = cv2.VideoWriter(str(tmp), cv2.VideoWriter.fourcc(*"FFV1"), fps, (w, h))
    try:
        if not writer.isOpened():
            raise RenderError(f"{tmp}: cannot open an FFV1 writer")
        for i in range(count):
            bgr = first if i == 0 else cv2.imread(str(frames / FRAME_NAME.format(i)))
            if bgr is None:
                raise RenderError(f"{frames / FRAME_NAME.format(i)}: missing or unreadable")
            writer.write(bgr)
        writer.release()
        tmp.replace(out)
    finally:
        writer.release()
        tmp.unlink(missing_ok=True)


def render(
    settings: RenderSettings,
    out: str | Path,
    progress: bool = True,
    limit: int | None = None,
    keep_frames: bool = False,
) -> dict:
    """Render ``settings.input`` with its weather into ``out`` (module docstring); returns a
    summary (frames, rendered, resumed, seconds, frames per second, output path)."""
    import time

    from tqdm import tqdm

    out = Path(out)
    video = out.suffix.lower() in VIDEO_SUFFIXES
    if video:
        check_ffv1(out)
    source = FrameSource(settings.input, settings.fps)
    count = source.count if limit is None else min(source.count, limit)
    if count <= 0:
        raise RenderError(f"{settings.input}: no frames")
    folder = frames_dir(out)
    t0 = time.perf_counter()
    with FolderLock(folder):
        record = folder / SETTINGS
        text = settings.to_json()
        if record.is_file() and record.read_text() != text:
            raise RenderError(
                f"{folder}: holds frames rendered with other settings ({record}); use another "
                "--out or delete it"
            )
        atomic_write_text(record, text)
        done = {i for i in range(count) if (folder / FRAME_NAME.format(i)).is_file()}
        maker = FolderDataset(
            source.path if source.files is not None else source.path.parent,
            size=(16, 16),  # replaced per frame below once the input's size is known
            scan=False,
            **settings.camera,
        )
        vp: VariantParams | None = None
        ref_id = f"render:{source.path.name}"
        weather: SequenceWeather | None = None
        depth_dir = settings.camera.get("depth_dir")
        if depth_dir is None and source.files is not None and (source.path / "depth").is_dir():
            depth_dir = str(source.path / "depth")
        rendered = 0
        bar = tqdm(
            total=count, initial=len(done), unit="frame", disable=not progress, desc="render"
        )
        try:
            for i, name, image in source.frames(lambda i: i not in done, count):
                h0, w0 = image.shape[:2]
                maker.size = output_size(settings.size, (w0, h0))
                depth_file = None
                if depth_dir is not None:
                    rel = name if source.files is not None else FRAME_NAME.format(i)
                    depth_file = Path(depth_dir) / Path(rel).with_suffix(".png")
                frame = maker.make_frame(image, name, depth_file)
                if weather is None:
                    vp = variant_of(settings.weather, settings.seed, frame.camera)
                    weather = SequenceWeather(
                        SamplingConfig(),
                        settings.sequence,
                        sequence_seed(settings.seed, ref_id),
                        frame.camera,
                        source.fps,
                        base=[vp],
                    )
                (fw,) = weather.frame(i)
                keep_freed_memory()  # once a process: frame-sized temporaries reuse memory
                renderer = FrameRenderer(
                    frame.image, frame.depth, frame.camera, settings.refine_haze
                )
                img, _ = renderer.render(fw.params, fw.drops)
                write_png(folder / FRAME_NAME.format(i), img, level=PNG_LEVEL)
                rendered += 1
                bar.update(1)
        finally:
            bar.close()
        missing = [i for i in range(count) if not (folder / FRAME_NAME.format(i)).is_file()]
        if missing:
            raise RenderError(
                f"{settings.input}: {len(missing)} of {count} frames could not be read "
                f"(first: frame {missing[0]}); the video is shorter than it says or damaged"
            )
        if video:
            encode_ffv1(folder, out, count, source.fps)
    if video and not keep_frames:
        shutil.rmtree(folder, ignore_errors=True)
    seconds = time.perf_counter() - t0
    return {
        "frames": count,
        "rendered": rendered,
        "resumed": count - rendered,
        "seconds": seconds,
        "frames_per_s": rendered / seconds if seconds > 0 else 0.0,
        "fps": source.fps,
        "out": str(out),
        "mor_m": (
            visibility_m(LN20 / settings.weather.mor_m) if settings.weather.mor_m > 0 else math.inf
        ),
    }
