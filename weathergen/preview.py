"""Contact sheets: a clean frame, its degraded variants and its depth, parameters underneath."""

from __future__ import annotations

import cv2
import numpy as np

from weathergen.shards import ShardSet


def depth_colour(depth: np.ndarray, far_m: float = 200.0) -> np.ndarray:
    """Log-scaled depth as an RGB image (far and sky = yellow end of viridis)."""
    d = np.where(np.isfinite(depth) & (depth > 0), depth, far_m)
    v = np.clip(np.log1p(d) / np.log1p(far_m), 0, 1)
    bgr = cv2.applyColorMap((v * 255).astype(np.uint8), cv2.COLORMAP_VIRIDIS)
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


def describe(row: np.void) -> list[str]:
    """Short text lines for a parameter row."""
    lines = [f"variant {int(row['variant'])}"]
    if row["beta"] > 0:
        lines.append(f"haze b={row['beta']:.4f}/m MOR={row['mor_m']:.0f}m A={row['airlight']:.2f}")
    if row["rain_rate_mm_h"] > 0:
        preset = row["rain_preset"].decode()
        lines.append(
            f"{preset} rain {row['rain_rate_mm_h']:.1f}mm/h {row['rain_angle_deg']:+.1f}deg "
            f"T={row['rain_exposure_s'] * 1e3:.1f}ms"
        )
    if row["n_drops"] > 0:
        lines.append(f"{int(row['n_drops'])} drops M={row['glass_distance_m'] * 100:.0f}cm")
    return lines


def _caption(img: np.ndarray, lines: list[str], width: int) -> np.ndarray:
    scale = max(0.35, width / 1400)
    line_h = int(22 * scale / 0.5)
    pad = np.full((line_h * max(len(lines), 1) + 8, img.shape[1], 3), 255, np.uint8)
    for k, text in enumerate(lines):
        cv2.putText(
            pad,
            text,
            (6, line_h * (k + 1)),
            cv2.FONT_HERSHEY_SIMPLEX,
            scale,
            (0, 0, 0),
            1,
            cv2.LINE_AA,
        )
    return np.concatenate([img, pad], axis=0)


def contact_sheet(shards: ShardSet, clean_rows: list[int], tile_width: int = 384) -> np.ndarray:
    """One row per clean frame: clean, each degraded variant, depth; captions underneath."""
    groups = shards.clean_groups()
    rows = []
    for cid in clean_rows:
        members = groups.get(cid, [])
        if not members:
            continue
        first = shards.sample(int(members[0]))
        tiles = [(first["clean"], [f"clean: {first['source'][-48:]}"])]
        for m in members:
            s = shards.sample(int(m))
            tiles.append((s["degraded"], describe(s["params"])))
        tiles.append((depth_colour(first["depth"]), ["depth (log, m)"]))
        h, w = first["clean"].shape[:2]
        th = int(round(h * tile_width / w))
        captioned = [
            _caption(cv2.resize(t, (tile_width, th), interpolation=cv2.INTER_AREA), c, tile_width)
            for t, c in tiles
        ]
        hmax = max(c.shape[0] for c in captioned)
        captioned = [
            np.pad(c, ((0, hmax - c.shape[0]), (0, 4), (0, 0)), constant_values=255)
            for c in captioned
        ]
        rows.append(np.concatenate(captioned, axis=1))
    if not rows:
        raise ValueError("no frames to show")
    wmax = max(r.shape[1] for r in rows)
    rows = [np.pad(r, ((0, 6), (0, wmax - r.shape[1]), (0, 0)), constant_values=255) for r in rows]
    return np.concatenate(rows, axis=0)
