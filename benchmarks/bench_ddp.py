"""Training samples/s: one process against DistributedDataParallel with 2 processes.

The same run (model, crops, global batch, steps) as fresh processes through the harness
(``enhance.train.launch``, what ``enhance train --nproc N`` calls): one process with 1 thread and
with all the cores' threads, then N processes (gloo on CPU, nccl on CUDA) with cores / N threads
each, with BatchNorm over the global batch (``sync_bn``, the default) and with per-rank
BatchNorm.  The
rate is global samples over the steps after ``--warmup`` (from rank 0's log.csv), so the
process start-up, which the table gives separately, is left out.

    python benchmarks/bench_ddp.py [--model ours71] [--model-kwargs '{"stages": 1}'] [--crop 64]
                                   [--batch 8] [--steps 6] [--warmup 2]

On CUDA the DDP rows need as many GPUs as processes (NCCL cannot share one GPU between ranks);
with fewer they are skipped.
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]

RUN = """
import json, sys
from enhance.train import TrainConfig, launch
doc = json.loads(sys.argv[1])
if __name__ == "__main__":
    launch(TrainConfig(**doc["cfg"]), nproc=doc["nproc"], threads=doc["threads"])
"""


def run(cfg: dict, nproc: int, threads: int, warmup: int) -> dict:
    script = Path(cfg["out"]).parent / f"run_{Path(cfg['out']).name}.py"
    script.write_text(RUN)
    env = dict(os.environ, OMP_NUM_THREADS=str(threads), PYTHONPATH=str(REPO))
    env.pop("WORLD_SIZE", None)
    doc = json.dumps({"cfg": cfg, "nproc": nproc, "threads": threads})
    t = time.perf_counter()
    res = subprocess.run(
        [sys.executable, str(script), doc], capture_output=True, text=True, env=env, cwd=REPO
    )
    wall = time.perf_counter() - t
    if res.returncode != 0:
        return {"error": (res.stderr.strip().splitlines() or ["failed"])[-1], "wall_s": wall}
    rows = list(csv.DictReader(open(Path(cfg["out"]) / "log.csv")))
    el = [float(r["elapsed_s"]) for r in rows]
    losses = [float(r["loss"]) for r in rows]
    timed = len(el) - warmup
    sps = cfg["batch_size"] * timed / (el[-1] - el[warmup - 1]) if timed > 0 else None
    return {
        "wall_s": wall,
        "train_s": el[-1],
        "startup_s": wall - el[-1],
        "samples_per_s": sps,
        "steps": len(rows),
        "final_loss": losses[-1],
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--model", default="ours71")
    ap.add_argument("--model-kwargs", default='{"stages": 1}', help="JSON")
    ap.add_argument("--crop", type=int, default=64)
    ap.add_argument("--batch", type=int, default=8, help="global batch")
    ap.add_argument("--steps", type=int, default=6, help="steps in all (warm-up included)")
    ap.add_argument("--warmup", type=int, default=2, help="first steps left out of the rate")
    ap.add_argument("--nproc", type=int, default=2)
    ap.add_argument("--frames", type=int, default=16, help="demo train frames (x4 pairs)")
    ap.add_argument("--size", default="256x128", help="demo frame WIDTHxHEIGHT")
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--no-per-rank-bn", action="store_true", help="skip the sync_bn=False row")
    ap.add_argument("--json", help="also write the results here")
    args = ap.parse_args()

    import torch

    from weathergen.pipeline import SynthConfig
    from weathergen.pipeline import run as synth

    cuda = args.device.startswith("cuda")
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    gpus = torch.cuda.device_count() if cuda else 0
    w, h = (int(v) for v in args.size.lower().split("x"))
    tmp = Path(tempfile.mkdtemp(prefix="bench_ddp_"))
    runs = []
    try:
        shards = tmp / "shards"
        synth(
            SynthConfig(
                dataset="demo",
                splits=("train",),
                size=(w, h),
                shard_size=max(1, args.frames // 2),
                dataset_options={"n_frames": args.frames},
            ),
            shards,
            workers=1,
            progress=False,
        )
        base = dict(
            shards=str(shards),
            model=args.model,
            model_kwargs=json.loads(args.model_kwargs),
            crop=args.crop,
            batch_size=args.batch,
            max_steps=args.steps,
            epochs=10_000,
            workers=0,
            device=args.device,
            progress=False,
        )
        # one process with 1 thread and with every core's thread: on a small (or shared,
        # oversubscribed) machine the intra-op threads of one process can cost more than they
        # bring, and the honest baseline is the faster of the two
        plan = [("1 process, 1 thread", 1, 1, True)]
        if cores > 1:
            plan.append((f"1 process, {cores} threads", 1, cores, True))
        label = f"DDP {args.nproc} processes"
        plan.append((f"{label}, global BatchNorm", args.nproc, max(1, cores // args.nproc), True))
        if not args.no_per_rank_bn:
            plan.append(
                (f"{label}, per-rank BatchNorm", args.nproc, max(1, cores // args.nproc), False)
            )
        for k, (name, nproc, threads, sync_bn) in enumerate(plan):
            if cuda and nproc > max(gpus, 1):
                runs.append({"label": name, "skipped": f"needs {nproc} GPUs, have {gpus}"})
                continue
            cfg = dict(base, out=str(tmp / f"run{k}"), sync_bn=sync_bn)
            r = run(cfg, nproc, threads, args.warmup)
            r.update(label=name, nproc=nproc, threads=threads, model=args.model)
            runs.append(r)
            print(f"  {name}: {r}", file=sys.stderr, flush=True)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)

    singles = [r.get("samples_per_s") or 0 for r in runs if r.get("nproc") == 1]
    one = max(singles) if singles else None
    dev = torch.cuda.get_device_name(0) if cuda else f"{cores} CPU cores"
    print(f"# Training samples/s, 1 process vs DDP ({args.device}, {dev})\n")
    print(
        f"{args.model} {json.loads(args.model_kwargs) or ''} on {args.crop} x {args.crop} crops "
        f"of demo frames, global batch {args.batch} ({args.batch // args.nproc} per rank under "
        f"DDP), Adam, fp32, {args.steps} steps, rate over the last {args.steps - args.warmup}.\n"
    )
    print(
        "| run | processes x threads | samples/s | vs best 1 process | start-up s | final loss |\n"
        "|---|---|---:|---:|---:|---:|"
    )
    for r in runs:
        if "skipped" in r or "error" in r:
            print(f"| {r['label']} | - | - | - | - | {r.get('skipped') or r.get('error')} |")
            continue
        sps = r["samples_per_s"]
        ratio = f"{sps / one:.2f}x" if one and sps else "-"
        print(
            f"| {r['label']} | {r['nproc']} x {r['threads']} | {sps:.2f} | {ratio} | "
            f"{r['startup_s']:.1f} | {r['final_loss']:.4f} |"
        )
    print(
        "\n(start-up: process start, imports, process group and shard opening, left out of the "
        "rate. Final losses: with global BatchNorm a DDP step is the single-process step up to "
        "float summation order, and a freshly initialised deep BatchNorm net amplifies that: "
        "feeding one process the same ours71 batch in another sample order moves its first "
        "loss by ~4e-4 relative, about what DDP does here; tests/test_ddp.py checks 2e-6 on a "
        "small net. Per-rank BatchNorm normalises by each rank's slice: another computation)"
    )
    if args.json:
        Path(args.json).write_text(json.dumps({"device": dev, "runs": runs}, indent=1))


if __name__ == "__main__":
    main()
