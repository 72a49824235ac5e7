"""Tables 3 and 5: the paper's task tables.

Table 3 (task metrics on the synthetic test sets): the frozen task network on the bad-weather
input, on the outputs of the five enhancers trained plainly (Table 2's recipe: each model's own
recovery loss) and on the outputs of ours33 / ours71 trained task-driven (L_R + alpha L_HT +
beta L_FI, ``enhance.taskdriven``), plus the clean input as a reference the paper does not print.
Table 5 (ablation, ours33 and ours71): (a) the task net alone on the degraded input; (b) + the
enhancer without training (random init, seed 0); (c) + the enhancer trained plainly; (c') +
joint task-driven training without the FIE (the paper's text describes its (c) as "joint training
... not trained with the feature identity network": we print both readings); (d) + FIE (ours).

Pipeline, every stage a cached job under the work folder (``paper.runner``: a stage whose inputs
did not change is reused, so ``table5`` after ``table3`` only adds what Table 5 needs):

1. data: Table 2's demo shards (``OUT/work-SCALE/shards/demo``) when present, else the same
   demo plan synthesised here (``paper.data``);
2. task networks pre-trained on the CLEAN train frames (``enhance.taskpretrain``),
   then frozen: lane and depth (ground truth: the demo's dense analytic depth); detection only
   with box labels (``DETECTION_BOXES``; the demo shards hold none, so it is skipped and said so);
3. the plain enhancers: Table 2's runs (``OUT/work-SCALE/runs/demo/<model>/last.pt``) when they
   exist for these shards, else short runs of ``enhance.train`` with Table 2's smoke recipe and
   per-model overrides (ours: lr 1e-4), the same steps for every model (``plain_steps``);
4. task-driven runs of ours33 / ours71 per task (``enhance.train.train``, ``TrainConfig.task``);
5. task metrics on a fixed subset of test pairs (one degraded variant per test frame, cycling
   through the variants; cpu and full: every pair), enhancer outputs clamped to [0, 1].

Scales (``paper.scales``, ``Scale.tasks``):

* ``smoke`` (default): demo data at 192 x 96 on a 2-core CPU. Task nets: 80 Adam steps of 4
  clean frames each (lr 1e-3 lane, 3e-4 depth); task-driven runs fine-tune the plain checkpoint
  (``--init``) for 8 steps of 2 full frames (bf16 autocast where native, channels_last, lr 1e-4:
  Table 2's per-model lr of ours, the paper's); evaluation
  on 12 test pairs with bf16 autocast for the enhancers.  These numbers show that the pipeline
  runs end to end; they are NOT comparable with the paper (the enhancers have seen a few dozen
  crops).
* ``cpu``: demo data at 256 x 128 (24 frames per split: SCALE=cpu Table 2's shards and its
  seed-0 runs, ``OUT/work-cpu/runs/seed0/demo/<model>``, when present, else short plain runs of
  120 steps), task nets pre-trained for 300 steps, task-driven fine-tunes of 48 steps of 2 full
  frames, every test frame scored in float32; the two tasks side by side, one process per core
  (``TaskRecipe.side_by_side``); Table 3 then Table 5 in ~75 minutes on a 2-core CPU.
* ``full``: the paper's protocol on ``OUT/work-full`` (``reproduce table2 --scale full``
  first): lane on TuSimple, depth and detection (``DETECTION_BOXES`` = KITTI label_2) on KITTI,
  task-driven runs from scratch with the paper's recipe, every test frame.  Not run here.
"""

from __future__ import annotations

import json
import os
import time
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
import torch

from paper.data import demo_plan, synthesise
from paper.runner import (
    Context,
    ReproduceError,
    file_stamp,
    hardware,
    resolve_path,
    side_by_side,
    stamp,
    worker_cpus,
)
from paper.scales import TASKS, TaskRecipe
from paper.table2 import MODELS
from paper.tables import Table, colour_cycle, new_figure

OURS = ("ours33", "ours71")
# the metrics the paper prints, per task (ours are fractions / metres; the paper's percentages)
METRICS = {"lane": ("accuracy", "fp", "fn"), "depth": ("rmse", "rmse_log"), "detection": ("map",)}
PERCENT = {"accuracy", "fp", "fn", "map"}
METRIC_LABELS = {
    "accuracy": "Acc (%)",
    "fp": "FP (%)",
    "fn": "FN (%)",
    "rmse": "RMSE (m)",
    "rmse_log": "RMSE log",
    "map": "mAP (%)",
}
HIGHER_BETTER = {"accuracy": True, "fp": False, "fn": False, "rmse": False, "rmse_log": False}
HIGHER_BETTER["map"] = True
TASK_LABELS = {"lane": "Lane detection", "depth": "Depth estimation", "detection": "Detection"}
T3_COLUMNS = (
    "degraded",
    "rescan",
    "deraindrop",
    "prenet",
    "ours33",
    "ours71",
    "ours33_td",
    "ours71_td",
    "clean",
)
T3_LABELS = {
    "degraded": "Bad weather",
    "rescan": "RESCAN",
    "deraindrop": "DeRaindrop",
    "prenet": "PReNet",
    "ours33": "Ours33 (plain)",
    "ours71": "Ours71 (plain)",
    "ours33_td": "Ours33 (task-driven)",
    "ours71_td": "Ours71 (task-driven)",
    "clean": "Clean input",
}
# Table 3 of the paper (the "Ours" columns are its task-driven models)
_P3 = ("degraded", "rescan", "deraindrop", "prenet", "ours33_td", "ours71_td")
PAPER_T3 = {
    "lane": {
        "accuracy": dict(zip(_P3, (95.86, 95.16, 95.38, 95.54, 96.19, 96.51), strict=True)),
        "fp": dict(zip(_P3, (2.85, 5.35, 4.69, 5.15, 3.09, 3.66), strict=True)),
        "fn": dict(zip(_P3, (3.70, 5.59, 5.04, 4.79, 3.34, 3.03), strict=True)),
    },
    "depth": {
        "rmse": dict(zip(_P3, (7.360, 7.549, 10.246, 6.245, 5.501, 5.351), strict=True)),
        "rmse_log": dict(zip(_P3, (0.343, 0.322, 0.487, 0.262, 0.219, 0.218), strict=True)),
    },
    "detection": {
        "map": dict(zip(_P3, (23.92, 21.87, 22.51, 23.80, 24.84, 29.55), strict=True)),
    },
}
T5_COLUMNS = ("a", "b", "c", "c2", "d")
T5_LABELS = {
    "a": "(a) HLT",
    "b": "(b) +EN w/o training",
    "c": "(c) +EN trained (plain)",
    "c2": "(c') +EN joint w/o FIE",
    "d": "(d) +FIE (ours)",
}
# Table 5 of the paper: (a), (b), (c), (d); the paper has no (c') column
PAPER_T5 = {
    ("lane", "accuracy"): {
        "ours71": (95.86, 94.23, 96.37, 96.51),
        "ours33": (95.86, 95.43, 95.95, 96.19),
    },
    ("depth", "rmse"): {
        "ours71": (7.360, 5.595, 5.428, 5.351),
        "ours33": (7.360, 5.616, 5.556, 5.501),
    },
    ("detection", "map"): {
        "ours71": (23.92, 22.31, 26.84, 29.55),
        "ours33": (23.92, 22.84, 23.75, 24.84),
    },
}
T5_METRIC = {"lane": "accuracy", "depth": "rmse", "detection": "map"}


# ------------------------------------------------------------------------------------ helpers
def eval_indices(ds, n: int | None) -> list[int]:
    """``n`` positions of a TaskShardDataset: one degraded variant per clean frame (frame g
    takes variant g mod its variant count), further rounds when n exceeds the frames."""
    if n is None or n >= len(ds):
        return list(range(len(ds)))
    pos = {index: p for p, index in enumerate(ds.indices)}
    lists = [[pos[i] for i in members if i in pos] for members in ds.shards.clean_groups().values()]
    lists = sorted((m for m in lists if m), key=lambda m: m[0])  # frames in dataset order
    out: list[int] = []
    r = 0
    while len(out) < n:
        for g, members in enumerate(lists):
            if r < len(members) and len(out) < n:
                out.append(members[(g + r) % len(members)])
        r += 1
    return sorted(out)


class _Images(torch.utils.data.Dataset):
    """Items of ``base`` at ``positions`` with ``degraded`` replaced by precomputed images."""

    def __init__(self, base, positions: list[int], images: list[torch.Tensor] | None = None):
        self.base, self.positions, self.images = base, positions, images

    def __len__(self) -> int:
        return len(self.positions)

    def __getitem__(self, i: int) -> dict:
        item = self.base[self.positions[i]]
        if self.images is not None:
            item["degraded"] = self.images[i]
        return item


@torch.no_grad()
def enhance_images(model, base, positions, amp: str, device) -> list[torch.Tensor]:
    """The enhancer's outputs (clamped to [0, 1], float32) on the degraded items, each by
    ``enhance eval``'s call (:func:`enhance.evaluate.enhance_images`: padded as the models'
    ``ModelInfo`` says, channels_last, cropped back)."""
    from enhance.engine import autocast_dtype
    from enhance.evaluate import enhance_images as enhance_batch

    dev = torch.device(device)
    dtype = autocast_dtype(amp, dev)
    model = model.to(dev, memory_format=torch.channels_last).eval()
    out = []
    for p in positions:
        y = enhance_batch(model, base[p]["degraded"][None], dev, dtype, channels_last=True)
        out.append(y[0].contiguous())
    return out


def _boxes() -> str | None:
    return os.environ.get("DETECTION_BOXES")


def _context(task: str) -> dict:
    if task != "detection":
        return {}
    from enhance.engine.config import TaskOptions
    from enhance.taskdriven import task_context

    return task_context(TaskOptions("detection", "", boxes=_boxes()))


def _cfg_stamp(cfg) -> dict:
    """A TrainConfig as stamped: everything but the time cap (set from the budget)."""
    return {k: v for k, v in json.loads(cfg.to_json()).items() if k != "max_time"}


# ------------------------------------------------------------------------------------ stages
@dataclass
class TaskSetup:
    ctx: Context
    recipe: TaskRecipe
    shards: dict[str, Path]  # per task
    tasks: list[str]
    skipped: dict[str, str]
    plain: dict[str, dict] = field(default_factory=dict)  # data -> model -> {"ckpt", ...}
    task_ckpt: dict[str, Path] = field(default_factory=dict)
    pretrain_info: dict[str, dict] = field(default_factory=dict)
    notes: list[str] = field(default_factory=list)
    timings: dict[str, float] = field(default_factory=dict)

    @property
    def work(self) -> Path:
        return self.ctx.work


def table2_work(ctx: Context) -> Path:
    """Table 2's work folder whose shards and runs Tables 3 / 5 reuse (OUT/work-SCALE)."""
    return ctx.out / f"work-{ctx.scale.name}"


def setup(ctx: Context) -> TaskSetup:
    sc = ctx.scale
    if sc.tasks is None:
        raise ValueError(f"Tables 3 and 5 have no scale {sc.name!r}")
    skipped = {}
    t2 = table2_work(ctx)
    if sc.demo_frames is not None:
        demo = t2 / "shards" / "demo"
        if (demo / "manifest.json").is_file():
            data = demo
            notes = [f"data: Table 2's demo shards ({demo})"]
        else:
            data = synthesise(ctx, demo_plan(sc.demo_frames))
            notes = [f"data: the Table 2 {sc.name} demo plan synthesised here ({data})"]
        shards = dict.fromkeys(TASKS, data)
        if not _boxes():
            skipped["detection"] = (
                "skipped: the demo shards hold no boxes (detection needs KITTI label_2 / VOC / "
                "COCO labels: DETECTION_BOXES)"
            )
    else:
        shards = {
            "lane": t2 / "shards" / "tusimple",
            "depth": t2 / "shards" / "kitti",
            "detection": t2 / "shards" / "kitti",
        }
        notes = [f"data: Table 2's full shards under {t2 / 'shards'}"]
        for t, d in shards.items():
            if not (d / "manifest.json").is_file():
                skipped[t] = f"skipped: no {d} (run reproduce table2 --scale full first)"
        if not _boxes() and "detection" not in skipped:
            skipped["detection"] = "skipped: DETECTION_BOXES (KITTI label_2 folder) is not set"
    tasks = [t for t in TASKS if t not in skipped]
    return TaskSetup(ctx, sc.tasks, shards, tasks, skipped, notes=notes)


def pretrain_tasks(s: TaskSetup) -> None:
    """Pre-train (or reuse) each task network on the clean train frames."""
    from enhance.taskpretrain import pretrain_config, trained_task
    from enhance.tasks import save_task
    from enhance.train import train

    for t in s.tasks:
        d = s.work / "tasks" / t
        kw = dict(s.recipe.pretrain)
        steps = kw.pop("steps")[t]
        kw["lr"] = kw["lr"][t]
        key = stamp({"shards": str(s.shards[t]), "steps": steps, **kw, "seed": 0, "task": t})

        def run(t=t, d=d, steps=steps, kw=kw) -> dict:
            t0 = time.perf_counter()
            cfg = pretrain_config(
                str(s.shards[t]),
                t,
                str(d),
                steps,
                boxes=_boxes() if t == "detection" else None,
                device=s.ctx.device,
                progress=False,
                **kw,
            )
            summary = train(cfg)
            save_task(trained_task(d), d / "task.pt")
            frames = json.loads((d / "config.json").read_text())["train_samples"]
            return {
                "task": t,
                "steps": steps,
                **kw,
                "clean_train_frames": frames,
                "first_loss": summary["first_loss"],
                "last_loss": summary["final_loss"],
                "seconds": round(time.perf_counter() - t0, 1),
            }

        info, reused = s.ctx.job(d / "info.json", key, run, needs=(d / "task.pt",), clear=d)
        if reused:
            s.ctx.log(f"reusing the {t} net {d / 'task.pt'}")
        else:
            s.ctx.log(
                f"pre-trained the {t} net: {steps} steps on {info['clean_train_frames']} clean "
                f"frames, loss {info['first_loss']:.3f} -> {info['last_loss']:.3f}, "
                f"{info['seconds']:.0f} s"
            )
        s.task_ckpt[t] = d / "task.pt"
        s.pretrain_info[t] = info


def plain_runs(s: TaskSetup, models=MODELS) -> None:
    """Per shard folder the tasks use: Table 2's runs for it where they exist, else short runs
    of enhance.train (smoke, cpu)."""
    for data in dict.fromkeys(str(s.shards[t]) for t in s.tasks):
        s.plain[data] = {m: _plain_run(s, Path(data), m) for m in models}


def _table2_run(s: TaskSetup, data: Path, m: str) -> Path | None:
    """Table 2's run of ``m`` on the shard folder ``data``, if there is one."""
    keys = ("demo",) if s.ctx.scale.demo_frames is not None else ("kitti", "tusimple")
    root = table2_work(s.ctx)
    # one seed: runs/<dataset>/<model>; several (cpu): runs/seed<N>/..., of which seed 0's
    for d in [r / k / m for r in (root / "runs", root / "runs" / "seed0") for k in keys]:
        conf = d / "config.json"
        if (d / "last.pt").is_file() and conf.is_file():
            if _trained_on(json.loads(conf.read_text()), d, root, data):
                return d
    return None


def _trained_on(conf: dict, run: Path, root: Path, data: Path) -> bool:
    """Whether the run in ``run`` (its ``config.json``: ``conf``) trained on ``data``: its
    recorded shard folder, or, where Table 2's work folder ``root`` was moved or copied since
    the run (the run's recorded ``out`` is elsewhere), the same place inside ``root``."""
    src = resolve_path(conf["shards"])
    if src.resolve() == data.resolve():
        return True
    old_root = Path(conf.get("out", run)).parents[len(run.relative_to(root).parts) - 1]
    try:
        return (root / src.relative_to(old_root)).resolve() == data.resolve()
    except ValueError:  # shards outside the old work folder: another run's data
        return False


def _plain_run(s: TaskSetup, data: Path, m: str) -> dict:
    from enhance.train import TrainConfig, train

    found = _table2_run(s, data, m)
    if found is not None:
        steps = None
        if (found / "log.json").is_file():
            steps = len(json.loads((found / "log.json").read_text()).get("steps", []))
        return {"ckpt": found / "last.pt", "source": f"Table 2 run {found}", "steps": steps}
    if s.recipe.plain_max_time is None:
        raise ReproduceError(f"no Table 2 run of {m} for {data}: run reproduce table2 first")
    d = s.work / "runs" / "plain" / data.name / m
    # Table 2's recipe at this scale with its per-model overrides (ours: the paper's lr), the
    # same step cap for every model, as Table 2's runs train about the same steps
    sc = s.ctx.scale
    tkw = {**sc.train_for(m), "max_time": s.recipe.plain_max_time}
    if s.recipe.plain_steps:
        tkw["max_steps"] = s.recipe.plain_steps
    cfg = TrainConfig(
        shards=str(data), model=m, out=str(d), device=s.ctx.device, progress=False, **tkw
    )

    def run() -> dict:
        summary = train(cfg)
        s.ctx.log(f"trained {m} plainly: {summary['steps']} steps, {summary['seconds']:.0f} s")
        return {"steps": summary["steps"], "seconds": summary["seconds"]}

    done, _ = s.ctx.job(
        d / "reproduce.json", stamp(_cfg_stamp(cfg)), run, needs=(d / "last.pt",), clear=d
    )
    return {"ckpt": d / "last.pt", "source": f"short plain run {d}", "steps": done["steps"]}


def _plain(s: TaskSetup, task: str, m: str) -> dict:
    """The plain run of ``m`` on the task's data."""
    return s.plain[str(s.shards[task])][m]


def _td_dir(s: TaskSetup, task: str, model: str, use_fie: bool) -> Path:
    return s.work / "runs" / "td" / task / f"{model}-{'fie' if use_fie else 'nofie'}"


def td_run(s: TaskSetup, task: str, model: str, use_fie: bool, runs_left: int) -> dict:
    """A task-driven run of ``model`` against the frozen ``task`` net (cached)."""
    from enhance.train import TaskOptions, TrainConfig, train

    d = _td_dir(s, task, model, use_fie)
    init = str(_plain(s, task, model)["ckpt"]) if s.recipe.td_init_from_plain else None
    opts = TaskOptions(
        task,
        str(s.task_ckpt[task]),
        use_fie=use_fie,
        boxes=_boxes() if task == "detection" else None,
        init=init,
    )
    cfg = TrainConfig(
        shards=str(s.shards[task]),
        model=model,
        out=str(d),
        device=s.ctx.device,
        progress=False,
        # the scale's per-model overrides, as the plain runs (ours: the paper's lr 1e-4; a
        # fine-tune at the baselines' 5e-4 undid ours33's plain gain: depth RMSE 6.01 -> 6.69 m)
        **s.ctx.scale.train_for(model, s.recipe.td_train),
    )
    key = stamp(
        {
            "cfg": _cfg_stamp(cfg),
            "opts": opts.to_json(),
            "task_sha": file_stamp(s.task_ckpt[task]),
            "init_sha": file_stamp(init) if init else None,
        }
    )

    def run() -> dict:
        if s.ctx.budget.seconds is not None:
            # a time cap from what is left of the budget (the step cap normally stops it first)
            cfg.max_time = s.ctx.budget.share(
                1, max(runs_left, 1), fraction=0.6, lo=30, hi=s.recipe.td_max_time
            )
        summary = train(replace(cfg, task=opts))
        rows = json.loads((d / "log.json").read_text())["steps"]
        s.ctx.log(
            f"task-driven {model} on {task} ({'FIE' if use_fie else 'no FIE'}): "
            f"{summary['steps']} steps, loss {summary['first_loss']:.4f} -> "
            f"{summary['final_loss']:.4f}, {summary['seconds']:.0f} s"
        )
        parts = ("loss", "part_recovery", "part_task", "part_fi")
        return {
            "steps": summary["steps"],
            "seconds": round(summary["seconds"], 1),
            "stopped": summary["stopped"],
            "loss": summary["loss"],
            "alpha": summary["alpha"],
            "beta": summary["beta"],
            "use_fie": use_fie,
            "init": init,
            "first": {k: rows[0].get(k) for k in parts},
            "last": {k: rows[-1].get(k) for k in parts},
        }

    done, reused = s.ctx.job(d / "reproduce.json", key, run, needs=(d / "last.pt",), clear=d)
    if reused:
        s.ctx.log(f"reusing the task-driven run {d}")
    return done


class Evaluator:
    """Task metrics per (task, column), cached on disk by the checkpoints' hashes; enhancer
    outputs are computed once per process and shared by the tasks that use the same data."""

    def __init__(self, s: TaskSetup):
        from enhance.tasks import TaskShardDataset, load_task

        self.s = s
        self.tasks, self.data, self.positions = {}, {}, {}
        for t in s.tasks:
            task = load_task(s.task_ckpt[t], t)
            ds = TaskShardDataset(s.shards[t], task, "test", **_context(t))
            self.tasks[t], self.data[t] = task, ds
            self.positions[t] = eval_indices(ds, s.recipe.eval_n)
        self._images: dict[tuple[str, str], list[torch.Tensor]] = {}

    def _enhancer(self, spec: dict):
        from enhance.engine.checkpoint import load_enhancer
        from enhance.models import build

        if spec["kind"] == "untrained":
            torch.manual_seed(0)
            return build(spec["model"]).eval()
        return load_enhancer(spec["ckpt"])[0]

    def key(self, spec: dict) -> str:
        if spec["kind"] == "input":
            return f"input:{spec['input']}"
        if spec["kind"] == "untrained":
            return f"untrained:{spec['model']}:seed0"
        return f"ckpt:{file_stamp(spec['ckpt'])}"

    def metrics(self, task: str, label: str, spec: dict) -> dict:
        from enhance.tasks.evaluate import evaluate_task

        s = self.s
        key = self.key(spec)
        job_key = stamp(
            {
                "task_sha": file_stamp(s.task_ckpt[task]),
                "shards": str(s.shards[task]),
                "positions": self.positions[task],
                "enhancer": key,
                "amp": s.recipe.eval_amp,
            }
        )

        def run() -> dict:
            t0 = time.perf_counter()
            base, pos = self.data[task], self.positions[task]
            if spec["kind"] == "input":
                ds = _Images(base, pos)
                res = evaluate_task(self.tasks[task], ds, input=spec["input"], device=s.ctx.device)
            else:
                ik = (str(s.shards[task]), key)
                if ik not in self._images:
                    model = self._enhancer(spec)
                    self._images[ik] = enhance_images(
                        model, base, pos, s.recipe.eval_amp, s.ctx.device
                    )
                ds = _Images(base, pos, self._images[ik])
                res = evaluate_task(self.tasks[task], ds, input="degraded", device=s.ctx.device)
            res["seconds"] = round(time.perf_counter() - t0, 1)
            main = self.tasks[task].main_metric
            s.ctx.log(f"{task:6s} {label:22s} {main} {res[main]:.4f}  ({res['seconds']:.0f} s)")
            return {"label": label, "spec": spec, "metrics": res}

        doc, _ = s.ctx.job(s.work / "evals" / task / f"{label}.json", job_key, run)
        return doc["metrics"]


def _spec_plain(s: TaskSetup, t: str, m: str) -> dict:
    return {"kind": "ckpt", "ckpt": str(_plain(s, t, m)["ckpt"]), "model": m}


def _spec_td(s: TaskSetup, task: str, m: str, fie: bool) -> dict:
    return {"kind": "ckpt", "ckpt": str(_td_dir(s, task, m, fie) / "last.pt"), "model": m}


TdRun = tuple[str, str, bool]  # (task, model, with the FIE)


def start(ctx: Context, fies: tuple[bool, ...]) -> tuple[TaskSetup, dict[TdRun, dict]]:
    """The stages both tables share: set-up, plain runs, task networks, and the task-driven
    runs of ours, with the FIE (``fies`` True), without it (False) or both; (the set-up, each
    run's record).  With ``side_by_side`` (cpu) each task's net and runs are made in a process
    of its own first (:func:`_task_jobs`), and the steps below find them done."""
    s = setup(ctx)
    for n in s.notes:
        ctx.log(n)
    for t, why in s.skipped.items():
        ctx.log(f"{t}: {why}")
    t0 = time.perf_counter()
    plain_runs(s)
    s.timings["plain_runs_s"] = round(time.perf_counter() - t0, 1)
    runs = [(t, m, fie) for t in s.tasks for m in OURS for fie in fies]
    cpus = worker_cpus(ctx, len(s.tasks)) if s.recipe.side_by_side else [None]
    if len(cpus) > 1:
        t0 = time.perf_counter()
        jobs = [(s, t, [r for r in runs if r[0] == t]) for t in s.tasks]
        side_by_side(ctx, "tasks", _task_jobs, jobs, cpus)
        s.timings["side_by_side_s"] = round(time.perf_counter() - t0, 1)
    t0 = time.perf_counter()
    pretrain_tasks(s)
    s.timings["pretrain_s"] = round(time.perf_counter() - t0, 1)
    t0 = time.perf_counter()
    td = {r: td_run(s, *r, len(runs) - i) for i, r in enumerate(runs)}
    s.timings["task_driven_s"] = round(time.perf_counter() - t0, 1)
    return s, td


def _task_jobs(s: TaskSetup, task: str, runs: list[TdRun]) -> None:
    """One task's net and task-driven runs (in a process of its own; cached for the caller)."""
    s.tasks = [task]
    pretrain_tasks(s)
    for i, r in enumerate(runs):
        td_run(s, *r, len(runs) - i)


def _td_recipes(s: TaskSetup) -> dict:
    per = {m: s.ctx.scale.train_for(m, s.recipe.td_train) for m in OURS}
    first = per[OURS[0]]
    return first if all(kw == first for kw in per.values()) else per


def common_doc(s: TaskSetup, table: str) -> dict:
    return {
        "table": table,
        "scale": s.ctx.scale.name,
        "device": s.ctx.device,
        "hardware": hardware(),
        "shards": {t: str(s.shards[t]) for t in s.tasks},
        "tasks": s.tasks,
        "skipped": s.skipped,
        "notes": s.notes,
        "pretrain": s.pretrain_info,
        "plain_runs": {
            data: {
                m: {k: str(v) if isinstance(v, Path) else v for k, v in d.items()}
                for m, d in runs.items()
            }
            for data, runs in s.plain.items()
        },
        # the recipe as ours' task-driven runs train with it: the scale's per-model overrides
        # (ours: lr 1e-4) over td_train, once when they agree, else per model
        "td_train": _td_recipes(s),
        "td_init_from_plain": s.recipe.td_init_from_plain,
        "eval_n": s.recipe.eval_n,
        "eval_amp": s.recipe.eval_amp,
    }


def _value(task: str, metric: str, res: dict | None) -> float | None:
    if res is None or metric not in res:
        return None
    v = float(res[metric])
    return v * 100 if metric in PERCENT else v


def _fmt(metric: str, v) -> str:
    if v is None:
        return "-"
    if isinstance(v, float) and np.isnan(v):
        return "nan"
    return f"{v:.2f}" if metric in PERCENT else f"{v:.3f}"


def _delta(metric: str, v: float, ref: float) -> tuple[str, str]:
    """(``v - ref`` as text, its verdict in ``metric``'s direction: better | WORSE | equal at
    the printed digits; percentage points for the percentages)."""
    d = v - ref
    digits = 2 if metric in PERCENT else 3
    if round(d, digits) == 0:
        verdict = "equal"
    else:
        verdict = "better" if (d > 0) == HIGHER_BETTER[metric] else "WORSE"
    return f"{d:+.{digits}f}", verdict


def _finite(v) -> bool:
    return v is not None and not (isinstance(v, float) and np.isnan(v))


def vs_input(
    title: str, metric: str, values: dict[str, float | None], labels: dict, ref: str, ours: tuple
) -> tuple[str, list[bool]]:
    """One standings bullet: the columns of ``values`` ranked best first in ``metric``'s
    direction, then each of ``ours`` against the column ``ref`` (the bad-weather input); and
    whether each of ``ours`` is strictly better than it."""
    vals = {c: v for c, v in values.items() if _finite(v)}
    order = sorted(vals, key=lambda c: -vals[c] if HIGHER_BETTER[metric] else vals[c])
    line = f"- {title}: ranking " + " > ".join(labels[c] for c in order)
    wins = []
    if _finite(vals.get(ref)):
        deltas = {c: _delta(metric, vals[c], vals[ref]) for c in ours if c in vals}
        wins = [verdict == "better" for _, verdict in deltas.values()]
        line += f"; vs {labels[ref]}: " + ", ".join(
            f"{labels[c]} {d} ({verdict})" for c, (d, verdict) in deltas.items()
        )
    return line + ".", wins


def _summary(wins: list[bool], what: str) -> str:
    n = sum(wins)
    return f"- {what} is better than the bad-weather input in {n} of {len(wins)} cells" + (
        "." if n == len(wins) else f"; not better in {len(wins) - n}."
    )


def table3_standings(doc: dict) -> list[str]:
    """Markdown lines: per task metric the columns ranked (the clean reference left out) and
    ours, plain and task-driven, against the bad-weather input."""
    lines = ["Standings against the task net on the bad-weather input (clean input left out):", ""]
    ours = ("ours33", "ours71", "ours33_td", "ours71_td")
    wins: list[bool] = []
    beats: list[bool] = []
    for t in doc["tasks"]:
        for metric in METRICS[t]:
            vals = {
                c: _value(t, metric, doc["results"][t].get(c)) for c in T3_COLUMNS if c != "clean"
            }
            title = f"{TASK_LABELS[t]}, {METRIC_LABELS[metric]}"
            line, w = vs_input(title, metric, vals, T3_LABELS, "degraded", ours)
            lines.append(line)
            wins += w
            vs_base = _best_vs_baselines(metric, vals, ours)
            if vs_base:
                lines.append(f"  - {vs_base[0]}")
                beats.append(vs_base[1])
        room = _room(t, doc["results"][t])
        if room:
            lines.append(room)
    if wins:
        lines.append(_summary(wins, "Ours (plain or task-driven)"))
    if beats:
        lines.append(
            f"- The best of ours beats every baseline (RESCAN, DeRaindrop, PReNet) in {sum(beats)} "
            f"of {len(beats)} metrics."
        )
    return lines


BASELINES = ("rescan", "deraindrop", "prenet")


def _best_vs_baselines(metric: str, vals: dict, ours: tuple) -> tuple[str, bool] | None:
    """(the best of ``ours`` in ``metric`` against each baseline, as text; whether it is better
    than all three); None without an ours or a baseline value."""
    have = {c: v for c, v in vals.items() if _finite(v)}
    mine = [c for c in ours if c in have]
    base = [c for c in BASELINES if c in have]
    if not mine or not base:
        return None
    best = (max if HIGHER_BETTER[metric] else min)(mine, key=lambda c: have[c])
    deltas = {c: _delta(metric, have[best], have[c]) for c in base}
    text = f"best of ours, {T3_LABELS[best]} {_fmt(metric, have[best])}, against " + ", ".join(
        f"{T3_LABELS[c]} {d} ({verdict})" for c, (d, verdict) in deltas.items()
    )
    return text + ".", all(v == "better" for _, v in deltas.values())


def _room(t: str, res: dict) -> str | None:
    """A bullet on what the weather costs the task net (bad-weather against clean input, per
    metric): roughly the room an enhancer has; None without both columns."""
    pairs = [
        (m, _value(t, m, res.get("degraded")), _value(t, m, res.get("clean"))) for m in METRICS[t]
    ]
    if not all(_finite(a) and _finite(b) for _, a, b in pairs):
        return None
    return (
        f"- {TASK_LABELS[t]}, what the weather costs the task net (bad weather -> clean input, "
        "roughly the room an enhancer has): "
        + ", ".join(f"{METRIC_LABELS[m]} {_fmt(m, a)} -> {_fmt(m, b)}" for m, a, b in pairs)
        + "."
    )


def table5_standings(doc: dict) -> list[str]:
    """Markdown lines: per task, model and metric the ablation's columns ranked and (b)-(d)
    against (a), the task net on the bad-weather input."""
    lines = ["Standings against (a), the task net on the bad-weather input:", ""]
    wins: list[bool] = []
    for t in doc["tasks"]:
        for m in OURS:
            for metric in METRICS[t]:
                vals = {c: _value(t, metric, doc["results"][t][m].get(c)) for c in T5_COLUMNS}
                title = f"{TASK_LABELS[t]}, {m}, {METRIC_LABELS[metric]}"
                line, w = vs_input(title, metric, vals, T5_LABELS, "a", ("c", "c2", "d"))
                lines.append(line)
                wins += w
    if wins:
        lines.append(_summary(wins, "A trained enhancer ((c), (c') or (d))"))
    return lines


def _finish(s: TaskSetup, table: str, ev: Evaluator, task_driven: dict, results, paper) -> dict:
    doc = common_doc(s, table)
    doc.update(
        wall_seconds=round(s.ctx.budget.elapsed(), 1),
        timings=s.timings,
        eval_images={t: len(ev.positions[t]) for t in s.tasks},
        task_driven=task_driven,
        results=results,
        paper=paper,
    )
    return doc


# ------------------------------------------------------------------------------------ Table 3
def table3(ctx: Context) -> Table:
    s, td = start(ctx, (True,))
    t0 = time.perf_counter()
    ev = Evaluator(s)
    results: dict[str, dict[str, dict]] = {}
    for t in s.tasks:
        cols = {
            "degraded": {"kind": "input", "input": "degraded"},
            "clean": {"kind": "input", "input": "clean"},
        }
        cols.update({m: _spec_plain(s, t, m) for m in MODELS})
        cols.update({f"{m}_td": _spec_td(s, t, m, True) for m in OURS})
        results[t] = {c: ev.metrics(t, c, cols[c]) for c in T3_COLUMNS if c in cols}
    s.timings["eval_s"] = round(time.perf_counter() - t0, 1)
    doc = _finish(
        s, "table3", ev, {f"{t}/{m}": v for (t, m, _), v in td.items()}, results, PAPER_T3
    )
    rows = []
    for t in s.tasks:
        for metric in METRICS[t]:
            for c in T3_COLUMNS:
                v = _value(t, metric, results[t].get(c))
                if v is not None:
                    rows.append(
                        [doc["scale"], t, metric, c, "ours", f"{v:.4f}", doc["eval_images"][t]]
                    )
    for t, d in PAPER_T3.items():
        for metric, row in d.items():
            for c, v in row.items():
                rows.append(["paper", t, metric, c, "paper", v, ""])
    figures = {
        f"table3_{t}_{metric}.png": (lambda t=t, metric=metric: plot_table3(doc, t, metric))
        for t in doc["tasks"]
        for metric in METRICS[t]
    }
    return Table(
        "table3",
        doc,
        format_table3(doc),
        ["scale", "task", "metric", "column", "source", "value", "eval_images"],
        rows,
        figures,
    )


def _td_rows(doc: dict, with_fie: bool) -> list[str]:
    lines = [
        "",
        "Task-driven runs (first -> last step: total loss, L_R, L_HT, L_FI):",
        "",
        "| run | steps | s | total | L_R | L_HT | L_FI |",
        "|---|---:|---:|---|---|---|---|",
    ]
    for name, r in doc["task_driven"].items():
        f, la = r["first"], r["last"]

        def pair(k, f=f, la=la):
            a, b = f.get(k), la.get(k)
            return "-" if a is None or b is None else f"{a:.4f} -> {b:.4f}"

        run = f"{name} ({'FIE' if r['use_fie'] else 'no FIE'})" if with_fie else name
        lines.append(
            f"| {run} | {r['steps']} | {r['seconds']:.0f} | {pair('loss')} | "
            f"{pair('part_recovery')} | {pair('part_task')} | {pair('part_fi')} |"
        )
    return lines


def format_table3(doc: dict) -> str:
    lines = _header(doc, "Table 3: task metrics on bad-weather input and enhanced images")
    cols = list(T3_COLUMNS)
    lines += [
        "",
        "| task | metric | source | " + " | ".join(T3_LABELS[c] for c in cols) + " |",
        "|---|---|---|" + "---:|" * len(cols),
    ]
    for t in TASKS:
        for metric in METRICS[t]:
            arrow = "higher better" if HIGHER_BETTER[metric] else "lower better"
            if t in doc["results"]:
                cells = [_fmt(metric, _value(t, metric, doc["results"][t].get(c))) for c in cols]
                lines.append(
                    f"| {TASK_LABELS[t]} | {METRIC_LABELS[metric]} ({arrow}) | "
                    f"ours ({doc['scale']}) | " + " | ".join(cells) + " |"
                )
            else:
                lines.append(
                    f"| {TASK_LABELS[t]} | {METRIC_LABELS[metric]} | ours | "
                    + " | ".join(["skipped"] * len(cols))
                    + " |"
                )
            paper = PAPER_T3[t][metric]
            lines.append(
                f"| {TASK_LABELS[t]} | {METRIC_LABELS[metric]} | paper | "
                + " | ".join(_fmt(metric, paper.get(c)) for c in cols)
                + " |"
            )
    lines += [
        "",
        "The paper's 'Ours' columns are its task-driven models; it prints no plainly trained ours "
        "and no clean-input row. Detection is RID / KITTI in the paper.",
        "",
        *table3_standings(doc),
        *_td_rows(doc, with_fie=True),
        "",
        "All metrics per column are in table3.json (depth: abs rel, sq rel, delta).",
    ]
    return "\n".join(lines) + "\n"


def _bar_figure(title: str, ours: dict, paper: dict, ylabel: str, scale: str):
    """Two panels: ours (``scale``) and the paper's, one bar per column."""
    fig = new_figure((10, 3.6), 110)
    axes = fig.subplots(1, 2)
    cycle = colour_cycle()
    colour = {k: cycle[i % len(cycle)] for i, k in enumerate(dict.fromkeys([*ours, *paper]))}
    for ax, (name, vals) in zip(axes, ((f"ours ({scale})", ours), ("paper", paper)), strict=True):
        labels = [k for k, v in vals.items() if v is not None]
        ys = [vals[k] for k in labels]
        ax.bar(range(len(ys)), ys, color=[colour[k] for k in labels])
        ax.set_xticks(range(len(ys)))
        ax.set_xticklabels(labels, rotation=35, ha="right", fontsize=7)
        for i, y in enumerate(ys):
            ax.annotate(f"{y:.3g}", (i, y), ha="center", va="bottom", fontsize=6)
        ax.set_title(name, fontsize=9)
        ax.set_ylabel(ylabel)
        ax.grid(axis="y", alpha=0.3)
        if not ys:
            ax.text(0.5, 0.5, "no value", ha="center", transform=ax.transAxes)
    note = f" -- {scale}: not comparable with the paper" if scale != "full" else ""
    fig.suptitle(title + note, fontsize=9)
    fig.tight_layout()
    return fig


def plot_table3(doc: dict, t: str, metric: str):
    ours = {T3_LABELS[c]: _value(t, metric, doc["results"][t].get(c)) for c in T3_COLUMNS}
    paper = {T3_LABELS[c]: v for c, v in PAPER_T3[t][metric].items()}
    return _bar_figure(
        f"Table 3: {TASK_LABELS[t]} {METRIC_LABELS[metric]}",
        ours,
        paper,
        METRIC_LABELS[metric],
        doc["scale"],
    )


# ------------------------------------------------------------------------------------ Table 5
def table5(ctx: Context) -> Table:
    s, td = start(ctx, (True, False))
    t0 = time.perf_counter()
    ev = Evaluator(s)
    results: dict[str, dict[str, dict[str, dict]]] = {}
    for t in s.tasks:
        results[t] = {}
        for m in OURS:
            specs = {
                "a": {"kind": "input", "input": "degraded"},
                "b": {"kind": "untrained", "model": m},
                "c": _spec_plain(s, t, m),
                "c2": _spec_td(s, t, m, False),
                "d": _spec_td(s, t, m, True),
            }
            labels = {
                "a": "degraded",
                "b": f"{m}_untrained",
                "c": m,
                "c2": f"{m}_td_nofie",
                "d": f"{m}_td",
            }
            results[t][m] = {c: ev.metrics(t, labels[c], specs[c]) for c in T5_COLUMNS}
    s.timings["eval_s"] = round(time.perf_counter() - t0, 1)
    doc = _finish(
        s,
        "table5",
        ev,
        {f"{t}/{m}/{'fie' if fie else 'nofie'}": v for (t, m, fie), v in td.items()},
        results,
        {f"{t}/{metric}": v for (t, metric), v in PAPER_T5.items()},
    )
    rows = []
    for t in s.tasks:
        for m in OURS:
            for metric in METRICS[t]:
                for c in T5_COLUMNS:
                    v = _value(t, metric, results[t][m][c])
                    if v is not None:
                        rows.append(
                            [
                                doc["scale"],
                                t,
                                metric,
                                m,
                                c,
                                "ours",
                                f"{v:.4f}",
                                doc["eval_images"][t],
                            ]
                        )
    for (t, metric), d in PAPER_T5.items():
        for m, vals in d.items():
            for c, v in zip(("a", "b", "c", "d"), vals, strict=True):
                rows.append(["paper", t, metric, m, c, "paper", v, ""])
    figures = {
        f"table5_{t}_{metric}.png": (lambda t=t, metric=metric: plot_table5(doc, t, metric))
        for t in doc["tasks"]
        for metric in METRICS[t]
    }
    return Table(
        "table5",
        doc,
        format_table5(doc),
        ["scale", "task", "metric", "model", "column", "source", "value", "eval_images"],
        rows,
        figures,
    )


def format_table5(doc: dict) -> str:
    lines = _header(doc, "Table 5: ablation (task net, + enhancer, + training, + FIE)")
    lines += [
        "- Columns: (a) the frozen task net on the bad-weather input; (b) + the enhancer with "
        "random weights (seed 0, eval mode); (c) + the enhancer trained plainly (L_R only); "
        "(c') + joint task-driven training without the FIE (L_R + alpha L_HT; the paper's text "
        "describes its (c) this way); (d) + the FIE (L_R + alpha L_HT + beta L_FI, ours). "
        + (
            "At this scale (c') and (d) are (c) fine-tuned for the same number of steps, so "
            "(c') vs (d) isolates the FIE and (c) vs (c') the task loss (plus those extra steps)."
            if doc["td_init_from_plain"]
            else ""
        ),
        "",
        "| task | metric | model | source | " + " | ".join(T5_LABELS[c] for c in T5_COLUMNS) + " |",
        "|---|---|---|---|" + "---:|" * len(T5_COLUMNS),
    ]
    for t in TASKS:
        metric = T5_METRIC[t]
        for m, tag in (("ours71", "71L"), ("ours33", "33L")):
            if t in doc["results"]:
                r = doc["results"][t][m]
                cells = [_fmt(metric, _value(t, metric, r[c])) for c in T5_COLUMNS]
            else:
                cells = ["skipped"] * len(T5_COLUMNS)
            lines.append(
                f"| {TASK_LABELS[t]} | {METRIC_LABELS[metric]} | {tag} | ours ({doc['scale']}) | "
                + " | ".join(cells)
                + " |"
            )
            a, b, c, d = PAPER_T5[(t, metric)][m]
            lines.append(
                f"| {TASK_LABELS[t]} | {METRIC_LABELS[metric]} | {tag} | paper | "
                + " | ".join(_fmt(metric, v) for v in (a, b, c, None, d))
                + " |"
            )
    lines += ["", "Every metric of every cell (lane FP / FN, depth RMSE log, ...):", ""]
    lines += [
        "| task | model | metric | " + " | ".join(T5_LABELS[c] for c in T5_COLUMNS) + " |",
        "|---|---|---|" + "---:|" * len(T5_COLUMNS),
    ]
    for t in doc["tasks"]:
        for m in OURS:
            for metric in METRICS[t]:
                r = doc["results"][t][m]
                lines.append(
                    f"| {t} | {m} | {METRIC_LABELS[metric]} | "
                    + " | ".join(_fmt(metric, _value(t, metric, r[c])) for c in T5_COLUMNS)
                    + " |"
                )
    lines += ["", *table5_standings(doc)]
    lines += _td_rows(doc, with_fie=False)
    return "\n".join(lines) + "\n"


def plot_table5(doc: dict, t: str, metric: str):
    """Grouped bars (a)-(d) for 33L and 71L, ours and (where it has the metric) the paper's."""
    paper_row = PAPER_T5.get((t, metric))
    fig = new_figure((10 if paper_row else 5.5, 3.6), 110)
    axes = fig.subplots(1, 2 if paper_row else 1, squeeze=False)
    panels = [
        (
            f"ours ({doc['scale']})",
            {m: [_value(t, metric, doc["results"][t][m][c]) for c in T5_COLUMNS] for m in OURS},
            list(T5_COLUMNS),
        )
    ]
    if paper_row:
        panels.append(("paper", {m: list(paper_row[m]) for m in OURS}, ["a", "b", "c", "d"]))
    for ax, (name, vals, cols) in zip(axes[0], panels, strict=True):
        width = 0.38
        for k, m in enumerate(OURS):
            xs = np.arange(len(cols)) + (k - 0.5) * width
            ys = [np.nan if v is None else v for v in vals[m]]
            ax.bar(xs, ys, width, label=m)
            for x, y in zip(xs, ys, strict=True):
                if np.isfinite(y):
                    ax.annotate(f"{y:.3g}", (x, y), ha="center", va="bottom", fontsize=6)
        ax.set_xticks(np.arange(len(cols)))
        ax.set_xticklabels([T5_LABELS[c] for c in cols], rotation=25, ha="right", fontsize=7)
        ax.set_title(name, fontsize=9)
        ax.set_ylabel(METRIC_LABELS[metric])
        ax.grid(axis="y", alpha=0.3)
        ax.legend(fontsize=7)
    note = f" -- {doc['scale']}: not comparable with the paper" if doc["scale"] != "full" else ""
    fig.suptitle(f"Table 5: {TASK_LABELS[t]} {METRIC_LABELS[metric]}{note}", fontsize=9)
    fig.tight_layout()
    return fig


# ------------------------------------------------------------------------------------ header
def _header(doc: dict, title: str) -> list[str]:
    hw = doc["hardware"]
    lines = [f"# {title} (scale: {doc['scale']})", ""]
    if doc["scale"] == "smoke":
        lines += [
            "> **Smoke run: these numbers are NOT comparable with the paper.** Demo data "
            "(procedural scenes), task networks pre-trained for a few dozen steps on a dozen "
            "clean frames, "
            "enhancers trained for a few dozen steps on a 2-core CPU (Table 2's smoke runs: "
            "tens of 64 x 64 crops), task-driven runs of a handful of steps; the task metrics are "
            "on a dozen test pairs. They show that the pipeline (pre-training, freezing, "
            "task-driven training with L_HT and the FIE, evaluation) runs end to end.",
            "",
        ]
    elif doc["scale"] == "cpu":
        lines += [
            "> **CPU run: these numbers are NOT comparable with the paper.** Demo data "
            "(procedural scenes) at 256 x 128, task networks pre-trained for a few hundred "
            "steps on two dozen clean frames, enhancers trained for a few hundred 64 x 64 crops "
            "(SCALE=cpu Table 2's seed-0 runs) and fine-tuned task-driven for a few dozen steps "
            "of full frames on a 2-core CPU, every test frame scored. Larger than smoke, so the "
            "differences between the columns mean more; the paper trains for days on 39,810 "
            "KITTI / 3,626 TuSimple frames.",
            "",
        ]
    lines.append(
        f"- Scale: **{doc['scale']}**. Wall time of this invocation {doc['wall_seconds']:.0f} s "
        f"(stages: {', '.join(f'{k} {v:.0f}' for k, v in doc['timings'].items())}); "
        "cached stages (task nets, runs, evaluations under the work folder) are reused."
    )
    lines.append(
        f"- Hardware: {hw['cpu']}, {hw['cpu_count']} cores, {hw['torch_threads']} torch "
        f"threads, GPU: {hw['gpu'] or 'none'}; torch {hw['torch']}; device {doc['device']}."
    )
    for n in doc["notes"]:
        lines.append(f"- {n}")
    for t in doc["tasks"]:
        p = doc["pretrain"][t]
        lines.append(
            f"- {t} task net: pre-trained on the clean train frames "
            f"({p['clean_train_frames']}) for "
            f"{p['steps']} Adam steps of {p['batch_size']} (lr {p['lr']:g}, cosine), loss "
            f"{p['first_loss']:.3f} -> {p['last_loss']:.3f}; then frozen."
        )
    for t, why in doc["skipped"].items():
        lines.append(f"- {t}: {why}.")
    for data, runs in doc["plain_runs"].items():
        for m, d in runs.items():
            steps = f", {d['steps']} steps" if d.get("steps") else ""
            lines.append(f"- {m} (plain, {Path(data).name}): {d['source']}{steps}")
    tr = doc["td_train"]
    lines.append(
        "- Task-driven runs: L = L_R (the model's loss: Charbonnier) + alpha L_HT + beta L_FI "
        "(alpha 0.01 lane / 0.05 depth / 0.002 detection, beta 0.01), task net frozen; "
        + (
            "; ".join(
                f"{m}: " + ", ".join(f"{k}={v}" for k, v in kw.items()) for m, kw in tr.items()
            )
            if all(isinstance(kw, dict) for kw in tr.values())
            else ", ".join(f"{k}={v}" for k, v in tr.items())
        )
        + (
            ", full frames; **started from the plain checkpoint** (fine-tuning; the paper "
            "trains from scratch)"
            if doc["td_init_from_plain"]
            else ", from scratch"
        )
        + "."
    )
    lines.append(
        f"- Evaluation: {', '.join(f'{t} {n}' for t, n in doc['eval_images'].items())} test pairs "
        + (
            "(every degraded variant of every test frame)"
            if doc["eval_n"] is None
            else "(one degraded variant per test frame)"
        )
        + ", enhancer outputs clamped to [0, 1]"
        + (f", enhancers under {doc['eval_amp']} autocast" if doc["eval_amp"] != "none" else "")
        + ". Lane: TuSimple metric (threshold 20 px x W / 1280), in %; depth: Monodepth2 protocol "
        "(Garg crop fractions, 80 m cap, no median scaling), RMSE in metres."
    )
    return lines
