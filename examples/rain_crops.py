"""Full-resolution crops of one frame: clean, light rain, heavy rain, heavy rain with haze.

Usage: python examples/rain_crops.py --out rain_crops.png [--kitti-root ../shared/data/kitti_raw
--frame "2011_09_26/2011_09_26_drive_unknownA_sync 0 l"]. Without ``--kitti-root`` a demo frame
is used. Each row prints the fraction of pixels the streak layer changes by more than 10 DN.
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

import cv2
import numpy as np

from weathergen.datasets import build
from weathergen.effects.compose import FrameRenderer
from weathergen.sampling import HazeParams, RainParams, VariantParams

ROWS = (
    ("clean", None, None),
    ("light 10 mm/h, 2 ms", 10.0, None),
    ("heavy 75 mm/h, 2 ms", 75.0, None),
    ("heavy 75 mm/h + haze MOR 200 m", 75.0, HazeParams(3.0 / 200.0, (0.85, 0.85, 0.87))),
)


def load_frame(kitti_root: str | None, line: str, size: tuple[int, int]):
    """A KITTI frame (split line ``line``) or, without a root, demo frame 0."""
    if kitti_root is None:
        return build("demo", None, "test", size, n_frames=1).load(0)
    with tempfile.TemporaryDirectory() as tmp:
        split = Path(tmp) / "one.txt"
        split.write_text(line + "\n")
        return build("kitti", kitti_root, str(split), size).load(0)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", required=True)
    ap.add_argument("--kitti-root", default=None)
    ap.add_argument("--frame", default="2011_09_26/2011_09_26_drive_unknownA_sync 0 l")
    ap.add_argument("--crop", default="300,200,420,280", help="x,y,w,h at 1024 x 512")
    args = ap.parse_args()
    frame = load_frame(args.kitti_root, args.frame, (1024, 512))
    renderer = FrameRenderer(frame.image, frame.depth, frame.camera)
    x, y, w, h = (int(v) for v in args.crop.split(","))
    tiles = []
    for label, rate, haze in ROWS:
        rain = RainParams("heavy", rate, 12.0, 0.002, 7) if rate else None
        vp = VariantParams(0, 0, 0, 0, haze, rain, None)
        image = renderer.render(vp)[0] if (rain or haze) else frame.image
        visible = float((renderer.streak_delta_dn(vp) > 10).mean())
        tile = np.ascontiguousarray(image[y : y + h, x : x + w])
        text = f"{label}: {visible:.1%} of pixels > 10 DN"
        cv2.putText(tile, text, (6, 18), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 0), 1)
        tiles.append(tile)
        print(text)
    sheet = np.vstack([np.hstack(tiles[:2]), np.hstack(tiles[2:])])
    cv2.imwrite(args.out, cv2.cvtColor(sheet, cv2.COLOR_RGB2BGR))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
