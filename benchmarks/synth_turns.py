"""End to end per KITTI frame in two trees, in alternating fresh processes (a speed-up's ratio on
a machine whose speed drifts: compare the pairs of one run, not runs of different hours).

One turn of a tree is a fresh process that loads the shared KITTI frames with their LiDAR depth,
renders the 4 variants of each (``render_frame``) and writes them with ``ShardWriter`` (Zstd-1,
add and close), ``--rounds`` times; the turn's figure is its least CPU ms per frame (this
thread's time). The trees take turns ``--turns`` times; each pair's ratio and their median are
printed.

    PYTHONPATH=. python benchmarks/synth_turns.py --baseline /path/to/old/checkout --turns 4
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent


def one_turn(frames: int, rounds: int) -> dict:
    """This tree's least CPU (and its wall) ms per frame over ``rounds`` rounds of ``frames``."""
    sys.path.insert(0, str(HERE))
    import bench_synth

    from weathergen.pipeline import SynthConfig, frame_seed, render_frame
    from weathergen.shards import ShardWriter

    ds = bench_synth.kitti_frames(frames)
    ds.load(0)  # imports, calibration caches
    cfg = SynthConfig(dataset="demo")
    best = None
    for _ in range(rounds):
        with tempfile.TemporaryDirectory() as tmp:
            cpu, wall = time.thread_time(), time.perf_counter()
            writer = None
            for i in range(frames):
                frame = ds.load(i)
                seed = frame_seed(0, "kitti", i)
                images, rows = render_frame(frame, cfg, seed)
                if writer is None:
                    writer = ShardWriter(
                        Path(tmp) / "turn.h5",
                        bench_synth.SIZE,
                        {"split": "kitti"},
                        with_depth_gt=frame.depth_gt is not None,
                    )
                writer.add(frame, i, seed, images, rows)
            writer.close()
            ms = 1e3 * (time.thread_time() - cpu) / frames
            wall_ms = 1e3 * (time.perf_counter() - wall) / frames
        if best is None or ms < best["cpu_ms"]:
            best = {"cpu_ms": ms, "wall_ms": wall_ms}
    return best


def turn_in(tree: str, frames: int, rounds: int) -> dict:
    """:func:`one_turn` in a fresh process importing ``tree``."""
    env = dict(os.environ, PYTHONPATH=tree)
    cmd = [sys.executable, __file__, "--one", "--frames", str(frames), "--rounds", str(rounds)]
    out = subprocess.run(cmd, env=env, capture_output=True, text=True, check=True).stdout
    return json.loads(out.strip().splitlines()[-1])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--baseline", help="the other tree (a checkout), taking turns with this one")
    ap.add_argument("--turns", type=int, default=4)
    ap.add_argument("--frames", type=int, default=8)
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--one", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.one:
        print(json.dumps(one_turn(args.frames, args.rounds)))
        return
    here = str(HERE.parent)
    trees = [here] if args.baseline is None else [here, args.baseline]
    ratios = []
    print(f"load average {os.getloadavg()[0]:.2f}; CPU ms per KITTI frame (4 variants + write)")
    for k in range(args.turns):
        got = [turn_in(t, args.frames, args.rounds)["cpu_ms"] for t in trees]
        line = f"turn {k + 1}: this tree {got[0]:.1f}"
        if len(got) == 2:
            ratios.append(got[0] / got[1])
            line += f", baseline {got[1]:.1f}, ratio {ratios[-1]:.3f}"
        print(line, flush=True)
    if ratios:
        print(f"median ratio {statistics.median(ratios):.3f} over {len(ratios)} pairs")
    print(f"load average {os.getloadavg()[0]:.2f}")


if __name__ == "__main__":
    main()
