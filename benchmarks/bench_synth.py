"""Synthesis speed per 1024 x 512 image: a per-stage profile, each effect, end to end with the
HDF5 write, peers, worker scaling and the issue-30 targets.

Prints Markdown, side by side in one run (ratios are what to compare: this machine is noisy;
the load average is printed with the figures). Peers: albumentations' RandomRain + RandomFog +
Spatter chain on the same images, when albumentations is installed (``make bench-synth``
installs it). Frames come from the KITTI sample in ../shared/data when present (LiDAR depth),
else from the demo scenes; the TuSimple sample (monocular prior) is profiled beside it.

The profile (:func:`profile_stages`) runs the real pipeline, ``ds.load`` -> ``render_frame`` ->
``ShardWriter.add``, with each stage's function wrapped by a timer where the pipeline looks it
up (module attributes), so the stages add up to the measured whole; what no stage covers is
"other" (glue, sampling, copies). Compression is the extra time of a Zstd-1 writer over a
writer without a codec fed the same rows.

    python benchmarks/bench_synth.py [--frames 6] [--repeat 3] [--out benchmarks/synth.json]
        [--md benchmarks/bench_synth.md] [--workers-frames 20] [--no-steps]
"""

from __future__ import annotations

import argparse
import contextlib
import importlib
import json
import os
import platform
import shutil
import sys
import tempfile
import time
from collections import defaultdict
from pathlib import Path

import cv2
import numpy as np

from weathergen.datasets.demo import DemoDataset
from weathergen.effects.drops import apply_drops, sample_geometry, trace_drops
from weathergen.effects.haze import GuidedFilter, haze
from weathergen.effects.rain import rain_layer, rain_streaks
from weathergen.effects.util import to_float
from weathergen.pipeline import SynthConfig, render_frame
from weathergen.sampling import SamplingConfig, frame_seed, sample_variants
from weathergen.shards import ShardWriter

SIZE = (1024, 512)
REPO = Path(__file__).resolve().parents[1]
EIGEN_ZHOU_FRAMES = 39_810 + 4_424
VARIANTS = 4


def data_root() -> Path:
    return Path(os.environ.get("WEATHERGEN_TEST_DATA", REPO.parent / "shared" / "data"))


KITTI_DRIVE = "2011_09_26/2011_09_26_drive_unknownA_sync"


def kitti_split(n: int) -> Path:
    """A split file of the shared KITTI drive's first ``n`` frames (left camera)."""
    split = Path(tempfile.mkdtemp()) / "bench_split.txt"
    split.write_text("".join(f"{KITTI_DRIVE} {i} l\n" for i in range(n)))
    return split


def kitti_frames(n: int):
    """KITTI sample frames with LiDAR depth, or None when the sample data is absent."""
    root = data_root() / "kitti_raw"
    if not (root / KITTI_DRIVE / "image_02" / "data").is_dir():
        return None
    try:
        from weathergen.datasets.kitti import KittiDataset
    except ImportError:
        return None
    return KittiDataset(str(root), split=str(kitti_split(n)), size=SIZE)


def tusimple_frames():
    """The TuSimple sample (6 labelled frames, monocular prior), or None when absent."""
    root = data_root() / "tusimple"
    if not (root / "label_data_sample.json").is_file():
        return None
    from weathergen.datasets.tusimple import TusimpleDataset

    return TusimpleDataset(str(root), split="label_data_sample.json", size=SIZE)


def load_average() -> str:
    one, five, fifteen = os.getloadavg()
    return f"{one:.2f} / {five:.2f} / {fifteen:.2f}"


def timeit(fn, repeat: int) -> float:
    """Median milliseconds of ``fn()`` over ``repeat`` runs (after one warm-up)."""
    fn()
    times = []
    for _ in range(repeat):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return 1e3 * float(np.median(times))


def albumentations_chain():
    try:
        import albumentations as A
    except ImportError:
        return None, None
    chain = A.Compose(
        [
            A.RandomRain(p=1.0),
            A.RandomFog(p=1.0),
            A.Spatter(mode="rain", p=1.0),
        ]
    )
    return chain, A.__version__


# -- the per-stage profile ------------------------------------------------------------------

# (module, attribute, stage): where the pipeline looks each stage's function up.
STAGES = (
    ("weathergen.datasets.kitti", "read_rgb", "decode (PNG/JPEG read)"),
    ("weathergen.datasets.tusimple", "read_rgb", "decode (PNG/JPEG read)"),
    ("weathergen.datasets.kitti", "resize_rgb", "resize to 1024 x 512"),
    ("weathergen.datasets.tusimple", "resize_rgb", "resize to 1024 x 512"),
    ("weathergen.datasets.kitti", "load_velodyne", "LiDAR read"),
    ("weathergen.datasets.kitti", "project_to_depth", "LiDAR projection"),
    ("weathergen.datasets.kitti", "sky_mask", "sky mask"),
    ("weathergen.depth.monocular", "sky_mask", "sky mask"),
    ("weathergen.datasets.kitti", "densify", "densification (IP-Basic + extrapolation)"),
    ("weathergen.datasets.tusimple", "horizon_row", "prior: horizon (lanes / LSD)"),
    ("weathergen.depth.stixels", "free_space", "prior: free space (DP)"),
    ("weathergen.depth.stixels", "_smooth_standing", "prior: row filter (domain transform)"),
    ("weathergen.depth.monocular", "image_prior", "prior: rest (horizon, stand-up)"),
    ("weathergen.camera.Camera", "ray_distance", "ray distance"),
    ("weathergen.effects.compose", "refined_distance", "guided filter (haze refinement)"),
    ("weathergen.effects.compose", "estimate_airlight", "airlight estimate"),
    ("weathergen.effects.compose", "haze", "haze + rain veil"),
    ("weathergen.effects.compose", "rain_layer", "rain layer (streak splat + blur)"),
    ("weathergen.effects.compose", "expand3", "rain layer (streak splat + blur)"),
    ("weathergen.effects.compose", "composite_streaks", "streak composite (linear light)"),
    ("weathergen.effects.compose", "sample_geometry", "lens drops: trace"),
    ("weathergen.effects.compose", "trace_drops", "lens drops: trace"),
    ("weathergen.effects.compose", "apply_drops", "lens drops: apply (remap + defocus)"),
    ("weathergen.effects.compose", "to_uint8", "to uint8"),
)
ORDER = [
    "decode (PNG/JPEG read)",
    "resize to 1024 x 512",
    "LiDAR read",
    "LiDAR projection",
    "sky mask",
    "densification (IP-Basic + extrapolation)",
    "prior: horizon (lanes / LSD)",
    "prior: free space (DP)",
    "prior: row filter (domain transform)",
    "prior: rest (horizon, stand-up)",
    "ray distance",
    "guided filter (haze refinement)",
    "airlight estimate",
    "haze + rain veil",
    "rain layer (streak splat + blur)",
    "streak composite (linear light)",
    "lens drops: trace",
    "lens drops: apply (remap + defocus)",
    "to uint8",
    "compression (Zstd-1)",
    "HDF5 write (no codec, Fletcher-32)",
    "shard close (digest, checksum, fsync)",
    "other (glue, sampling, copies)",
]


class StageTimer:
    """Wraps the functions of :data:`STAGES` where the pipeline looks them up; ``seconds``
    holds each stage's exclusive total (a stage called inside another is taken out of the
    outer one's time)."""

    def __init__(self):
        self.seconds: dict[str, float] = defaultdict(float)
        self.calls: dict[str, int] = defaultdict(int)
        self._inner: list[float] = []  # time spent in wrapped callees, per open call

    def wrap(self, fn, stage: str):
        def timed(*a, **kw):
            self._inner.append(0.0)
            t = time.perf_counter()
            try:
                return fn(*a, **kw)
            finally:
                spent = time.perf_counter() - t
                inner = self._inner.pop()
                self.seconds[stage] += spent - inner
                self.calls[stage] += 1
                if self._inner:
                    self._inner[-1] += spent

        return timed

    @contextlib.contextmanager
    def installed(self):
        undo = []
        try:
            for mod_name, attr, stage in STAGES:
                mod_path, _, cls = mod_name.rpartition(".")
                if cls and cls[0].isupper():
                    owner = getattr(importlib.import_module(mod_path), cls)
                else:
                    owner = importlib.import_module(mod_name)
                fn = owner.__dict__[attr]
                undo.append((owner, attr, fn))
                setattr(owner, attr, self.wrap(fn, stage))
            yield self
        finally:
            for owner, attr, fn in reversed(undo):
                setattr(owner, attr, fn)


def profile_stages(ds, n: int, label: str, repeat: int = 1) -> dict:
    """The real pipeline over ``n`` frames of ``ds`` (``repeat`` passes), stage by stage.

    Returns {"frames", "wall_ms_per_frame", "stages": {stage: ms per frame}, "bytes"}: the
    wall covers load + depth, render_frame's 4 variants and the Zstd-1 shard write (add and
    close); compression = the Zstd-1 writer's add() less a codec-free writer's add() of the
    same rows (that one's time is not in the wall, its add() is the "HDF5 write" stage)."""
    n = min(n, len(ds))
    cfg = SynthConfig(dataset="demo")
    timer = StageTimer()
    wall = zstd_add = plain_add = close_s = 0.0
    nbytes = 0
    ds.load(0)  # warm-up: imports, calibration caches
    tmp = Path(tempfile.mkdtemp(prefix="bench_synth_"))
    try:
        with timer.installed():
            for r in range(repeat):
                writers = {}
                for i in range(n):
                    t0 = time.perf_counter()
                    frame = ds.load(i)
                    seed = frame_seed(0, label, i)
                    images, rows = render_frame(frame, cfg, seed)
                    if not writers:
                        for codec in ("zstd", "none"):
                            writers[codec] = ShardWriter(
                                tmp / f"{label}-{r}-{codec}.h5",
                                SIZE,
                                {"split": label},
                                lanes_shape=None if frame.lanes is None else frame.lanes.shape,
                                with_depth_gt=frame.depth_gt is not None,
                                compression=codec,
                            )
                    t1 = time.perf_counter()
                    writers["zstd"].add(frame, i, seed, images, rows)
                    t2 = time.perf_counter()
                    wall += t2 - t0
                    zstd_add += t2 - t1
                    writers["none"].add(frame, i, seed, images, rows)
                    plain_add += time.perf_counter() - t2
                t = time.perf_counter()
                writers["zstd"].close()
                close_s += time.perf_counter() - t
                wall += time.perf_counter() - t
                writers["none"].close()
                nbytes = (tmp / f"{label}-{r}-zstd.h5").stat().st_size
                plain_bytes = (tmp / f"{label}-{r}-none.h5").stat().st_size
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    count = n * repeat
    stages = {k: 1e3 * v / count for k, v in timer.seconds.items()}
    stages["HDF5 write (no codec, Fletcher-32)"] = 1e3 * plain_add / count
    stages["compression (Zstd-1)"] = max(0.0, 1e3 * (zstd_add - plain_add) / count)
    stages["shard close (digest, checksum, fsync)"] = 1e3 * close_s / count
    wall_ms = 1e3 * wall / count
    stages["other (glue, sampling, copies)"] = max(0.0, wall_ms - sum(stages.values()))
    return {
        "frames": n,
        "repeat": repeat,
        "wall_ms_per_frame": wall_ms,
        "stages": stages,
        "shard_bytes_per_frame": nbytes / n,
        "uncompressed_bytes_per_frame": plain_bytes / n,
    }


def profile_table(profiles: dict[str, dict]) -> list[str]:
    """Markdown: one row per stage, ms per frame / per degraded image / share, per source."""
    names = list(profiles)
    head = "| stage | " + " | ".join(f"{k} ms/frame | {k} ms/image | {k} share" for k in names)
    lines = [head + " |", "|---|" + "---:|---:|---:|" * len(names)]
    for stage in ORDER:
        if not any(stage in p["stages"] for p in profiles.values()):
            continue
        cells = []
        for p in profiles.values():
            ms = p["stages"].get(stage)
            if ms is None or ms == 0:
                cells += ["-", "-", "-"]
            else:
                cells += [
                    f"{ms:.1f}",
                    f"{ms / VARIANTS:.1f}",
                    f"{100 * ms / p['wall_ms_per_frame']:.0f} %",
                ]
        lines.append(f"| {stage} | " + " | ".join(cells) + " |")
    total = []
    for p in profiles.values():
        w = p["wall_ms_per_frame"]
        total += [f"**{w:.1f}**", f"**{w / VARIANTS:.1f}**", "100 %"]
    lines.append("| **whole (measured wall)** | " + " | ".join(total) + " |")
    return lines


# -- worker scaling -------------------------------------------------------------------------


def workers_scaling(n: int, counts=(1, 2)) -> dict | None:
    """frames/s of ``pipeline.run`` on the shared KITTI drive's first ``n`` frames with
    ``--workers`` 1 and 2 (a spawned pool; shards of n / 4 frames), one after the other in
    this run, and whether the outputs are byte-identical."""
    from weathergen.pipeline import run

    root = data_root() / "kitti_raw"
    if not (root / KITTI_DRIVE).is_dir():
        return None
    split = kitti_split(n)
    cfg = SynthConfig(
        dataset="kitti", root=str(root), splits=(str(split),), shard_size=max(1, n // 4)
    )
    out: dict = {"frames": n, "shard_size": cfg.shard_size, "rows": {}}
    sums = []
    with tempfile.TemporaryDirectory() as tmp:
        for w in counts:
            t = time.perf_counter()
            summary = run(cfg, Path(tmp) / f"w{w}", workers=w, progress=False)
            s = time.perf_counter() - t
            out["rows"][w] = {"seconds": s, "frames_per_s": summary["clean"] / s}
            doc = json.loads((Path(tmp) / f"w{w}" / "manifest.json").read_text())
            sums.append(sorted((e["file"], e["sha256"]) for e in doc["shards"]))
    out["identical"] = all(x == sums[0] for x in sums)
    return out


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--frames", type=int, default=6)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--out", default=str(REPO / "benchmarks" / "synth.json"))
    ap.add_argument("--md", help="also write the Markdown here")
    ap.add_argument("--workers-frames", type=int, default=20, help="0: no worker scaling")
    ap.add_argument("--no-steps", action="store_true", help="leave out the per-effect steps")
    args = ap.parse_args()
    cv2.setNumThreads(1)
    md: list[str] = []

    def say(line: str = "") -> None:
        print(line, flush=True)
        md.append(line)

    load_before = load_average()
    ds = kitti_frames(args.frames)
    source = "KITTI sample (LiDAR depth)" if ds is not None else "demo scenes"
    if ds is None:
        ds = DemoDataset("test", SIZE, n_frames=args.frames)
    tus = tusimple_frames()

    # 1. The per-stage profile of the real pipeline, KITTI (LiDAR) and TuSimple (prior).
    profiles = {"KITTI": profile_stages(ds, args.frames, "kitti", repeat=1)}
    if tus is not None:
        profiles["TuSimple"] = profile_stages(tus, args.frames, "tusimple", repeat=1)

    t = time.perf_counter()
    frames = [ds.load(i) for i in range(min(args.frames, len(ds)))]
    load_ms = 1e3 * (time.perf_counter() - t) / len(frames)
    cfg = SamplingConfig()

    rows: dict[str, list[float]] = {}

    def add(name: str, ms: float) -> None:
        rows.setdefault(name, []).append(ms)

    chain, alb_version = albumentations_chain()

    def bench_frame(i: int, f) -> None:
        vps = sample_variants(cfg, frame_seed(0, "bench", i))
        light, heavy = vps[0], vps[2]
        dist = f.camera.ray_distance(f.depth)
        img = to_float(f.image)
        guide = GuidedFilter(f.image)
        add("haze (exact formula)", timeit(lambda: haze(img, dist, 0.02, 0.85), args.repeat))
        add(
            "haze + guided-filter refinement",
            timeit(lambda: haze(img, dist, 0.02, 0.85, refine=GuidedFilter(f.image)), args.repeat),
        )
        add(
            "haze refinement, guide reused",
            timeit(lambda: haze(img, dist, 0.02, 0.85, refine=guide), args.repeat),
        )
        for label, vp in (("light", light), ("heavy", heavy)):
            r = vp.rain
            add(
                f"rain streaks, {label} (sampled rate)",
                timeit(
                    lambda r=r: rain_streaks(
                        img,
                        dist,
                        f.camera,
                        r.rate_mm_h,
                        r.angle_deg,
                        np.random.default_rng(r.seed),
                        exposure_s=r.exposure_s,
                    ),
                    args.repeat,
                ),
            )
        d = vps[0].drops

        def trace(d=d):
            g = sample_geometry(
                f.camera,
                np.random.default_rng(d.seed),
                d.n_drops,
                d.glass_distance_m,
                d.radius_mm,
                d.contact_angle_deg,
            )
            return trace_drops(f.camera, g, d.glass_distance_m, d.background_m)

        layer = trace()
        add("lens drops: trace (once per frame)", timeit(trace, args.repeat))
        add("lens drops: apply (per variant)", timeit(lambda: apply_drops(img, layer), args.repeat))

        def frame_all(f=f, i=i):
            return render_frame(f, SynthConfig(dataset="demo"), frame_seed(0, "bench", i))

        add("all effects, 4 variants, per degraded image", timeit(frame_all, args.repeat) / 4)
        alpha_only = lambda: rain_layer(f.camera, dist, 60.0, 10.0, np.random.default_rng(0))  # noqa: E731
        add("rain layer only (60 mm/h)", timeit(alpha_only, args.repeat))

    def bench_peer(f) -> None:
        if chain is not None:
            add(
                f"albumentations {alb_version} RandomRain+RandomFog+Spatter",
                timeit(lambda: chain(image=f.image)["image"], args.repeat),
            )

    for i, f in enumerate(frames):
        if not args.no_steps:
            bench_frame(i, f)
        bench_peer(f)

    # End to end including the HDF5 write (Zstd-1), per degraded image.
    with tempfile.TemporaryDirectory() as tmp:
        t = time.perf_counter()
        writer = ShardWriter(
            Path(tmp) / "bench.h5",
            SIZE,
            {"split": "bench"},
            with_depth_gt=frames[0].depth_gt is not None,
        )
        for i, f in enumerate(frames):
            seed = frame_seed(0, "bench", i)
            images, prow = render_frame(f, SynthConfig(dataset="demo"), seed)
            writer.add(f, i, seed, images, prow)
        writer.close()
        e2e = 1e3 * (time.perf_counter() - t) / (4 * len(frames))
        mb = (Path(tmp) / "bench.h5").stat().st_size / 1e6
    add("end to end incl. HDF5 write, per degraded image", e2e)

    scaling = workers_scaling(args.workers_frames) if args.workers_frames > 0 else None
    load_after = load_average()

    peer_key = next((k for k in rows if k.startswith("albumentations")), None)
    peer = float(np.mean(rows[peer_key])) if peer_key else None
    say(
        f"# weathergen synthesis benchmark ({platform.processor() or platform.machine()}, "
        f"{os.cpu_count()} cores, 1 thread)\n"
    )
    say(
        f"Load average (1/5/15 min) {load_before} before, {load_after} after: a shared machine, "
        "compare the figures within this run.\n"
    )
    kp = profiles["KITTI"]
    say("## Per-stage profile (the real pipeline: load + depth, 4 variants, Zstd-1 shard)\n")
    say(
        f"{kp['frames']} KITTI frames (LiDAR depth)"
        + (f", {profiles['TuSimple']['frames']} TuSimple frames (monocular prior)" if tus else "")
        + f", {SIZE[0]}x{SIZE[1]}, 1 thread; ms per clean frame, per degraded image "
        "(frame / 4) and share of the measured wall.\n"
    )
    for line in profile_table(profiles):
        say(line)
    say(
        f"\nShard: {kp['shard_bytes_per_frame'] / 1e6:.2f} MB per frame with Zstd-1 "
        f"({kp['uncompressed_bytes_per_frame'] / 1e6:.2f} MB without a codec).\n"
    )
    say(f"## Per effect and peers ({len(frames)} x {SIZE[0]}x{SIZE[1]} from {source})\n")
    say(f"load + depth {load_ms:.1f} ms/frame; shard {mb:.1f} MB.\n")
    say("| step | ms per image | x peer chain |\n|---|---:|---:|")
    for k, v in rows.items():
        ratio = f"{np.mean(v) / peer:.2f}" if peer else "-"
        say(f"| {k} | {np.mean(v):.1f} | {ratio} |")

    # The targets of issue 30.
    per_image = kp["wall_ms_per_frame"] / VARIANTS
    say("\n## Targets (issue 30)\n")
    say("| measure | target | measured | met |\n|---|---|---:|---|")
    say(
        f"| end to end per degraded 1024x512 KITTI image, 1 core, depth amortised over 4 | "
        f"<= 40 ms | {per_image:.1f} ms | {'yes' if per_image <= 40 else 'no'} |"
    )
    if peer:
        r = per_image / peer
        say(
            f"| whole process vs the albumentations chain, same frames, same run | <= 0.30x | "
            f"{r:.2f}x ({per_image:.0f} vs {peer:.0f} ms) | {'yes' if r <= 0.30 else 'no'} |"
        )
    projected = None
    if scaling is not None:
        fps1 = scaling["rows"][1]["frames_per_s"]
        fps2 = scaling["rows"][2]["frames_per_s"]
        s21 = fps2 / fps1
        # measured 1-worker pipeline cost per frame, divided by the measured 2-worker scaling
        projected = EIGEN_ZHOU_FRAMES * kp["wall_ms_per_frame"] / 1e3 / s21 / 3600
        say(
            f"| projected eigen_zhou x 4 with --workers 2 | <= 1 h | {projected:.2f} h | "
            f"{'yes' if projected <= 1 else 'no'} |"
        )
    if tus is not None:
        tp = profiles["TuSimple"]
        rt = tp["wall_ms_per_frame"] / kp["wall_ms_per_frame"]
        say(
            f"| TuSimple frame (monocular prior) / KITTI LiDAR frame, whole pipeline | <= 1.5x | "
            f"{rt:.2f}x ({tp['wall_ms_per_frame']:.0f} vs {kp['wall_ms_per_frame']:.0f} ms) | "
            f"{'yes' if rt <= 1.5 else 'no'} |"
        )
    if scaling is not None:
        say(
            f"| --workers 2 over --workers 1, same run | >= 1.8x | {s21:.2f}x "
            f"({fps2:.2f} vs {fps1:.2f} frames/s) | {'yes' if s21 >= 1.8 else 'no'} |"
        )
        say(
            f"\nWorkers: `pipeline.run` on the first {scaling['frames']} frames of the shared "
            f"KITTI drive, shards of {scaling['shard_size']}, spawned pool (start-up included); "
            f"outputs byte-identical across worker counts: "
            f"{'yes' if scaling['identical'] else 'NO'}."
        )
        say(
            f"\nProjection: T = {EIGEN_ZHOU_FRAMES} frames x {kp['wall_ms_per_frame']:.0f} ms "
            f"(one worker's measured wall per frame: load + depth + 4 variants + write) / "
            f"{s21:.2f} (measured --workers 2 scaling) = {projected:.2f} h."
        )
    Path(args.out).write_text(
        json.dumps(
            {
                "source": source,
                "frames": len(frames),
                "load_ms": load_ms,
                "load_average": [load_before, load_after],
                "profiles": profiles,
                "rows": {k: float(np.mean(v)) for k, v in rows.items()},
                "workers": scaling,
                "kitti_projection_h_workers_2": projected,
            },
            indent=1,
        )
    )
    if args.md:
        Path(args.md).write_text("\n".join(md) + "\n")


if __name__ == "__main__":
    sys.exit(main())
