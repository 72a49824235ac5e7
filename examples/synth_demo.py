"""Synthesise a small demo set and plot a few clean/degraded pairs.

    python examples/synth_demo.py [--out demo_example]

Writes DIR/shards (HDF5 + manifest) and DIR/pairs.png.
"""

from __future__ import annotations

import argparse
import textwrap
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

from weathergen.pipeline import SynthConfig, run  # noqa: E402
from weathergen.preview import describe  # noqa: E402
from weathergen.shards import open_shards  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", default="demo_example")
    ap.add_argument("--frames", type=int, default=4)
    args = ap.parse_args()
    out = Path(args.out)
    cfg = SynthConfig(
        dataset="demo", size=(512, 256), shard_size=4, dataset_options={"n_frames": args.frames}
    )
    print(run(cfg, out / "shards", workers=1))

    pairs = open_shards(out / "shards", split="test")
    fig, axes = plt.subplots(3, 2, figsize=(10, 8))
    for row, index in enumerate((0, 2, 5)):
        s = pairs.sample(index)
        axes[row, 0].imshow(s["clean"])
        axes[row, 0].set_title(f"clean {s['source']}", fontsize=8)
        axes[row, 1].imshow(s["degraded"])
        title = textwrap.fill("; ".join(describe(s["params"])), 70)  # wrapped: never clipped
        axes[row, 1].set_title(title, fontsize=7)
    for ax in axes.flat:
        ax.axis("off")
    fig.tight_layout()
    fig.savefig(out / "pairs.png", dpi=120)
    print(f"wrote {out / 'pairs.png'}")


if __name__ == "__main__":
    main()
