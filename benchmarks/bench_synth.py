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
        [--baseline /work/main --rounds 2]

``--baseline TREE`` profiles that tree's weathergen and this one's in turns, each in a fresh
process (``PYTHONPATH``), and adds a before / after table.
"""

from __future__ import annotations

import argparse
import contextlib
import importlib
import json
import os
import platform
import shutil
import subprocess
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
    """A split file of ``n`` frames of the shared KITTI drive (left camera): its 20 frames in
    order, over again when ``n`` is larger."""
    split = Path(tempfile.mkdtemp()) / "bench_split.txt"
    split.write_text("".join(f"{KITTI_DRIVE} {i % 20} l\n" for i in range(n)))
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
    ("weathergen.effects.compose", "streak_samples", "rain layer (streak splat + blur)"),
    ("weathergen.effects.compose", "splat_streaks", "rain layer (streak splat + blur)"),
    ("weathergen.effects.compose", "expand3", "rain layer (streak splat + blur)"),
    ("weathergen.effects.compose", "composite_streaks", "streak composite (linear light)"),
    ("weathergen.effects.compose", "sample_geometry", "lens drops: trace"),
    ("weathergen.effects.compose", "trace_drops", "lens drops: trace"),
    ("weathergen.effects.compose", "apply_drops", "lens drops: apply (remap + defocus)"),
    ("weathergen.effects.compose", "to_uint8", "to uint8"),
)
# What an older tree's pipeline calls instead (a --baseline before issue 30: rain_layer whole)
OLDER_STAGES = (("weathergen.effects.compose", "rain_layer", "rain layer (streak splat + blur)"),)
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
    (wall) and ``cpu`` (this thread's CPU time) hold each stage's exclusive totals (a stage
    called inside another is taken out of the outer one's time)."""

    def __init__(self):
        self.seconds: dict[str, float] = defaultdict(float)
        self.cpu: dict[str, float] = defaultdict(float)
        self.calls: dict[str, int] = defaultdict(int)
        self._inner: list[list[float]] = []  # wall, cpu spent in wrapped callees, per open call

    def wrap(self, fn, stage: str):
        def timed(*a, **kw):
            self._inner.append([0.0, 0.0])
            t, c = time.perf_counter(), time.thread_time()
            try:
                return fn(*a, **kw)
            finally:
                spent, spent_cpu = time.perf_counter() - t, time.thread_time() - c
                inner, inner_cpu = self._inner.pop()
                self.seconds[stage] += spent - inner
                self.cpu[stage] += spent_cpu - inner_cpu
                self.calls[stage] += 1
                if self._inner:
                    self._inner[-1][0] += spent
                    self._inner[-1][1] += spent_cpu

        return timed

    @contextlib.contextmanager
    def installed(self):
        undo = []
        try:
            for mod_name, attr, stage in STAGES + OLDER_STAGES:
                mod_path, _, cls = mod_name.rpartition(".")
                if cls and cls[0].isupper():
                    owner = getattr(importlib.import_module(mod_path), cls)
                else:
                    owner = importlib.import_module(mod_name)
                fn = owner.__dict__.get(attr)
                if fn is None:  # an OLDER_STAGES function this tree does not have
                    continue
                undo.append((owner, attr, fn))
                setattr(owner, attr, self.wrap(fn, stage))
            yield self
        finally:
            for owner, attr, fn in reversed(undo):
                setattr(owner, attr, fn)


class Clock:
    """Wall and CPU (this thread) seconds of what runs inside ``with clock:``, summed."""

    def __init__(self):
        self.wall = self.cpu = 0.0

    def __enter__(self):
        self._t, self._c = time.perf_counter(), time.thread_time()
        return self

    def __exit__(self, *exc):
        self.wall += time.perf_counter() - self._t
        self.cpu += time.thread_time() - self._c


def profile_stages(ds, n: int, label: str, repeat: int = 1) -> dict:
    """The real pipeline over ``n`` frames of ``ds`` (``repeat`` passes), stage by stage.

    Returns per-frame milliseconds, CPU time of this thread (``cpu``: what one free core would
    take, the machine's other load left out) and wall (``wall``), for the whole and for each
    stage. The whole covers load + depth, render_frame's 4 variants and the Zstd-1 shard write
    (add and close); compression = the Zstd-1 writer's add() less a codec-free writer's add()
    of the same rows (that one's time is not in the whole; its add() is the "HDF5 write")."""
    n = min(n, len(ds))
    cfg = SynthConfig(dataset="demo")
    timer = StageTimer()
    whole, zstd_add, plain_add, close = Clock(), Clock(), Clock(), Clock()
    ds.load(0)  # warm-up: imports, calibration caches
    tmp = Path(tempfile.mkdtemp(prefix="bench_synth_"))
    try:
        with timer.installed():
            for r in range(repeat):
                writers = {}
                for i in range(n):
                    with whole:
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
                        with zstd_add:
                            writers["zstd"].add(frame, i, seed, images, rows)
                    with plain_add:
                        writers["none"].add(frame, i, seed, images, rows)
                with whole, close:
                    writers["zstd"].close()
                writers["none"].close()
                nbytes = (tmp / f"{label}-{r}-zstd.h5").stat().st_size
                plain_bytes = (tmp / f"{label}-{r}-none.h5").stat().st_size
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    count = n * repeat
    out: dict = {
        "frames": n,
        "repeat": repeat,
        "shard_bytes_per_frame": nbytes / n,
        "uncompressed_bytes_per_frame": plain_bytes / n,
    }
    for key, stage_totals in (("wall", timer.seconds), ("cpu", timer.cpu)):
        stages = {k: 1e3 * v / count for k, v in stage_totals.items()}
        write = 1e3 * getattr(plain_add, key) / count
        stages["HDF5 write (no codec, Fletcher-32)"] = write
        stages["compression (Zstd-1)"] = max(0.0, 1e3 * getattr(zstd_add, key) / count - write)
        stages["shard close (digest, checksum, fsync)"] = 1e3 * getattr(close, key) / count
        total = 1e3 * getattr(whole, key) / count
        stages["other (glue, sampling, copies)"] = max(0.0, total - sum(stages.values()))
        out[key] = {"ms_per_frame": total, "stages": stages}
    return out


def profile_table(profiles: dict[str, dict]) -> list[str]:
    """Markdown: one row per stage; per source CPU ms per frame and per degraded image, share
    of the frame's CPU time, and wall ms per frame."""
    names = list(profiles)
    head = "| stage | " + " | ".join(
        f"{k} CPU ms/frame | {k} CPU ms/image | {k} share | {k} wall ms/frame" for k in names
    )
    lines = [head + " |", "|---|" + "---:|---:|---:|---:|" * len(names)]
    for stage in ORDER:
        if not any(stage in p["cpu"]["stages"] for p in profiles.values()):
            continue
        cells = []
        for p in profiles.values():
            ms = p["cpu"]["stages"].get(stage)
            wall = p["wall"]["stages"].get(stage)
            if not ms and not wall:
                cells += ["-", "-", "-", "-"]
            else:
                ms = ms or 0.0
                cells += [
                    f"{ms:.1f}",
                    f"{ms / VARIANTS:.1f}",
                    f"{100 * ms / p['cpu']['ms_per_frame']:.0f} %",
                    f"{wall or 0.0:.1f}",
                ]
        lines.append(f"| {stage} | " + " | ".join(cells) + " |")
    total = []
    for p in profiles.values():
        c, w = p["cpu"]["ms_per_frame"], p["wall"]["ms_per_frame"]
        total += [f"**{c:.1f}**", f"**{c / VARIANTS:.1f}**", "100 %", f"**{w:.1f}**"]
    lines.append("| **whole (measured)** | " + " | ".join(total) + " |")
    return lines


# -- worker scaling -------------------------------------------------------------------------


def workers_scaling(n: int, counts=(1, 2)) -> dict | None:
    """Throughput of ``pipeline.run`` (``--workers`` 1 and 2, a spawned pool) on KITTI frames
    of the shared drive, one worker count after the other in this run.

    After a warm-up run of ``2 n`` frames (page cache, imports), each count runs ``n`` and
    ``2 n`` frames (shards of 4): frames/s = n / (T(2n) - T(n)), the rate of a long run with the
    pool's start-up (spawn, imports, first shard) taken out; the plain n / T(n) is given beside
    it. Also whether the outputs are byte-identical across the
    counts."""
    from weathergen.pipeline import run

    root = data_root() / "kitti_raw"
    if not (root / KITTI_DRIVE).is_dir():
        return None
    out: dict = {"frames": n, "shard_size": 4, "rows": {}, "load_average": load_average()}
    sums: dict[int, list] = {}
    splits = {m: str(kitti_split(m)) for m in (n, 2 * n)}  # one config per size: same bytes
    with tempfile.TemporaryDirectory() as tmp:
        # a warm-up run first: the frames' files in the page cache and the imports done, or
        # the first count's T(n) would carry them and its marginal rate come out too high
        warm = SynthConfig(dataset="kitti", root=str(root), splits=(splits[2 * n],), shard_size=4)
        run(warm, Path(tmp) / "warm-up", workers=1, progress=False)
        for w in counts:
            secs = {}
            for m in (n, 2 * n):
                cfg = SynthConfig(
                    dataset="kitti", root=str(root), splits=(splits[m],), shard_size=4
                )
                t = time.perf_counter()
                run(cfg, Path(tmp) / f"w{w}-{m}", workers=w, progress=False)
                secs[m] = time.perf_counter() - t
            doc = json.loads((Path(tmp) / f"w{w}-{n}" / "manifest.json").read_text())
            sums[w] = sorted((e["file"], e["sha256"]) for e in doc["shards"])
            out["rows"][w] = {
                "seconds_n": secs[n],
                "seconds_2n": secs[2 * n],
                "frames_per_s": n / max(1e-9, secs[2 * n] - secs[n]),
                "frames_per_s_with_startup": n / secs[n],
            }
    out["identical"] = all(x == sums[counts[0]] for x in sums.values())
    out["load_average_after"] = load_average()
    return out


def mean_profile(runs: list[dict]) -> dict:
    """The stage-by-stage mean of several :func:`profile_stages` results of one source."""
    out = dict(runs[0])
    for key in ("wall", "cpu"):
        stages = sorted({k for r in runs for k in r[key]["stages"]})
        out[key] = {
            "ms_per_frame": float(np.mean([r[key]["ms_per_frame"] for r in runs])),
            "stages": {
                k: float(np.mean([r[key]["stages"].get(k, 0.0) for r in runs])) for k in stages
            },
        }
    out["rounds"] = len(runs)
    return out


def child_profiles(tree: str, frames: int) -> dict:
    """:func:`profile_stages` of KITTI (and TuSimple) frames in a fresh process that imports
    weathergen from ``tree`` (this script's own code for the timing)."""
    env = dict(os.environ, PYTHONPATH=str(Path(tree).resolve()))
    cmd = [sys.executable, str(Path(__file__).resolve()), "--child-profile"]
    res = subprocess.run(
        cmd + ["--frames", str(frames)], env=env, capture_output=True, text=True, check=False
    )
    if res.returncode != 0:
        raise RuntimeError(f"profile under {tree} failed:\n{res.stderr[-2000:]}")
    return json.loads(res.stdout.strip().splitlines()[-1])


def own_profiles(frames: int) -> dict:
    ds = kitti_frames(frames)
    if ds is None:
        ds = DemoDataset("test", SIZE, n_frames=frames)
    out = {"KITTI": profile_stages(ds, frames, "kitti", repeat=1)}
    tus = tusimple_frames()
    if tus is not None:
        out["TuSimple"] = profile_stages(tus, frames, "tusimple", repeat=1)
    return out


def turn_pairs(runs: dict[str, list[dict]]) -> list[str]:
    """Markdown: each turn's whole CPU ms per frame, baseline then this tree, their ratio, and
    the median ratio per source (on a machine whose speed drifts, the pairs of one run are
    what compares)."""
    lines = []
    for source in runs["after"][0]:
        pairs = [
            (b[source]["cpu"]["ms_per_frame"], a[source]["cpu"]["ms_per_frame"])
            for b, a in zip(runs["before"], runs["after"], strict=True)
        ]
        cells = ", ".join(f"{b:.1f} -> {a:.1f} ({a / b:.2f})" for b, a in pairs)
        median = float(np.median([a / b for b, a in pairs]))
        lines.append(f"- {source}, whole CPU ms per frame by turn: {cells}; median {median:.2f}")
    return lines


def before_after_table(before: dict, after: dict) -> list[str]:
    """Markdown: CPU ms per frame of each stage, before / after / ratio, per source."""
    names = [k for k in after if k in before]
    head = "| stage | " + " | ".join(f"{k} before | {k} after | {k} after / before" for k in names)
    lines = [head + " |", "|---|" + "---:|---:|---:|" * len(names)]
    for stage in [*ORDER, None]:
        cells = []
        for k in names:
            if stage is None:
                b, a = before[k]["cpu"]["ms_per_frame"], after[k]["cpu"]["ms_per_frame"]
            else:
                b = before[k]["cpu"]["stages"].get(stage, 0.0)
                a = after[k]["cpu"]["stages"].get(stage, 0.0)
            if not b and not a:
                cells += ["-", "-", "-"]
            else:
                cells += [f"{b:.1f}", f"{a:.1f}", f"{a / b:.2f}" if b else "-"]
        if all(c == "-" for c in cells):
            continue
        name = "**whole (CPU ms per frame)**" if stage is None else stage
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    return lines


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--frames", type=int, default=6)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--out", default=str(REPO / "benchmarks" / "synth.json"))
    ap.add_argument("--md", help="also write the Markdown here")
    ap.add_argument("--workers-frames", type=int, default=20, help="0: no worker scaling")
    ap.add_argument("--no-steps", action="store_true", help="leave out the per-effect steps")
    ap.add_argument(
        "--baseline",
        help="a tree to profile side by side with this one (e.g. /work/main), in turns",
    )
    ap.add_argument("--rounds", type=int, default=2, help="turns of baseline / this tree")
    ap.add_argument("--child-profile", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args()
    cv2.setNumThreads(1)
    if args.child_profile:
        print(json.dumps(own_profiles(args.frames)))
        return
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

    # 1. The per-stage profile of the real pipeline, KITTI (LiDAR) and TuSimple (prior); with
    # --baseline, that tree's and this one's in fresh processes, in turns (A B A B ...).
    baseline: dict | None = None
    runs: dict[str, list[dict]] = {"before": [], "after": []}
    if args.baseline:
        for _ in range(args.rounds):
            runs["before"].append(child_profiles(args.baseline, args.frames))
            runs["after"].append(child_profiles(str(REPO), args.frames))
        baseline = {k: mean_profile([r[k] for r in runs["before"]]) for k in runs["before"][0]}
        profiles = {k: mean_profile([r[k] for r in runs["after"]]) for k in runs["after"][0]}
    else:
        profiles = own_profiles(args.frames)

    t = time.perf_counter()
    frames = [ds.load(i) for i in range(min(args.frames, len(ds)))]
    load_ms = 1e3 * (time.perf_counter() - t) / len(frames)
    cfg = SamplingConfig()

    rows: dict[str, list[float]] = {}

    def add(name: str, ms: float) -> None:
        rows.setdefault(name, []).append(ms)

    chain, alb_version = albumentations_chain()

    def bench_frame(i: int, f) -> None:
        vps = sample_variants(cfg, frame_seed(0, "bench", i), f.camera)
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

    peer_cpu: list[float] = []

    def bench_peer(f) -> None:
        if chain is not None:
            fn = lambda: chain(image=f.image)["image"]  # noqa: E731
            c = time.thread_time()
            add(
                f"albumentations {alb_version} RandomRain+RandomFog+Spatter",
                timeit(fn, args.repeat),
            )
            peer_cpu.append(1e3 * (time.thread_time() - c) / (args.repeat + 1))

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
    say(f"`python benchmarks/{Path(sys.argv[0]).name} {' '.join(sys.argv[1:])}`\n")
    say(
        f"Load average (1/5/15 min) {load_before} before, {load_after} after: a shared machine, "
        "compare the figures within this run.\n"
    )
    kp = profiles["KITTI"]
    say("## Per-stage profile (the real pipeline: load + depth, 4 variants, Zstd-1 shard)\n")
    say(
        f"{kp['frames']} KITTI frames (LiDAR depth)"
        + (f", {profiles['TuSimple']['frames']} TuSimple frames (monocular prior)" if tus else "")
        + f", {SIZE[0]}x{SIZE[1]}, 1 thread; CPU ms per clean frame, per degraded image "
        "(frame / 4), share of the frame's CPU time, and wall ms per frame under this load.\n"
    )
    for line in profile_table(profiles):
        say(line)
    say(
        f"\nShard: {kp['shard_bytes_per_frame'] / 1e6:.2f} MB per frame with Zstd-1 "
        f"({kp['uncompressed_bytes_per_frame'] / 1e6:.2f} MB without a codec).\n"
    )
    if baseline is not None:
        say(
            f"## Before / after, side by side in this run ({args.rounds} turns of "
            f"`{args.baseline}` then this tree, each in a fresh process, means)\n"
        )
        say("CPU ms per clean frame.\n")
        for line in before_after_table(baseline, profiles):
            say(line)
        say("")
        for line in turn_pairs(runs):
            say(line)
        say("")
    say(f"## Per effect and peers ({len(frames)} x {SIZE[0]}x{SIZE[1]} from {source})\n")
    say(f"load + depth {load_ms:.1f} ms/frame; shard {mb:.1f} MB.\n")
    say("| step | ms per image | x peer chain |\n|---|---:|---:|")
    for k, v in rows.items():
        ratio = f"{np.mean(v) / peer:.2f}" if peer else "-"
        say(f"| {k} | {np.mean(v):.1f} | {ratio} |")

    # The targets of issue 30: CPU time (what a free core takes), the wall under this load
    # beside it.
    kc, kw = kp["cpu"]["ms_per_frame"], kp["wall"]["ms_per_frame"]
    per_image = kc / VARIANTS
    say("\n## Targets (issue 30)\n")
    say(
        "CPU ms: this thread's CPU time (the work one free core does; the machine's other load "
        "left out); wall ms: elapsed under this run's load.\n"
    )
    say("| measure | target | measured | met |\n|---|---|---:|---|")
    say(
        f"| end to end per degraded 1024x512 KITTI image, 1 core, depth amortised over 4 | "
        f"<= 40 ms | {per_image:.1f} ms CPU ({kw / VARIANTS:.1f} wall) | "
        f"{'yes' if per_image <= 40 else 'no'} |"
    )
    peer_c = float(np.mean(peer_cpu)) if peer_cpu else None
    if peer and peer_c:
        r = per_image / peer_c
        say(
            f"| whole process vs the albumentations chain, same frames, same run | <= 0.30x | "
            f"{r:.2f}x CPU ({per_image:.0f} vs {peer_c:.0f} ms; wall {kw / VARIANTS:.0f} vs "
            f"{peer:.0f} ms = {kw / VARIANTS / peer:.2f}x) | {'yes' if r <= 0.30 else 'no'} |"
        )
    projected = s21 = None
    if scaling is not None:
        fps1 = scaling["rows"][1]["frames_per_s"]
        fps2 = scaling["rows"][2]["frames_per_s"]
        s21 = fps2 / fps1
        # one worker's measured cost per frame on a free core, over the measured 2-worker scaling
        projected = EIGEN_ZHOU_FRAMES * kc / 1e3 / s21 / 3600
        say(
            f"| projected eigen_zhou x 4 with --workers 2 | <= 1 h | {projected:.2f} h | "
            f"{'yes' if projected <= 1 else 'no'} |"
        )
    if tus is not None:
        tc = profiles["TuSimple"]["cpu"]["ms_per_frame"]
        rt = tc / kc
        say(
            f"| TuSimple frame (monocular prior) / KITTI LiDAR frame, whole pipeline | <= 1.5x | "
            f"{rt:.2f}x ({tc:.0f} vs {kc:.0f} ms CPU) | {'yes' if rt <= 1.5 else 'no'} |"
        )
    if scaling is not None:
        say(
            f"| --workers 2 over --workers 1, same run | >= 1.8x | {s21:.2f}x "
            f"({fps2:.2f} vs {fps1:.2f} frames/s) | {'yes' if s21 >= 1.8 else 'no'} |"
        )
        r1, r2 = scaling["rows"][1], scaling["rows"][2]
        say(
            f"\nWorkers: `pipeline.run` (spawned pool, shards of {scaling['shard_size']}) on "
            f"{scaling['frames']} and {2 * scaling['frames']} KITTI frames of the shared drive "
            f"per worker count, load average {scaling['load_average']} before, "
            f"{scaling['load_average_after']} after; frames/s = {scaling['frames']} / "
            f"(T({2 * scaling['frames']}) - T({scaling['frames']})): "
            f"1 worker {r1['seconds_2n']:.1f} - {r1['seconds_n']:.1f} s, "
            f"2 workers {r2['seconds_2n']:.1f} - {r2['seconds_n']:.1f} s "
            f"(with start-up: {r1['frames_per_s_with_startup']:.2f} and "
            f"{r2['frames_per_s_with_startup']:.2f} frames/s); outputs byte-identical across "
            f"worker counts: {'yes' if scaling['identical'] else 'NO'}."
        )
        say(
            f"\nProjection: T = N x t_1 / S_2 = {EIGEN_ZHOU_FRAMES} frames x {kc:.0f} ms "
            f"(t_1: one worker's CPU time per frame, load + depth + 4 variants + write, measured "
            f"above) / {s21:.2f} (S_2: the measured --workers 2 scaling) = {projected:.2f} h; "
            f"with the wall per frame under this run's load ({kw:.0f} ms) "
            f"{EIGEN_ZHOU_FRAMES * kw / 1e3 / s21 / 3600:.2f} h."
        )
    Path(args.out).write_text(
        json.dumps(
            {
                "source": source,
                "frames": len(frames),
                "load_ms": load_ms,
                "load_average": [load_before, load_after],
                "profiles": profiles,
                "baseline": {"tree": args.baseline, "profiles": baseline},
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
