"""The data of the reproduction runs: which datasets a scale uses, and their synthesis.

smoke / cpu: the built-in demo scenes plus the real samples in ``../shared/data`` when present
(KITTI: the 20 frames of ``2011_09_26_drive_unknownA_sync``, left camera, 16 train / 4 test,
through split files written into the work folder because that drive is in no eigen_zhou list;
TuSimple: the 6 labelled frames of ``label_data_sample.json``, 4 train / 2 test).  full: the
KITTI and TuSimple roots from ``KITTI_ROOT`` / ``TUSIMPLE_ROOT``.
"""

from __future__ import annotations

import os
import time
from dataclasses import dataclass
from pathlib import Path

from paper.runner import REPO, Context, ReproduceError
from paper.scales import Scale
from runkit.atomicio import atomic_write_text


@dataclass
class DatasetPlan:
    key: str  # result key: demo, kitti, tusimple
    label: str
    synth: dict  # SynthConfig keywords
    note: str


def shared_data() -> Path:
    env = os.environ.get("WEATHERGEN_TEST_DATA")
    return Path(env) if env else REPO.parent / "shared" / "data"


def demo_plan(n: int) -> DatasetPlan:
    return DatasetPlan(
        "demo",
        "demo (procedural)",
        dict(dataset="demo", dataset_options={"n_frames": n}),
        f"{n} train / {n} test procedural frames (weathergen's built-in demo scenes)",
    )


def _write(path: Path, text: str) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_text(path, text)


def sample_plans(work: Path) -> list[DatasetPlan]:
    """Plans for the real samples under ../shared/data (when present); writes their split files
    into ``work/splits``."""
    plans = []
    root = shared_data()
    kitti = root / "kitti_raw"
    drive = "2011_09_26/2011_09_26_drive_unknownA_sync"
    frames = sorted((kitti / drive / "image_02" / "data").glob("*.png"))
    if frames:
        d = work / "splits" / "kitti"
        idx = [int(p.stem) for p in frames]
        n_test = max(1, len(idx) // 5)
        _write(d / "train.txt", "".join(f"{drive} {i} l\n" for i in idx[:-n_test]))
        _write(d / "test.txt", "".join(f"{drive} {i} l\n" for i in idx[-n_test:]))
        plans.append(
            DatasetPlan(
                "kitti",
                "KITTI sample",
                dict(
                    dataset="kitti",
                    root=str(kitti),
                    splits=(str(d / "train.txt"), str(d / "test.txt")),
                ),
                f"{len(idx) - n_test} train / {n_test} test frames of {drive} (left camera), "
                "LiDAR depth",
            )
        )
    tus = root / "tusimple"
    labels = tus / "label_data_sample.json"
    if labels.is_file():
        lines = [x for x in labels.read_text().splitlines() if x.strip()]
        d = work / "splits" / "tusimple"
        n_test = max(1, len(lines) // 3)
        _write(d / "train.json", "\n".join(lines[:-n_test]) + "\n")
        _write(d / "test.json", "\n".join(lines[-n_test:]) + "\n")
        plans.append(
            DatasetPlan(
                "tusimple",
                "TuSimple sample",
                dict(
                    dataset="tusimple",
                    root=str(tus),
                    splits=(str(d / "train.json"), str(d / "test.json")),
                ),
                f"{len(lines) - n_test} train / {n_test} test labelled frames of "
                "label_data_sample.json, ground-prior depth",
            )
        )
    return plans


def datasets(sc: Scale, work: Path) -> tuple[list[DatasetPlan], list[str]]:
    """(plans, notes) of Table 2's datasets at scale ``sc``."""
    notes = []
    if sc.demo_frames is not None:
        plans = [demo_plan(sc.demo_frames), *sample_plans(work)]
        if len(plans) == 1:
            notes.append(f"real samples not found under {shared_data()}: demo data only")
        return plans, notes
    plans = []
    for key, env, label in (
        ("kitti", "KITTI_ROOT", "KITTI"),
        ("tusimple", "TUSIMPLE_ROOT", "TuSimple"),
    ):
        root = os.environ.get(env)
        if not root:
            notes.append(f"{env} is not set: {label} skipped")
            continue
        plans.append(
            DatasetPlan(
                key,
                label,
                dict(dataset=key, root=root, splits=("train", "test")),
                f"{label} train / test splits of the paper (section 1 of REFERENCE.md)",
            )
        )
    if not plans:
        raise ReproduceError(
            f"scale {sc.name} needs KITTI_ROOT and/or TUSIMPLE_ROOT; or run --scale smoke"
        )
    return plans, notes


def synthesise(ctx: Context, p: DatasetPlan) -> Path:
    """Synthesise ``p`` at the context's scale into ``WORK/shards/KEY`` (a finished folder is
    kept: weathergen's synthesis resumes and keeps complete shards)."""
    from weathergen.pipeline import SynthConfig, run

    sc = ctx.scale
    out = ctx.work / "shards" / p.key
    kw = dict(p.synth)
    kw.setdefault("shard_size", 8 if sc.cpu_sized else 64)
    cfg = SynthConfig(size=sc.size, seed=0, **kw)
    t0 = time.perf_counter()
    s = run(
        cfg,
        out,
        workers=1 if sc.cpu_sized else max(1, (os.cpu_count() or 2) - 1),
        progress=False,
    )
    ctx.log(
        f"synthesised {p.label}: {s['clean']} clean / {s['degraded']} degraded at "
        f"{sc.size[0]}x{sc.size[1]} in {time.perf_counter() - t0:.1f} s"
    )
    return out
