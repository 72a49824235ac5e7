"""What the effects did to the frames of a shard folder: streak visibility per preset, sky share,
and where the frames' depth came from (the share of each depth source, with its sky share).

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


def sky_fractions(shards: ShardSet) -> np.ndarray:
    """The fraction of pixels that are sky (+inf depth) of every clean frame, in clean-id
    order (float64, one depth map read per frame)."""
    groups = shards.clean_groups()
    out = np.zeros(shards.n_clean, np.float64)
    for cid, group in groups.items():
        out[cid] = float(np.isposinf(shards.depth(group[0])).mean())
    return out


def _spread(values: np.ndarray) -> dict[str, float]:
    if not values.size:
        return {}
    return {
        "min": float(np.min(values)),
        "mean": float(np.mean(values)),
        "max": float(np.max(values)),
    }


def sky_share(shards: ShardSet, fractions: np.ndarray | None = None) -> dict[str, float]:
    """Min / mean / max over the clean frames of the fraction of pixels that are sky (+inf);
    ``fractions``: :func:`sky_fractions` already read."""
    return _spread(sky_fractions(shards) if fractions is None else fractions)


def depth_sources(shards: ShardSet, fractions: np.ndarray | None = None) -> dict[str, dict]:
    """Per depth source (:meth:`ShardSet.depth_records`; ``unknown`` for shards older than
    format 1.1), most frequent first: its clean ``frames``, their ``share`` of the clean frames
    (0..1) and their ``sky_fraction`` min / mean / max; ``fractions`` as in :func:`sky_share`."""
    if fractions is None:
        fractions = sky_fractions(shards)
    names = np.array([s.decode("ascii") for s in shards.depth_records()["depth_source"]])
    kinds, counts = np.unique(names, return_counts=True)
    order = sorted(
        zip(kinds.tolist(), counts.tolist(), strict=True), key=lambda kc: (-kc[1], kc[0])
    )
    return {
        name: {
            "frames": int(n),
            "share": n / max(len(names), 1),
            "sky_fraction": _spread(fractions[names == name]),
        }
        for name, n in order
    }
