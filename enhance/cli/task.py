"""Click commands of the task side: ``pretrain-task``, ``eval-task``, ``lane-eval``.

They are defined on the group ``task_commands``; ``enhance.cli`` attaches each of them to the
main CLI (``enhance pretrain-task`` ...).

* ``pretrain-task SHARDS --task T [--out RUN] [--resume] [--nproc N]``: trains the task network
  on the clean frames of the train split (each clean frame once per epoch, random flips) as a
  run of the training engine (``enhance.taskpretrain``: run folder, exact resume, DDP,
  checkpoints); detection needs ``--boxes`` (KITTI label_2 folder, VOC XML folder or COCO JSON).
  Writes ``RUN/task.pt`` (task checkpoint, ``torch.load(weights_only=True)``), ``RUN/log.json``
  and, when the ``--eval-split`` exists, ``RUN/metrics.json`` / ``.md`` (clean frames).  ``RUN``
  defaults to ``runs/task-<T>``.
* ``eval-task SHARDS|FOLDER --task T --task-checkpoint T.pt [--input degraded|clean]...
  [--enhancer CKPT]...``: task metrics on one split, one row per input plus one per enhancer
  (on the degraded input), to JSON and Markdown; by default beside the first enhancer
  checkpoint, else beside the task checkpoint.  ``--task-checkpoint`` takes a task checkpoint
  or a plain state dict of the architecture (``--task-kwargs`` JSON builds it).  A FOLDER of
  real images with VOC XML (RID) is an evaluation-only detection set (degraded input only).
* ``lane-eval PRED.json GT.json``: TuSimple's official benchmark on its JSON-lines files.

The task choices are the registry's (``enhance.tasks.list_tasks``).
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import click

from enhance.cli.common import (
    NPROC,
    SIZE,
    TASK,
    THREADS,
    check_split,
    device_option,
    json_object,
    resolve_device,
)
from enhance.threads import set_threads
from runkit.atomicio import atomic_write_text
from runkit.clitypes import RUNTIME_ERRORS, CLIGroup, RuntimeFailure

TASK_HELP = "task network (from the enhance.tasks registry)"
TASK_KWARGS_HELP = "JSON object of keyword arguments of the task (e.g. '{\"hidden\": 32}')"
BOXES_HELP = (
    "detection box labels: KITTI label_2 folder, Pascal VOC XML folder or COCO JSON "
    "(required for --task detection)"
)
BOXES_SIZE_HELP = "WxH the KITTI label_2 boxes refer to (default: KITTI's 1242x375)"


@click.group(name="task", cls=CLIGroup)
def task_commands() -> None:
    """Task networks: pre-training, evaluation, TuSimple lane benchmark."""


def _context(task: str, boxes: str | None, boxes_size) -> dict:
    if task != "detection":
        return {}
    if boxes is None:
        raise click.UsageError(
            "the detection task needs box labels: --boxes DIR|FILE.json (KITTI label_2 txt, "
            "Pascal VOC XML or COCO JSON); the shards hold no boxes"
        )
    from enhance.tasks.boxes import KITTI_SIZE, BoxLabelIndex

    return {"boxes": BoxLabelIndex(boxes, tuple(boxes_size) if boxes_size else KITTI_SIZE)}


def _fmt(v) -> str:
    if isinstance(v, float):
        return "nan" if math.isnan(v) else f"{v:.4f}"
    return str(v)


def metrics_markdown(title: str, rows: dict[str, dict], notes: list[str] | None = None) -> str:
    """A Markdown table: one row per input, one column per metric (timings left out)."""
    keys = []
    for r in rows.values():
        for k in r:
            if k not in keys and not k.startswith("_") and k not in ("seconds",):
                keys.append(k)
    lines = [f"# {title}", ""]
    lines += ["| input | " + " | ".join(keys) + " |", "|---|" + "---|" * len(keys)]
    for name, r in rows.items():
        lines.append(f"| {name} | " + " | ".join(_fmt(r.get(k, "")) for k in keys) + " |")
    if notes:
        lines += [""] + [f"- {n}" for n in notes]
    return "\n".join(lines) + "\n"


def _write(out: Path, doc: dict, md: str) -> None:
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(doc, indent=1, default=float) + "\n")
    out.with_suffix(".md").write_text(md)


def _protocol_notes(task) -> list[str]:
    if task.name == "depth":
        return [
            "Monodepth2 protocol: 1e-3 < gt < 80 m, Garg crop (fractions of 1242 x 375) "
            f"{'on' if task.crop == 'garg' else 'off'}, median scaling "
            f"{'on' if task.median_scaling else 'off'}, predictions clamped to [1e-3, 80]; "
            "ground truth = LiDAR depth_gt when the shards have it, else the dense depth",
        ]
    if task.name == "lane":
        return [
            "TuSimple LaneEval.bench, threshold 20 px x width / 1280 / cos(angle), 85% rule, "
            "run_time 0; accuracy / fp / fn are fractions"
        ]
    return ["COCOeval bbox: map = AP@[.5:.95], map50 = AP@.5, maxDets 100"]


# pretrain-task's parameters that set a TrainConfig field (what --resume compares)
PRETRAIN_FIELDS = {
    "shards": "shards",
    "task_name": "task",
    "steps": "max_steps",
    "batch_size": "batch_size",
    "lr": "lr",
    "split": "train_split",
    "flip": "flip",
    "seed": "seed",
    "device": "device",
    "quiet": "progress",
}


@task_commands.command("pretrain-task")
@click.argument("shards", type=click.Path(exists=True, file_okay=False))
@click.option("--task", "task_name", type=TASK, required=True, help=TASK_HELP)
@click.option(
    "--out",
    type=click.Path(file_okay=False),
    default=None,
    help="run folder for task.pt, log.json, metrics.json (default: runs/task-<task>)",
)
@click.option("--steps", type=click.IntRange(min=1), default=300, help="optimiser steps")
@click.option("--batch-size", type=click.IntRange(min=1), default=4, help="clean frames per step")
@click.option("--lr", type=float, default=1e-3, help="Adam learning rate (cosine decay to 0)")
@click.option("--task-kwargs", default=None, help=TASK_KWARGS_HELP)
@click.option("--boxes", type=click.Path(exists=True), default=None, help=BOXES_HELP)
@click.option("--boxes-image-size", type=SIZE, default=None, help=BOXES_SIZE_HELP)
@click.option("--split", default="train", help="split of SHARDS to train on (folder shards: all)")
@click.option(
    "--eval-split",
    default="test",
    help="split scored on its clean frames after training (skipped when absent)",
)
@click.option(
    "--limit", type=click.IntRange(min=1), default=None, help="use only the first N clean frames"
)
@click.option(
    "--eval-limit",
    type=click.IntRange(min=1),
    default=None,
    help="score only the first N frames of --eval-split",
)
@click.option("--flip/--no-flip", default=True, help="random horizontal flips (labels flipped)")
@click.option("--seed", type=int, default=0, help="seed of the data order, flips and init")
@device_option()
@THREADS
@click.option("--quiet", is_flag=True, help="no per-step log lines")
@click.option(
    "--resume", is_flag=True, help="continue the run in --out from its last.pt (as enhance train)"
)
@NPROC
def pretrain_task_cmd(
    shards,
    task_name,
    out,
    steps,
    batch_size,
    lr,
    task_kwargs,
    boxes,
    boxes_image_size,
    split,
    eval_split,
    limit,
    eval_limit,
    flip,
    seed,
    device,
    threads,
    quiet,
    resume,
    nproc,
):
    """Train a reference task network on the CLEAN images of SHARDS.

    The run is enhance train's (enhance.taskpretrain): the run folder holds its config.json,
    log.csv, loss.png and rotated last.pt / best.pt, --resume continues it exactly, --nproc
    trains it under DDP; at its end task.pt (the task checkpoint --task-checkpoint takes),
    log.json and the --eval-split metrics are written."""
    from click.core import ParameterSource

    from enhance.cli.enhancer import interrupt_hint
    from enhance.taskpretrain import log_rows, pretrain_config, trained_task
    from enhance.tasks import base as tbase
    from enhance.tasks.evaluate import evaluate_task
    from enhance.train import launch
    from runkit.clitypes import exit_interrupted
    from runkit.interrupt import Interrupted

    kwargs = json_object(task_kwargs, "--task-kwargs")
    ctx = _context(task_name, boxes, boxes_image_size)
    check_split(shards, split)
    device = resolve_device(device)
    if nproc == 1:
        set_threads(threads)
    run = Path(out) if out else Path("runs") / f"task-{task_name}"
    click_ctx = click.get_current_context()
    typed = tuple(
        field
        for param, field in PRETRAIN_FIELDS.items()
        if click_ctx.get_parameter_source(param)
        in (ParameterSource.COMMANDLINE, ParameterSource.ENVIRONMENT)
    )
    cfg = pretrain_config(
        shards,
        task_name,
        str(run),
        steps,
        batch_size,
        lr,
        kwargs,
        boxes,
        boxes_image_size,
        split,
        limit,
        flip,
        seed,
        device=device,
        progress=not quiet,
        explicit=typed,
    )
    try:
        launch(cfg, resume=resume, nproc=nproc, threads=threads)
    except KeyboardInterrupt as e:  # Ctrl-C, SIGTERM
        exit_interrupted(e, interrupt_hint(run, resume, isinstance(e, Interrupted)))
    task = trained_task(run)
    tbase.save_task(task, run / "task.pt")
    stored = json.loads((run / "config.json").read_text())
    engine_log = json.loads((run / "log.json").read_text())
    doc = {
        "task": task_name,
        "task_kwargs": task.kwargs,
        "shards": str(shards),
        "split": stored["train_split"],
        "n_clean_frames": stored["train_samples"],
        "steps": stored["max_steps"],
        "batch_size": stored["batch_size"],
        "lr": stored["lr"],
        "log": log_rows(run),
        "epochs": engine_log["epochs"],  # what a later --resume keeps of the log
    }
    atomic_write_text(run / "log.json", json.dumps(doc, indent=1) + "\n")
    task.to(device)
    try:
        test = tbase.TaskShardDataset(
            shards, task, eval_split, limit=eval_limit, clean_only=True, **ctx
        )
    except RUNTIME_ERRORS as e:  # no such split, or no labels there: skip the evaluation
        click.echo(f"no evaluation on {eval_split!r}: {e}", err=True)
        test = None
    if test is not None:
        res = evaluate_task(task, test, input="clean", device=device)
        rows = {"clean": res}
        _write(
            run / "metrics.json",
            {"task": task_name, "split": eval_split, "rows": rows},
            metrics_markdown(
                f"{task_name} task network on clean {eval_split} frames",
                rows,
                _protocol_notes(task),
            ),
        )
        click.echo(json.dumps({k: v for k, v in res.items() if not k.startswith("_")}))
    click.echo(f"wrote {run / 'task.pt'}", err=True)


def default_eval_task_out(
    task_name: str, split: str, task_checkpoint: str, enhancers: tuple[str, ...], data: Path
) -> Path:
    """``eval-task``'s JSON path without ``--out``: beside the first enhancer checkpoint (the
    run it evaluates), else beside the task checkpoint; ``eval-<task>-<split>.json`` (a real
    image folder: ``eval-<task>-<folder name>.json``).  Never the working directory."""
    where = Path(enhancers[0] if enhancers else task_checkpoint).resolve().parent
    tag = split if (data / "manifest.json").is_file() else data.resolve().name
    return where / f"eval-{task_name}-{tag}.json"


@task_commands.command("eval-task")
@click.argument("data", type=click.Path(exists=True, file_okay=False))
@click.option("--task", "task_name", type=TASK, required=True, help=TASK_HELP)
@click.option(
    "--task-checkpoint",
    type=click.Path(exists=True, dir_okay=False),
    required=True,
    help="task checkpoint (pretrain-task's task.pt) or a plain state dict of the architecture",
)
@click.option(
    "--task-kwargs",
    default=None,
    help=TASK_KWARGS_HELP + "; builds the architecture of a plain state dict",
)
@click.option(
    "--enhancer",
    "enhancers",
    multiple=True,
    type=click.Path(exists=True, dir_okay=False),
    help="enhancer checkpoint run before the task on the degraded input; repeatable, one row each",
)
@click.option(
    "--input",
    "inputs",
    multiple=True,
    type=click.Choice(["degraded", "clean"]),
    help="unenhanced rows to score; repeatable (default: degraded and clean for shards, "
    "degraded for a real-image folder)",
)
@click.option("--split", default="test", help="split of the shard folder (folder shards: all)")
@click.option(
    "--limit", type=click.IntRange(min=1), default=None, help="score only the first N samples"
)
@click.option("--batch-size", type=click.IntRange(min=1), default=1, help="images per forward")
@click.option("--boxes", type=click.Path(exists=True), default=None, help=BOXES_HELP)
@click.option("--boxes-image-size", type=SIZE, default=None, help=BOXES_SIZE_HELP)
@click.option(
    "--size",
    type=SIZE,
    default=None,
    help="WxH to resize the images of a real-image FOLDER to (default: their own size)",
)
@click.option(
    "--out",
    type=click.Path(dir_okay=False),
    default=None,
    help="JSON path, the Markdown table goes beside it as .md (default: "
    "eval-<task>-<split>.json beside the first --enhancer, else beside --task-checkpoint)",
)
@click.option(
    "--lane-json",
    type=click.Path(file_okay=False),
    default=None,
    help="lane task: also write TuSimple-format gt.json / pred_<row>.json into this folder",
)
@device_option()
@THREADS
def eval_task_cmd(
    data,
    task_name,
    task_checkpoint,
    task_kwargs,
    enhancers,
    inputs,
    split,
    limit,
    batch_size,
    boxes,
    boxes_image_size,
    size,
    out,
    lane_json,
    device,
    threads,
):
    """Task metrics on one split: one row per --input (default: the bad-weather and the clean
    images) plus one per --enhancer (the enhanced bad-weather images).

    Writes JSON + Markdown to --out, by default beside the checkpoint it evaluates (never the
    working directory): DIR/eval-<task>-<split>.json, DIR = the first --enhancer's folder, else
    the --task-checkpoint's folder."""
    from enhance.engine.checkpoint import load_enhancer
    from enhance.evaluate import inference_form
    from enhance.tasks import base as tbase
    from enhance.tasks.evaluate import evaluate_task

    kwargs = json_object(task_kwargs, "--task-kwargs")
    data = Path(data)
    shards = (data / "manifest.json").is_file()
    if shards:
        ctx = _context(task_name, boxes, boxes_image_size)
        check_split(data, split)
        inputs = inputs or ("degraded", "clean")
    elif task_name == "detection":
        if "clean" in inputs:
            raise click.UsageError(f"{data}: a real-image folder has no clean images")
        inputs = inputs or ("degraded",)
    else:
        raise RuntimeFailure(
            f"{data}: no manifest.json (not a shard folder; a real-image folder is for "
            "--task detection only)"
        )
    device = resolve_device(device)
    set_threads(threads)
    task = tbase.load_task(task_checkpoint, task_name, **kwargs)
    if shards:
        ds = tbase.TaskShardDataset(data, task, split, limit=limit, **ctx)
        kind = f"shards ({split} split)"
    else:
        from enhance.tasks.boxes import BoxFolderDataset

        ds = BoxFolderDataset(data, task.class_map, size, limit)
        kind = "real bad-weather folder (VOC boxes, no clean pair)"
    rows, raw = {}, {}
    keep = bool(lane_json) and task_name == "lane"
    for name in inputs:
        res = evaluate_task(task, ds, None, name, batch_size, device, keep_predictions=keep)
        if keep:
            raw[name] = (res.pop("_predictions"), res.pop("_labels"))
        rows[name] = res
        click.echo(f"{name}: {json.dumps(res)}", err=True)
    for path in enhancers:
        model, mname = load_enhancer(path, device)
        model = inference_form(model, device)  # as enhance eval runs it: fused, streamed
        label = f"{mname} ({Path(path).name})"
        if label in rows:  # two runs' best.pt: name the run folder too, so both rows stay
            label = f"{mname} ({Path(path).parent.name}/{Path(path).name})"
        if label in rows:
            label = f"{label} #{len(rows)}"
        res = evaluate_task(task, ds, model, "degraded", batch_size, device, keep_predictions=keep)
        if keep:
            raw[label] = (res.pop("_predictions"), res.pop("_labels"))
        rows[label] = res
        click.echo(f"{label}: {json.dumps(res)}", err=True)
    doc = {
        "task": task_name,
        "task_checkpoint": str(task_checkpoint),
        "task_kwargs": task.kwargs,
        "data": str(data),
        "kind": kind,
        "n": len(ds) if limit is None else min(len(ds), limit),
        "rows": rows,
        "main_metric": task.main_metric,
    }
    out = (
        Path(out)
        if out
        else default_eval_task_out(task_name, split, task_checkpoint, enhancers, data)
    )
    _write(
        out, doc, metrics_markdown(f"{task_name} on {data} ({kind})", rows, _protocol_notes(task))
    )
    if keep:
        write_lane_files(Path(lane_json), raw)
    click.echo(json.dumps(doc["rows"]))
    click.echo(f"wrote {out} and {out.with_suffix('.md')}", err=True)


def write_lane_files(folder: Path, raw: dict) -> None:
    """TuSimple-format ``gt.json`` and one ``pred_<input>.json`` per row (raw_file = index)."""
    from enhance.tasks import lane as tlane

    folder.mkdir(parents=True, exist_ok=True)
    gt_written = False
    for name, (preds, labels) in raw.items():
        rows_p, rows_g = [], []
        for p_batch, lab in zip(preds, labels, strict=True):
            for j, p in enumerate(p_batch):
                key = f"{lab['source'][j]}#{int(lab['index'][j])}"
                gt = tlane.gt_lane_list(lab["lanes"][j].numpy())
                hs = lab["h_samples"][j].tolist()
                width = int(lab["image_width"][j])  # px: the x of both files are at this width
                rows_g.append({"lanes": gt, "h_samples": hs, "raw_file": key, "image_width": width})
                rows_p.append(
                    {
                        "lanes": p["lanes"],
                        "h_samples": hs,
                        "raw_file": key,
                        "run_time": 0,
                        "image_width": width,
                    }
                )
        safe = "".join(c if c.isalnum() else "_" for c in name)
        tlane.write_tusimple_json(folder / f"pred_{safe}.json", rows_p)
        if not gt_written:
            tlane.write_tusimple_json(folder / "gt.json", rows_g)
            gt_written = True


@task_commands.command("lane-eval")
@click.argument("pred", type=click.Path(exists=True, dir_okay=False))
@click.argument("gt", type=click.Path(exists=True, dir_okay=False))
@click.option(
    "--pixel-thresh",
    type=click.FloatRange(min=0, min_open=True),
    default=None,
    show_default="20, TuSimple's (enhance.tasks.lane.PIXEL_THRESH)",
    help="lane point match threshold in px at 1280 px wide",
)
@click.option(
    "--image-width",
    type=click.IntRange(min=1),
    default=None,
    help="scale the threshold by WIDTH / 1280 (lanes at a resized width; default: the width "
    "the files record, as eval-task --lane-json writes them, else 1280)",
)
@click.option("--json", "as_json", is_flag=True, help="print the official JSON list")
def lane_eval_cmd(pred, gt, pixel_thresh, image_width, as_json):
    """TuSimple lane benchmark (official evaluate/lane.py) on PRED.json against GT.json."""
    from enhance.tasks import lane as tlane

    if pixel_thresh is None:
        pixel_thresh = tlane.PIXEL_THRESH
    width = tlane.scoring_width(pred, gt, image_width)  # ValueError: exit 1
    thresh = pixel_thresh * width / tlane.REFERENCE_WIDTH
    click.echo(f"lanes at {width} px wide: threshold {thresh:.3g} px", err=True)
    res = tlane.bench_one_submit(pred, gt, thresh)  # ValueError / KeyError: exit 1
    if as_json:
        click.echo(
            json.dumps(
                [
                    {"name": "Accuracy", "value": res["Accuracy"], "order": "desc"},
                    {"name": "FP", "value": res["FP"], "order": "asc"},
                    {"name": "FN", "value": res["FN"], "order": "desc"},  # sic, as the official
                ]
            )
        )
    else:
        for k in ("Accuracy", "FP", "FN"):
            click.echo(f"{k} {res[k]:.6f}")


def main() -> None:  # pragma: no cover - the task commands alone, as `enhance-task`
    task_commands(prog_name="enhance-task")
