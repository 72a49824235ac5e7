"""Run every benchmark of the project and write benchmarks/RESULTS.md (``make bench``).

Each benchmark runs as its own process (its stdout, Markdown, goes into RESULTS.md as is; its
stderr shows progress here), in this order:

    synth   bench_synth.py   ms/image per effect and end to end, albumentations beside it
    shards  bench_shards.py  HDF5 write / read MB/s and ratio per filter, Fletcher-32 cost
    memory  bench_memory.py  RSS over a long synthesis run and its slope
    train   bench_train.py   training samples/s, inference latency and memory per model
    ddp     bench_ddp.py     training samples/s, 1 process vs DDP 2 processes
    io      bench_io.py      shard read MB/s against what training (train, ddp) consumes
    dask    bench_dask.py    synthesis throughput on a Dask LocalCluster, 1 vs 2 workers

The header records the hardware, the versions, the load average before and after (the machine
may be shared: read ratios, not absolute figures) and the device: the training and inference
benchmarks run on CUDA when ``--device cuda`` (or ``auto`` with a GPU present), otherwise on the
CPU, and RESULTS.md says which; synthesis always runs on the CPU.

    python benchmarks/run_all.py                 # ~15-20 min on a (busy) 2-core CPU
    python benchmarks/run_all.py --quick         # ~5 min: fewer frames, steps and models
    python benchmarks/run_all.py --only ddp,dask --out /tmp/RESULTS.md
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import os
import platform
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
REPO = HERE.parent

# name: (script, full-run arguments, --quick arguments, what it measures)
TINY = '{"stages": 1, "n_layers": [4, 2], "growth": [8, 16]}'
BENCHES: dict[str, tuple[str, list[str], list[str], str]] = {
    "synth": (
        "bench_synth.py",
        ["--frames", "4", "--repeat", "2", "--workers-frames", "8"],
        ["--frames", "1", "--repeat", "1", "--workers-frames", "0"],
        "synthesis per-stage profile, ms/image per effect, end to end, peers, targets",
    ),
    "shards": (
        "bench_shards.py",
        ["--images", "24"],
        ["--images", "6"],
        "HDF5 write / read MB/s per filter",
    ),
    "memory": (
        "bench_memory.py",
        ["--frames", "1000"],
        ["--frames", "150"],
        "RSS slope over a long synthesis run",
    ),
    "train": (
        "bench_train.py",
        # fp32 training at 128 x 128 crops and bf16 inference at 1024 x 512: bf16 training at
        # bench_train's default 256 x 256 takes minutes per step on a small CPU
        ["--steps", "1", "--crop", "128", "--train-precisions", "fp32", "--size", "1024x512"],
        ["--models", "ours71,ours33,prenet", "--steps", "1", "--crop", "64"]
        + ["--train-precisions", "fp32", "--size", "256x128"],
        "training samples/s, inference latency and memory per model",
    ),
    "ddp": (
        "bench_ddp.py",
        ["--model", "ours71", "--model-kwargs", '{"stages": 1}', "--crop", "64", "--batch", "8"]
        + ["--steps", "6", "--warmup", "2"],
        ["--model", "ours33", "--model-kwargs", TINY, "--crop", "32", "--batch", "4"]
        + ["--steps", "4", "--warmup", "1", "--frames", "4", "--no-per-rank-bn"],
        "training samples/s, 1 process vs DDP 2 processes",
    ),
    "io": (
        "bench_io.py",
        ["--frames", "8"],
        ["--frames", "4"],
        "shard read MB/s vs training consumption",
    ),
    "dask": (
        "bench_dask.py",
        ["--frames", "12"],
        ["--frames", "6"],
        "Dask LocalCluster synthesis, 1 vs 2 workers",
    ),
}
DEVICE_AWARE = ("train", "ddp", "io")


def _version(mod: str) -> str:
    try:
        m = __import__(mod)
    except Exception:  # noqa: BLE001  (absent or broken: say so)
        return "not installed"
    return str(getattr(m, "__version__", "?"))


def cpu_model() -> str:
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def mem_gib() -> str:
    try:
        with open("/proc/meminfo") as f:
            kb = int(next(ln for ln in f if ln.startswith("MemTotal")).split()[1])
        return f"{kb / 2**20:.1f} GiB"
    except (OSError, StopIteration, ValueError):
        return "?"


def loadavg() -> str:
    try:
        return " / ".join(f"{x:.2f}" for x in os.getloadavg())
    except OSError:
        return "?"


def cpu_ticks() -> list[int] | None:
    """The aggregate /proc/stat CPU counters (user nice system idle iowait irq softirq steal)."""
    try:
        with open("/proc/stat") as f:
            return [int(x) for x in f.readline().split()[1:9]]
    except (OSError, ValueError):
        return None


def steal_share(a: list[int] | None, b: list[int] | None) -> str:
    """Share of the CPU time the hypervisor gave to others between two cpu_ticks() samples."""
    if not a or not b:
        return "?"
    d = [y - x for x, y in zip(a, b, strict=True)]
    total = sum(d)
    return f"{100 * d[7] / total:.0f}%" if total > 0 else "?"


def git_rev() -> str:
    try:
        rev = subprocess.run(
            ["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True, cwd=REPO
        ).stdout.strip()
        dirty = subprocess.run(
            ["git", "status", "--porcelain"], capture_output=True, text=True, cwd=REPO
        ).stdout.strip()
        return f"{rev}{' + uncommitted changes' if dirty else ''}" if rev else "?"
    except OSError:
        return "?"


def resolve_device(name: str) -> tuple[str, str]:
    """(device for the training benchmarks, sentence for the header)."""
    import torch

    have = torch.cuda.is_available()
    if name == "auto":
        name = "cuda" if have else "cpu"
    if name.startswith("cuda"):
        if not have:
            raise SystemExit("--device cuda: CUDA is not available on this machine")
        return name, f"GPU: {torch.cuda.get_device_name(0)} ({torch.cuda.device_count()} visible)"
    why = "no CUDA device available" if not have else "--device cpu"
    return "cpu", f"CPU ({why}); every figure below is a CPU figure"


def demote(md: str) -> str:
    """A benchmark's own '# title' lines become '### title' under this file's sections."""
    return re.sub(r"^(#{1,3}) ", lambda m: "#" * (len(m.group(1)) + 2) + " ", md, flags=re.M)


def headline(jsons: dict[str, Path]) -> list[str]:
    out = []

    def load(name):
        p = jsons.get(name)
        return json.loads(p.read_text()) if p and p.is_file() else None

    if doc := load("ddp"):
        runs = [r for r in doc["runs"] if r.get("samples_per_s")]
        singles = [r for r in runs if r["nproc"] == 1]
        if singles:
            best = max(singles, key=lambda r: r["samples_per_s"])
            one = best["samples_per_s"]
            for r in runs:
                if r["nproc"] > 1:
                    out.append(
                        f"training {r['model']}: {one:.2f} samples/s in the best single process "
                        f"({best['label']}), {r['samples_per_s']:.2f} with {r['label']} "
                        f"({r['samples_per_s'] / one:.2f}x)"
                    )
    if doc := load("dask"):
        rows = doc["rows"]
        if len(rows) >= 2:
            a, b = rows[0], rows[-1]
            out.append(
                f"Dask synthesis: {a['frames_per_s']:.2f} frames/s with {a['workers']} worker, "
                f"{b['frames_per_s']:.2f} with {b['workers']} "
                f"(scaling {b['frames_per_s'] / a['frames_per_s']:.2f}x without cluster start-up, "
                f"{b['frames_per_s_wall'] / a['frames_per_s_wall']:.2f}x wall); outputs "
                f"{'byte-identical' if doc['identical'] else 'DIFFER'}"
            )
    if doc := load("io"):
        r0 = doc["readers"][0]
        line = (
            f"shard reads: {r0['pairs_s']:.1f} pairs/s = {r0['decoded_mb_s']:.0f} MB/s decoded "
            f"in one process"
        )
        cons = doc.get("consumers") or []
        if cons:
            worst = min(cons, key=lambda c: c["headroom"])
            line += (
                f"; the hungriest trainer measured ({worst['consumer']}, "
                f"{worst['samples_s']:.2f} samples/s) leaves {worst['headroom']:.1f}x headroom"
            )
        out.append(line)
    if doc := load("train"):
        r = doc.get("rows", {}).get("ours71", {})
        bits = [
            f"{k[6:]} {v['samples_per_s']:.2f} samples/s"
            for k, v in r.items()
            if k.startswith("train_") and "samples_per_s" in v
        ]
        bits += [
            f"inference {k[6:]} {v['latency_s']:.2f} s/frame"
            for k, v in r.items()
            if k.startswith("infer_") and "latency_s" in v
        ]
        if bits:
            out.append("ours71 (bench_train): " + ", ".join(bits))
    if doc := load("synth"):
        rows = doc.get("rows", {})
        e2e = next((v for k, v in rows.items() if k.startswith("end to end")), None)
        peer = next((v for k, v in rows.items() if k.startswith("albumentations")), None)
        if e2e:
            out.append(
                f"synthesis end to end: {e2e:.0f} ms per degraded 1024x512 image"
                + (f" (albumentations chain {peer:.0f} ms)" if peer else "")
            )
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="the short variant of every benchmark")
    ap.add_argument("--device", default="auto", help="auto | cpu | cuda (training benchmarks)")
    ap.add_argument("--only", help="comma list of benchmarks to run (default: all)")
    ap.add_argument("--skip", default="", help="comma list of benchmarks to leave out")
    ap.add_argument("--memory-frames", type=int, help="frames of the memory benchmark")
    ap.add_argument(
        "--threads",
        type=int,
        default=1,
        help="torch threads of bench_train's processes (0 = torch's default, all cores): one "
        "thread gives per-core figures and, on a small or shared machine, is the faster "
        "setting (with 2 threads on a busy 2-core VM, ops waiting for both threads ran up to "
        "25x slower)",
    )
    ap.add_argument("--timeout", type=float, default=1800, help="seconds per benchmark")
    ap.add_argument("--out", default=str(HERE / "RESULTS.md"))
    args = ap.parse_args()

    import torch

    device, device_line = resolve_device(args.device)
    names = args.only.split(",") if args.only else list(BENCHES)
    names = [n for n in names if n not in set(args.skip.split(","))]
    unknown = [n for n in names if n not in BENCHES]
    if unknown:
        raise SystemExit(f"unknown benchmark(s) {unknown}; known: {', '.join(BENCHES)}")
    started = dt.datetime.now(dt.timezone.utc)
    load0, ticks0 = loadavg(), cpu_ticks()
    t_all = time.perf_counter()
    work = Path(tempfile.mkdtemp(prefix="bench_all_"))
    jsons = {n: work / f"{n}.json" for n in BENCHES}
    env = dict(os.environ, PYTHONPATH=str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    results = []
    for name in names:
        script, full, quick, what = BENCHES[name]
        cmd = [sys.executable, str(HERE / script), *(quick if args.quick else full)]
        if name == "synth":
            cmd += ["--out", str(jsons["synth"])]  # not the committed benchmarks/synth.json
        elif name in ("train", "ddp", "dask", "io"):
            cmd += ["--json", str(jsons[name])]
        if name in DEVICE_AWARE:
            cmd += ["--device", device]
        if name == "train":
            cmd += ["--threads", str(args.threads)]
        if name == "io":
            for src in ("train", "ddp"):
                if jsons[src].is_file():
                    cmd += [f"--{src}-json", str(jsons[src])]
        if name == "memory" and args.memory_frames:
            cmd[cmd.index("--frames") + 1] = str(args.memory_frames)
        shown = " ".join(["python", f"benchmarks/{script}", *cmd[2:]]).replace(str(work), "$TMP")
        print(f"[run_all] {name}: {shown}", file=sys.stderr, flush=True)
        t = time.perf_counter()
        try:
            res = subprocess.run(
                cmd, stdout=subprocess.PIPE, text=True, cwd=REPO, env=env, timeout=args.timeout
            )
            rc, out = res.returncode, res.stdout
        except subprocess.TimeoutExpired as e:
            rc, out = "timeout", (e.stdout or b"").decode() if isinstance(e.stdout, bytes) else ""
        secs = time.perf_counter() - t
        print(f"[run_all] {name}: {secs:.0f} s, exit {rc}", file=sys.stderr, flush=True)
        results.append({"name": name, "what": what, "cmd": shown, "s": secs, "rc": rc, "out": out})

    total = time.perf_counter() - t_all
    versions = {
        m: _version(m)
        for m in ("torch", "numpy", "cv2", "h5py", "dask", "distributed", "albumentations")
    }
    import h5py

    threads = torch.get_num_threads()
    aff = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    lines = [
        "# Benchmark results",
        "",
        f"Written by `{' '.join(['python benchmarks/run_all.py', *sys.argv[1:]])}` "
        f"(`make bench` runs it) on {started:%Y-%m-%d %H:%M} UTC; the benchmarks took "
        f"{total / 60:.1f} min.",
        "",
        f"**Ran on: {device_line}.** Synthesis (synth, memory, dask) always runs on the CPU.",
        "",
        "| | |",
        "|---|---|",
        f"| CPU | {cpu_model()}, {os.cpu_count()} logical cores ({aff} usable) |",
        f"| torch threads | bench_train: {args.threads or threads} per process; bench_ddp: 1 "
        f"and {aff} for the single process, {max(1, aff // 2)} per rank for DDP x2; synthesis "
        "and reads: 1 per process |",
        f"| memory | {mem_gib()} |",
        f"| load average (1/5/15 min) | {load0} before, {loadavg()} after: a shared machine; "
        "read the ratios within a table, not absolute figures |",
        f"| CPU time stolen by the hypervisor during the run | {steal_share(ticks0, cpu_ticks())} "
        "(/proc/stat steal: what a virtual machine's cores did not get) |",
        f"| OS, Python | {platform.platform()}, Python {platform.python_version()} |",
        f"| torch | {versions['torch']} (CUDA {torch.version.cuda or 'none'}) |",
        f"| numpy / OpenCV / h5py (HDF5) | {versions['numpy']} / {versions['cv2']} / "
        f"{versions['h5py']} ({h5py.version.hdf5_version}) |",
        f"| dask / distributed | {versions['dask']} / {versions['distributed']} |",
        f"| albumentations (peer) | {versions['albumentations']} |",
        f"| code | git {git_rev()} |",
        "",
    ]
    heads = headline(jsons)
    if heads:
        lines += ["## Headline numbers", ""] + [f"- {h}" for h in heads] + [""]
    lines += ["## Runs", "", "| benchmark | measures | seconds | status |", "|---|---|---:|---|"]
    for r in results:
        ok = "ok" if r["rc"] == 0 else f"FAILED ({r['rc']})"
        lines.append(f"| [{r['name']}](#{r['name']}) | {r['what']} | {r['s']:.0f} | {ok} |")
    lines.append("")
    for r in results:
        lines += [f"## {r['name']}", "", f"`{r['cmd']}` ({r['s']:.0f} s)", ""]
        body = r["out"].strip() or "(no output)"
        lines += [demote(body), ""]
        if r["rc"] != 0:
            lines += [f"**exit status {r['rc']}** (its stderr went to the terminal)", ""]
    Path(args.out).write_text("\n".join(lines))
    print(f"[run_all] wrote {args.out} ({total / 60:.1f} min)", file=sys.stderr)
    failed = [r["name"] for r in results if r["rc"] != 0]
    if failed:
        print(f"[run_all] failed: {', '.join(failed)}", file=sys.stderr)
        sys.exit(1)


if __name__ == "__main__":
    main()
