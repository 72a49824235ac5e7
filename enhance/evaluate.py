"""``enhance eval``: PSNR / SSIM of a checkpoint on the test split at full frame size.

For each shard folder (one dataset) every test pair is enhanced at its full size (padded as the
models' ``ModelInfo`` says, by reflection to a multiple of 4, when needed, then cropped back),
the output is clamped to [0, 1] and rounded to 8 bits, and PSNR / SSIM (``enhance.metrics``:
Gaussian 11, sigma 1.5, RGB, data range 255) are averaged over the images.  The identity
baseline ("bad weather input": the degraded image itself) is scored the same way.  Results go to
``eval.json`` and ``eval.md``; ``--save-images N`` writes N side-by-side PNGs (degraded |
enhanced | clean).
"""

from __future__ import annotations

import json
import os
import time
from pathlib import Path

import numpy as np
import torch
from torch import nn

from enhance.data import PairDataset, eval_loader, to_uint8
from enhance.engine.config import TrainConfig
from enhance.engine.loop import Validation
from enhance.engine.runtime import Runtime
from enhance.metrics import MeanMeter, psnr, ssim
from enhance.models import pad_for
from enhance.padding import crop_back
from weathergen.imageio import write_png

IDENTITY = "bad weather input"


@torch.no_grad()
def enhance_images(
    model: nn.Module,
    x: torch.Tensor,
    device: torch.device,
    amp_dtype: torch.dtype | None = None,
    channels_last: bool = False,
) -> torch.Tensor:
    """Run ``model`` on N x 3 x H x W in [0, 1] padded for any registered model
    (``enhance.models.pad_for``) and cropped back; float32 output on the CPU, clamped to
    [0, 1]."""
    xp, size = pad_for(None, x.to(device))
    if channels_last:
        xp = xp.contiguous(memory_format=torch.channels_last)
    with torch.autocast(
        device.type, dtype=amp_dtype or torch.float32, enabled=amp_dtype is not None
    ):
        y = model(xp)
    return crop_back(y, size).float().clamp(0, 1).cpu()


def _label(img: np.ndarray, text: str) -> np.ndarray:
    """``text`` in white on a dark band at the top left (legible on a white fog sky)."""
    import cv2

    out = img.copy()
    scale = max(0.4, img.shape[1] / 900)
    (tw, th), base = cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, scale, 1)
    pad = max(3, int(4 * scale))
    x1, y1 = min(out.shape[1], tw + 2 * pad + 6), min(out.shape[0], th + base + 2 * pad)
    band = out[:y1, :x1].astype(np.float32)
    out[:y1, :x1] = (band * 0.25).astype(out.dtype)  # the band: the image darkened to a quarter
    cv2.putText(
        out,
        text,
        (6 + pad, pad + th),
        cv2.FONT_HERSHEY_SIMPLEX,
        scale,
        (255, 255, 255),
        1,
        cv2.LINE_AA,
    )
    return out


def save_side_by_side(path: Path, degraded, enhanced, clean, scores: tuple[float, float]) -> None:
    """degraded | enhanced | clean as one PNG (uint8 RGB inputs)."""

    gap = np.full((degraded.shape[0], 4, 3), 255, np.uint8)
    tiles = [
        _label(degraded, "degraded"),
        gap,
        _label(enhanced, f"enhanced {scores[0]:.2f} dB / {scores[1]:.4f}"),
        gap,
        _label(clean, "clean"),
    ]
    sheet = np.concatenate(tiles, 1)
    write_png(path, sheet)


def evaluate_model(
    model: nn.Module,
    shards: str | os.PathLike,
    split: str = "test",
    device: str | torch.device = "cpu",
    amp_dtype: torch.dtype | None = None,
    channels_last: bool = False,
    limit: int | None = None,
    save_images: int = 0,
    image_dir: str | os.PathLike | None = None,
    name: str = "model",
    progress: bool = True,
    workers: int = 0,
) -> dict:
    """PSNR / SSIM of ``model`` and of the identity on one shard folder's ``split``."""
    from tqdm import tqdm

    device = torch.device(device)
    data = PairDataset(shards, split, limit=limit or None)
    was_training = model.training
    model.eval()
    meters = {k: MeanMeter() for k in ("psnr", "ssim", "id_psnr", "id_ssim")}
    per_image = []
    if save_images and image_dir is not None:
        Path(image_dir).mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    t_model = 0.0
    for i, (deg, clean) in enumerate(
        tqdm(eval_loader(data, workers), desc=f"eval {name}", disable=not progress, leave=False)
    ):
        t1 = time.perf_counter()
        out = enhance_images(model, deg, device, amp_dtype, channels_last)
        t_model += time.perf_counter() - t1
        o8 = torch.from_numpy(to_uint8(out[0])).permute(2, 0, 1)[None]
        c8 = torch.from_numpy(to_uint8(clean[0])).permute(2, 0, 1)[None]
        d8 = torch.from_numpy(to_uint8(deg[0])).permute(2, 0, 1)[None]
        p, s = float(psnr(o8, c8)[0]), float(ssim(o8, c8)[0])
        ip, is_ = float(psnr(d8, c8)[0]), float(ssim(d8, c8)[0])
        for k, v in zip(meters, (p, s, ip, is_), strict=True):
            meters[k].add(v)
        per_image.append(
            {"index": i, "psnr": p, "ssim": s, "identity_psnr": ip, "identity_ssim": is_}
        )
        if i < save_images and image_dir is not None:
            save_side_by_side(
                Path(image_dir) / f"{split}-{i:05d}.png",
                d8[0].permute(1, 2, 0).numpy(),
                o8[0].permute(1, 2, 0).numpy(),
                c8[0].permute(1, 2, 0).numpy(),
                (p, s),
            )
    model.train(was_training)
    w, h = data.frame_size()
    return {
        "shards": str(shards),
        "dataset": data.dataset_name,
        "split": split,
        "images": len(data),
        "size": [w, h],
        "model": {"name": name, "psnr": meters["psnr"].mean, "ssim": meters["ssim"].mean},
        "identity": {
            "name": IDENTITY,
            "psnr": meters["id_psnr"].mean,
            "ssim": meters["id_ssim"].mean,
        },
        "seconds": time.perf_counter() - t0,
        "model_ms_per_image": 1000 * t_model / max(len(data), 1),
        "per_image": per_image,
    }


def format_markdown(results: list[dict], title: str | None = None) -> str:
    lines = []
    if title:
        lines += [f"# {title}", ""]
    lines += [
        "| dataset | split | images | size | method | PSNR (dB) | SSIM |",
        "|---|---|---:|---|---|---:|---:|",
    ]
    for r in results:
        size = f"{r['size'][0]}x{r['size'][1]}"
        for key in ("identity", "model"):
            m = r[key]
            lines.append(
                f"| {r['dataset']} | {r['split']} | {r['images']} | {size} | {m['name']} | "
                f"{m['psnr']:.2f} | {m['ssim']:.4f} |"
            )
    lines += [
        "",
        "PSNR / SSIM on 8-bit RGB at the full frame size; SSIM: Gaussian window 11, sigma 1.5, "
        "data range 255 (pytorch_msssim).",
    ]
    return "\n".join(lines) + "\n"


def inference_form(model: torch.nn.Module, device: torch.device | str) -> torch.nn.Module:
    """The form ``enhance eval`` and ``eval-task`` run an enhancer in: channels_last (NCHW
    depthwise convs are ~10x slower on the CPU), BatchNorm folded and activations fused (the
    eval-mode model to ~1e-6, 2-3x faster on the CPU), and row-streamed where the net allows
    (``enhance.inference.stream``, the automatic rule of ``enhance apply``: exact, memory bounded
    by the
    frame width; ours71 at 1024 x 512: 390 MB instead of 1.3 GB, and 1.9x faster).  A copy:
    ``model`` itself is left as it is."""
    from enhance.inference.fuse import deploy
    from enhance.inference.stream import stream_for

    model = deploy(model).to(memory_format=torch.channels_last)
    return stream_for(model, torch.device(device))[0]


def evaluate_checkpoint(
    shards: list[str] | str,
    checkpoint: str | os.PathLike,
    out: str | os.PathLike | None = None,
    split: str = "test",
    device: str = "auto",
    amp: str = "none",
    limit: int | None = None,
    save_images: int = 0,
    progress: bool = True,
) -> dict:
    """Evaluate a checkpoint on one or more shard folders; write eval.json / eval.md to ``out``."""
    from enhance.engine.checkpoint import model_from_checkpoint
    from enhance.engine.runtime import autocast_dtype, resolve_device

    if isinstance(shards, (str, os.PathLike)):
        shards = [shards]
    dev = resolve_device(device)
    amp_dtype = autocast_dtype(amp, dev)
    model, ckpt = model_from_checkpoint(checkpoint, dev)
    channels_last = True  # NCHW depthwise convs (ours) are ~10x slower on CPU
    model = inference_form(model, dev)
    out_dir = Path(out) if out else Path(checkpoint).resolve().parent / f"eval-{split}"
    out_dir.mkdir(parents=True, exist_ok=True)
    name = ckpt["model_name"]
    results = []
    for k, s in enumerate(shards):
        img_dir = out_dir / (f"images-{k}" if len(shards) > 1 else "images")
        results.append(
            evaluate_model(
                model,
                s,
                split=split,
                device=dev,
                amp_dtype=amp_dtype,
                channels_last=channels_last,
                limit=limit,
                save_images=save_images,
                image_dir=img_dir if save_images else None,
                name=name,
                progress=progress,
            )
        )
    doc = {
        "checkpoint": str(checkpoint),
        "model": name,
        "step": int(ckpt["step"]),
        "amp": amp,
        "device": str(dev),
        "results": results,
    }
    (out_dir / "eval.json").write_text(json.dumps(doc, indent=1) + "\n")
    (out_dir / "eval.md").write_text(
        format_markdown(results, f"{name} ({Path(checkpoint).name}, step {doc['step']})")
    )
    doc["out"] = str(out_dir)
    return doc


def psnr_validation(cfg: TrainConfig) -> Validation:
    """PSNR / SSIM of the first ``cfg.val_samples`` pairs of ``cfg.val_split``; best = PSNR."""

    def run(model: nn.Module, rt: Runtime) -> dict:
        res = evaluate_model(
            model,
            cfg.shards,
            split=cfg.val_split,
            device=rt.device,
            amp_dtype=rt.amp_dtype,
            channels_last=rt.channels_last,
            limit=cfg.val_samples,
            progress=False,
        )
        return {"val_psnr": res["model"]["psnr"], "val_ssim": res["model"]["ssim"]}

    return Validation(run, "val_psnr", higher_better=True)
