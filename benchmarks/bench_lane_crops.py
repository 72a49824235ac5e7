"""Which crops can the lane head take?  A frozen lane net's loss on windows of its frames.

The lane net (``LaneTask``, hidden 32) is trained with ``enhance.taskpretrain`` (the engine) on the
clean train frames
of demo shards at ``--size`` (flips on), frozen, then scored (its cross-entropy, ``task.loss``)
on the clean test frames: whole, and on ``--draws`` random windows per frame of each size, cut
with ``enhance.augment.CropFlip`` and the lanes moved with them (rows outside a window become
padding, so every window keeps the head's R rows).  Task-driven training computes its L_HT on
exactly such windows of a frozen net trained on full frames, so a window the net scores far
worse than a full frame is one it cannot take.  Prints a Markdown table and writes it to ``--md``
(default benchmarks/bench_lane_crops.md).

    python benchmarks/bench_lane_crops.py [--frames 16] [--steps 600] [--size 64x32]
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

REPO = Path(__file__).resolve().parents[1]


def windows(w: int, h: int) -> list[tuple[int, int]]:
    """(h, w) windows: full height at 7/8, 3/4, 1/2 of the width; full width at 7/8, 3/4,
    1/2 of the height; both at 7/8 and 3/4."""
    out = [(h, w * k // 8) for k in (7, 6, 4)] + [(h * k // 8, w) for k in (7, 6, 4)]
    return out + [(h * k // 8, w * k // 8) for k in (7, 6)]


def window_losses(task, test, crop, draws: int) -> list[float]:
    """``task.loss`` of each of ``draws`` random ``crop`` windows (one, the frame, for None) of
    every clean frame of ``test``."""
    from enhance.augment import CropFlip, apply_to_labels
    from enhance.tasks import collate

    t = CropFlip(crop, False, False)
    out = []
    for i in range(len(test)):
        item = test[i]
        shape = tuple(item["clean"].shape[1:]) + (3,)
        for r in range(draws if crop else 1):
            p = t.get_params(np.random.default_rng([7, r, i]), shape)
            labels = {k: item[k] for k in ("lanes", "h_samples", "image_width")}
            labels = apply_to_labels(labels, task.label_targets, p)
            img = item["clean"][:, p.y : p.y + p.height, p.x : p.x + p.width]
            batch = collate([{"clean": img, **labels}])
            with torch.no_grad():
                out.append(float(task.loss(task(batch["clean"]), batch)))
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--frames", type=int, default=16, help="demo frames per split")
    ap.add_argument(
        "--steps",
        type=int,
        default=600,
        help="pre-training steps of 4 frames",
    )
    ap.add_argument("--size", default="64x32", help="frame WIDTHxHEIGHT")
    ap.add_argument("--draws", type=int, default=4, help="random windows per test frame")
    ap.add_argument("--md", default=str(REPO / "benchmarks" / "bench_lane_crops.md"))
    ns = ap.parse_args()
    w, h = (int(v) for v in ns.size.lower().split("x"))
    torch.manual_seed(0)
    torch.set_num_threads(1)

    from enhance.taskpretrain import log_rows, pretrain_config, trained_task
    from enhance.tasks import TaskShardDataset, freeze
    from enhance.train import train as run_training
    from weathergen.pipeline import SynthConfig, run

    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory() as tmp:
        shards, out = Path(tmp) / "shards", Path(tmp) / "lane-run"
        cfg = SynthConfig(dataset="demo", size=(w, h), dataset_options={"n_frames": ns.frames})
        run(cfg, shards, progress=False)
        recipe = pretrain_config(
            str(shards), "lane", str(out), ns.steps, task_kwargs={"hidden": 32}, progress=False
        )
        run_training(recipe)
        task = freeze(trained_task(out))
        log = log_rows(out)
        train = TaskShardDataset(shards, task, "train", clean_only=True)
        test = TaskShardDataset(shards, task, "test", clean_only=True)
        rows = []
        for crop in [None, *windows(w, h)]:
            losses = window_losses(task, test, crop, ns.draws)
            rows.append((crop, np.mean(losses), np.std(losses) / np.sqrt(len(losses)), losses))
    full = rows[0][1]
    lines = [
        f"# Lane head on crops ({w} x {h} demo frames)",
        "",
        f"`python benchmarks/bench_lane_crops.py --frames {ns.frames} --steps {ns.steps} "
        f"--size {ns.size} --draws {ns.draws}`: a lane net (hidden 32) trained on the "
        f"{len(train)} clean train frames, full frames with flips, for {ns.steps} steps of 4 "
        f"(loss {log[0]['loss']:.3f} -> {log[-1]['loss']:.3f}), frozen; its loss on the "
        f"{len(test)} clean test frames, whole and as {ns.draws} random windows each "
        f"(lanes moved with them, rows outside a window as padding). "
        f"{time.perf_counter() - t0:.0f} s, one thread.",
        "",
        "| window (h x w) | loss | +- (s.e.) | x full frame |",
        "|---|---|---|---|",
    ]
    for crop, mean, se, _ in rows:
        name = "full frame" if crop is None else f"{crop[0]} x {crop[1]}"
        lines.append(f"| {name} | {mean:.3f} | {se:.3f} | {mean / full:.2f} |")
    text = "\n".join(lines) + "\n"
    print(text)
    Path(ns.md).write_text(text)


if __name__ == "__main__":
    main()
