"""A 5-second rainy clip of the demo drive, with weather that stays coherent from frame to frame.

Usage: python examples/rain_clip.py --out rain_clip.mkv [--preset heavy-rain] [--seconds 5]
[--size 512x256] [--wiper-period 2] [--independent]

The demo drive (procedural, exact depth, 10 Hz) gets one weather state for the whole clip
(weathergen.sequences): the haze and the rain's rate and direction hold, the streaks are new
every frame, and the lens drops stay where they landed while new ones arrive with the rain,
merge, slide down past their critical size and are cleared by the wiper. ``--independent``
draws every frame's weather on its own instead (what ``weathergen synth`` does without
``--sequences``), for comparison. OUT ending in .mkv is a lossless FFV1 video; any other OUT
is a folder of PNG frames. ``weathergen render VIDEO --out OUT.mkv`` does the same for a
video of your own.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import cv2
import numpy as np

from weathergen.datasets.demo import DRIVE_FPS, DemoDataset
from weathergen.effects.compose import FrameRenderer
from weathergen.render import PRESETS, variant_of
from weathergen.sampling import SamplingConfig
from weathergen.sequences import SequenceConfig, SequenceWeather, sequence_seed


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", required=True, help="OUT.mkv (FFV1) or a folder for PNG frames")
    ap.add_argument("--preset", default="heavy-rain", choices=sorted(PRESETS))
    ap.add_argument("--seconds", type=float, default=5.0)
    ap.add_argument("--size", default="512x256", help="WIDTHxHEIGHT")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--wiper-period", type=float, default=0.0, help="seconds (0: no wiper)")
    ap.add_argument("--independent", action="store_true", help="new weather every frame")
    args = ap.parse_args()

    w, h = (int(v) for v in args.size.lower().split("x"))
    n = max(1, round(args.seconds * DRIVE_FPS))
    drive = DemoDataset("test", (w, h), n_frames=n, drive_frames=n)
    cfg = SequenceConfig(wiper_period_s=args.wiper_period)

    def weather_for(seed: int) -> SequenceWeather:
        """One explicit weather state (the preset), evolving along a sequence of this seed."""
        return SequenceWeather(
            SamplingConfig(),
            cfg,
            sequence_seed(seed, "demo/test/drive0000"),
            drive.camera,
            DRIVE_FPS,
            base=[variant_of(PRESETS[args.preset], seed, drive.camera)],
        )

    out = Path(args.out)
    video = out.suffix.lower() == ".mkv"
    if video:
        out.parent.mkdir(parents=True, exist_ok=True)
        writer = cv2.VideoWriter(str(out), cv2.VideoWriter.fourcc(*"FFV1"), DRIVE_FPS, (w, h))
        if not writer.isOpened():
            raise SystemExit("this OpenCV cannot write FFV1; give --out a folder for PNG frames")
    else:
        out.mkdir(parents=True, exist_ok=True)
    coherent = weather_for(args.seed)
    drops = []
    for i in range(n):
        frame = drive.load(i)
        if args.independent:  # a fresh weather state every frame, its frame 0
            (fw,) = weather_for(args.seed * 1_000_003 + i).frame(0)
        else:
            (fw,) = coherent.frame(i)
        drops.append(0 if fw.drops is None else len(fw.drops))
        img, _ = FrameRenderer(frame.image, frame.depth, frame.camera).render(fw.params, fw.drops)
        bgr = np.ascontiguousarray(img[..., ::-1])
        if video:
            writer.write(bgr)
        else:
            cv2.imwrite(str(out / f"frame_{i:06d}.png"), bgr)
    if video:
        writer.release()
    print(
        f"wrote {n} frames ({n / DRIVE_FPS:g} s at {DRIVE_FPS:g} Hz, {w} x {h}) to {out}; "
        f"lens drops per frame {min(drops)}-{max(drops)}"
    )


if __name__ == "__main__":
    main()
