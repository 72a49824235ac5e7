"""Synthesis throughput on a Dask LocalCluster of 1 and 2 workers, and the scaling ratio.

Runs ``weathergen synth --dataset demo --scheduler local --workers N`` (what a user runs) for
each N, timing the whole command, then the same synthesis submitted to a LocalCluster of N
workers that is already up and warm (``weathergen.pipeline.run(scheduler=ADDRESS)``), so the
table gives both the wall time and the throughput without Python and cluster start-up (what a
long run sees).  Checks that every output is byte-identical whatever N (the manifests' SHA-256
lists agree).

    python benchmarks/bench_dask.py [--frames 12] [--size 512x256] [--shard-size 4]

``--frames`` is per demo split (train and test): 12 gives 24 clean frames, 96 degraded images.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def synth_on_cluster(out: Path, args, workers: int) -> float:
    """Seconds of the synthesis alone on a started, warmed LocalCluster of ``workers``."""
    from weathergen.distributed import connect
    from weathergen.pipeline import SynthConfig, run

    w, h = (int(v) for v in args.size.lower().split("x"))
    cfg = SynthConfig(
        dataset="demo",
        size=(w, h),
        shard_size=args.shard_size,
        dataset_options={"n_frames": args.frames},
    )
    with connect("local", workers) as client:
        client.wait_for_workers(workers)
        client.run(lambda: __import__("weathergen.pipeline"))  # imports done on every worker
        t = time.perf_counter()
        run(cfg, out, scheduler=client.scheduler.address, progress=False)
        return time.perf_counter() - t


def synth(out: Path, args, workers: int) -> float:
    cmd = [sys.executable, "-m", "weathergen.cli", "synth", "--dataset", "demo"]
    cmd += ["--out", str(out), "--size", args.size, "--demo-frames", str(args.frames)]
    cmd += ["--shard-size", str(args.shard_size), "--scheduler", "local"]
    cmd += ["--workers", str(workers), "--quiet"]
    t = time.perf_counter()
    res = subprocess.run(cmd, capture_output=True, text=True, cwd=REPO)
    if res.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)} failed:\n{res.stderr[-2000:]}")
    return time.perf_counter() - t


def digests(out: Path) -> list:
    doc = json.loads((out / "manifest.json").read_text())
    return sorted((s["file"], s.get("sha256")) for s in doc["shards"])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--frames", type=int, default=12, help="demo frames per split (x2 splits)")
    ap.add_argument("--size", default="512x256")
    ap.add_argument("--shard-size", type=int, default=4)
    ap.add_argument("--workers", default="1,2", help="worker counts to compare")
    ap.add_argument("--json", help="also write the results here")
    args = ap.parse_args()
    counts = [int(x) for x in args.workers.split(",")]
    tmp = Path(tempfile.mkdtemp(prefix="bench_dask_"))
    rows = []
    try:
        for n in counts:
            wall = synth(tmp / f"w{n}", args, n)
            warm = synth_on_cluster(tmp / f"c{n}", args, n)
            doc = json.loads((tmp / f"w{n}" / "manifest.json").read_text())
            clean = sum(s["n_clean"] for s in doc["shards"])
            degraded = sum(s["n_degraded"] for s in doc["shards"])
            rows.append(
                {
                    "workers": n,
                    "wall_s": wall,
                    "synth_s": warm,
                    "clean": clean,
                    "degraded": degraded,
                    "shards": len(doc["shards"]),
                    "frames_per_s_wall": clean / wall,
                    "frames_per_s": clean / warm,
                }
            )
            print(f"  {n} workers: {rows[-1]}", file=sys.stderr, flush=True)
        ref = digests(tmp / f"w{counts[0]}")
        same = all(digests(tmp / f"{k}{n}") == ref for n in counts for k in "wc")
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    base = rows[0]
    print(f"# Dask LocalCluster synthesis, demo {args.size}, {os.cpu_count()} CPUs\n")
    print(
        f"{base['clean']} clean frames ({args.frames} per split), {base['degraded']} degraded "
        f"images, {base['shards']} shard tasks of {args.shard_size} frames; "
        f"`weathergen synth --scheduler local --workers N`, single-threaded workers.\n"
    )
    print(
        "| workers | CLI wall s | frames/s (CLI wall) | synthesis s on a started cluster | "
        "frames/s | degraded images/s | scaling vs 1 |\n|---:|---:|---:|---:|---:|---:|---:|"
    )
    for r in rows:
        print(
            f"| {r['workers']} | {r['wall_s']:.1f} | {r['frames_per_s_wall']:.2f} | "
            f"{r['synth_s']:.1f} | {r['frames_per_s']:.2f} | "
            f"{r['degraded'] / r['synth_s']:.1f} | "
            f"{r['frames_per_s'] / base['frames_per_s']:.2f}x |"
        )
    print(
        "\n(CLI wall: the whole `weathergen synth` command, Python start-up and cluster start "
        "included; started cluster: the same run submitted to a LocalCluster already up, which "
        "is the throughput a long run sees)"
    )
    print(f"\nOutputs byte-identical across worker counts: {'yes' if same else 'NO'}.")
    if args.json:
        Path(args.json).write_text(json.dumps({"rows": rows, "identical": same}, indent=1))


if __name__ == "__main__":
    main()
