"""How close streamed inference is to its kernels: per model, the share of a streamed forward's
time spent inside the convolution / matrix-product kernels themselves, and the bytes its line
buffers hold.  The kernel time is a floor for any schedule built on those kernels at that strip
size: copies, activations and Python can be cut, the kernels' own time cannot.

    python benchmarks/bench_bounds.py --models ours71,ours33,prenet --size 1024x512

One thread, float32, channels_last, deploy form (BatchNorm folded), 16-row strips, 1 warm-up.
"""

from __future__ import annotations

import argparse
import json
import time

import common

KERNELS = (
    "aten::addmm",
    "aten::addmm_",
    "aten::mm",
    "mkldnn::_convolution_pointwise",
    "aten::mkldnn_convolution",
    "aten::_convolution",
    "aten::conv2d",
)


def measure(name: str, size: tuple[int, int], rows: int) -> dict:
    import torch
    from torch.profiler import profile

    from enhance.inference.fuse import deploy
    from enhance.inference.stream import StreamedModel

    net = StreamedModel(deploy(common.bench_model(name).eval()), rows)
    w, h = size
    x = torch.rand(1, 3, h, w).contiguous(memory_format=torch.channels_last)
    net(x)  # warm-up
    t = time.perf_counter()
    net(x)
    latency = time.perf_counter() - t
    with profile() as prof:
        net(x)
    events = prof.key_averages()
    total = sum(e.self_cpu_time_total for e in events)
    # a kernel's self time: its own work (a conv op that only dispatches has ~0 self time)
    kernel = sum(e.self_cpu_time_total for e in events if e.key in KERNELS)
    share = kernel / total
    return {
        "model": name,
        "latency_s": latency,
        "kernel_share": share,
        "kernel_floor_s": latency * share,
        "buffers_mb": net.peak_bytes / 2**20,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--models", default="ours71,ours33,prenet")
    ap.add_argument("--size", default="1024x512", help="W x H")
    ap.add_argument("--rows", type=int, default=16)
    ap.add_argument("--json", default=None)
    ap.add_argument("--md", default=None, help="also write the table to this Markdown file")
    ns = ap.parse_args()
    import torch

    torch.set_num_threads(1)
    size = tuple(int(v) for v in ns.size.split("x"))
    rows = [measure(m, size, ns.rows) for m in ns.models.split(",")]
    ref = next((r for r in rows if r["model"] == "prenet"), None)
    lines = [
        f"## Streamed inference against its kernels on {common.cpu_name()}, torch "
        f"{torch.__version__}",
        "",
        f"{ns.size}, 1 thread, float32, channels_last, deploy form, {ns.rows}-row strips; streamed "
        "s: one timed forward after a warm-up; kernel share: the convolution and matrix-product "
        "kernels' self time in a profiled forward (torch.profiler); kernel floor = streamed s x "
        "that share, what the forward would take with copies, activations and Python at zero "
        "cost; line buffers: the bytes the stream holds between strips, at most "
        "(StreamedModel.peak_bytes).",
        "",
        "| model | streamed s | kernel share | kernel floor s | floor / PReNet's streamed s "
        "| line buffers MB | buffers / PReNet's |",
        "|---|---:|---:|---:|---:|---:|---:|",
    ]
    for r in rows:
        floor = f"{r['kernel_floor_s'] / ref['latency_s']:.2f}" if ref else "-"
        buffers = f"{r['buffers_mb'] / ref['buffers_mb']:.2f}" if ref else "-"
        lines.append(
            f"| {r['model']} | {r['latency_s']:.2f} | {r['kernel_share']:.0%} | "
            f"{r['kernel_floor_s']:.2f} | {floor} | {r['buffers_mb']:.0f} | {buffers} |"
        )
    text = "\n".join(lines) + "\n"
    print(text, end="")
    if ns.md:
        with open(ns.md, "w") as f:
            f.write(text)
    if ns.json:
        with open(ns.json, "w") as f:
            json.dump(rows, f, indent=1)


if __name__ == "__main__":
    main()
