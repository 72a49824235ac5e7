"""Shard read throughput against what training consumes.

Synthesises demo shards at the paper's 1024 x 512 (or reads ``--shards DIR``), then measures the
training read path: ``ShardSet.pair`` (HDF5 + Zstd decode of one degraded and one clean image),
``PairDataset`` full frames and 256 x 256 training crops with flips (uint8 -> float CHW), and a
``DataLoader`` with ``--workers`` processes.  A crop still decodes the whole frame pair (one chunk
is one image), so training at S samples/s needs S x 2 x W x H x 3 bytes/s decoded whatever the
crop.  The consumers are the training rates of ``bench_train.py --json`` (``--train-json``) and
``bench_ddp.py --json`` (``--ddp-json``), else one short measurement of ours71 here.  The files
were just written, so they are read from the page cache: this is decode throughput, the figure
that matters once a disk delivers the compressed MB/s in the table.

    python benchmarks/bench_io.py [--frames 8] [--workers 2] [--train-json benchmarks/train.json]
"""

from __future__ import annotations

import argparse
import json
import math
import os
import shutil
import tempfile
import time
from pathlib import Path


def timed(fn, n: int) -> float:
    """Items per second of ``fn(i)`` over i in range(n) (after one warm-up call)."""
    fn(0)
    t = time.perf_counter()
    for i in range(n):
        fn(i)
    return n / (time.perf_counter() - t)


def own_consumer(device: str, steps: int) -> dict:
    """ours71 training samples/s at 256 x 256 crops, batch 2, fp32 (bench_train's setting)."""
    import torch

    from enhance.losses import charbonnier
    from enhance.models import build

    dev = torch.device(device)
    torch.manual_seed(0)
    m = build("ours71").to(dev, memory_format=torch.channels_last).train()
    opt = torch.optim.Adam(m.parameters(), 1e-4)
    x = torch.rand(2, 3, 256, 256, device=dev).contiguous(memory_format=torch.channels_last)

    def step():
        loss = charbonnier(m(x), x)
        opt.zero_grad()
        loss.backward()
        opt.step()

    step()
    if dev.type == "cuda":
        torch.cuda.synchronize()
    t = time.perf_counter()
    for _ in range(steps):
        step()
    if dev.type == "cuda":
        torch.cuda.synchronize()
    return {"ours71 fp32 256x256 (measured here)": 2 * steps / (time.perf_counter() - t)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--shards", help="read this shard folder instead of synthesising one")
    ap.add_argument("--frames", type=int, default=8, help="demo frames to synthesise (x4 pairs)")
    ap.add_argument("--size", default="1024x512")
    ap.add_argument("--workers", type=int, default=2, help="DataLoader workers for the last row")
    ap.add_argument("--train-json", help="bench_train.py --json output (the consumers)")
    ap.add_argument("--ddp-json", help="bench_ddp.py --json output (more consumers)")
    ap.add_argument("--device", default="cpu", help="device of the own consumer measurement")
    ap.add_argument("--steps", type=int, default=2, help="own consumer: timed steps")
    ap.add_argument("--json", help="also write the results here")
    args = ap.parse_args()

    import cv2
    import torch
    from torch.utils.data import DataLoader

    from enhance.data import PairDataset
    from weathergen.shards import open_shards

    cv2.setNumThreads(1)
    torch.set_num_threads(1)
    tmp = None
    if args.shards:
        shards = Path(args.shards)
        split = "train" if any(shards.glob("train-*.h5")) else None
    else:
        from weathergen.pipeline import SynthConfig, run

        w, h = (int(v) for v in args.size.lower().split("x"))
        tmp = Path(tempfile.mkdtemp(prefix="bench_io_"))
        shards, split = tmp / "shards", "train"
        t = time.perf_counter()
        cfg = SynthConfig(
            dataset="demo",
            splits=("train",),
            size=(w, h),
            shard_size=max(1, args.frames // 2),
            dataset_options={"n_frames": args.frames},
        )
        run(cfg, shards, workers=1, progress=False)
        synth_s = time.perf_counter() - t
    try:
        ss = open_shards(shards, split)
        n = len(ss)
        deg, clean = ss.pair(0)
        pair_mb = (deg.nbytes + clean.nbytes) / 1e6
        files = sorted(set(ss.files))
        disk_mb = sum(p.stat().st_size for p in files) / 1e6
        # compressed bytes one pair reads: a degraded chunk and a clean chunk (the depth and
        # labels in the files are not read by training)
        import h5py

        stored = {"degraded": [0, 0], "clean": [0, 0]}
        for p in files:
            with h5py.File(p, "r") as f:
                for key, acc in stored.items():
                    acc[0] += f[key].id.get_storage_size()
                    acc[1] += f[key].shape[0]
        disk_per_pair = sum(b / max(c, 1) for b, c in stored.values()) / 1e6
        h, w = deg.shape[:2]
        rows = []

        def row(name, pairs_s):
            rows.append(
                {
                    "reader": name,
                    "pairs_s": pairs_s,
                    "decoded_mb_s": pairs_s * pair_mb,
                    "compressed_mb_s": pairs_s * disk_per_pair,
                }
            )

        reads = max(n, 64)  # several passes over a small folder
        row("ShardSet.pair (uint8, 1 process)", timed(lambda i: ss.pair(i % n), reads))
        full = PairDataset(shards, split)
        row("PairDataset full frame -> float (1 process)", timed(lambda i: full[i % n], reads))
        crop = PairDataset(shards, split, crop=256, flip=True)
        row("PairDataset 256 crop + flips (1 process)", timed(lambda i: crop[(0, i % n)], reads))
        if args.workers > 0:
            loader = DataLoader(crop, batch_size=4, shuffle=True, num_workers=args.workers)
            t, seen = time.perf_counter(), 0
            for epoch in range(1 + max(1, reads // n)):  # epoch 0 pays the worker start-up
                if epoch == 1:
                    t, seen = time.perf_counter(), 0
                for d, _ in loader:
                    seen += d.shape[0]
            row(f"DataLoader, {args.workers} workers, 256 crops", seen / (time.perf_counter() - t))

        consumers: dict[str, float] = {}
        if args.train_json and Path(args.train_json).is_file():
            doc = json.loads(Path(args.train_json).read_text())
            for model, r in doc.get("rows", {}).items():
                for k, v in r.items():
                    if k.startswith("train_") and "samples_per_s" in v:
                        consumers[f"{model} {k[6:]} (bench_train)"] = v["samples_per_s"]
        if args.ddp_json and Path(args.ddp_json).is_file():
            doc = json.loads(Path(args.ddp_json).read_text())
            for r in doc.get("runs", []):
                if r.get("samples_per_s"):
                    consumers[f"{r['model']} {r['label']} (bench_ddp)"] = r["samples_per_s"]
        if not consumers:
            consumers = own_consumer(args.device, args.steps)

        best_single = rows[0]["pairs_s"]
        print(f"# Shard read throughput vs training consumption ({w}x{h} frames)\n")
        src = (
            f"{shards}"
            if args.shards
            else f"{args.frames} demo frames synthesised ({synth_s:.0f} s)"
        )
        print(
            f"Shards: {src}; {n} pairs in {len(files)} files, {disk_mb:.1f} MB on disk "
            f"({disk_per_pair:.2f} MB compressed per pair read, {pair_mb:.2f} MB decoded: "
            f"degraded + clean uint8). Page-cache reads; 1 thread per process.\n"
        )
        print("| reader | pairs/s | decoded MB/s | compressed MB/s |\n|---|---:|---:|---:|")
        for r in rows:
            print(
                f"| {r['reader']} | {r['pairs_s']:.1f} | {r['decoded_mb_s']:.0f} | "
                f"{r['compressed_mb_s']:.0f} |"
            )
        print(
            "\n| training consumer | samples/s | decoded MB/s needed | compressed MB/s needed | "
            "reader headroom (1 process) | reader processes needed |\n"
            "|---|---:|---:|---:|---:|---:|"
        )
        cons_rows = []
        for name, sps in consumers.items():
            head = best_single / sps if sps else float("inf")
            cons_rows.append({"consumer": name, "samples_s": sps, "headroom": head})
            print(
                f"| {name} | {sps:.2f} | {sps * pair_mb:.1f} | {sps * disk_per_pair:.1f} | "
                f"{head:.1f}x | {max(1, math.ceil(1 / head)) if head > 0 else '-'} |"
            )
        print(
            "\n(headroom = ShardSet.pair pairs/s in one process / training samples/s; above 1x "
            "the reader in the training process keeps up, below it needs that many DataLoader "
            "workers)"
        )
        if args.json:
            Path(args.json).write_text(
                json.dumps(
                    {
                        "frame": [w, h],
                        "pair_mb": pair_mb,
                        "compressed_mb_per_pair": disk_per_pair,
                        "readers": rows,
                        "consumers": cons_rows,
                    },
                    indent=1,
                )
            )
    finally:
        if tmp is not None:
            shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    main()
