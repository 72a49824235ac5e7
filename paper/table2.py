"""Table 2 (PSNR / SSIM on the synthetic test sets) and Figure 1 (SSIM against cost).

Table 2: synthesise the scale's datasets with weathergen (``paper.data``), train the five models
on each (``enhance.train``; at the budgeted scales every model trains the same number of
steps, as the paper trains every model for the same epochs, planned from the time left and the
seconds per training step measured on this machine: see :func:`measure_step_costs` and
:func:`run_jobs`), evaluate them and the bad-weather input at full frame size, and
write ``table2.{md,csv,json}`` beside the paper's numbers, then ``figure1.png``.  Figure 1 plots
SSIM against MACs with bubble area proportional to parameters, one bubble per model, from
``table2.json``.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

from paper.cost import cost_rows
from paper.data import datasets, synthesise
from paper.runner import Context, ReproduceError, hardware, side_by_side, worker_cpus
from paper.tables import Table, colour_cycle, new_figure, save_figure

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
# A budgeted run gives every model the same number of training steps (the paper trains every
# model for the same epochs), not the same time: before each dataset's runs, what is left of the
# budget (less the evaluations still to come, EVAL_FORWARD_SHARE) over the summed seconds per step
# of the runs still to go is the step count of each of that dataset's runs, and a run's time cap
# (STEP_TIME_SLACK x those steps at its step cost) is only a safety net.  (Planned before every
# run instead, a step cost misjudged by the calibration moved the steps within a row: PReNet
# calibrated at 2.06 s and trained at 1.60 s / step, and the demo row got 196-220 steps.  A time
# share alone, the first rule, gave 110-179 steps on one dataset at SCALE=cpu, as a step cost
# measured in a few steps is off by tens of percent, and the same model 110 / 127 steps for the
# two seeds.)  The step cost is measured here, at run time
# (measure_step_costs: CALIBRATION_STEPS steps of each model at the scale's exact training
# settings, the first excluded as warm-up; then each model's mean over its finished runs), as it
# depends on the CPU and the precision (bf16 with AMX, fp32 on AVX2: not the same proportions).
CALIBRATION_STEPS = 3
STEP_TIME_SLACK = 2.0  # a run's time cap: this x its steps at its step cost (a slower model)
# FALLBACK only, used when the measurement fails: time per step relative to the baselines'
# (measured at 192 x 96, 4 x 64^2 crops, bf16, 1 thread on an AMX CPU: RESCAN / PReNet /
# DeRaindrop 0.28-0.36 s, ours33 0.66 s, ours71 1.6 s; on an AVX2 CPU in fp32 the proportions
# differ: baselines 1.5-2.6 s, ours33 1.7 s, ours71 4.9 s)
FALLBACK_STEP_COST = {"ours33": 2.0, "ours71": 5.0}
# An evaluation's expected time, reserved out of the budget for the runs still to go: the test
# images x seconds per image, that model's measured seconds per image once it has a finished run;
# before, its step cost x the seconds per image per second of step cost of the finished runs; before
# any, EVAL_FORWARD_SHARE of a training step per as many pixels (a forward of the full frame
# against the forward + backward of a batch of crops; measured at SCALE=cpu on the old time
# shares: 0.40-0.60 of a step per 256 x 128 image at batch 4 x 64^2, against 2/3 from this rule).
# (The mean of the evaluations so far, the earlier reserve, guessed 20 s for demo's 96-image
# evaluations of 50-120 s, so at SCALE=cpu its first run trained 225 steps, the rest 188-203.)
EVAL_FORWARD_SHARE = 1 / 3
EVAL_GUESS_S = 20.0  # one evaluation, with relative step costs and no finished run yet
CSV_COLUMNS = [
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


def step_seconds(log_csv: str | os.PathLike) -> float | None:
    """Mean seconds per training step of a run from its ``log.csv`` (``elapsed_s`` per step),
    the first step excluded (warm-up: allocations, first-call dispatch); None with < 2 steps."""
    import csv

    try:
        with open(log_csv, newline="") as f:
            elapsed = [float(r["elapsed_s"]) for r in csv.DictReader(f)]
    except (OSError, KeyError, TypeError, ValueError):
        return None
    if len(elapsed) < 2 or not elapsed[-1] > elapsed[0]:
        return None
    return (elapsed[-1] - elapsed[0]) / (len(elapsed) - 1)


def time_steps(
    ctx: Context, shards: Path, name: str, tkw: dict, steps: int, sub: str = ""
) -> float:
    """Seconds per training step of ``name`` on ``shards`` with the run's own TrainConfig
    keywords ``tkw`` (crop, batch, amp, channels_last; torch's threads as set for the table):
    ``steps`` steps of ``enhance.train`` in ``WORK/calibrate/[SUB/]NAME`` (removed after), the
    first excluded."""
    import shutil

    from enhance.train import TrainConfig, train

    run_dir = ctx.work / "calibrate" / sub / name
    shutil.rmtree(run_dir, ignore_errors=True)
    kw = {**tkw, "max_steps": steps, "max_time": None, "save_every": 0, "val_samples": 0}
    cfg = TrainConfig(
        shards=str(shards), model=name, out=str(run_dir), device=ctx.device, progress=False, **kw
    )
    try:
        train(cfg)
        sec = step_seconds(run_dir / "log.csv")
    finally:
        shutil.rmtree(run_dir, ignore_errors=True)
    if sec is None:
        raise RuntimeError(f"{name}: no step time in its log.csv")
    return sec


def measure_step_costs(ctx: Context, shards: Path, models: tuple[str, ...], sub: str = "") -> dict:
    """Each model's seconds per training step on this machine, before the budget is shared:
    :func:`time_steps` with ``CALIBRATION_STEPS`` steps per model on ``shards`` (crops of fixed
    size: the cost does not depend on the dataset).  Its time counts inside the budget (at smoke
    on a 2-core AVX2 CPU in fp32 about 50 s in all: ~14 s of steps per round of the five
    models).  If any model's measurement fails, every model falls back to the relative constants
    ``FALLBACK_STEP_COST`` (baselines 1), with the error recorded, until every model has a
    finished run to measure.  ``sub``: the calibration runs' subfolder (one per seed process)."""
    import time

    sc = ctx.scale
    t0 = time.perf_counter()
    doc: dict = {"steps": CALIBRATION_STEPS, "warmup_steps_excluded": 1}
    try:
        sec = {
            m: time_steps(ctx, shards, m, sc.train_for(m), CALIBRATION_STEPS, sub) for m in models
        }
        doc.update(method="measured", calibration={m: round(v, 3) for m, v in sec.items()})
    except Exception as e:  # noqa: BLE001 - any failure: the documented fallback
        sec = {m: FALLBACK_STEP_COST.get(m, 1.0) for m in models}
        doc.update(method="fallback", calibration=sec, error=f"{type(e).__name__}: {e}")
    doc["seconds"] = round(time.perf_counter() - t0, 1)
    ctx.log(
        f"step cost ({doc['method']}, {doc['seconds']:.0f} s): "
        + ", ".join(f"{m} {v:.2f}" for m, v in sec.items())
        + (" s/step" if doc["method"] == "measured" else f" (relative; {doc['error']})")
    )
    return doc


def train_and_evaluate(ctx: Context, shards: Path, run_dir: Path, seed: int, name: str, tkw):
    """One Table 2 job: train ``name`` on ``shards`` into ``run_dir``, evaluate ``last.pt``."""
    import time

    from enhance.evaluate import evaluate_checkpoint
    from enhance.train import TrainConfig, train

    sc = ctx.scale
    cfg = TrainConfig(
        shards=str(shards),
        model=name,
        out=str(run_dir),
        device=ctx.device,
        progress=False,
        seed=seed,
        **tkw,
    )
    t0 = time.perf_counter()
    summary = train(cfg)
    t_train = time.perf_counter() - t0
    t0 = time.perf_counter()
    ev = evaluate_checkpoint(
        shards,
        run_dir / "last.pt",
        out=run_dir / "eval",
        device=ctx.device,
        amp=sc.eval_amp,
        limit=sc.eval_limit,
        save_images=1,
        progress=False,
    )["results"][0]
    t_eval = time.perf_counter() - t0
    if sc.cpu_sized:
        (run_dir / "best.pt").unlink(missing_ok=True)  # = last.pt here; saves disk
    return {
        "model": ev["model"],
        "identity": ev["identity"],
        "images": ev["images"],
        "summary": {k: summary[k] for k in ("steps", "first_loss", "recent_mean_loss", "loss")},
        "batch_size": cfg.batch_size,
        "train_seconds": t_train,
        "eval_seconds": t_eval,
        "seconds_per_step": step_seconds(run_dir / "log.csv"),
    }


def run_jobs(
    ctx: Context,
    seeds: tuple[int, ...],
    plans: list,
    shards: dict,
    models: tuple[str, ...],
    test_images: dict[str, int],
    calibrate_sub: str = "",
) -> tuple[list[dict], dict | None]:
    """Train and evaluate every model on every dataset for each of ``seeds`` in turn, sharing
    what is left of ``ctx.budget`` (results, the step-cost record; None without a budget);
    ``test_images``: the images each dataset's evaluation scores, by plan key;
    ``calibrate_sub``: the step-cost calibration's subfolder (a seed process's own)."""
    sc = ctx.scale
    budget = ctx.budget
    jobs = [(seed, p, name) for seed in seeds for p in plans for name in models]
    results: list[dict] = []
    step_cost = None
    if budget.seconds is not None:
        step_cost = measure_step_costs(ctx, shards[plans[0].key], models, calibrate_sub)
    run_sps: dict[str, list[float]] = {}  # model -> seconds per step of its finished runs

    def in_seconds() -> bool:
        """Whether the step costs are seconds: a measured calibration, or after a failed one
        (relative fallback constants) once every model has a finished run."""
        return step_cost["method"] == "measured" or all(run_sps.get(x) for x in models)

    def cost(m: str) -> float:
        """A model's step cost: the mean of its finished runs' if any (once ``in_seconds``),
        else the calibration's."""
        if in_seconds() and run_sps.get(m):
            return sum(run_sps[m]) / len(run_sps[m])
        return step_cost["calibration"][m]

    def eval_cost(key: str, m: str) -> float:
        """The seconds ``m``'s evaluation on dataset ``key`` is expected to take (see
        EVAL_FORWARD_SHARE)."""
        done = [r for r in results if r["eval_images"]]
        own = [r["eval_seconds"] / r["eval_images"] for r in done if r["model"] == m]
        if own:
            return test_images[key] * sum(own) / len(own)
        per_cost = [r["eval_seconds"] / (r["eval_images"] * cost(r["model"])) for r in done]
        if per_cost:
            return test_images[key] * cost(m) * sum(per_cost) / len(per_cost)
        if not in_seconds():
            return EVAL_GUESS_S
        t, frame = sc.train_for(m), sc.size[0] * sc.size[1]
        step_pixels = t["batch_size"] * (t["crop"] ** 2 if t.get("crop") else frame)
        return test_images[key] * cost(m) * EVAL_FORWARD_SHARE * frame / step_pixels

    row_steps: dict[tuple[int, str], int] = {}  # (seed, dataset) -> its runs' steps
    for ji, (seed, p, name) in enumerate(jobs):
        run_dir = ctx.work / "runs" / (f"seed{seed}" if len(sc.seeds) > 1 else "") / p.key / name
        tkw = sc.train_for(name)
        if budget.seconds is not None:
            # at a dataset's first run (per seed), one step count for every run still to go:
            # what is left of the budget (less their evaluations) over their summed step costs,
            # kept for the dataset's other runs, so a step cost misjudged by the calibration
            # moves the next dataset's steps, not the rest of this row's; the time cap only a
            # safety net.  With relative step costs (a failed calibration; seconds from the
            # second dataset on) a time share in their proportion.
            reserve = sum(eval_cost(q.key, m) for _, q, m in jobs[ji:])
            total = sum(cost(m) for _, _, m in jobs[ji:])
            share = budget.share(cost(name), total, reserve=reserve, lo=10.0)
            if in_seconds():
                steps = row_steps.setdefault((seed, p.key), max(2, int(share / cost(name))))
                tkw["max_steps"] = min(tkw.get("max_steps", steps), steps)
                cap = STEP_TIME_SLACK * tkw["max_steps"] * cost(name)
                share = max(10.0, min(cap, budget.left() - reserve))
            tkw["max_time"] = share
        done, _ = ctx.job(
            run_dir / "reproduce.json",
            None,
            lambda seed=seed, p=p, name=name, tkw=tkw, run_dir=run_dir: train_and_evaluate(
                ctx, shards[p.key], run_dir, seed, name, tkw
            ),
            clear=run_dir,
        )
        s = done["summary"]
        row = {
            "seed": seed,
            "dataset": p.key,
            "dataset_label": p.label,
            "model": name,
            "psnr": done["model"]["psnr"],
            "ssim": done["model"]["ssim"],
            "identity_psnr": done["identity"]["psnr"],
            "identity_ssim": done["identity"]["ssim"],
            "eval_images": done["images"],
            "train_steps": s["steps"],
            "train_samples": s["steps"] * done["batch_size"],
            "first_loss": s["first_loss"],
            "final_loss": s["recent_mean_loss"],
            "loss": s["loss"],
            "train_seconds": round(done["train_seconds"], 1),
            "eval_seconds": round(done["eval_seconds"], 1),
            "max_time": round(tkw["max_time"], 1) if "max_time" in tkw else None,
            "seconds_per_step": (
                round(done["seconds_per_step"], 3) if done.get("seconds_per_step") else None
            ),
            "paper_psnr": TABLE2.get(p.key, {}).get(name, (None, None))[0],
            "paper_ssim": TABLE2.get(p.key, {}).get(name, (None, None))[1],
        }
        results.append(row)
        if row["seconds_per_step"]:
            run_sps.setdefault(name, []).append(row["seconds_per_step"])
        ctx.log(
            f"seed {seed} {p.key:9s} {name:10s} {row['psnr']:6.2f} dB {row['ssim']:.4f} "
            f"(input {row['identity_psnr']:.2f} / {row['identity_ssim']:.4f}); "
            f"{s['steps']} steps {done['train_seconds']:.0f} s, eval {done['eval_seconds']:.0f} s"
        )
    if step_cost is not None:
        step_cost["runs"] = {m: round(sum(v) / len(v), 3) for m in models if (v := run_sps.get(m))}
    return results, step_cost


def _seed_jobs(ctx: Context, seed: int, plans, shards, models, test_images):
    """One seed's :func:`run_jobs` (in its own process, side by side with the other seeds)."""
    return run_jobs(ctx, (seed,), plans, shards, models, test_images, f"seed{seed}")


def merge_step_costs(docs: list[dict | None]) -> dict | None:
    """One step-cost record of seeds calibrated side by side: the first seed's fields with each
    model's calibration and run means averaged over the seeds, and every seed's own in
    ``by_seed``."""
    docs = [d for d in docs if d is not None]
    if not docs:
        return None

    def mean(field: str) -> dict:
        keys = [m for m in docs[0].get(field, {}) if all(m in d.get(field, {}) for d in docs)]
        return {m: round(sum(d[field][m] for d in docs) / len(docs), 3) for m in keys}

    failed = [d for d in docs if d["method"] != "measured"]
    merged = {**(failed[0] if failed else docs[0])}  # a failure's fallback constants and error
    if not failed:
        merged["calibration"] = mean("calibration")
    merged.update(seconds=max(d["seconds"] for d in docs), runs=mean("runs"), by_seed=docs)
    return merged


def table2(ctx: Context, models: tuple[str, ...] = MODELS) -> Table:
    """Run the Table 2 pipeline (every job afresh: a budgeted run's length depends on the time
    left, so its result is not reusable).  Several seeds on a CPU with a core for each train
    side by side, one process per seed (:func:`paper.runner.worker_cpus`); else in turn."""
    from weathergen.shards import open_shards

    sc = ctx.scale
    plans, notes = datasets(sc, ctx.work)
    for n in notes:
        ctx.log(n)
    shards = {p.key: synthesise(ctx, p) for p in plans}
    sizes = {
        p.key: {
            "train": len(open_shards(shards[p.key], "train")),
            "test": len(open_shards(shards[p.key], "test")),
        }
        for p in plans
    }
    n_eval = {k: min(v["test"], sc.eval_limit or v["test"]) for k, v in sizes.items()}
    budget = ctx.budget
    workers = worker_cpus(ctx, len(sc.seeds))
    if len(workers) > 1:
        jobs = [(ctx, seed, plans, shards, models, n_eval) for seed in sc.seeds]
        parts, per = side_by_side(ctx, "seeds", _seed_jobs, jobs, workers)
        results = [r for part, _ in parts for r in part]
        step_cost = merge_step_costs([c for _, c in parts])
        parallel = {"processes": len(workers), "threads_each": per}
    else:
        results, step_cost = run_jobs(ctx, sc.seeds, plans, shards, models, n_eval)
        parallel = None
    doc = {
        "scale": sc.name,
        "size": list(sc.size),
        "train": sc.train,
        "per_model": sc.per_model,
        "seeds": list(sc.seeds),
        "seeds_side_by_side": parallel,
        "budget_s": budget.seconds,
        "step_cost": step_cost,
        "eval_limit": sc.eval_limit,
        "eval_amp": sc.eval_amp,
        "datasets": [
            {"key": p.key, "label": p.label, "note": p.note, "pairs": sizes[p.key]} for p in plans
        ],
        "notes": notes,
        "hardware": hardware(),
        "device": ctx.device,
        "wall_seconds": round(budget.elapsed(), 1),
        "results": results,
        "paper": {k: {m: list(v) for m, v in d.items()} for k, d in TABLE2.items()},
    }
    return Table(
        "table2",
        doc,
        format_table2(doc),
        CSV_COLUMNS,
        csv_rows(doc, models),
        {"figure1.png": lambda: figure1_plot(json.loads(json.dumps(doc)))},
    )


def csv_rows(doc: dict, models: tuple[str, ...] = MODELS) -> list[list]:
    """table2.csv: per (seed, dataset) the input's row, then one per model; then the paper's."""
    rows = []
    for r in doc["results"]:
        if r["model"] == models[0]:
            rows.append(
                [
                    doc["scale"],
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
        rows.append(
            [
                doc["scale"],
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
            rows.append(["paper", "", key, "paper", m, ps, ss, "", "", ""])
    return rows


def _paper_row(key: str, models: list[str]) -> str:
    paper = [f"{TABLE2[key][m][0]:.2f}/{TABLE2[key][m][1]:.4f}" for m in models]
    label = {"kitti": "KITTI", "tusimple": "TuSimple"}[key]
    return f"| {label} | paper | - | " + " | ".join(paper) + " |"


def format_table2(doc: dict) -> str:
    res = doc["results"]
    models = [m for m in MODELS if any(r["model"] == m for r in res)]
    hw = doc["hardware"]
    lines = [f"# Table 2: PSNR / SSIM on synthetic test sets (scale: {doc['scale']})", ""]
    if doc["scale"] == "smoke":
        tr = doc["train"]
        lines += [
            "> **Smoke run: these numbers are NOT comparable with the paper.** Each model trained "
            f"for {_span([r['train_seconds'] for r in res], 's')} on a "
            f"{hw['cpu_count']}-core CPU ({_span([r['train_steps'] for r in res], 'steps')} of "
            f"{tr.get('batch_size')} crops of {tr.get('crop')} x {tr.get('crop')}; see the "
            f"second table) on tiny data at {doc['size'][0]} x {doc['size'][1]}; they only show "
            "that synthesis, training and evaluation run end to end. The paper trains 100 epochs "
            "on 39,810 / 3,626 frames at 1024 x 512.",
            "",
        ]
    elif doc["scale"] == "cpu":
        lines += [
            "> **CPU run: NOT comparable with the paper.** Every model trains the same number of "
            "steps, planned to fit a "
            f"{(doc.get('budget_s') or 0) / 60:.0f}-minute budget, on a 2-core CPU on small data "
            f"at {doc['size'][0]} x {doc['size'][1]}, twice (seeds "
            f"{', '.join(str(x) for x in doc.get('seeds', [0]))}"
            + ("; side by side, one core each" if doc.get("seeds_side_by_side") else "")
            + "), so the ranking can be checked for stability; the paper trains 100 epochs on "
            "39,810 / 3,626 frames at 1024 x 512.",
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
        f"- Hardware: {hw['cpu']}, {hw['cpu_count']} cores, {_threads_text(doc)}, "
        f"GPU: {hw['gpu'] or 'none'}; torch {hw['torch']}. Wall time {doc['wall_seconds']:.0f} s.",
    ]
    lines += step_cost_lines(doc, models)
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
            lines.append(_paper_row(key, models))
    for key in TABLE2:
        if key not in seen:
            lines.append(_paper_row(key, models))
    lines += [
        "",
        "PSNR (dB) / SSIM on 8-bit RGB (SSIM: Gaussian 11, sigma 1.5, data range 255). "
        "'bad weather input' scores the degraded image itself.",
        "",
        *standings(doc, models),
        "",
        "| seed | dataset | model | train steps | train s | s / step | first -> last loss | "
        "eval images | eval s |",
        "|---:|---|---|---:|---:|---:|---|---:|---:|",
    ]
    for r in res:
        sps = f"{r['seconds_per_step']:.2f}" if r.get("seconds_per_step") else "-"
        lines.append(
            f"| {r.get('seed', 0)} | {r['dataset']} | {r['model']} | {r['train_steps']} | "
            f"{r['train_seconds']:.0f} | {sps} | "
            f"{r['first_loss']:.4f} -> {r['final_loss']:.4f} ({r['loss']}) | {r['eval_images']} | "
            f"{r['eval_seconds']:.0f} |"
        )
    return "\n".join(lines) + "\n"


def _threads_text(doc: dict) -> str:
    """'1 torch threads', or how the seeds shared the CPU when they trained side by side."""
    par = doc.get("seeds_side_by_side")
    if not par:
        return f"{doc['hardware']['torch_threads']} torch threads"
    return (
        f"the {par['processes']} seeds trained side by side, one process per seed on its own "
        f"core(s) with {par['threads_each']} torch thread(s), each seed with the whole budget"
    )


def _span(values: list[float], unit: str) -> str:
    """'12-37 steps' (or '30 steps' when all are equal) of a list of numbers."""
    if not values:
        return f"? {unit}"
    lo, hi = round(min(values)), round(max(values))
    return f"{lo} {unit}" if lo == hi else f"{lo}-{hi} {unit}"


def step_cost_lines(doc: dict, models: list[str]) -> list[str]:
    """Markdown bullets: the step costs the budget was shared by, and the steps each model
    actually trained (per dataset and seed, from the results)."""
    res = doc["results"]
    lines = []
    sc = doc.get("step_cost")
    if sc:
        cal = sc.get("calibration", {})
        if sc.get("method") == "measured":
            lines.append(
                "- Step plan: before each dataset's runs, the budget left (less the evaluations "
                "to come, each its test images x the model's seconds per image) over the summed "
                "seconds per step of the runs still to go is the step count of each of that "
                f"dataset's runs, a run's time cap ({STEP_TIME_SLACK:g}x those steps) only a "
                "safety net; "
                "the seconds per step measured on this machine before "
                f"training ({sc['steps']} steps per model at these settings, the first excluded "
                f"as warm-up; {sc['seconds']:.0f} s of the budget"
                + (
                    "; each seed's process measured its own, the mean of the seeds is shown"
                    if sc.get("by_seed")
                    else ""
                )
                + "), then each model's mean over its finished runs: calibration "
                + ", ".join(f"{m} {cal[m]:.2f}" for m in models if m in cal)
                + " s/step"
                + (
                    "; in the runs "
                    + ", ".join(f"{m} {v:.2f}" for m, v in sc["runs"].items())
                    + " s/step."
                    if sc.get("runs")
                    else "."
                )
            )
        else:
            lines.append(
                "- Time shares: the step-cost measurement failed "
                f"({sc.get('error', '?')}), so the budget was shared by the fallback relative "
                "costs "
                + ", ".join(f"{m} {cal[m]:g}" for m in models if m in cal)
                + " (measured in bf16 on another CPU) until every model had a finished run, then "
                "by the runs' measured seconds per step"
                + (
                    " (" + ", ".join(f"{m} {v:.2f}" for m, v in sc["runs"].items()) + " s/step)"
                    if sc.get("runs")
                    else ""
                )
                + ": the step counts below may differ by model."
            )
    if res:
        per = []
        for m in models:
            steps = [str(r["train_steps"]) for r in res if r["model"] == m]
            if steps:
                per.append(f"{m} {' / '.join(steps)}")
        keys = " / ".join(
            f"{r['dataset']}" + (f" s{r.get('seed', 0)}" if len(doc.get("seeds", [0])) > 1 else "")
            for r in res
            if r["model"] == res[0]["model"]
        )
        lines.append(f"- Training steps per model ({keys}): " + "; ".join(per) + ".")
    return lines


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
                + ("the same for every seed." if same else "NOT the same across seeds: ")
                + ("" if same else swaps(res, key, seeds, orders[0]) + ".")
            )
            lines.append(seed_spread_line(res, d, seeds, models, orders[0]))
    return lines


def seed_spread_line(res: list[dict], d: dict, seeds: list[int], models: list[str], order) -> str:
    """A Markdown bullet for dataset ``d`` trained with several seeds: the ranking by the
    seeds' mean PSNR, each model's seed-to-seed PSNR spread (max - min), and how many of the
    pairs whose order changes with the seed are closer, for every seed, than the larger of
    their two models' spreads (the noise a single seed's ranking is read against)."""
    psnr: dict[str, list[float]] = {}
    for r in res:
        if r["dataset"] == d["key"] and r.get("seed", 0) in seeds:
            psnr.setdefault(r["model"], []).append(r["psnr"])
    ms = [m for m in models if len(psnr.get(m, [])) == len(seeds)]
    mean = {m: sum(psnr[m]) / len(seeds) for m in ms}
    spread = {m: max(psnr[m]) - min(psnr[m]) for m in ms}
    by_mean = sorted(ms, key=lambda m: -mean[m])
    pairs = swapped_pairs(res, d["key"], seeds, [m for m in order if m in ms])
    within = sum(all(abs(g) <= max(spread[a], spread[b]) for g in gaps) for a, b, gaps in pairs)
    return (
        f"- {d['label']}, mean of the {len(seeds)} seeds: ranking "
        + " > ".join(f"{LABELS[m]} {mean[m]:.2f}" for m in by_mean)
        + " dB; seed-to-seed PSNR spread (max - min) "
        + ", ".join(f"{LABELS[m]} {spread[m]:.2f}" for m in ms)
        + " dB"
        + _swaps_within(len(pairs), within)
    )


def _swaps_within(swapped: int, within: int) -> str:
    """The end of :func:`seed_spread_line`: of the ``swapped`` pairs, ``within`` are closer
    than their models' spread."""
    if not swapped:
        return "."
    if swapped == 1:
        verb = "is" if within else "is NOT"
        return f"; the pair that swaps {verb} closer than the larger spread of its two models."
    return (
        f"; {within} of the {swapped} pairs that swap are closer than the larger spread of "
        "their two models."
    )


def swapped_pairs(
    res: list[dict], dataset: str, seeds: list[int], order: list[str]
) -> list[tuple[str, str, list[float]]]:
    """The pairs ``(a, b, gaps)`` of models, ``a`` ahead of ``b`` in ``order``, whose PSNR order
    differs between the seeds of ``dataset``; ``gaps``: a's PSNR - b's, per seed."""
    psnr = {(r.get("seed", 0), r["model"]): r["psnr"] for r in res if r["dataset"] == dataset}
    out = []
    for i, a in enumerate(order):
        for b in order[i + 1 :]:
            gaps = [psnr[(s, a)] - psnr[(s, b)] for s in seeds if (s, a) in psnr and (s, b) in psnr]
            if any(g > 0 for g in gaps) and any(g <= 0 for g in gaps):
                out.append((a, b, gaps))
    return out


def swaps(res: list[dict], dataset: str, seeds: list[int], order: list[str]) -> str:
    """The pairs of models whose order differs between the seeds of ``dataset``, each with its
    PSNR gap per seed ('DeRaindrop vs Ours (71-layer): -0.01 / +0.41 dB (seeds 0 / 1)')."""
    return "; ".join(
        f"{LABELS[a]} vs {LABELS[b]}: "
        + " / ".join(f"{g:+.2f}" for g in gaps)
        + f" dB (seeds {' / '.join(str(s) for s in seeds)})"
        for a, b, gaps in swapped_pairs(res, dataset, seeds, order)
    )


# ----------------------------------------------------------------------------------- Figure 1
def figure1_plot(doc: dict):
    """SSIM against GMACs (Table 4 convention, 1024 x 512), bubble area = parameters: a
    matplotlib Figure from a table2.json document."""
    cost = {r["model"]: r for r in cost_rows(list(MODELS))}
    fig = new_figure((6.4, 5.0), 120)
    ax = fig.subplots()
    colours = colour_cycle()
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
            xytext=(0, area**0.5 / 2 + 3),  # above the bubble (area in points^2)
            textcoords="offset points",
        )
    ax.set_xlabel("GMACs per image at 1024 x 512 (Table 4 convention)")
    ax.set_ylabel("SSIM (mean over the Table 2 datasets)")
    title = f"Figure 1: SSIM vs cost; filled = ours ({doc['scale']}), dashed = paper"
    if doc["scale"] == "smoke":
        title += "\nsmoke numbers: not comparable with the paper"
    ax.set_title(title, fontsize=8)
    ax.grid(alpha=0.3)
    ax.margins(0.18)  # scatter's autoscale sees the centres only: room for the largest bubble
    legend = ax.legend(fontsize=6, loc="upper center", bbox_to_anchor=(0.5, -0.16), ncol=3)
    for handle in legend.legend_handles:  # one marker size in the legend, not the bubble's
        handle.set_sizes([30])  # type: ignore[union-attr]
    fig.tight_layout()
    return fig


def figure1(out: str | os.PathLike = "results") -> Path:
    """Draw ``OUT/figure1.png`` from ``OUT/table2.json``."""
    out = Path(out)
    path = out / "table2.json"
    if not path.is_file():
        raise ReproduceError(f"{path} not found: run `make reproduce-table2` first")
    return save_figure(figure1_plot(json.loads(path.read_text())), out / "figure1.png")
