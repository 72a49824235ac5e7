"""Inference and training speed and memory of the five enhancers, beside this machine's GEMM rate.

One run measures, in this order and on the same machine: the bf16 and fp32 GEMM rates (a
4096^3 ``torch.matmul``), then for every model inference at 1024 x 512 (batch 1; the eager
eval-mode model, its ``enhance.inference.fuse.deploy`` form: BatchNorm folded, activations fused, no
channel concats, and that form row-streamed by ``enhance.inference.stream`` in strips of
``--stream-rows`` rows, for the nets that stream, with its dense 1x1 convolutions as matrix
products (``enhance.inference.rowgemm``, the default) and as oneDNN modules; the model exported to
ONNX
and run by onnxruntime, and that ONNX file converted to OpenVINO IR and run by OpenVINO's CPU
plugin in float32 (the files ``enhance apply --backend onnxruntime / openvino`` runs: legacy
exporter, dynamic axes, written once per model by a child of its own; each runtime's own
session, ``--threads`` intra-op threads); optionally tiled), then a
training step at
``--crop`` x ``--crop`` x ``--batch`` (each model's own loss, Adam; ours with and without
activation checkpointing).
Achieved GFLOP/s = 2 x MACs / seconds, MACs of the whole forward (every recursive stage, thop
convention) and 3 x that for a training step (forward + two backward GEMMs).  The targets of the
enhancer issue are checked in the same run and printed as a table: latency and memory compare
the best form of each model; the training rate is compared with the GEMM rate at the precision
the run uses (bf16 where the device has it natively, else fp32: emulated bf16 is no yardstick).

Every measurement runs in its own subprocess so its peak memory is its own: on CPU the rise of
the process's maximum resident set size over the measured work (activations and workspace; the
weights and the interpreter are in the baseline); on CUDA ``torch.cuda.max_memory_allocated``.
channels_last throughout; one warm-up, then the mean of ``--steps`` timed runs.  Threads: 1 by
default (``--threads``): on a shared 2-core machine two spin-waiting OpenMP threads can be many
times slower than one.  ``--threads 1,all`` runs the inference forms once per count (``all``:
the usable CPUs) in the same run and adds a table of the backends side by side per count:
eager, fused, fused + streamed PyTorch, onnxruntime, OpenVINO, the fastest and the ratios
(training and tiling at the first count only).  ``OMP_WAIT_POLICY`` is PASSIVE, as in the CLIs.
The onnxruntime / OpenVINO outputs are compared with the eager PyTorch output of the same input
(saved by the eager child): ``max diff vs eager``.

    .venv/bin/python benchmarks/bench_infer.py                     # ~6-10 min on a 2-core CPU
    .venv/bin/python benchmarks/bench_infer.py --models ours71,prenet --no-train
    .venv/bin/python benchmarks/bench_infer.py --models ours33,ours71,prenet --no-train \
        --threads 1,all --forms eager,deploy,stream,onnxruntime,openvino --steps 1
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time

import common
from common import device_name, fmt, has_cuda, resolve_precision, rss_mb

MODELS = ("ours71", "ours33", "prenet", "rescan", "deraindrop")
OURS = ("ours71", "ours33")
FORMS = ("eager", "deploy", "stream", "stream_modules", "onnxruntime", "openvino")
RUNTIMES = ("onnxruntime", "openvino")  # the exported forms


def _sync(dev) -> None:
    import torch

    if dev.type == "cuda":
        torch.cuda.synchronize()


def _gemm(ns) -> dict:
    import torch

    from enhance.engine.runtime import native_bf16

    dev = torch.device(ns.device)
    n = 4096 if dev.type == "cuda" else 2048
    out = {}
    for name, dt in (("bf16", torch.bfloat16), ("fp32", torch.float32)):
        # emulated bf16 (an AVX2 CPU) runs at ~0.3 GFLOP/s: 512^3 measures that rate in seconds
        size = n if name == "fp32" or native_bf16(dev) else 512
        a = torch.randn(size, size, device=dev, dtype=dt)
        b = torch.randn(size, size, device=dev, dtype=dt)
        torch.matmul(a, b)
        _sync(dev)
        reps = 3
        t = time.perf_counter()
        for _ in range(reps):
            torch.matmul(a, b)
        _sync(dev)
        out[f"gemm_{name}_gflops"] = 2 * size**3 * reps / (time.perf_counter() - t) / 1e9
        out[f"gemm_{name}_n"] = size
    out["gemm_n"] = n
    return out


def _timed(fn, steps: int, dev) -> float:
    """Seconds per call of ``fn`` over ``steps`` calls after one warm-up (which counts towards
    the memory peak: CUDA's peak counter is reset first)."""
    import torch

    if dev.type == "cuda":
        torch.cuda.reset_peak_memory_stats()
    fn()
    _sync(dev)
    t = time.perf_counter()
    for _ in range(steps):
        fn()
    _sync(dev)
    return (time.perf_counter() - t) / steps


def _peak(dev, base: float) -> float:
    import torch

    if dev.type == "cuda":
        return torch.cuda.max_memory_allocated() / 2**20
    return rss_mb() - base


def child(ns) -> dict:
    import torch

    from enhance.cost import count_cost

    torch.set_num_threads(ns.threads)
    if ns.mode == "gemm":
        return _gemm(ns)
    if ns.mode == "export":
        return _export(ns)
    dev = torch.device(ns.device)
    kw = {"grad_checkpoint": True} if ns.grad_checkpoint else {}
    model = common.bench_model(ns.model, dev, **kw)
    amp = dict(device_type=dev.type, dtype=torch.bfloat16, enabled=ns.precision == "bf16")
    out = {"model": ns.model, "mode": ns.mode, "precision": ns.precision}
    if ns.mode == "train":
        from enhance.losses import get_loss, resolve_loss

        c = ns.crop
        out["gmacs"] = count_cost(model, (c, c), paper_convention=False)["macs"] * ns.batch / 1e9
        model.train()
        opt = torch.optim.Adam(model.parameters(), 1e-4)
        loss_fn = get_loss(resolve_loss("auto", ns.model))
        x = torch.rand(ns.batch, 3, c, c, device=dev).contiguous(memory_format=torch.channels_last)
        y = torch.rand_like(x)

        def step():
            with torch.autocast(**amp):
                o = model.forward_features(x)
            loss, _ = loss_fn(o, x, y)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()

        base = rss_mb()
        dt = _timed(step, ns.steps, dev)  # the warm-up's optimizer state is part of the peak
        out.update(step_s=dt, samples_per_s=ns.batch / dt, gflops=3 * 2 * out["gmacs"] / dt)
    else:
        from enhance.inference.frame import TorchRunner, enhance_image
        from enhance.inference.fuse import deploy

        w, h = ns.size
        out["gmacs"] = count_cost(model, (w, h), paper_convention=False)["macs"] / 1e9
        model.eval()
        net = deploy(model) if ns.form == "deploy" else model
        amp_mode = "bf16" if ns.precision == "bf16" else "none"
        runner = TorchRunner(net, dev, amp_mode, fuse=False) if ns.tile else None  # net is fused
        if ns.form in ("stream", "stream_modules"):
            from enhance.inference.stream import NotStreamable, StreamedModel

            try:  # stream_modules: every layer as its module (no 1x1 matrix forms)
                net = StreamedModel(deploy(model), ns.stream_rows, gemm=ns.form == "stream")
            except NotStreamable as e:
                return {"model": ns.model, "mode": ns.mode, "skipped": str(e)}
        out["form"] = ns.form
        out["tile"] = ns.tile
        x = torch.rand(1, 3, h, w, device=dev).contiguous(memory_format=torch.channels_last)
        img = x[0].permute(1, 2, 0).cpu().numpy()
        if ns.form in RUNTIMES:
            return _runtime(ns, out, x.cpu().contiguous())
        last = {}

        def fwd():
            if runner is not None:
                return enhance_image(runner, img, tile=ns.tile, overlap=ns.overlap)
            with torch.no_grad(), torch.autocast(**amp):
                last["y"] = net(x)
                return last["y"]

        base = rss_mb()
        dt = _timed(fwd, ns.steps, dev)
        out.update(latency_s=dt, gflops=2 * out["gmacs"] / dt, peak_mb=_peak(dev, base))
        if ns.form == "eager" and ns.ref:  # what the exported runtimes are compared with
            import numpy as np

            np.save(ns.ref, last["y"].float().cpu().contiguous().numpy())
        if ns.form in ("stream", "stream_modules"):  # the line buffers' own share of the peak
            out["buffers_mb"] = net.peak_bytes / 2**20
        if ns.form in ("deploy", "stream", "stream_modules") and not ns.tile:
            # deploy against the eager model; streamed against deploy on the whole frame (its
            # own exactness; the two bound streamed vs eager)
            refnet = model if ns.form == "deploy" else net.model
            with torch.no_grad(), torch.autocast(**amp):
                ref = refnet(x).float()
                got = net(x).float()
            out["max_abs_diff_vs_eager" if ns.form == "deploy" else "max_abs_diff_vs_deploy"] = (
                float((got - ref).abs().max())
            )
        return out  # the peak is the timed runs', not the reference comparison's
    out["peak_mb"] = _peak(dev, base)
    return out


def _export(ns) -> dict:
    """The model as ONNX (``ns.onnx``) and as OpenVINO IR (``ns.ir``), as ``enhance apply``
    exports a checkpoint for onnxruntime / openvino: legacy exporter, dynamic axes."""
    from pathlib import Path

    from enhance.inference.export import export_model

    model = common.bench_model(ns.model).eval()
    out = {"model": ns.model, "mode": "export"}
    for key, kind in (("onnx", "onnx"), ("ir", "openvino")):
        t = time.perf_counter()
        try:
            export_model(model, Path(getattr(ns, key)), kind, (64, 64), False, True, "legacy")
        except ValueError as e:  # OpenVINO not installed: its form is reported as skipped
            out[f"{kind}_error"] = str(e)
            continue
        out[f"{kind}_export_s"] = time.perf_counter() - t
    return out


def _runtime(ns, out: dict, x) -> dict:
    """Time the exported file of ``ns.form`` (onnxruntime / openvino) on ``x`` with
    ``ns.threads`` intra-op threads; compare with the eager output saved at ``ns.ref``."""
    import numpy as np
    import torch

    from enhance.inference.frame import OnnxRunner, OpenVinoRunner

    path = ns.onnx if ns.form == "onnxruntime" else ns.ir
    if not path or not os.path.exists(path):
        return {"model": ns.model, "mode": ns.mode, "skipped": f"no {ns.form} file"}
    try:
        make = OnnxRunner if ns.form == "onnxruntime" else OpenVinoRunner
        runner = make(path, "cpu", ns.threads)
    except ValueError as e:
        return {"model": ns.model, "mode": ns.mode, "skipped": str(e)}
    last = {}

    def fwd():
        last["y"] = runner(x)

    base = rss_mb()
    dt = _timed(fwd, ns.steps, torch.device("cpu"))
    out.update(latency_s=dt, gflops=2 * out["gmacs"] / dt, peak_mb=_peak(torch.device("cpu"), base))
    out["runtime"] = runner.providers[0]
    if ns.ref and os.path.exists(ns.ref):
        ref = np.load(ns.ref)
        y = last["y"].numpy()
        diff = np.abs(y - ref).max() if y.shape == ref.shape else float("inf")
        out["max_abs_diff_vs_eager"] = float(diff)
    return out


def run_child(ns, **kw) -> dict:
    return common.run_child(__file__, ns, **kw)


def common_cpus() -> int:
    from enhance.threads import usable_cpus

    return usable_cpus()


def _version(module: str) -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version(module)
    except PackageNotFoundError:
        return "(not installed)"


def thread_counts(text: str) -> list[int]:
    """'1,all' -> [1, usable CPUs]; duplicates dropped, order kept."""
    from enhance.threads import usable_cpus

    counts: list[int] = []
    for part in str(text).split(","):
        n = usable_cpus() if part.strip() == "all" else int(part)
        if n not in counts:
            counts.append(n)
    return counts


BACKEND_COLS = (  # (form key, label) of the backends table
    ("infer_eager", "eager PyTorch"),
    ("infer_deploy", "fused PyTorch"),
    ("infer_stream", "fused + streamed PyTorch"),
    ("infer_onnxruntime", "onnxruntime"),
    ("infer_openvino", "OpenVINO"),
)


def backends_table(by_threads: dict, models: list[str]) -> list[str]:
    """Markdown: per model and thread count, each backend's latency (s), the fastest, and the
    ratios eager / fastest, fastest PyTorch / OpenVINO, onnxruntime / OpenVINO."""
    labels = [lab for _, lab in BACKEND_COLS]
    lines = [
        "| model | threads | "
        + " | ".join(f"{lab} s" for lab in labels)
        + " | fastest | eager / fastest | best PyTorch / OpenVINO | onnxruntime / OpenVINO "
        "| OpenVINO peak MB | onnxruntime peak MB | OpenVINO vs eager max diff |",
        "|---|---:|" + "---:|" * len(labels) + "---|---:|---:|---:|---:|---:|---:|",
    ]
    for m in models:
        for t, rows in by_threads.items():
            r = rows.get(m, {})

            def lat(key, r=r):
                return r.get(key, {}).get("latency_s")

            vals = {lab: lat(key) for key, lab in BACKEND_COLS}
            have = {k: v for k, v in vals.items() if v is not None}
            fastest = min(have, key=have.get) if have else None
            torch_best = min((v for k, v in have.items() if "PyTorch" in k), default=None)
            ov = vals["OpenVINO"]
            cells = [fmt(vals[lab], ".2f") for lab in labels]
            cells += [
                fastest or "-",
                fmt(_ratio(vals["eager PyTorch"], have.get(fastest)), ".2f"),
                fmt(_ratio(torch_best, ov), ".2f"),
                fmt(_ratio(vals["onnxruntime"], ov), ".2f"),
                fmt(r.get("infer_openvino", {}).get("peak_mb"), ".0f"),
                fmt(r.get("infer_onnxruntime", {}).get("peak_mb"), ".0f"),
                fmt(r.get("infer_openvino", {}).get("max_abs_diff_vs_eager"), ".1e"),
            ]
            lines.append(f"| {m} | {t} | " + " | ".join(cells) + " |")
    return lines


def _ratio(a, b):
    return a / b if a is not None and b else None


INFER_FORMS = ("infer_eager", "infer_deploy", "infer_stream", "infer_stream_modules")


def targets(
    rows: dict, gemm: dict, precision: str = "bf16"
) -> list[tuple[str, str, float | None, str]]:
    """(measure, target, value, verdict) for the enhancer issue's targets."""

    def get(m, key, field):
        return rows.get(m, {}).get(key, {}).get(field)

    def best(m, field, forms=INFER_FORMS):  # model m's best form (lowest latency / peak)
        vals = [v for k in forms if (v := get(m, k, field)) is not None]
        return min(vals) if vals else None

    gemm_rate = gemm.get(f"gemm_{precision}_gflops")
    g71 = get("ours71", "train_ckpt", "gflops") or get("ours71", "train", "gflops")
    tm71 = get("ours71", "train_ckpt", "peak_mb")
    tmpre = get("prenet", "train", "peak_mb")
    whole = ("infer_eager", "infer_deploy")
    out = [
        (
            "ours71 latency / PReNet's (best form of each)",
            "<= 1",
            _ratio(best("ours71", "latency_s"), best("prenet", "latency_s")),
        ),
        (
            "ours71 peak memory / PReNet's (best form of each)",
            "<= 0.5",
            _ratio(best("ours71", "peak_mb"), best("prenet", "peak_mb")),
        ),
        (
            "ours71 peak memory / PReNet's (whole-frame forms)",
            "<= 0.5",
            _ratio(best("ours71", "peak_mb", whole), best("prenet", "peak_mb", whole)),
        ),
        (
            "ours33 latency / PReNet's (best form of each)",
            "<= 0.5",
            _ratio(best("ours33", "latency_s"), best("prenet", "latency_s")),
        ),
        (f"ours71 training GFLOP/s / {precision} GEMM GFLOP/s", ">= 0.25", _ratio(g71, gemm_rate)),
        ("ours71 training peak (checkpointed) / PReNet's", "<= 1", _ratio(tm71, tmpre)),
    ]
    res = []
    for name, tgt, v in out:
        op, lim = tgt.split()
        ok = None if v is None else (v <= float(lim) if op == "<=" else v >= float(lim))
        res.append((name, tgt, v, "-" if ok is None else ("met" if ok else "NOT met")))
    return res


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--mode", default="infer", help=argparse.SUPPRESS)
    ap.add_argument("--model", default="ours71", help=argparse.SUPPRESS)
    ap.add_argument("--form", default="eager", help=argparse.SUPPRESS)
    ap.add_argument("--grad-checkpoint", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--onnx", default=None, help=argparse.SUPPRESS)
    ap.add_argument("--ir", default=None, help=argparse.SUPPRESS)
    ap.add_argument("--ref", default=None, help=argparse.SUPPRESS)
    ap.add_argument("--models", default=",".join(MODELS))
    ap.add_argument(
        "--forms",
        default=",".join(FORMS),
        help=f"inference forms to time, of {','.join(FORMS)} (stream*: with --stream-rows)",
    )
    ap.add_argument(
        "--precision",
        default="auto",
        help="bf16 (autocast), fp32, or auto: bf16 where the device has it natively, else fp32",
    )
    ap.add_argument("--size", default="1024x512", help="inference WIDTHxHEIGHT")
    ap.add_argument("--tile", type=int, default=0, help="also time tiled deploy inference")
    ap.add_argument(
        "--stream-rows", type=int, default=16, help="rows per strip of streamed inference (0: off)"
    )
    ap.add_argument("--overlap", type=int, default=64, help="tile halo (px)")
    ap.add_argument("--crop", type=int, default=96, help="training crop (square)")
    ap.add_argument("--batch", type=int, default=4, help="training batch")
    ap.add_argument("--steps", type=int, default=2, help="timed runs after the warm-up")
    ap.add_argument("--no-train", action="store_true", help="inference only")
    ap.add_argument("--device", default="cuda" if has_cuda() else "cpu")
    ap.add_argument(
        "--threads",
        default="1",
        help="threads per process; a list such as 1,all times the inference forms per count "
        "(all = the usable CPUs; training and tiling at the first count)",
    )
    ap.add_argument("--json", default=None, help="also write the results here")
    ap.add_argument("--md", default=None, help="also write the Markdown here")
    ns = ap.parse_args()
    ns.size = tuple(int(v) for v in str(ns.size).lower().split("x"))
    if ns.child:
        ns.threads = int(ns.threads)
        print(json.dumps(child(ns)))
        return

    import torch

    from enhance.threads import passive_wait_policy

    passive_wait_policy()  # as the CLIs: OMP_WAIT_POLICY=PASSIVE unless set (children inherit)
    counts = thread_counts(ns.threads)
    forms = [f for f in ns.forms.split(",") if f]
    if bad := sorted(set(forms) - set(FORMS)):
        ap.error(f"--forms: unknown {', '.join(bad)} (of {', '.join(FORMS)})")
    ns.threads = counts[0]
    tmp = tempfile.TemporaryDirectory(prefix="bench-infer-")
    load0 = os.getloadavg()[0]
    t0 = time.perf_counter()
    ns.precision = resolve_precision(ns.precision, ns.device)
    models = ns.models.split(",")
    size = f"{ns.size[0]}x{ns.size[1]}"
    gemm = run_child(ns, mode="gemm")
    print(f"  gemm: {gemm}", file=sys.stderr, flush=True)
    by_threads: dict[int, dict[str, dict]] = {t: {m: {} for m in models} for t in counts}
    rows = by_threads[counts[0]]
    common = dict(precision=ns.precision, steps=ns.steps)
    exports: dict[str, dict] = {}
    for m in models:
        files = {
            "onnx": os.path.join(tmp.name, f"{m}.onnx"),
            "ir": os.path.join(tmp.name, f"{m}.xml"),
            "ref": os.path.join(tmp.name, f"{m}_eager.npy"),
        }
        if any(f in RUNTIMES for f in forms):
            exports[m] = run_child(ns, mode="export", model=m, onnx=files["onnx"], ir=files["ir"])
            print(f"  {m} export: {exports[m]}", file=sys.stderr, flush=True)
        for t in counts:
            ns.threads = t
            first = t == counts[0]
            plans = []
            for form in forms:
                kw = dict(mode="infer", form=form, size=size)
                if form.startswith("stream"):
                    if not ns.stream_rows:
                        continue
                    kw["stream_rows"] = ns.stream_rows
                if form == "eager" or form in RUNTIMES:
                    kw["ref"] = files["ref"]
                if form in RUNTIMES:
                    kw.update(onnx=files["onnx"], ir=files["ir"])
                plans.append((f"infer_{form}", kw))
            if ns.tile and first:
                plans.append(
                    (
                        "infer_tiled",
                        dict(
                            mode="infer", form="deploy", size=size, tile=ns.tile, overlap=ns.overlap
                        ),
                    )
                )
            if not ns.no_train and first:
                plans.append(("train", dict(mode="train", crop=ns.crop, batch=ns.batch)))
                if m in OURS:
                    plans.append(
                        (
                            "train_ckpt",
                            dict(mode="train", crop=ns.crop, batch=ns.batch, grad_checkpoint=True),
                        )
                    )
            for key, kw in plans:
                r = run_child(ns, model=m, **common, **kw)
                by_threads[t][m][key] = r
                print(f"  {m} {t} thread(s) {key}: {r}", file=sys.stderr, flush=True)
    ns.threads = counts[0]
    tmp.cleanup()

    dev = device_name(ns.device)
    lines = [
        f"## bench_infer on {ns.device} ({dev}), torch {torch.__version__}, {ns.threads} thread(s)",
        "",
        f"GEMM ({gemm.get('gemm_n')}^3 matmul): bf16 {fmt(gemm.get('gemm_bf16_gflops'), '.1f')} "
        f"GFLOP/s (at {gemm.get('gemm_bf16_n', gemm.get('gemm_n'))}^3), "
        f"fp32 {fmt(gemm.get('gemm_fp32_gflops'), '.0f')} GFLOP/s. Inference: 1 x 3 x "
        f"{ns.size[1]} x {ns.size[0]}, {ns.precision}; training: {ns.batch} x {ns.crop} x "
        f"{ns.crop}, {ns.precision}, each model's own loss. channels_last; GFLOP/s = 2 x MACs of "
        "the whole forward (all stages) / s (x3 for a training step); peak = max-RSS rise "
        "(CPU); streamed line buffers = the bytes the stream's buffers hold between strips, at "
        f"most (StreamedModel.peak_bytes). {ns.steps} timed runs after 1 warm-up.",
        "",
    ]
    cols = [
        ("infer_eager", "latency_s", "eager s", ".2f"),
        ("infer_deploy", "latency_s", "deploy s", ".2f"),
        ("infer_eager", "peak_mb", "eager peak MB", ".0f"),
        ("infer_deploy", "peak_mb", "deploy peak MB", ".0f"),
        ("infer_deploy", "gflops", "deploy GFLOP/s", ".1f"),
        ("infer_deploy", "max_abs_diff_vs_eager", "deploy vs eager max diff", ".1e"),
    ]
    if ns.stream_rows:
        cols += [
            ("infer_stream", "latency_s", f"streamed {ns.stream_rows} rows s", ".2f"),
            ("infer_stream", "peak_mb", "streamed peak MB", ".0f"),
            ("infer_stream", "buffers_mb", "streamed line buffers MB", ".0f"),
            ("infer_stream", "max_abs_diff_vs_deploy", "streamed vs deploy max diff", ".1e"),
            ("infer_stream_modules", "latency_s", "streamed, 1x1 as modules s", ".2f"),
            ("infer_stream_modules", "peak_mb", "streamed, 1x1 as modules peak MB", ".0f"),
        ]
    if ns.tile:
        cols += [
            ("infer_tiled", "latency_s", f"tiled {ns.tile} s", ".2f"),
            ("infer_tiled", "peak_mb", f"tiled {ns.tile} peak MB", ".0f"),
        ]
    if not ns.no_train:
        cols += [
            ("train", "samples_per_s", "train samples/s", ".2f"),
            ("train", "peak_mb", "train peak MB", ".0f"),
            ("train", "gflops", "train GFLOP/s", ".1f"),
            ("train_ckpt", "samples_per_s", "ckpt train samples/s", ".2f"),
            ("train_ckpt", "peak_mb", "ckpt train peak MB", ".0f"),
        ]
    cols.append(("infer_eager", "gmacs", "GMACs (forward)", ".1f"))
    lines.append("| model | " + " | ".join(c[2] for c in cols) + " |")
    lines.append("|---|" + "---:|" * len(cols))
    for m in models:
        vals = [fmt(rows[m].get(k, {}).get(f), s) for k, f, _, s in cols]
        lines.append(f"| {m} | " + " | ".join(vals) + " |")
    lines += [
        "",
        "| target (enhancer issue) | required | measured | verdict |",
        "|---|---|---:|---|",
    ]
    for name, tgt, v, verdict in targets(rows, gemm, ns.precision):
        lines.append(f"| {name} | {tgt} | {fmt(v, '.2f')} | {verdict} |")
    if any(f in RUNTIMES for f in forms) or len(counts) > 1:
        ov = next(
            (
                r["runtime"]
                for t in by_threads.values()
                for m in t.values()
                for k, r in m.items()
                if k == "infer_openvino" and "runtime" in r
            ),
            None,
        )
        lines += [
            "",
            f"Backends side by side ({', '.join(map(str, counts))} thread(s), the same run; "
            "seconds per 1 x 3 x "
            f"{ns.size[1]} x {ns.size[0]} frame, {ns.precision}; onnxruntime "
            f"{_version('onnxruntime')}, OpenVINO {_version('openvino')} CPU plugin in float32; "
            "both run the model's ONNX export as `enhance apply` makes it (legacy exporter, "
            "dynamic axes). best PyTorch / OpenVINO > 1: OpenVINO is faster. Max diff: "
            "OpenVINO's output against eager PyTorch's on the same input. Untrained weights "
            "(seeded; ours with a small random head): the speed does not depend on them.",
            "",
            *backends_table(by_threads, models),
        ]
        if ov is None:
            lines += ["", "(no OpenVINO row: not installed, pip install openvino)"]
    every = [
        (f"{m} {t}T {k}", r) for t in counts for m in models for k, r in by_threads[t][m].items()
    ]
    errors = [f"- {name}: {r['error']}" for name, r in every if "error" in r]
    skipped = [f"- {name}: {r['skipped']}" for name, r in every if "skipped" in r]
    if skipped:
        lines += [
            "",
            "Skipped (not streamable: whole-frame forms only; or not installed):",
            *skipped,
        ]
    if errors:
        lines += ["", "Errors:", *errors]
    lines += [
        "",
        f"(total {time.perf_counter() - t0:.0f} s; 1-minute load average {load0:.1f} at the "
        f"start, {os.getloadavg()[0]:.1f} at the end, on {common_cpus()} usable CPUs)",
    ]
    text = "\n".join(lines) + "\n"
    print(text)
    if ns.md:
        with open(ns.md, "w") as f:
            f.write(text)
    if ns.json:
        with open(ns.json, "w") as f:
            doc = {
                "device": dev,
                "gemm": gemm,
                "rows": rows,  # the first thread count
                "rows_by_threads": {str(t): r for t, r in by_threads.items()},
                "exports": exports,
                "args": vars(ns),
            }
            json.dump(doc, f, indent=1)


if __name__ == "__main__":
    main()
