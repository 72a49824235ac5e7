"""Lens drops before (f/6 focused at 6 m) and after (a dash camera's lens) beside real photos.

Renders one drop layer on a demo frame (1024 x 512) through three lenses, the old camera's
f/6 focused at 6 m and two dash-camera lenses focused at their hyperfocal distance (f/2.8 and
f/1.6, the ends of synth's range), and measures the drops the same way in every image, real
photos included: blobs found by a Laplacian-of-Gaussian detector (radius r = sqrt(2) sigma),
and for each blob the edge's blur from its radial profile, sigma_edge = C / (sqrt(2 pi) g_max)
for a profile of contrast C and steepest slope g_max (exact for a Gaussian-blurred step). The
ratio sigma_edge / r does not depend on the image's resolution.

The real photos are not part of this repository: give them with ``--real`` from a fetched copy,
e.g. the demo inputs of rui1996/DeRaindrop (Qian et al., CVPR 2018; ``demo/input/case1.jpg``,
``case5.jpg``; that repository states no licence, so its photos are not redistributed here):

    git clone https://github.com/rui1996/DeRaindrop /tmp/DeRaindrop
    python examples/drops_vs_real.py --real /tmp/DeRaindrop/demo/input/case1.jpg \\
        /tmp/DeRaindrop/demo/input/case5.jpg --out drops_vs_real.png

Without ``--real`` the figure holds our three renders only (what docs/drops_vs_real.png is).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import cv2
import numpy as np

SIZE = (1024, 512)
CROP = (40, 40, 420, 280)  # x, y, w, h of the renders shown (sky, trees, a roof: drops show)
PANEL_W = 420


def render_drops(n_drops: int, seed: int) -> tuple[list[tuple[str, np.ndarray]], np.ndarray]:
    """[(label, RGB)] of one drop layer seen through each lens, and its coverage mask."""
    from weathergen.datasets.demo import DemoDataset
    from weathergen.effects.compose import FrameRenderer
    from weathergen.sampling import (
        DropParams,
        OpticsParams,
        SamplingConfig,
        VariantParams,
        acceptable_coc_m,
    )

    frame = DemoDataset("test", SIZE, n_frames=1).load(0)
    cam = frame.camera
    drops = DropParams(n_drops, 0.25, 6.0, 0.0, (1.5, 4.0), (30.0, 45.0), seed)
    vp = VariantParams(0, seed, 0, 0, None, None, drops)
    renderer = FrameRenderer(frame.image, frame.depth, cam, refine_haze=False)
    coc = acceptable_coc_m(SamplingConfig(), cam)
    out = []
    for n, focus, name in (
        (6.0, 6.0, "ours before: f/6, focus 6 m"),
        (2.8, cam.hyperfocal_m(coc, 2.8), "ours after: f/2.8, focus {:.2f} m"),
        (1.6, cam.hyperfocal_m(coc, 1.6), "ours after: f/1.6, focus {:.2f} m"),
    ):
        lens = OpticsParams(n, focus)
        img, _ = renderer.render(VariantParams(**{**vp.__dict__, "optics": lens}))
        sigma = renderer.drop_layer(drops, lens).blur_sigma_px
        out.append((name.format(focus) + f", blur sigma {sigma:.1f} px", img))
    return out, renderer.drop_layer(drops).mask > 0


def drop_stats(rgb: np.ndarray, where: np.ndarray | None = None) -> dict:
    """Blob radius and edge blur (pixels) of the drops in ``rgb``: medians over the blobs the
    LoG detector finds (those centred in ``where`` when given)."""
    from skimage.feature import blob_log

    gray = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY).astype(np.float64) / 255.0
    blobs = blob_log(gray, min_sigma=3.0, max_sigma=10.0, num_sigma=8, threshold=0.05)
    h, w = gray.shape
    radii, edges = [], []
    for y, x, s in blobs:
        r = np.sqrt(2.0) * s
        yi, xi = int(round(y)), int(round(x))
        if where is not None and not where[yi, xi]:
            continue
        if not (2 * r + 2 <= x < w - 2 * r - 2 and 2 * r + 2 <= y < h - 2 * r - 2):
            continue
        rho = np.arange(0.0, 2.0 * r, 0.5)
        ang = np.linspace(0, 2 * np.pi, 24, endpoint=False)
        px = (x + rho[:, None] * np.cos(ang)).astype(np.float32)
        py = (y + rho[:, None] * np.sin(ang)).astype(np.float32)
        prof = cv2.remap(gray.astype(np.float32), px, py, cv2.INTER_LINEAR).mean(axis=1)
        inner = prof[rho < 0.5 * r].mean()
        outer = prof[rho >= 1.5 * r].mean()
        slope = np.abs(np.diff(prof)).max() / 0.5
        contrast = abs(inner - outer)
        if contrast < 0.03 or slope <= 0:
            continue
        radii.append(r)
        edges.append(contrast / (np.sqrt(2 * np.pi) * slope))
    radii_a, edges_a = np.array(radii), np.array(edges)
    return {
        "blobs": int(radii_a.size),
        "radius_px": float(np.median(radii_a)) if radii else float("nan"),
        "edge_sigma_px": float(np.median(edges_a)) if edges else float("nan"),
        "edge_over_radius": float(np.median(edges_a / radii_a)) if edges else float("nan"),
        "width_px": int(w),
    }


def panel(rgb: np.ndarray, label: str) -> np.ndarray:
    h = int(round(rgb.shape[0] * PANEL_W / rgb.shape[1]))
    img = cv2.resize(rgb, (PANEL_W, h), interpolation=cv2.INTER_AREA)
    bar = np.full((22, PANEL_W, 3), 255, np.uint8)
    cv2.putText(bar, label, (4, 16), cv2.FONT_HERSHEY_SIMPLEX, 0.42, (0, 0, 0), 1, cv2.LINE_AA)
    return np.vstack([bar, img])


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", default="drops_vs_real.png", help="the figure (PNG)")
    ap.add_argument("--real", nargs="*", default=[], help="real photos of drops on glass")
    ap.add_argument("--drops", type=int, default=90, help="drops on the glass (0.25 m away)")
    ap.add_argument("--seed", type=int, default=7, help="the drop layer's seed")
    ap.add_argument("--stats", help="also write the measured statistics here (JSON)")
    args = ap.parse_args(argv)

    renders, mask = render_drops(args.drops, args.seed)
    rows, stats = [], {}
    x, y, w, h = CROP
    for name, img in renders:
        stats[name] = drop_stats(img, mask)
        rows.append(panel(img[y : y + h, x : x + w], name))
    for path in args.real:
        bgr = cv2.imread(str(path))
        if bgr is None:
            ap.error(f"{path}: not an image")
        rgb = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
        name = f"real: DeRaindrop {Path(path).parent.name}/{Path(path).name}"
        stats[name] = drop_stats(rgb)
        ih, iw = rgb.shape[:2]
        cw, ch = iw * w // SIZE[0], ih * h // (SIZE[0] * ih // iw)  # the same share of the width
        rows.insert(0, panel(rgb[:ch, :cw] if ch <= ih else rgb[:, :cw], name))
    height = max(r.shape[0] for r in rows)
    rows = [np.vstack([r, np.full((height - r.shape[0], PANEL_W, 3), 255, np.uint8)]) for r in rows]
    sheet = np.hstack([np.hstack([r, np.full((height, 4, 3), 255, np.uint8)]) for r in rows])
    cv2.imwrite(args.out, cv2.cvtColor(sheet, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_PNG_COMPRESSION, 9])
    print("| image | blobs | median edge sigma px | per 1000 px of width | sigma / radius |")
    print("|---|---|---|---|---|")
    for name, s in stats.items():
        print(
            f"| {name} ({s['width_px']} px wide) | {s['blobs']} | {s['edge_sigma_px']:.2f} | "
            f"{1e3 * s['edge_sigma_px'] / s['width_px']:.2f} | {s['edge_over_radius']:.2f} |"
        )
    if args.stats:
        Path(args.stats).write_text(json.dumps(stats, indent=1) + "\n")
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
