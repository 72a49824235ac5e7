"""Five consecutive frames of the demo drive: weather drawn per frame vs coherent weather.

Usage: python examples/sequence_strip.py --out docs/sequence_strip.png [--start 20] [--seed 0]

Top row: what ``weathergen synth`` draws without ``--sequences`` (every frame its own weather,
variant 3 of the paper protocol: heavy rain, lens drops and haze), so fog, drops and rain
direction jump every 0.1 s. Bottom row: ``--sequences`` (one weather state for the drive,
evolving in time: the same haze and rain, new streaks, lens drops that stay and accumulate).
Under each tile: MOR, rain angle, the number of lens drops and the lens's f-number (drawn per
frame and variant without ``--sequences``, once for the drive with it).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import cv2
import numpy as np

from weathergen.datasets.demo import DRIVE_FPS, DemoDataset
from weathergen.effects.compose import FrameRenderer
from weathergen.effects.haze import visibility_m
from weathergen.sampling import SamplingConfig, frame_seed, sample_variants
from weathergen.sequences import SequenceConfig, SequenceWeather, sequence_seed

VARIANT = 3  # paper protocol: heavy rain x haze draw 2, with the lens drops
SIZE = (320, 160)


def label(img: np.ndarray, text: str) -> np.ndarray:
    bar = np.full((22, img.shape[1], 3), 255, np.uint8)
    cv2.putText(bar, text, (4, 16), cv2.FONT_HERSHEY_SIMPLEX, 0.3, (0, 0, 0), 1, cv2.LINE_AA)
    return np.concatenate([img, bar], 0)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", required=True)
    ap.add_argument("--start", type=int, default=20, help="first frame of the strip")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()

    n = args.start + 5
    drive = DemoDataset("test", SIZE, n_frames=n, drive_frames=n)
    cfg = SamplingConfig()
    coherent = SequenceWeather(
        cfg,
        SequenceConfig(),
        sequence_seed(args.seed, drive.sequence(0).id),
        drive.camera,
        DRIVE_FPS,
    )
    rows: list[list[np.ndarray]] = [[], []]
    for i in range(args.start, n):
        frame = drive.load(i)
        renderer = FrameRenderer(frame.image, frame.depth, frame.camera)
        vp = sample_variants(cfg, frame_seed(args.seed, "test", i), frame.camera)[VARIANT]
        img, _ = renderer.render(vp)  # as synth (pipeline.render_frame) without --sequences
        n_drops = vp.drops.n_drops if vp.drops else 0
        rows[0].append((img, vp, n_drops))
        fw = coherent.frame(i)[VARIANT]
        img, _ = renderer.render(fw.params, fw.drops)
        rows[1].append((img, fw.params, 0 if fw.drops is None else len(fw.drops)))
    strip = []
    for name, row in zip(("independent", "coherent"), rows, strict=True):
        tiles = []
        for k, (img, vp, n_drops) in enumerate(row):
            mor = visibility_m(vp.haze.beta) if vp.haze else float("inf")
            angle = vp.rain.angle_deg if vp.rain else 0.0
            t = (args.start + k) / DRIVE_FPS
            lens = f", f/{vp.optics.f_number:.1f}" if vp.optics else ""
            text = f"{name} t={t:.1f}s MOR {mor:.0f} m, {angle:+.0f} deg, {n_drops} drops{lens}"
            tiles.append(label(img, text))
        strip.append(np.concatenate(tiles, 1))
    sheet = np.concatenate(strip, 0)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(out), cv2.cvtColor(sheet, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_PNG_COMPRESSION, 9])
    print(f"wrote {out} ({sheet.shape[1]} x {sheet.shape[0]})")


if __name__ == "__main__":
    main()
