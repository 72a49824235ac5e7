"""Weather on the fly: can one DataLoader worker feed the training step?

Images per second of one process (= one DataLoader worker, one thread) for what ``enhance
train --online`` does per sample, beside the training step it feeds and the albumentations
RandomRain + RandomFog + Spatter chain that ``bench_synth.py`` builds (reused from there):

- weathergen transform, full frame: ``OnlineWeather`` over frames in memory (one draw, all
  three effects of the paper's protocol; the render itself);
- ``OnlinePairDataset`` item: what a worker does per sample under ``--online --crop C``: read a
  clean frame + depth from the shards, draw, render the full frame, crop, flip, tensor;
- ``PairDataset`` item: the stored pairs' path it replaces (read degraded + clean, crop, tensor);
- a DataLoader with one worker over ``OnlinePairDataset``, batches of ``--batch``: the same,
  with the worker's inter-process transfer;
- albumentations 2.0.8's chain on the same full frames (``make bench-online`` installs it;
  without it the row is left out);
- the training step of ``--model`` (ours33) on ``--batch`` x ``--crop``^2 crops (the README's CPU
  example: ``--crop 128``, batch 8), fp32, measured by ``bench_train.py``'s child in its own
  process.

"workers to feed the step" = training samples/s / the row's images/s. Frames: the KITTI sample
in ../shared/data (LiDAR depth) when present, else the demo scenes, synthesised to shards at
``--size`` in a temporary folder first. Prints a Markdown table and writes it to ``--md``
(default benchmarks/bench_online.md).

    python benchmarks/bench_online.py [--frames 4] [--repeat 3] [--size 1024x512]
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

import common
import numpy as np
from bench_synth import albumentations_chain, kitti_frames, timeit
from common import cpu_name, fmt

REPO = Path(__file__).resolve().parents[1]


def synth_shards(out: Path, frames: int, size: tuple[int, int]) -> str:
    """Shards of ``frames`` KITTI sample frames (else demo frames) at ``size`` in ``out``;
    returns where the frames came from."""
    from weathergen.pipeline import SynthConfig, run

    ds = kitti_frames(frames)
    if ds is not None:
        cfg = SynthConfig(
            dataset="kitti", root=str(ds.root), splits=(str(ds.split_file),), size=size
        )
        source = "KITTI sample (LiDAR depth)"
    else:
        cfg = SynthConfig(
            dataset="demo", splits=("train",), size=size, dataset_options={"n_frames": frames}
        )
        source = "demo scenes (exact depth)"
    run(cfg, out, progress=False)
    return source


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--frames", type=int, default=4, help="clean frames")
    ap.add_argument("--repeat", type=int, default=3, help="timed runs per frame (median)")
    ap.add_argument("--size", default="1024x512", help="frame WIDTHxHEIGHT (synth's default)")
    ap.add_argument("--model", default="ours33")
    ap.add_argument("--crop", type=int, default=128)
    ap.add_argument("--batch", type=int, default=8)
    ap.add_argument("--steps", type=int, default=2, help="timed training steps after a warm-up")
    ap.add_argument("--loader-batches", type=int, default=3, help="timed DataLoader batches")
    ap.add_argument("--md", default=str(REPO / "benchmarks" / "bench_online.md"))
    ns = ap.parse_args()
    size = tuple(int(v) for v in ns.size.lower().split("x"))
    ns.device, ns.threads = "cpu", 1

    import cv2
    import torch

    cv2.setNumThreads(1)
    torch.set_num_threads(1)
    from enhance.data import OnlinePairDataset, PairDataset, train_loader
    from weathergen.shards import read_manifest
    from weathergen.transforms import FrameList, OnlineWeather, ShardFrames

    load0 = os.getloadavg()[0]
    rows: list[tuple[str, float]] = []  # (what, ms per image)
    with tempfile.TemporaryDirectory() as tmp:
        t = time.perf_counter()
        source = synth_shards(Path(tmp), ns.frames, size)
        synth_s = time.perf_counter() - t
        split = read_manifest(tmp)["shards"][0]["split"]
        shard_frames = ShardFrames(tmp, split)
        n = len(shard_frames)
        memory = FrameList([shard_frames.frame(i) for i in range(n)])
        weather = OnlineWeather(memory, shard_frames.transform(), seed=0)
        keys = [(0, i) for i in range(len(weather))][: max(n, 4)]

        def per_item(fn) -> float:
            return float(np.mean([timeit(lambda k=k: fn(k), ns.repeat) for k in keys]))

        rows.append(
            ("weathergen transform, full frame (render only)", per_item(weather.__getitem__))
        )
        online = OnlinePairDataset(tmp, split, crop=ns.crop, flip=True, seed=0)
        rows.append(
            (
                f"OnlinePairDataset item (shard read + render + {ns.crop} crop)",
                per_item(online.__getitem__),
            )
        )
        stored = PairDataset(tmp, split, crop=ns.crop, flip=True, seed=0)
        rows.append(
            (f"PairDataset item (stored pair, {ns.crop} crop)", per_item(stored.__getitem__))
        )
        chain, version = albumentations_chain()
        if chain is not None:
            images = [memory.frame(i)[0] for i in range(n)]
            ms = float(
                np.mean(
                    [timeit(lambda im=im: chain(image=im)["image"], ns.repeat) for im in images]
                )
            )
            rows.append((f"albumentations {version} RandomRain+RandomFog+Spatter, full frame", ms))
        # one DataLoader worker: the first batch (worker start-up) is not timed
        batches = ns.loader_batches + 1
        epochs = -(-batches * ns.batch // len(online))
        it = (b for e in range(epochs) for b in train_loader(online, ns.batch, e, 0, workers=1))
        next(it)
        t = time.perf_counter()
        for _ in range(ns.loader_batches):
            next(it)
        loader_ms = 1e3 * (time.perf_counter() - t) / (ns.loader_batches * ns.batch)
        rows.append(
            (f"DataLoader, 1 worker, batches of {ns.batch} over OnlinePairDataset", loader_ms)
        )

    step = common.run_child(
        str(Path(__file__).with_name("bench_train.py")),
        ns,
        mode="train",
        model=ns.model,
        precision="fp32",
        crop=ns.crop,
        batch=ns.batch,
        steps=ns.steps,
    )
    train_sps = step.get("samples_per_s")
    load1 = os.getloadavg()[0]

    lines = [
        f"# bench_online: weather on the fly against the training step ({cpu_name()}, "
        f"{os.cpu_count()} cores, 1 thread per process)",
        "",
        f"Frames: {n} x {size[0]}x{size[1]} from {source} (synthesised to shards in "
        f"{synth_s:.0f} s); {ns.repeat} timed runs per item after a warm-up, median, mean over "
        f"items. Training step: {ns.model}, {ns.batch} x {ns.crop}x{ns.crop} crops, fp32, "
        f"channels_last, Adam, {ns.steps} timed steps (bench_train.py): "
        f"{fmt(train_sps, '.2f')} samples/s ({fmt(step.get('step_s'), '.1f')} s a step)"
        + (f"; error: {step['error']}" if "error" in step else "")
        + ".",
        f"Load average (1 min) {load0:.1f} at the start, {load1:.1f} at the end, on "
        f"{os.cpu_count()} cores shared with other jobs: absolute times are inflated, the ratios "
        "are what to read.",
        "",
        "| per sample | ms / image | images/s per worker | workers to feed one training step |",
        "|---|---:|---:|---:|",
    ]
    for what, ms in rows:
        ips = 1e3 / ms
        need = f"{train_sps / ips:.3f}" if train_sps else "-"
        lines.append(f"| {what} | {ms:.1f} | {ips:.1f} | {need} |")
    if train_sps:
        lines.append(
            f"| training step ({ns.model}, batch {ns.batch}, {ns.crop}^2, fp32) | "
            f"{1e3 / train_sps:.0f} | {train_sps:.2f} (samples/s) | - |"
        )
    text = "\n".join(lines) + "\n"
    print(text)
    Path(ns.md).write_text(text)
    print(f"written to {ns.md}", file=sys.stderr)


if __name__ == "__main__":
    main()
