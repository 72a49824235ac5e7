"""How coherent the weather is along a sequence: the issue-28 numbers, per shard folder.

Usage: python benchmarks/bench_sequences.py SHARDS [SHARDS ...] [--variant 3] [--first 10]
[--frames 5]

For ``--frames`` consecutive clean frames from ``--first`` (variant ``--variant``) of each
folder: MOR, the lens-drop count, the rain angle, and the share of the drop pixels of frame
k + 1 that were drop pixels in frame k (the drop layers traced from the stored parameters; for
sequence shards replayed from the sequence start). Compare a folder written with
``weathergen synth --sequences`` with one written without it (same input and seed).
"""

from __future__ import annotations

import argparse

import numpy as np

from weathergen.effects.drops import sample_geometry, trace_drops
from weathergen.sampling import from_row
from weathergen.sequences import replay
from weathergen.shards import open_shards


def drop_mask(shards, i: int, params: np.ndarray) -> tuple[np.ndarray, int]:
    """The covered pixels of sample ``i``'s drop layer and its drop count."""
    cam = shards.camera(i)
    vp = from_row(params[i])
    p = vp.drops
    assert p is not None, "the variant has no lens drops"
    seq = shards.sequence(i)
    if seq is None:
        geom = sample_geometry(
            cam,
            np.random.default_rng(p.seed),
            p.n_drops,
            p.glass_distance_m,
            p.radius_mm,
            p.contact_angle_deg,
            p.tilt_deg,
        )
    else:
        geom = replay(params[i], seq["row"], cam).drops
    layer = trace_drops(cam, geom, p.glass_distance_m, p.background_m, p.tilt_deg)
    return layer.mask > 0, len(geom)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("folders", nargs="+")
    ap.add_argument("--variant", type=int, default=3)
    ap.add_argument("--first", type=int, default=10)
    ap.add_argument("--frames", type=int, default=5)
    args = ap.parse_args()
    for folder in args.folders:
        s = open_shards(folder)
        p = s.params()
        rows = np.flatnonzero(p["variant"] == args.variant)[args.first : args.first + args.frames]
        masks, counts = zip(*(drop_mask(s, int(i), p) for i in rows), strict=True)
        kept = [
            100.0 * (a & b).sum() / max(int(b.sum()), 1)
            for a, b in zip(masks[:-1], masks[1:], strict=True)
        ]
        kind = "coherent (--sequences)" if s.has_sequences else "independent"
        print(
            f"{folder}: {kind}, variant {args.variant}, "
            f"frames {args.first}-{rows.size + args.first - 1}"
        )
        print("  MOR (m)        ", " / ".join(f"{m:.0f}" for m in p["mor_m"][rows]))
        print("  lens drops     ", " / ".join(str(c) for c in counts))
        print("  rain angle (deg)", " / ".join(f"{a:.0f}" for a in p["rain_angle_deg"][rows]))
        print("  drop pixels kept", ", ".join(f"{k:.1f} %" for k in kept))


if __name__ == "__main__":
    main()
