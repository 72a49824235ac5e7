"""Training throughput and inference latency / peak memory of the five enhancement models.

One run prints, side by side: training samples/s at 256 x 256 crops (bf16 autocast +
channels_last, and fp32), inference latency and peak memory at 1024 x 512 (batch 1), the Table 4
MACs, and the ratio ours71 / PReNet for each column (the paper's claim: the 71-layer net needs a
fraction of PReNet's compute and memory).  The ours nets train at their defaults (activation
checkpointing per block) and as ``-plain`` (``grad_checkpoint=False``, the unconstrained form);
the targets are checked: training peak of each ours net at most PReNet's, time per sample
within 1.3x of its plain form.

Every measurement runs in its own subprocess so peak memory is per model: on CPU the peak is the
rise of the process's maximum resident set size during the timed work (activations and
workspace, not the weights; for training from before the warm-up step, the first step being
a training step like the others); on CUDA ``torch.cuda.max_memory_allocated``.  Timings: one warm-up
step / forward, then the mean of ``--steps`` timed ones.  fp32 uses channels_last too (NCHW
depthwise convs make the ours nets ~10x slower on CPU, which would measure a PyTorch path, not
the network).

    .venv/bin/python benchmarks/bench_train.py            # ~10 min on a 2-core CPU
    .venv/bin/python benchmarks/bench_train.py --infer-precisions bf16,fp32 --steps 3
"""

from __future__ import annotations

import argparse
import json
import sys
import time

import common
from common import device_name, fmt, has_cuda, rss_mb

MODELS = ("ours71", "ours71-plain", "ours33", "ours33-plain", "prenet", "rescan", "deraindrop")
# NAME-plain: the ours net without activation checkpointing (its unconstrained form)
PLAIN = "-plain"
TIME_TARGET = 1.3  # time per sample at the default / plain, at most


def model_spec(name: str) -> tuple[str, dict]:
    """(registry name, keywords) of a benchmarked model name."""
    if name.endswith(PLAIN):
        return name[: -len(PLAIN)], {"grad_checkpoint": False}
    return name, {}


def child(args) -> dict:
    import torch

    from enhance.cost import count_cost
    from enhance.losses import get_loss, resolve_loss

    if args.threads:
        torch.set_num_threads(args.threads)
    dev = torch.device(args.device)
    amp = args.precision == "bf16"
    cuda = dev.type == "cuda"
    name, kw = model_spec(args.model)
    model = common.bench_model(name, dev, **kw)
    ac = dict(device_type=dev.type, dtype=torch.bfloat16, enabled=amp)

    def sync():
        if cuda:
            torch.cuda.synchronize()

    out = {"model": args.model, "precision": args.precision, "mode": args.mode}
    if args.mode == "train":
        model.train()
        opt = torch.optim.Adam(model.parameters(), 1e-4)
        loss_fn = get_loss(resolve_loss("auto", name))
        c = args.crop
        x = torch.rand(args.batch, 3, c, c, device=dev).contiguous(
            memory_format=torch.channels_last
        )
        y = torch.rand_like(x)
        base = rss_mb()

        def step():
            with torch.autocast(**ac):
                o = model.forward_features(x)
            loss, _ = loss_fn(o, x, y)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()

        if cuda:
            torch.cuda.reset_peak_memory_stats()
        step()
        sync()
        t = time.perf_counter()
        for _ in range(args.steps):
            step()
        sync()
        dt = (time.perf_counter() - t) / args.steps
        out.update(samples_per_s=args.batch / dt, step_s=dt)
    else:
        model.eval()
        w, h = args.size
        x = torch.rand(1, 3, h, w, device=dev).contiguous(memory_format=torch.channels_last)
        out["gmacs"] = count_cost(model, (w, h))["macs"] / 1e9
        base = rss_mb()
        if cuda:
            torch.cuda.reset_peak_memory_stats()
        with torch.no_grad(), torch.autocast(**ac):
            model(x)  # warm-up (also the peak for memory)
            sync()
            t = time.perf_counter()
            for _ in range(args.steps):
                model(x)
            sync()
        out["latency_s"] = (time.perf_counter() - t) / args.steps
    if cuda:
        out["peak_mb"] = torch.cuda.max_memory_allocated() / 2**20
    else:
        out["peak_mb"] = rss_mb() - base
    out["params"] = sum(p.numel() for p in model.parameters())
    return out


def target_lines(rows: dict, precisions: list[str]) -> list[str]:
    """The part-2 targets of each ours net at its defaults: training peak at most PReNet's,
    time per sample within TIME_TARGET x its plain form's."""
    out = []
    for m in rows:
        plain = rows.get(m + PLAIN)
        if not m.startswith("ours") or m.endswith(PLAIN) or plain is None or "prenet" not in rows:
            continue
        for p in precisions:
            r, q, pr = rows[m][f"train_{p}"], plain[f"train_{p}"], rows["prenet"][f"train_{p}"]
            if not all("samples_per_s" in x for x in (r, q, pr)):
                continue
            slow = q["samples_per_s"] / r["samples_per_s"]
            fast = "met" if slow <= TIME_TARGET else "MISSED"
            out.append(
                f"\ntarget {m} train {p}: peak {r['peak_mb']:.0f} MB "
                f"(plain {q['peak_mb']:.0f}, PReNet {pr['peak_mb']:.0f}): "
                f"{'met' if r['peak_mb'] <= pr['peak_mb'] else 'MISSED'}; time per sample "
                f"{slow:.2f}x plain (<= {TIME_TARGET}x): {fast}"
            )
    return out


def run_child(ns, **kw) -> dict:
    return common.run_child(__file__, ns, **kw)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--mode", default="train")
    ap.add_argument("--model", default="ours71")
    ap.add_argument("--precision", default="bf16")
    ap.add_argument("--models", default=",".join(MODELS))
    ap.add_argument("--crop", type=int, default=256, help="training crop (square)")
    ap.add_argument("--batch", type=int, default=2, help="training batch")
    ap.add_argument("--steps", type=int, default=2, help="timed steps / forwards after warm-up")
    ap.add_argument("--size", default="1024x512", help="inference WIDTHxHEIGHT")
    ap.add_argument("--train-precisions", default="bf16,fp32")
    ap.add_argument("--infer-precisions", default="bf16", help="bf16 and/or fp32")
    ap.add_argument("--device", default="cuda" if has_cuda() else "cpu")
    ap.add_argument("--threads", type=int, default=0)
    ap.add_argument("--json", default=None, help="also write the results here")
    ns = ap.parse_args()
    ns.size = tuple(int(v) for v in str(ns.size).lower().split("x"))
    if ns.child:
        print(json.dumps(child(ns)))
        return

    import torch

    t0 = time.perf_counter()
    models = ns.models.split(",")
    tps = ns.train_precisions.split(",") if ns.train_precisions else []
    ips = ns.infer_precisions.split(",") if ns.infer_precisions else []
    rows = {m: {} for m in models}
    size = f"{ns.size[0]}x{ns.size[1]}"
    for m in models:
        for p in tps:
            r = run_child(
                ns, mode="train", model=m, precision=p, crop=ns.crop, batch=ns.batch, steps=ns.steps
            )
            rows[m][f"train_{p}"] = r
            print(f"  {m} train {p}: {r}", file=sys.stderr, flush=True)
        for p in ips:
            r = run_child(
                ns, mode="infer", model=m, precision=p, size=size, steps=max(1, ns.steps - 1)
            )
            rows[m][f"infer_{p}"] = r
            print(f"  {m} infer {p}: {r}", file=sys.stderr, flush=True)

    dev = device_name(ns.device)
    print(f"\n## bench_train on {ns.device} ({dev}), torch {torch.__version__}\n")
    print(
        f"Training: {ns.batch} x {ns.crop} x {ns.crop} crops, each model's own loss, Adam; "
        f"inference: 1 x 3 x {ns.size[1]} x {ns.size[0]}; channels_last throughout; "
        f"{ns.steps} timed steps after 1 warm-up.\n"
    )
    cols = [f"train {p} samples/s" for p in tps] + [f"train {p} peak MB" for p in tps[:1]]
    cols += [f"infer {p} s" for p in ips] + [f"infer {p} peak MB" for p in ips]
    cols += ["GMACs (Table 4 conv.)", "params"]
    print("| model | " + " | ".join(cols) + " |")
    print("|---|" + "---:|" * len(cols))

    def values(m):
        r = rows[m]
        v = [r[f"train_{p}"].get("samples_per_s") for p in tps]
        v += [r[f"train_{p}"].get("peak_mb") for p in tps[:1]]
        v += [r[f"infer_{p}"].get("latency_s") for p in ips]
        v += [r[f"infer_{p}"].get("peak_mb") for p in ips]
        gm = next((r[f"infer_{p}"].get("gmacs") for p in ips if "gmacs" in r[f"infer_{p}"]), None)
        pa = next((x.get("params") for x in r.values() if "params" in x), None)
        return v + [gm, pa]

    specs = [".2f"] * len(tps) + [".0f"] * len(tps[:1]) + [".2f"] * len(ips) + [".0f"] * len(ips)
    specs += [".2f", ",d"]
    for m in models:
        print(
            f"| {m} | "
            + " | ".join(fmt(v, s) for v, s in zip(values(m), specs, strict=True))
            + " |"
        )
    if "ours71" in rows and "prenet" in rows:
        a, b = values("ours71"), values("prenet")
        ratio = [(x / y if x is not None and y else None) for x, y in zip(a, b, strict=True)]
        print("| ours71 / prenet | " + " | ".join(fmt(v, ".2f") for v in ratio) + " |")
    for line in target_lines(rows, tps):
        print(line)
    print(
        f"\n(total {time.perf_counter() - t0:.0f} s; training samples/s: higher is better; "
        "latency, memory, MACs: lower is better)"
    )
    for m in models:
        for k, r in rows[m].items():
            if "error" in r:
                print(f"{m} {k}: error {r['error']}")
    if ns.json:
        with open(ns.json, "w") as f:
            json.dump({"device": dev, "rows": rows}, f, indent=1)


if __name__ == "__main__":
    main()
