"""What the effects did to the frames of a shard folder: streak visibility per preset, sky share.

The rain streak layer is re-rendered from each sample's stored parameters (the shards keep the
clean frame, its depth, the camera and every draw), so the statistics describe the streaks alone,
not the haze or the lens drops composited with them.
"""

from __future__ import annotations

import numpy as np

from weathergen.effects.compose import FrameRenderer
from weathergen.sampling import from_row
from weathergen.shards import ShardSet

STREAK_THRESHOLDS_DN = (5, 10, 20)


def streak_visibility(shards: ShardSet, max_per_preset: int = 8) -> dict[str, dict]:
    """Per rain preset: the mean fraction of pixels the streaks change by more than 5, 10 and
    20 (8-bit) DN, over up to ``max_per_preset`` samples spread over the split."""
    params = shards.params()
    presets = [p.decode() for p in np.unique(params["rain_preset"]) if p]
    out: dict[str, dict] = {}
    for preset in presets:
        rows = np.flatnonzero(params["rain_preset"] == preset.encode())
        picks = rows[np.linspace(0, rows.size - 1, min(max_per_preset, rows.size)).astype(int)]
        fractions = []
        for index in picks.tolist():
            s = shards.sample(index)
            renderer = FrameRenderer(s["clean"], s["depth"], shards.camera(index), False)
            delta = renderer.streak_delta_dn(from_row(s["params"]))
            fractions.append([float((delta > t).mean()) for t in STREAK_THRESHOLDS_DN])
        mean = np.mean(fractions, axis=0)
        out[preset] = {
            "samples": len(picks),
            **{f"gt_{t}dn": float(m) for t, m in zip(STREAK_THRESHOLDS_DN, mean, strict=True)},
        }
    return out


def sky_share(shards: ShardSet) -> dict[str, float]:
    """Min / mean / max over the clean frames of the fraction of pixels that are sky (+inf)."""
    fractions = [
        float(np.isposinf(shards.depth(group[0])).mean())
        for group in shards.clean_groups().values()
    ]
    if not fractions:
        return {}
    return {
        "min": float(np.min(fractions)),
        "mean": float(np.mean(fractions)),
        "max": float(np.max(fractions)),
    }
