"""``make reproduce-table2 | reproduce-table4``: the paper's Tables 2 and 4 and Figure 1.

Table 2 (PSNR / SSIM on the synthetic test sets): synthesise KITTI and TuSimple shards with
weathergen, train the five models on each, evaluate them and the bad-weather input at full size,
and write ``results/table2.{md,csv,json}`` beside the paper's numbers, then ``figure1.png``.

Scales:

* ``full``: the paper's protocol.  Roots from ``KITTI_ROOT`` and ``TUSIMPLE_ROOT`` (a dataset
  whose root is unset is skipped and said so), 1024 x 512 frames, eigen_zhou / TuSimple train and
  test splits, the paper's recipe (100 epochs, batch 8, Adam 1e-4 / 5 at 30, 50, 80, full frames),
  every test frame.  Days of GPU time; ``AMP=bf16`` in the environment turns on autocast.
* ``smoke`` (the Makefile default): the same pipeline, short, on this kind of 2-core CPU in under
  20 minutes: the built-in demo scenes plus the real samples in ``../shared/data`` when present
  (KITTI: the 20 frames of ``2011_09_26_drive_unknownA_sync``, left camera, 16 train / 4 test,
  through split files written here because that drive is in no eigen_zhou list; TuSimple: the 6
  labelled frames of ``label_data_sample.json``, 4 train / 2 test).  192 x 96 frames, 64 x 64
  crops, batch 4, bf16 autocast + channels_last, lr 5e-4 (ours: the paper's 1e-4), each run capped
  by 400 steps and by its share of a 16-minute budget (in proportion to its step cost,
  ``STEP_COST``, so all train for about the same steps); evaluation on the first 4 test pairs in
  float32.  Its numbers show that the pipeline works; they are not comparable with the paper.
* ``cpu``: as smoke at 256 x 128 with 24 demo frames, 96 x 96 crops, every test pair, and every
  model trained twice (seeds 0 and 1) within a 105-minute budget, so the ranking's stability can
  be read off; under 2 hours on a 2-core CPU.

Table 4 needs no training: parameters and MACs (``enhance.cost``, the thop 0.0.31 convention) at
1024 x 512 beside the paper's figures.  Figure 1 plots SSIM against MACs with bubble area
proportional to parameters, one bubble per model, from ``table2.json``.
"""

from __future__ import annotations

import csv
import json
import os
import platform
import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path

import torch

from enhance.cost import TABLE4

REPO = Path(__file__).resolve().parents[1]
MODELS = ("rescan", "deraindrop", "prenet", "ours33", "ours71")  # Table 2's column order
LABELS = {
    "rescan": "RESCAN",
    "deraindrop": "DeRaindrop",
    "prenet": "PReNet",
    "ours33": "Ours (33-layer)",
    "ours71": "Ours (71-layer)",
}
# Table 2 of the paper: PSNR / SSIM
TABLE2: dict[str, dict[str, tuple[float, float]]] = {
    "kitti": {
        "rescan": (22.95, 0.7166),
        "deraindrop": (19.58, 0.6845),
        "prenet": (25.19, 0.7878),
        "ours33": (25.56, 0.7932),
        "ours71": (27.06, 0.8227),
    },
    "tusimple": {
        "rescan": (20.28, 0.6581),
        "deraindrop": (20.97, 0.7240),
        "prenet": (27.21, 0.8266),
        "ours33": (27.79, 0.8059),
        "ours71": (28.37, 0.8348),
    },
}
SMOKE_BUDGET_S = 16 * 60  # the whole smoke run, leaving margin under 20 minutes
CPU_BUDGET_S = 105 * 60  # SCALE=cpu: both seeds, leaving margin under 2 hours
SCALES = ("smoke", "cpu", "full")
CPU_SCALES = ("smoke", "cpu")  # sized for a 2-core CPU: one synthesis worker, small shards
# the paper's Adam lr for its own nets (the short scales use 5e-4 for the baselines)
OURS_RECIPE = {"ours33": {"lr": 1e-4}, "ours71": {"lr": 1e-4}}
# time per training step relative to the baselines' (measured at 192 x 96, 4 x 64^2 crops, bf16,
# 1 CPU thread: RESCAN / PReNet / DeRaindrop 0.28-0.36 s, ours33 0.66 s, ours71 1.6 s); a
# budgeted run gives each model a time share in this proportion, so every model trains for about
# the same number of steps (the paper trains every model for the same epochs), not the same time
STEP_COST = {"ours33": 2.0, "ours71": 5.0}
EVAL_GUESS_S = 20.0  # first guess of one evaluation's time (then the measured mean)


# ----------------------------------------------------------------------------------- Table 4
def cost_rows(models: list[str], size: tuple[int, int] = (1024, 512)) -> list[dict]:
    """Params, GMACs, GFLOPs (2 x MACs) of each model at ``size`` beside Table 4."""
    from enhance.cost import table4_rows
    from enhance.models import build

    rows = table4_rows({m: build(m) for m in models}, size)
    for r in rows:
        r["gflops"] = 2 * r["gmacs"]
        r["size"] = list(size)
    return rows


def format_cost_md(rows: list[dict], size: tuple[int, int] = (1024, 512)) -> str:
    lines = [
        f"Cost at 1 x 3 x {size[1]} x {size[0]} (thop 0.0.31 convention: conv MACs + bias, "
        "2 per BatchNorm element; ours71/ours33 per single recursive stage, PReNet with its 6 "
        "iterations, RESCAN its 4 stages). "
        "Table 4's 'FLOPs (G)' are these MACs; GFLOPs = 2 x GMACs."
        + (
            ""
            if tuple(size) == (1024, 512)
            else " Table 4 is at 1024 x 512: ratios only compare there."
        ),
        "",
        "| model | params | Table 4 params (M) | GMACs | Table 4 G | ratio | GFLOPs |",
        "|---|---:|---:|---:|---:|---:|---:|",
    ]
    for r in rows:
        pp = f"{r['paper_mparams']:.2f}" if "paper_mparams" in r else "-"
        pg = f"{r['paper_gmacs']:.2f}" if "paper_gmacs" in r else "-"
        ratio = f"{r['ratio']:.3f}" if "ratio" in r else "-"
        lines.append(
            f"| {r['model']} | {r['params']:,} | {pp} | {r['gmacs']:.2f} | {pg} | {ratio} | "
            f"{r['gflops']:.2f} |"
        )
    return "\n".join(lines) + "\n"


def table4(out: str | os.PathLike = "results") -> Path:
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    rows = cost_rows(list(TABLE4))
    md = "# Table 4: model cost\n\n" + format_cost_md(rows)
    (out / "table4.md").write_text(md)
    (out / "table4.json").write_text(json.dumps(rows, indent=1) + "\n")
    print(md, end="")
    print(f"wrote {out / 'table4.md'} and table4.json")
    return out / "table4.md"


# ----------------------------------------------------------------------------------- Table 2
@dataclass
class DatasetPlan:
    key: str  # result key: demo, kitti, tusimple
    label: str
    synth: dict  # SynthConfig keywords
    note: str


@dataclass
class Scale:
    name: str
    size: tuple[int, int]
    train: dict  # TrainConfig keywords
    eval_limit: int | None
    eval_amp: str
    per_run_seconds: float | None
    seeds: tuple[int, ...] = (0,)  # training seeds; each trains every model on every dataset
    per_model: dict = field(default_factory=dict)  # model -> TrainConfig keywords over ``train``
    budget_s: float | None = None  # wall-clock budget of the whole run, shared between the runs


def shared_data() -> Path:
    env = os.environ.get("WEATHERGEN_TEST_DATA")
    return Path(env) if env else REPO.parent / "shared" / "data"


def hardware() -> dict:
    cpu = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    hw = {
        "cpu": cpu,
        "cpu_count": os.cpu_count(),
        "torch_threads": torch.get_num_threads(),
        "torch": torch.__version__,
        "python": platform.python_version(),
        "gpu": torch.cuda.get_device_name(0) if torch.cuda.is_available() else None,
    }
    return hw


def _write_sample_splits(work: Path) -> list[DatasetPlan]:
    """Split files for the real samples under ../shared/data (when present)."""
    plans = []
    root = shared_data()
    kitti = root / "kitti_raw"
    drive = "2011_09_26/2011_09_26_drive_unknownA_sync"
    frames = sorted((kitti / drive / "image_02" / "data").glob("*.png"))
    if frames:
        d = work / "splits" / "kitti"
        d.mkdir(parents=True, exist_ok=True)
        idx = [int(p.stem) for p in frames]
        n_test = max(1, len(idx) // 5)
        (d / "train.txt").write_text("".join(f"{drive} {i} l\n" for i in idx[:-n_test]))
        (d / "test.txt").write_text("".join(f"{drive} {i} l\n" for i in idx[-n_test:]))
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
        d.mkdir(parents=True, exist_ok=True)
        n_test = max(1, len(lines) // 3)
        (d / "train.json").write_text("\n".join(lines[:-n_test]) + "\n")
        (d / "test.json").write_text("\n".join(lines[-n_test:]) + "\n")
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
                "label_data_sample.json, flat-road depth",
            )
        )
    return plans


def plan(scale: str, work: Path) -> tuple[Scale, list[DatasetPlan], list[str]]:
    notes = []
    if scale in CPU_SCALES:
        smoke = scale == "smoke"
        sc = Scale(
            scale,
            (192, 96) if smoke else (256, 128),
            dict(
                epochs=1000 if smoke else 10000,
                max_steps=400 if smoke else 4000,
                batch_size=4,
                crop=64 if smoke else 96,
                lr=5e-4,
                amp="bf16",
                channels_last=True,
            ),
            eval_limit=4 if smoke else None,
            eval_amp="none",  # float32: bf16 rounding is amplified by the deep BN chains
            per_run_seconds=None,
            seeds=(0,) if smoke else (0, 1),
            budget_s=SMOKE_BUDGET_S if smoke else CPU_BUDGET_S,
            per_model=dict(OURS_RECIPE),
        )
        n = 12 if smoke else 24
        plans = [
            DatasetPlan(
                "demo",
                "demo (procedural)",
                dict(dataset="demo", dataset_options={"n_frames": n}),
                f"{n} train / {n} test procedural frames (weathergen's built-in demo scenes)",
            )
        ]
        plans += _write_sample_splits(work)
        if len(plans) == 1:
            notes.append(f"real samples not found under {shared_data()}: demo data only")
        return sc, plans, notes
    if scale != "full":
        raise ValueError(f"unknown scale {scale!r}")
    sc = Scale(
        "full",
        (1024, 512),
        dict(amp=os.environ.get("AMP", "none")),
        eval_limit=None,
        eval_amp="none",
        per_run_seconds=None,
    )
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
        raise SystemExit(
            "reproduce-table2 SCALE=full needs KITTI_ROOT and/or TUSIMPLE_ROOT; or run SCALE=smoke"
        )
    return sc, plans, notes


def synthesise(p: DatasetPlan, sc: Scale, work: Path) -> Path:
    from weathergen.pipeline import SynthConfig, run

    out = work / "shards" / p.key
    kw = dict(p.synth)
    kw.setdefault("shard_size", 8 if sc.name in CPU_SCALES else 64)
    cfg = SynthConfig(size=sc.size, seed=0, **kw)
    t0 = time.perf_counter()
    s = run(
        cfg,
        out,
        workers=1 if sc.name in CPU_SCALES else max(1, (os.cpu_count() or 2) - 1),
        progress=False,
    )
    print(
        f"[table2] synthesised {p.label}: {s['clean']} clean / {s['degraded']} degraded at "
        f"{sc.size[0]}x{sc.size[1]} in {time.perf_counter() - t0:.1f} s",
        flush=True,
    )
    return out


def table2(
    scale: str = "smoke",
    out: str | os.PathLike = "results",
    work: str | os.PathLike | None = None,
    device: str = "auto",
    models: tuple[str, ...] = MODELS,
    budget_s: float | None = None,
) -> dict:
    """Run the Table 2 pipeline; write table2.md/.csv/.json and figure1.png into ``out``.

    budget_s: wall-clock budget shared between the runs (default: the scale's; smoke 16 min, cpu
    105 min, full none)."""
    from enhance.evaluate import evaluate_checkpoint
    from enhance.train import TrainConfig, train

    t_start = time.perf_counter()
    out = Path(out)
    work = Path(work) if work else out / f"work-{scale}"
    out.mkdir(parents=True, exist_ok=True)
    work.mkdir(parents=True, exist_ok=True)
    sc, plans, notes = plan(scale, work)
    for n in notes:
        print(f"[table2] {n}", flush=True)
    shards = {p.key: synthesise(p, sc, work) for p in plans}
    budget_s = sc.budget_s if budget_s is None else budget_s
    jobs = [(seed, p, name) for seed in sc.seeds for p in plans for name in models]
    results = []
    for ji, (seed, p, name) in enumerate(jobs):
        run_dir = work / "runs" / (f"seed{seed}" if len(sc.seeds) > 1 else "") / p.key / name
        if run_dir.exists():
            shutil.rmtree(run_dir)
        tkw = {**sc.train, **sc.per_model.get(name, {})}
        if budget_s is not None:
            # share what is left of the budget between the remaining runs (eval included)
            left = budget_s - (time.perf_counter() - t_start)
            remaining = len(jobs) - ji
            evals = [r["eval_seconds"] for r in results]
            per_eval = sum(evals) / len(evals) if evals else EVAL_GUESS_S
            weight = sum(STEP_COST.get(m, 1.0) for _, _, m in jobs[ji:])
            share = STEP_COST.get(name, 1.0) / weight
            tkw["max_time"] = max(10.0, (left - remaining * per_eval) * share)
        cfg = TrainConfig(
            shards=str(shards[p.key]),
            model=name,
            out=str(run_dir),
            device=device,
            progress=False,
            seed=seed,
            **tkw,
        )
        t0 = time.perf_counter()
        summary = train(cfg)
        t_train = time.perf_counter() - t0
        t0 = time.perf_counter()
        ev = evaluate_checkpoint(
            shards[p.key],
            run_dir / "last.pt",
            out=run_dir / "eval",
            device=device,
            amp=sc.eval_amp,
            limit=sc.eval_limit,
            save_images=1,
            progress=False,
        )["results"][0]
        t_eval = time.perf_counter() - t0
        if sc.name in CPU_SCALES:
            (run_dir / "best.pt").unlink(missing_ok=True)  # = last.pt here; saves disk
        row = {
            "seed": seed,
            "dataset": p.key,
            "dataset_label": p.label,
            "model": name,
            "psnr": ev["model"]["psnr"],
            "ssim": ev["model"]["ssim"],
            "identity_psnr": ev["identity"]["psnr"],
            "identity_ssim": ev["identity"]["ssim"],
            "eval_images": ev["images"],
            "train_steps": summary["steps"],
            "train_samples": summary["steps"] * cfg.batch_size,
            "first_loss": summary["first_loss"],
            "final_loss": summary["recent_mean_loss"],
            "loss": summary["loss"],
            "train_seconds": round(t_train, 1),
            "eval_seconds": round(t_eval, 1),
            "paper_psnr": TABLE2.get(p.key, {}).get(name, (None, None))[0],
            "paper_ssim": TABLE2.get(p.key, {}).get(name, (None, None))[1],
        }
        results.append(row)
        print(
            f"[table2] seed {seed} {p.key:9s} {name:10s} {row['psnr']:6.2f} dB {row['ssim']:.4f} "
            f"(input {row['identity_psnr']:.2f} / {row['identity_ssim']:.4f}); "
            f"{summary['steps']} steps {t_train:.0f} s, eval {t_eval:.0f} s",
            flush=True,
        )
    wall = time.perf_counter() - t_start
    sizes = {}
    for p in plans:
        from weathergen.shards import open_shards

        sizes[p.key] = {
            "train": len(open_shards(shards[p.key], "train")),
            "test": len(open_shards(shards[p.key], "test")),
        }
    doc = {
        "scale": sc.name,
        "size": list(sc.size),
        "train": sc.train,
        "per_model": sc.per_model,
        "seeds": list(sc.seeds),
        "budget_s": budget_s,
        "eval_limit": sc.eval_limit,
        "eval_amp": sc.eval_amp,
        "datasets": [
            {"key": p.key, "label": p.label, "note": p.note, "pairs": sizes[p.key]} for p in plans
        ],
        "notes": notes,
        "hardware": hardware(),
        "device": str(device),
        "wall_seconds": round(wall, 1),
        "results": results,
        "paper": {k: {m: list(v) for m, v in d.items()} for k, d in TABLE2.items()},
    }
    (out / "table2.json").write_text(json.dumps(doc, indent=1) + "\n")
    with open(out / "table2.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(
            [
                "scale",
                "seed",
                "dataset",
                "source",
                "model",
                "psnr",
                "ssim",
                "train_steps",
                "train_seconds",
                "eval_images",
            ]
        )
        for r in results:
            if r["model"] == models[0]:
                w.writerow(
                    [
                        sc.name,
                        r["seed"],
                        r["dataset"],
                        "ours",
                        "bad weather input",
                        f"{r['identity_psnr']:.4f}",
                        f"{r['identity_ssim']:.5f}",
                        "",
                        "",
                        r["eval_images"],
                    ]
                )
            w.writerow(
                [
                    sc.name,
                    r["seed"],
                    r["dataset"],
                    "ours",
                    r["model"],
                    f"{r['psnr']:.4f}",
                    f"{r['ssim']:.5f}",
                    r["train_steps"],
                    r["train_seconds"],
                    r["eval_images"],
                ]
            )
        for key, d in TABLE2.items():
            for m, (ps, ss) in d.items():
                w.writerow(["paper", "", key, "paper", m, ps, ss, "", "", ""])
    md = format_table2(doc)
    (out / "table2.md").write_text(md)
    print(md, end="")
    try:
        figure1(out)
    except Exception as e:  # the table is the product; a plotting problem must not lose it
        print(f"[table2] figure1 failed: {e}")
    print(f"[table2] wrote {out}/table2.md, table2.csv, table2.json, figure1.png in {wall:.0f} s")
    return doc


def format_table2(doc: dict) -> str:
    res = doc["results"]
    models = [m for m in MODELS if any(r["model"] == m for r in res)]
    hw = doc["hardware"]
    lines = [f"# Table 2: PSNR / SSIM on synthetic test sets (scale: {doc['scale']})", ""]
    if doc["scale"] == "smoke":
        lines += [
            "> **Smoke run: these numbers are NOT comparable with the paper.** Each model trained "
            "for one to three minutes on a 2-core CPU (about 100 steps of 4 crops of 64 x 64; see "
            "the second table) on tiny data at "
            f"{doc['size'][0]} x {doc['size'][1]}; they only show that synthesis, training and "
            "evaluation run end to end. The paper trains 100 epochs on 39,810 / 3,626 frames at "
            "1024 x 512.",
            "",
        ]
    elif doc["scale"] == "cpu":
        lines += [
            "> **CPU run: NOT comparable with the paper.** Every model trains for its share of a "
            f"{(doc.get('budget_s') or 0) / 60:.0f}-minute budget on a 2-core CPU on small data "
            f"at {doc['size'][0]} x {doc['size'][1]}, twice (seeds "
            f"{', '.join(str(x) for x in doc.get('seeds', [0]))}), so the ranking can be checked "
            "for stability; the paper trains 100 epochs on 39,810 / 3,626 frames at 1024 x 512.",
            "",
        ]
    w, h = doc["size"]
    tr = doc["train"]
    lines += [
        f"- Frames: {w} x {h}; evaluation at full frame size"
        + (f", first {doc['eval_limit']} test pairs" if doc["eval_limit"] else ", every test pair")
        + f", {doc['eval_amp'] if doc['eval_amp'] != 'none' else 'fp32'} inference.",
        "- Training: "
        + ", ".join(f"{k}={v}" for k, v in tr.items())
        + "".join(
            f"; {m}: " + ", ".join(f"{k}={v}" for k, v in kw.items())
            for m, kw in doc.get("per_model", {}).items()
        )
        + "; each model's own loss (Charbonnier for ours, -SSIM PReNet, stage MSE RESCAN, "
        "attention + multi-scale DeRaindrop without its VGG / GAN terms).",
        f"- Hardware: {hw['cpu']}, {hw['cpu_count']} cores, {hw['torch_threads']} torch threads, "
        f"GPU: {hw['gpu'] or 'none'}; torch {hw['torch']}. Wall time {doc['wall_seconds']:.0f} s.",
    ]
    for d in doc["datasets"]:
        lines.append(
            f"- {d['label']}: {d['note']}; {d['pairs']['train']} train / "
            f"{d['pairs']['test']} test degraded images."
        )
    for n in doc["notes"]:
        lines.append(f"- {n}")
    lines += [
        "",
        "| dataset | source | bad weather input | " + " | ".join(LABELS[m] for m in models) + " |",
        "|---|---|" + "---:|" * (len(models) + 1),
    ]
    seeds = doc.get("seeds", [0])
    by = {(r.get("seed", 0), r["dataset"], r["model"]): r for r in res}
    seen = []
    for d in doc["datasets"]:
        key = d["key"]
        seen.append(key)
        for seed in seeds:
            rows = [by[(seed, key, m)] for m in models if (seed, key, m) in by]
            ident = (
                f"{rows[0]['identity_psnr']:.2f}/{rows[0]['identity_ssim']:.4f}" if rows else "-"
            )
            cells = [
                f"{r['psnr']:.2f}/{r['ssim']:.4f}" if (r := by.get((seed, key, m))) else "-"
                for m in models
            ]
            src = f"ours ({doc['scale']}" + (f", seed {seed})" if len(seeds) > 1 else ")")
            lines.append(f"| {d['label']} | {src} | {ident} | " + " | ".join(cells) + " |")
        if key in TABLE2:
            paper = [f"{TABLE2[key][m][0]:.2f}/{TABLE2[key][m][1]:.4f}" for m in models]
            label = {"kitti": "KITTI", "tusimple": "TuSimple"}[key]
            lines.append(f"| {label} | paper | - | " + " | ".join(paper) + " |")
    for key in TABLE2:
        if key not in seen:
            paper = [f"{TABLE2[key][m][0]:.2f}/{TABLE2[key][m][1]:.4f}" for m in models]
            label = {"kitti": "KITTI", "tusimple": "TuSimple"}[key]
            lines.append(f"| {label} | paper | - | " + " | ".join(paper) + " |")
    lines += [
        "",
        "PSNR (dB) / SSIM on 8-bit RGB (SSIM: Gaussian 11, sigma 1.5, data range 255). "
        "'bad weather input' scores the degraded image itself.",
        "",
        *standings(doc, models),
        "",
        "| seed | dataset | model | train steps | train s | first -> last loss | eval images | "
        "eval s |",
        "|---:|---|---|---:|---:|---|---:|---:|",
    ]
    for r in res:
        lines.append(
            f"| {r.get('seed', 0)} | {r['dataset']} | {r['model']} | {r['train_steps']} | "
            f"{r['train_seconds']:.0f} | "
            f"{r['first_loss']:.4f} -> {r['final_loss']:.4f} ({r['loss']}) | {r['eval_images']} | "
            f"{r['eval_seconds']:.0f} |"
        )
    return "\n".join(lines) + "\n"


def ranking(res: list[dict], seed: int, dataset: str, models: list[str]) -> list[str]:
    """Models of one (seed, dataset) by PSNR, best first (SSIM breaks ties)."""
    rows = [r for r in res if r.get("seed", 0) == seed and r["dataset"] == dataset]
    rows = [r for r in rows if r["model"] in models]
    return [r["model"] for r in sorted(rows, key=lambda r: (-r["psnr"], -r["ssim"]))]


def standings(doc: dict, models: list[str]) -> list[str]:
    """Markdown lines: where ours stands against the input and the baselines, per dataset and
    seed, and whether the ranking agrees across seeds."""
    res, seeds = doc["results"], doc.get("seeds", [0])
    lines = ["Standings (PSNR; SSIM in brackets):", ""]
    for d in doc["datasets"]:
        key = d["key"]
        orders = []
        for seed in seeds:
            rows = {r["model"]: r for r in res if r.get("seed", 0) == seed and r["dataset"] == key}
            if not rows:
                continue
            order = ranking(res, seed, key, models)
            orders.append(order)
            ident = next(iter(rows.values()))
            bits = []
            for ours in (m for m in ("ours71", "ours33") if m in rows):
                o = rows[ours]
                vs = [
                    f"{o['psnr'] - rows[b]['psnr']:+.2f} dB ({o['ssim'] - rows[b]['ssim']:+.4f}) "
                    f"vs {LABELS[b]}"
                    for b in ("prenet", "rescan", "deraindrop")
                    if b in rows
                ]
                gain = (
                    f"{o['psnr'] - ident['identity_psnr']:+.2f} dB "
                    f"({o['ssim'] - ident['identity_ssim']:+.4f}) vs the input"
                )
                bits.append(f"{LABELS[ours]} {gain}, " + ", ".join(vs))
            tag = f"seed {seed}: " if len(seeds) > 1 else ""
            lines.append(
                f"- {d['label']}, {tag}ranking {' > '.join(LABELS[m] for m in order)}; "
                + "; ".join(bits)
                + "."
            )
        if len(orders) > 1:
            same = all(o == orders[0] for o in orders)
            lines.append(
                f"- {d['label']}: the ranking of the {len(orders[0])} models is "
                + ("the same for every seed." if same else "NOT the same across seeds.")
            )
    return lines


# ----------------------------------------------------------------------------------- Figure 1
def figure1(out: str | os.PathLike = "results") -> Path:
    """SSIM against GMACs (Table 4 convention, 1024 x 512), bubble area = parameters."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out = Path(out)
    path = out / "table2.json"
    if not path.is_file():
        raise SystemExit(f"{path} not found: run `make reproduce-table2` first")
    doc = json.loads(path.read_text())
    cost = {r["model"]: r for r in cost_rows(list(MODELS))}
    fig, ax = plt.subplots(figsize=(6.4, 5.0), dpi=120)
    colours = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    for i, m in enumerate(MODELS):
        rows = [r for r in doc["results"] if r["model"] == m]
        if not rows:
            continue
        ssim = sum(r["ssim"] for r in rows) / len(rows)
        g = cost[m]["gmacs"]
        area = cost[m]["params"] / 1e6 * 250 + 25  # area proportional to parameters
        c = colours[i % len(colours)]
        ax.scatter(
            g,
            ssim,
            s=area,
            color=c,
            alpha=0.55,
            edgecolor="k",
            lw=0.6,
            label=f"{LABELS[m]} ({cost[m]['params'] / 1e6:.2f} M)",
        )
        paper = [TABLE2[k][m][1] for k in TABLE2]
        ax.scatter(
            cost[m]["paper_gmacs"],
            sum(paper) / len(paper),
            s=area,
            facecolor="none",
            edgecolor=c,
            lw=1.2,
            ls="--",
        )
        ax.annotate(
            LABELS[m],
            (g, ssim),
            fontsize=7,
            ha="center",
            va="bottom",
            xytext=(0, 8),
            textcoords="offset points",
        )
    ax.set_xlabel("GMACs per image at 1024 x 512 (Table 4 convention)")
    ax.set_ylabel("SSIM (mean over the Table 2 datasets)")
    title = f"Figure 1: SSIM vs cost; filled = ours ({doc['scale']}), dashed = paper"
    if doc["scale"] == "smoke":
        title += "\nsmoke numbers: not comparable with the paper"
    ax.set_title(title, fontsize=8)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=6, loc="upper center", bbox_to_anchor=(0.5, -0.16), ncol=3, markerscale=0.5)
    fig.tight_layout()
    target = out / "figure1.png"
    fig.savefig(target)
    plt.close(fig)
    return target


def main(argv: list[str] | None = None) -> None:
    import argparse

    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("what", choices=["table2", "table4", "figure1"])
    ap.add_argument("--scale", default=os.environ.get("SCALE", "smoke"), choices=list(SCALES))
    ap.add_argument("--out", default="results")
    ap.add_argument("--work", default=None)
    ap.add_argument("--device", default="auto")
    a = ap.parse_args(argv)
    from enhance.threads import set_threads

    set_threads(None)  # the idle cores (enhance/threads.py)
    if a.what == "table2":
        table2(a.scale, a.out, a.work, a.device)
    elif a.what == "table4":
        table4(a.out)
    else:
        print(figure1(a.out))


if __name__ == "__main__":
    main()
