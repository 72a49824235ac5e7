"""``make reproduce-table3 | reproduce-table5``: the paper's task tables (Table 3, Table 5).

Table 3 (task metrics on the synthetic test sets): the frozen task network on the bad-weather
input, on the outputs of the five enhancers trained plainly (Table 2's recipe: each model's own
recovery loss) and on the outputs of ours33 / ours71 trained task-driven (L_R + alpha L_HT +
beta L_FI, ``enhance.taskdriven``), plus the clean input as a reference the paper does not print.
Table 5 (ablation, ours33 and ours71): (a) the task net alone on the degraded input; (b) + the
enhancer without training (random init, seed 0); (c) + the enhancer trained plainly; (c') +
joint task-driven training without the FIE (the paper's text describes its (c) as "joint training
... not trained with the feature identity network": we print both readings); (d) + FIE (ours).

Pipeline, with every stage cached under the work folder (a stage whose inputs did not change is
reused, so ``reproduce-table5`` after ``reproduce-table3`` only adds what Table 5 needs):

1. data: Table 2's demo shards (``OUT/work-smoke/shards/demo``) when present, else the same
   demo plan synthesised with ``enhance.reproduce.synthesise``;
2. task networks pre-trained on the CLEAN train frames (``enhance.taskdriven.pretrain_task``),
   then frozen: lane and depth (ground truth: the demo's dense analytic depth); detection only
   with box labels (``DETECTION_BOXES``; the demo shards hold none, so it is skipped and said so);
3. the plain enhancers: Table 2's runs (``OUT/work-smoke/runs/demo/<model>/last.pt``) when they
   exist for these shards, else short runs of ``enhance.train`` with Table 2's smoke recipe;
4. task-driven runs of ours33 / ours71 per task (``enhance.taskdriven.train_task_driven``);
5. task metrics on a fixed subset of test pairs (one degraded variant per test frame, cycling
   through the variants), enhancer outputs clamped to [0, 1].

Scales:

* ``smoke`` (default): demo data at 192 x 96 on this kind of 2-core CPU. Task nets: 80 Adam
  steps of 4 clean frames each (lr 1e-3 lane, 3e-4 depth); task-driven runs fine-tune the plain
  checkpoint (``--init``) for 6 steps of 2 full frames (bf16 autocast, channels_last, lr 5e-4);
  evaluation on 12 test pairs with bf16 autocast for the enhancers.  These numbers show that the
  pipeline runs end to end; they are NOT comparable with the paper (the enhancers have seen a few
  dozen crops).
* ``full``: the paper's protocol on ``OUT/work-full`` (``make reproduce-table2 SCALE=full``
  first): lane on TuSimple, depth and detection (``DETECTION_BOXES`` = KITTI label_2) on KITTI,
  task-driven runs from scratch with the paper's recipe, every test frame.  Not run here.
"""

from __future__ import annotations

import csv
import hashlib
import json
import os
import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from enhance import reproduce as rep

TASKS = ("lane", "depth", "detection")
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
SMOKE_BUDGET_S = 25 * 60


def log(msg: str) -> None:
    print(f"[tasks] {msg}", flush=True)


# ------------------------------------------------------------------------------------ scales
@dataclass
class TaskScale:
    name: str
    pretrain: dict  # pretrain_task keywords (per task: "steps", "lr")
    td_train: dict  # TrainConfig keywords of the task-driven runs
    td_init_from_plain: bool
    eval_n: int | None  # test pairs scored (None = all)
    eval_amp: str  # autocast of the enhancers at evaluation
    plain_max_time: float | None  # a missing plain run's training time (smoke)
    budget_s: float | None
    notes: list[str] = field(default_factory=list)


def scale_plan(name: str) -> TaskScale:
    if name == "smoke":
        return TaskScale(
            "smoke",
            # depth at lr 1e-3 saturates its sigmoid disparities (constant 100 m); 3e-4 learns
            dict(
                steps={"lane": 80, "depth": 80, "detection": 80},
                lr={"lane": 1e-3, "depth": 3e-4, "detection": 1e-3},
                batch_size=4,
            ),
            dict(
                epochs=1000,
                max_steps=6,
                batch_size=2,
                lr=5e-4,
                amp="bf16",
                channels_last=True,
                crop=None,
            ),
            td_init_from_plain=True,
            eval_n=12,
            eval_amp="bf16",
            plain_max_time=45.0,
            budget_s=SMOKE_BUDGET_S,
        )
    if name == "full":
        steps = int(os.environ.get("PRETRAIN_STEPS", "20000"))
        return TaskScale(
            "full",
            dict(steps=dict.fromkeys(TASKS, steps), lr=dict.fromkeys(TASKS, 1e-4), batch_size=8),
            dict(amp=os.environ.get("AMP", "none"), crop=None),
            td_init_from_plain=False,
            eval_n=None,
            eval_amp="none",
            plain_max_time=None,
            budget_s=None,
        )
    raise ValueError(f"unknown scale {name!r}")


# ------------------------------------------------------------------------------------ helpers
def _sha_file(path: str | os.PathLike) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()[:16]


def _stamp(obj) -> str:
    return hashlib.sha256(json.dumps(obj, sort_keys=True, default=str).encode()).hexdigest()[:16]


def _cached(path: Path, stamp: str) -> dict | None:
    if path.is_file():
        doc = json.loads(path.read_text())
        if doc.get("stamp") == stamp:
            return doc
    return None


def _write_json(path: Path, doc: dict) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    tmp.write_text(json.dumps(doc, indent=1, default=float) + "\n")
    os.replace(tmp, path)


def eval_indices(ds, n: int | None) -> list[int]:
    """``n`` positions of a TaskShardDataset: one degraded variant per clean frame (frame g
    takes variant g mod its variant count), further rounds when n exceeds the frames."""
    groups: dict[tuple[int, int], list[int]] = {}
    for pos, index in enumerate(ds.indices):
        k, row = ds.shards.locate(index)
        ci = int(ds.shards._file(k)["clean_index"][row])
        groups.setdefault((k, ci), []).append(pos)
    lists = list(groups.values())
    if n is None or n >= len(ds):
        return list(range(len(ds)))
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
    """The enhancer's outputs (clamped to [0, 1], float32) on the degraded items."""
    from enhance.taskdriven import _pad_to
    from enhance.train import autocast_dtype

    dev = torch.device(device)
    dtype = autocast_dtype(amp, dev)
    model = model.to(dev, memory_format=torch.channels_last).eval()
    out = []
    for p in positions:
        x = base[p]["degraded"][None].to(dev).contiguous(memory_format=torch.channels_last)
        xp, (h, w) = _pad_to(x, 32)
        with torch.autocast(dev.type, dtype=dtype or torch.float32, enabled=dtype is not None):
            y = model(xp)
        out.append(y[..., :h, :w].float().clamp(0, 1)[0].contiguous().cpu())
    return out


# ------------------------------------------------------------------------------------ stages
@dataclass
class Setup:
    scale: TaskScale
    out: Path
    work: Path
    device: str
    shards: dict[str, Path]  # per task
    tasks: list[str]
    skipped: dict[str, str]
    plain: dict[str, dict] = field(default_factory=dict)  # model -> {"ckpt", "source", ...}
    task_ckpt: dict[str, Path] = field(default_factory=dict)
    pretrain_info: dict[str, dict] = field(default_factory=dict)
    notes: list[str] = field(default_factory=list)
    timings: dict[str, float] = field(default_factory=dict)
    t_start: float = field(default_factory=time.perf_counter)

    def left(self) -> float:
        if self.scale.budget_s is None:
            return float("inf")
        return self.scale.budget_s - (time.perf_counter() - self.t_start)


def _resolve(p: str | os.PathLike) -> Path:
    p = Path(p)
    if p.is_absolute() or p.exists():
        return p
    return rep.REPO / p


def setup(scale: str, out: str | os.PathLike, work: str | os.PathLike | None, device: str) -> Setup:
    out = Path(out)
    sc = scale_plan(scale)
    work = Path(work) if work else out / f"work-tasks-{scale}"
    work.mkdir(parents=True, exist_ok=True)
    out.mkdir(parents=True, exist_ok=True)
    boxes = os.environ.get("DETECTION_BOXES")
    skipped = {}
    if scale == "smoke":
        t2 = out / "work-smoke"
        demo = t2 / "shards" / "demo"
        notes = []
        if (demo / "manifest.json").is_file():
            data = demo
            notes.append(f"data: Table 2's demo shards ({demo})")
        else:
            rsc, plans, _ = rep.plan("smoke", work)
            data = rep.synthesise(next(p for p in plans if p.key == "demo"), rsc, work)
            notes.append(f"data: the Table 2 smoke demo plan synthesised here ({data})")
        shards = dict.fromkeys(TASKS, data)
        if not boxes:
            skipped["detection"] = (
                "skipped: the demo shards hold no boxes (detection needs KITTI label_2 / VOC / "
                "COCO labels: DETECTION_BOXES)"
            )
    else:
        t2 = out / "work-full"
        shards = {
            "lane": t2 / "shards" / "tusimple",
            "depth": t2 / "shards" / "kitti",
            "detection": t2 / "shards" / "kitti",
        }
        notes = [f"data: Table 2's full shards under {t2 / 'shards'}"]
        for t, d in shards.items():
            if not (d / "manifest.json").is_file():
                skipped[t] = f"skipped: no {d} (run make reproduce-table2 SCALE=full first)"
        if not boxes and "detection" not in skipped:
            skipped["detection"] = "skipped: DETECTION_BOXES (KITTI label_2 folder) is not set"
    tasks = [t for t in TASKS if t not in skipped]
    s = Setup(sc, out, work, device, shards, tasks, skipped, notes=notes)
    return s


def _context(task: str) -> dict:
    if task != "detection":
        return {}
    from enhance.taskdriven import TaskOptions, task_context

    return task_context(TaskOptions("detection", "", boxes=os.environ.get("DETECTION_BOXES")))


def pretrain_tasks(s: Setup) -> None:
    """Pre-train (or reuse) each task network on the clean train frames; score it on clean and
    degraded test frames."""
    from enhance.taskdriven import pretrain_task
    from enhance.tasks import TaskShardDataset, build_task, save_task

    for t in s.tasks:
        d = s.work / "tasks" / t
        kw = dict(s.scale.pretrain)
        steps = kw.pop("steps")[t]
        kw["lr"] = kw["lr"][t]
        stamp = _stamp({"shards": str(s.shards[t]), "steps": steps, **kw, "seed": 0, "task": t})
        info = _cached(d / "info.json", stamp)
        if info is None or not (d / "task.pt").is_file():
            t0 = time.perf_counter()
            torch.manual_seed(0)
            task = build_task(t)
            ctx = _context(t)
            ds = TaskShardDataset(
                s.shards[t], task, "train", flip=True, seed=0, clean_only=True, **ctx
            )
            hist = pretrain_task(task, ds, steps, device=s.device, log_every=20, **kw)
            d.mkdir(parents=True, exist_ok=True)
            save_task(task, d / "task.pt")
            info = {
                "stamp": stamp,
                "task": t,
                "steps": steps,
                **kw,
                "clean_train_frames": len(ds),
                "first_loss": hist[0]["loss"],
                "last_loss": hist[-1]["loss"],
                "seconds": round(time.perf_counter() - t0, 1),
            }
            _write_json(d / "info.json", info)
            log(
                f"pre-trained the {t} net: {steps} steps on {len(ds)} clean frames, loss "
                f"{info['first_loss']:.3f} -> {info['last_loss']:.3f}, {info['seconds']:.0f} s"
            )
        else:
            log(f"reusing the {t} net {d / 'task.pt'}")
        s.task_ckpt[t] = d / "task.pt"
        s.pretrain_info[t] = info


def plain_runs(s: Setup, models=rep.MODELS) -> None:
    """Per shard folder the tasks use: Table 2's runs for it where they exist, else short runs
    of enhance.train (smoke)."""
    for data in dict.fromkeys(str(s.shards[t]) for t in s.tasks):
        s.plain[data] = {}
        for m in models:
            s.plain[data][m] = _plain_run(s, Path(data), m)


def _plain_run(s: Setup, data: Path, m: str) -> dict:
    from enhance.train import TrainConfig, train

    t2_runs = s.out / ("work-smoke" if s.scale.name == "smoke" else "work-full") / "runs"
    found = None
    for ds_key in ("demo",) if s.scale.name == "smoke" else ("kitti", "tusimple"):
        d = t2_runs / ds_key / m
        conf = d / "config.json"
        if (d / "last.pt").is_file() and conf.is_file():
            src = _resolve(json.loads(conf.read_text())["shards"])
            if src.resolve() == data.resolve():
                found = d
                break
    if found is not None:
        conf = json.loads((found / "config.json").read_text())
        steps = None
        if (found / "log.json").is_file():
            steps = len(json.loads((found / "log.json").read_text()).get("steps", []))
        return {"ckpt": found / "last.pt", "source": f"Table 2 run {found}", "steps": steps}
    if s.scale.name != "smoke":
        raise SystemExit(f"no Table 2 run of {m} for {data}: run make reproduce-table2 first")
    d = s.work / "runs" / "plain" / data.name / m
    rsc, _, _ = rep.plan("smoke", s.work)
    tkw = dict(rsc.train, max_time=s.scale.plain_max_time)
    cfg = TrainConfig(shards=str(data), model=m, out=str(d), device=s.device, progress=False, **tkw)
    stamp = _stamp({k: v for k, v in json.loads(cfg.to_json()).items() if k != "max_time"})
    done = _cached(d / "reproduce.json", stamp)
    if done is None:
        if d.exists():
            shutil.rmtree(d)
        summary = train(cfg)
        done = {"stamp": stamp, "steps": summary["steps"], "seconds": summary["seconds"]}
        _write_json(d / "reproduce.json", done)
        log(f"trained {m} plainly: {summary['steps']} steps, {summary['seconds']:.0f} s")
    return {"ckpt": d / "last.pt", "source": f"short plain run {d}", "steps": done["steps"]}


def td_run(s: Setup, task: str, model: str, use_fie: bool, runs_left: int) -> dict:
    """A task-driven run of ``model`` against the frozen ``task`` net (cached)."""
    from enhance.taskdriven import TaskOptions, train_task_driven
    from enhance.train import TrainConfig

    d = s.work / "runs" / "td" / task / f"{model}-{'fie' if use_fie else 'nofie'}"
    init = str(_plain(s, task, model)["ckpt"]) if s.scale.td_init_from_plain else None
    opts = TaskOptions(
        task,
        str(s.task_ckpt[task]),
        use_fie=use_fie,
        boxes=os.environ.get("DETECTION_BOXES") if task == "detection" else None,
        init=init,
    )
    kw = dict(s.scale.td_train)
    cfg = TrainConfig(
        shards=str(s.shards[task]), model=model, out=str(d), device=s.device, progress=False, **kw
    )
    stamp = _stamp(
        {
            "cfg": {k: v for k, v in json.loads(cfg.to_json()).items() if k != "max_time"},
            "opts": opts.to_json(),
            "task_sha": _sha_file(s.task_ckpt[task]),
            "init_sha": _sha_file(init) if init else None,
        }
    )
    done = _cached(d / "reproduce.json", stamp)
    if done is not None and (d / "last.pt").is_file():
        log(f"reusing the task-driven run {d}")
        return done
    if d.exists():
        shutil.rmtree(d)
    if s.scale.budget_s is not None:
        # a time cap from what is left of the budget (the step cap normally stops it first)
        cfg.max_time = max(30.0, min(600.0, 0.6 * s.left() / max(runs_left, 1)))
    summary = train_task_driven(cfg, opts)
    rows = json.loads((d / "log.json").read_text())["steps"]
    done = {
        "stamp": stamp,
        "steps": summary["steps"],
        "seconds": round(summary["seconds"], 1),
        "stopped": summary["stopped"],
        "loss": summary["loss"],
        "alpha": summary["alpha"],
        "beta": summary["beta"],
        "use_fie": use_fie,
        "init": init,
        "first": {k: rows[0].get(k) for k in ("loss", "part_recovery", "part_task", "part_fi")},
        "last": {k: rows[-1].get(k) for k in ("loss", "part_recovery", "part_task", "part_fi")},
    }
    _write_json(d / "reproduce.json", done)
    log(
        f"task-driven {model} on {task} ({'FIE' if use_fie else 'no FIE'}): {summary['steps']} "
        f"steps, loss {summary['first_loss']:.4f} -> {summary['final_loss']:.4f}, "
        f"{summary['seconds']:.0f} s"
    )
    return done


class Evaluator:
    """Task metrics per (task, column), cached on disk by the checkpoints' hashes; enhancer
    outputs are computed once per process and shared by the tasks that use the same data."""

    def __init__(self, s: Setup):
        from enhance.tasks import TaskShardDataset, load_task

        self.s = s
        self.tasks, self.data, self.positions = {}, {}, {}
        for t in s.tasks:
            task = load_task(s.task_ckpt[t], t)
            ds = TaskShardDataset(s.shards[t], task, "test", **_context(t))
            self.tasks[t], self.data[t] = task, ds
            self.positions[t] = eval_indices(ds, s.scale.eval_n)
        self._images: dict[tuple[str, str], list[torch.Tensor]] = {}

    def _enhancer(self, spec: dict):
        from enhance.models import build
        from enhance.taskdriven import load_enhancer

        if spec["kind"] == "untrained":
            torch.manual_seed(0)
            return build(spec["model"]).eval()
        return load_enhancer(spec["ckpt"])[0]

    def key(self, spec: dict) -> str:
        if spec["kind"] == "input":
            return f"input:{spec['input']}"
        if spec["kind"] == "untrained":
            return f"untrained:{spec['model']}:seed0"
        return f"ckpt:{_sha_file(spec['ckpt'])}"

    def metrics(self, task: str, label: str, spec: dict) -> dict:
        from enhance.taskdriven import evaluate_task

        s = self.s
        key = self.key(spec)
        stamp = _stamp(
            {
                "task_sha": _sha_file(s.task_ckpt[task]),
                "shards": str(s.shards[task]),
                "positions": self.positions[task],
                "enhancer": key,
                "amp": s.scale.eval_amp,
            }
        )
        path = s.work / "evals" / task / f"{label}.json"
        doc = _cached(path, stamp)
        if doc is not None:
            return doc["metrics"]
        t0 = time.perf_counter()
        base, pos = self.data[task], self.positions[task]
        if spec["kind"] == "input":
            ds = _Images(base, pos)
            res = evaluate_task(self.tasks[task], ds, input=spec["input"], device=s.device)
        else:
            ik = (str(s.shards[task]), key)
            if ik not in self._images:
                model = self._enhancer(spec)
                self._images[ik] = enhance_images(model, base, pos, s.scale.eval_amp, s.device)
            ds = _Images(base, pos, self._images[ik])
            res = evaluate_task(self.tasks[task], ds, input="degraded", device=s.device)
        res["seconds"] = round(time.perf_counter() - t0, 1)
        _write_json(path, {"stamp": stamp, "label": label, "spec": spec, "metrics": res})
        main = self.tasks[task].main_metric
        log(f"{task:6s} {label:22s} {main} {res[main]:.4f}  ({res['seconds']:.0f} s)")
        return res


def _plain(s: Setup, task: str, m: str) -> dict:
    """The plain run of ``m`` on the task's data."""
    return s.plain[str(s.shards[task])][m]


def _spec_plain(s: Setup, t: str, m: str) -> dict:
    return {"kind": "ckpt", "ckpt": str(_plain(s, t, m)["ckpt"]), "model": m}


def _spec_td(s: Setup, task: str, m: str, fie: bool) -> dict:
    d = s.work / "runs" / "td" / task / f"{m}-{'fie' if fie else 'nofie'}"
    return {"kind": "ckpt", "ckpt": str(d / "last.pt"), "model": m}


def _start(scale: str, out, work, device) -> Setup:
    threads = os.environ.get("TORCH_THREADS")
    if threads:
        torch.set_num_threads(int(threads))
    elif scale == "smoke":
        torch.set_num_threads(1)  # shared 2-core machine: one thread avoids OpenMP spin-waits
    s = setup(scale, out, work, device)
    for n in s.notes:
        log(n)
    for t, why in s.skipped.items():
        log(f"{t}: {why}")
    t0 = time.perf_counter()
    pretrain_tasks(s)
    s.timings["pretrain_s"] = round(time.perf_counter() - t0, 1)
    t0 = time.perf_counter()
    plain_runs(s)
    s.timings["plain_runs_s"] = round(time.perf_counter() - t0, 1)
    return s


def _common_doc(s: Setup, table: str) -> dict:
    return {
        "table": table,
        "scale": s.scale.name,
        "device": s.device,
        "hardware": rep.hardware(),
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
        "td_train": s.scale.td_train,
        "td_init_from_plain": s.scale.td_init_from_plain,
        "eval_n": s.scale.eval_n,
        "eval_amp": s.scale.eval_amp,
    }


def _value(task: str, metric: str, res: dict | None) -> float | None:
    if res is None or metric not in res:
        return None
    v = float(res[metric])
    return v * 100 if metric in PERCENT else v


# ------------------------------------------------------------------------------------ Table 3
def table3(
    scale: str = "smoke",
    out: str | os.PathLike = "results",
    work: str | os.PathLike | None = None,
    device: str = "cpu",
) -> dict:
    s = _start(scale, out, work, device)
    td = {}
    t0 = time.perf_counter()
    n_runs = len(s.tasks) * len(OURS)
    for i, t in enumerate(s.tasks):
        for j, m in enumerate(OURS):
            td[(t, m)] = td_run(s, t, m, True, n_runs - (i * len(OURS) + j))
    s.timings["task_driven_s"] = round(time.perf_counter() - t0, 1)
    t0 = time.perf_counter()
    ev = Evaluator(s)
    results: dict[str, dict[str, dict]] = {}
    for t in s.tasks:
        cols = {
            "degraded": {"kind": "input", "input": "degraded"},
            "clean": {"kind": "input", "input": "clean"},
        }
        cols.update({m: _spec_plain(s, t, m) for m in rep.MODELS})
        cols.update({f"{m}_td": _spec_td(s, t, m, True) for m in OURS})
        results[t] = {c: ev.metrics(t, c, cols[c]) for c in T3_COLUMNS if c in cols}
    s.timings["eval_s"] = round(time.perf_counter() - t0, 1)
    wall = time.perf_counter() - s.t_start
    doc = _common_doc(s, "table3")
    doc.update(
        wall_seconds=round(wall, 1),
        timings=s.timings,
        eval_images={t: len(ev.positions[t]) for t in s.tasks},
        task_driven={f"{t}/{m}": v for (t, m), v in td.items()},
        results=results,
        paper=PAPER_T3,
    )
    outp = Path(out)
    _write_json(outp / "table3.json", doc)
    with open(outp / "table3.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["scale", "task", "metric", "column", "source", "value", "eval_images"])
        for t in s.tasks:
            for metric in METRICS[t]:
                for c in T3_COLUMNS:
                    v = _value(t, metric, results[t].get(c))
                    if v is not None:
                        w.writerow(
                            [s.scale.name, t, metric, c, "ours", f"{v:.4f}", doc["eval_images"][t]]
                        )
        for t, d in PAPER_T3.items():
            for metric, row in d.items():
                for c, v in row.items():
                    w.writerow(["paper", t, metric, c, "paper", v, ""])
    md = format_table3(doc)
    (outp / "table3.md").write_text(md)
    plots = plot_table3(doc, outp)
    print(md, end="")
    log(
        f"wrote {outp}/table3.md, table3.csv, table3.json and {len(plots)} bar charts "
        f"in {wall:.0f} s"
    )
    return doc


def _fmt(metric: str, v) -> str:
    if v is None:
        return "-"
    if isinstance(v, float) and np.isnan(v):
        return "nan"
    return f"{v:.2f}" if metric in PERCENT else f"{v:.3f}"


def _header(doc: dict, title: str) -> list[str]:
    hw = doc["hardware"]
    lines = [f"# {title} (scale: {doc['scale']})", ""]
    if doc["scale"] == "smoke":
        lines += [
            "> **Smoke run: these numbers are NOT comparable with the paper.** Demo data "
            "(procedural scenes), task networks pre-trained for a few dozen steps on a dozen "
            "clean frames, "
            "enhancers trained for seconds to a minute on a 2-core CPU (Table 2's smoke runs: "
            "tens of 64 x 64 crops), task-driven runs of a handful of steps; the task metrics are "
            "on a dozen test pairs. They show that the pipeline (pre-training, freezing, "
            "task-driven training with L_HT and the FIE, evaluation) runs end to end.",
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
        + ", ".join(f"{k}={v}" for k, v in tr.items())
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
        "(one degraded variant per test frame), enhancer outputs clamped to [0, 1]"
        + (f", enhancers under {doc['eval_amp']} autocast" if doc["eval_amp"] != "none" else "")
        + ". Lane: TuSimple metric (threshold 20 px x W / 1280), in %; depth: Monodepth2 protocol "
        "(Garg crop fractions, 80 m cap, no median scaling), RMSE in metres."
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

        lines.append(
            f"| {name} ({'FIE' if r['use_fie'] else 'no FIE'}) | {r['steps']} | "
            f"{r['seconds']:.0f} | "
            f"{pair('loss')} | {pair('part_recovery')} | {pair('part_task')} | {pair('part_fi')} |"
        )
    lines += ["", "All metrics per column are in table3.json (depth: abs rel, sq rel, delta)."]
    return "\n".join(lines) + "\n"


def _bar_figure(path: Path, title: str, ours: dict, paper: dict, ylabel: str, scale: str) -> None:
    """Two panels: ours (``scale``) and the paper's, one bar per column."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(10, 3.6), dpi=110)
    cycle = plt.rcParams["axes.prop_cycle"].by_key()["color"]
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
    note = " -- smoke: not comparable with the paper" if scale == "smoke" else ""
    fig.suptitle(title + note, fontsize=9)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def plot_table3(doc: dict, out: Path) -> list[Path]:
    paths = []
    for t in doc["tasks"]:
        for metric in METRICS[t]:
            ours = {T3_LABELS[c]: _value(t, metric, doc["results"][t].get(c)) for c in T3_COLUMNS}
            paper = {T3_LABELS[c]: v for c, v in PAPER_T3[t][metric].items()}
            p = out / f"table3_{t}_{metric}.png"
            _bar_figure(
                p,
                f"Table 3: {TASK_LABELS[t]} {METRIC_LABELS[metric]}",
                ours,
                paper,
                METRIC_LABELS[metric],
                doc["scale"],
            )
            paths.append(p)
    return paths


# ------------------------------------------------------------------------------------ Table 5
def table5(
    scale: str = "smoke",
    out: str | os.PathLike = "results",
    work: str | os.PathLike | None = None,
    device: str = "cpu",
) -> dict:
    s = _start(scale, out, work, device)
    td = {}
    t0 = time.perf_counter()
    runs = [(t, m, fie) for t in s.tasks for m in OURS for fie in (True, False)]
    for i, (t, m, fie) in enumerate(runs):
        td[(t, m, fie)] = td_run(s, t, m, fie, len(runs) - i)
    s.timings["task_driven_s"] = round(time.perf_counter() - t0, 1)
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
    wall = time.perf_counter() - s.t_start
    doc = _common_doc(s, "table5")
    doc.update(
        wall_seconds=round(wall, 1),
        timings=s.timings,
        eval_images={t: len(ev.positions[t]) for t in s.tasks},
        task_driven={f"{t}/{m}/{'fie' if fie else 'nofie'}": v for (t, m, fie), v in td.items()},
        results=results,
        paper={f"{t}/{metric}": v for (t, metric), v in PAPER_T5.items()},
    )
    outp = Path(out)
    _write_json(outp / "table5.json", doc)
    with open(outp / "table5.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["scale", "task", "metric", "model", "column", "source", "value", "eval_images"])
        for t in s.tasks:
            for m in OURS:
                for metric in METRICS[t]:
                    for c in T5_COLUMNS:
                        v = _value(t, metric, results[t][m][c])
                        if v is None:
                            continue
                        w.writerow(
                            [
                                s.scale.name,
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
                    w.writerow(["paper", t, metric, m, c, "paper", v, ""])
    md = format_table5(doc)
    (outp / "table5.md").write_text(md)
    plots = plot_table5(doc, outp)
    print(md, end="")
    log(
        f"wrote {outp}/table5.md, table5.csv, table5.json and {len(plots)} bar charts "
        f"in {wall:.0f} s"
    )
    return doc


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
    lines += [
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

        lines.append(
            f"| {name} | {r['steps']} | {r['seconds']:.0f} | {pair('loss')} | "
            f"{pair('part_recovery')} | {pair('part_task')} | {pair('part_fi')} |"
        )
    return "\n".join(lines) + "\n"


def plot_table5(doc: dict, out: Path) -> list[Path]:
    """One figure per task metric: grouped bars (a)-(d) for 33L and 71L, ours and the paper."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    paths = []
    for t in doc["tasks"]:
        for metric in METRICS[t]:
            paper_row = PAPER_T5.get((t, metric))
            fig, axes = plt.subplots(
                1,
                2 if paper_row else 1,
                figsize=(10 if paper_row else 5.5, 3.6),
                dpi=110,
                squeeze=False,
            )
            panels = [
                (
                    f"ours ({doc['scale']})",
                    {
                        m: [_value(t, metric, doc["results"][t][m][c]) for c in T5_COLUMNS]
                        for m in OURS
                    },
                    list(T5_COLUMNS),
                )
            ]
            if paper_row:
                panels.append(
                    ("paper", {m: list(paper_row[m]) for m in OURS}, ["a", "b", "c", "d"])
                )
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
                ax.set_xticklabels(
                    [T5_LABELS[c] for c in cols], rotation=25, ha="right", fontsize=7
                )
                ax.set_title(name, fontsize=9)
                ax.set_ylabel(METRIC_LABELS[metric])
                ax.grid(axis="y", alpha=0.3)
                ax.legend(fontsize=7)
            note = " -- smoke: not comparable with the paper" if doc["scale"] == "smoke" else ""
            fig.suptitle(f"Table 5: {TASK_LABELS[t]} {METRIC_LABELS[metric]}{note}", fontsize=9)
            fig.tight_layout()
            p = out / f"table5_{t}_{metric}.png"
            fig.savefig(p)
            plt.close(fig)
            paths.append(p)
    return paths


def main(argv: list[str] | None = None) -> None:
    import argparse

    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("what", choices=["table3", "table5"])
    ap.add_argument("--scale", default=os.environ.get("SCALE", "smoke"), choices=["smoke", "full"])
    ap.add_argument("--out", default="results")
    ap.add_argument("--work", default=None, help="cache folder (default OUT/work-tasks-SCALE)")
    ap.add_argument("--device", default="cpu")
    a = ap.parse_args(argv)
    if a.device == "auto":
        a.device = "cuda" if torch.cuda.is_available() else "cpu"
    (table3 if a.what == "table3" else table5)(a.scale, a.out, a.work, a.device)


if __name__ == "__main__":
    main()
