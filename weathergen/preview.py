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
    if "f_number" in (row.dtype.names or ()) and np.isfinite(row["f_number"]):
        lines.append(f"f/{row['f_number']:.1f} focus {row['focus_m']:.2f}m")
    return lines


FONT = cv2.FONT_HERSHEY_SIMPLEX
MARGIN_PX = 6
MAX_PATH_LINES = 3


def caption_scale(width: int) -> float:
    """Font scale of the captions under a tile ``width`` pixels wide."""
    return max(0.35, width / 1400)


def path_lines(prefix: str, path: str, width: int, max_lines: int = MAX_PATH_LINES) -> list[str]:
    """``prefix`` + ``path`` wrapped into caption lines that fit ``width`` pixels, broken only
    after a ``/``; when that takes more than ``max_lines`` lines the leading folders give way
    to ``.../``. A single name wider than the tile keeps a line of its own, whole."""
    scale = caption_scale(width)

    def fits(text: str) -> bool:
        return cv2.getTextSize(text, FONT, scale, 1)[0][0] <= width - 2 * MARGIN_PX

    def wrap(parts: list[str], lead: str) -> list[str]:
        lines, current = [], lead
        for part in parts:
            if current.strip() and not fits(current + part):
                lines.append(current.rstrip())
                current = ""
            current += part
        return [*lines, current]

    names = path.split("/")
    parts = [name + "/" for name in names[:-1]] + names[-1:]
    lines = wrap(parts, prefix)
    for dropped in range(1, len(parts)):
        if len(lines) <= max_lines:
            break
        lines = wrap(parts[dropped:], prefix + ".../")
    return lines


def _caption(img: np.ndarray, lines: list[str], width: int) -> np.ndarray:
    scale = caption_scale(width)
    line_h = int(22 * scale / 0.5)
    pad = np.full((line_h * max(len(lines), 1) + 8, img.shape[1], 3), 255, np.uint8)
    for k, text in enumerate(lines):
        cv2.putText(
            pad,
            text,
            (MARGIN_PX, line_h * (k + 1)),
            FONT,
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
        tiles = [(first["clean"], path_lines("clean: ", first["source"], tile_width))]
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
