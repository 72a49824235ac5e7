"""Click commands of the task side: ``pretrain-task``, ``eval-task``, ``lane-eval``.

They are defined on the group ``task_commands``; attach them to the main CLI with
``for c in task_commands.commands.values(): main.add_command(c)`` (or ``main.add_command(
task_commands)`` for a ``task`` sub-group).

* ``pretrain-task SHARDS --task depth|lane|detection --out RUN``: trains the task network on the
  clean frames of the train split (each clean frame once per epoch, random flips); detection needs
  ``--boxes`` (KITTI label_2 folder, VOC XML folder or COCO JSON).  Writes ``RUN/task.pt`` (task
  checkpoint, ``torch.load(weights_only=True)``), ``RUN/log.json`` and, when a test split exists,
  ``RUN/metrics.json`` / ``.md`` (clean test frames).
* ``eval-task SHARDS|FOLDER --task T --task-checkpoint T.pt [--input degraded|clean]...
  [--enhancer CKPT]...``: task metrics on the test split, one row per input / enhancer, to JSON and
  Markdown.  ``--task-checkpoint`` takes a task checkpoint or a plain state dict of the
  architecture (``--task-kwargs`` JSON builds it).  A FOLDER of real images with VOC XML (RID) is
  an evaluation-only detection set (degraded input only).
* ``lane-eval PRED.json GT.json``: TuSimple's official benchmark on its JSON-lines files.
"""

from __future__ import annotations

import json
import math
import sys
from pathlib import Path

import click
import torch

from enhance.tasks import base as tbase
from enhance.tasks import lane as tlane
from enhance.threads import set_threads

TASKS = ("depth", "lane", "detection")


@click.group(name="task")
def task_commands() -> None:
    """Task networks: pre-training, evaluation, TuSimple lane benchmark."""


def _kwargs(text: str | None) -> dict:
    if not text:
        return {}
    try:
        kw = json.loads(text)
    except json.JSONDecodeError as e:
        raise click.BadParameter(f"not JSON: {e}", param_hint="--task-kwargs") from e
    if not isinstance(kw, dict):
        raise click.BadParameter("must be a JSON object", param_hint="--task-kwargs")
    return kw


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


@task_commands.command("pretrain-task")
@click.argument("shards", type=click.Path(exists=True, file_okay=False))
@click.option("--task", "task_name", type=click.Choice(TASKS), required=True)
@click.option("--out", type=click.Path(file_okay=False), required=True, help="run folder")
@click.option("--steps", type=int, default=300, show_default=True)
@click.option("--batch-size", type=int, default=4, show_default=True)
@click.option("--lr", type=float, default=1e-3, show_default=True)
@click.option("--task-kwargs", default=None, help="JSON keyword arguments of the task")
@click.option("--boxes", type=click.Path(exists=True), default=None, help="detection labels")
@click.option("--boxes-image-size", type=int, nargs=2, default=None, help="W H of KITTI labels")
@click.option("--split", default="train", show_default=True)
@click.option("--eval-split", default="test", show_default=True)
@click.option("--limit", type=int, default=None, help="use only the first N clean frames")
@click.option("--eval-limit", type=int, default=None)
@click.option("--flip/--no-flip", default=True, show_default=True)
@click.option("--seed", type=int, default=0, show_default=True)
@click.option("--device", default="cpu", show_default=True)
@click.option("--threads", type=int, default=None, help="torch CPU threads")
@click.option("--quiet", is_flag=True)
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
):
    """Train a reference task network on the CLEAN images of SHARDS."""
    from enhance.taskdriven import evaluate_task, pretrain_task

    set_threads(threads)
    torch.manual_seed(seed)
    task = tbase.build_task(task_name, **_kwargs(task_kwargs))
    ctx = _context(task_name, boxes, boxes_image_size)
    ds = tbase.TaskShardDataset(
        shards, task, split, limit=limit, flip=flip, seed=seed, clean_only=True, **ctx
    )
    run = Path(out)
    run.mkdir(parents=True, exist_ok=True)

    def show(row):
        if not quiet:
            click.echo(
                f"step {row['step']:5d}  loss {row['loss']:.4f}  lr {row['lr']:.2e}  "
                f"{row['elapsed_s']:.1f}s",
                err=True,
            )

    log = pretrain_task(task, ds, steps, batch_size, lr, device, seed, progress=show)
    tbase.save_task(task, run / "task.pt")
    doc = {
        "task": task_name,
        "task_kwargs": task.kwargs,
        "shards": str(shards),
        "split": split,
        "n_clean_frames": len(ds),
        "steps": steps,
        "batch_size": batch_size,
        "lr": lr,
        "log": log,
    }
    (run / "log.json").write_text(json.dumps(doc, indent=1) + "\n")
    try:
        test = tbase.TaskShardDataset(
            shards, task, eval_split, limit=eval_limit, clean_only=True, **ctx
        )
    except Exception as e:  # noqa: BLE001 - no test split: skip the evaluation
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


@task_commands.command("eval-task")
@click.argument("data", type=click.Path(exists=True, file_okay=False))
@click.option("--task", "task_name", type=click.Choice(TASKS), required=True)
@click.option("--task-checkpoint", type=click.Path(exists=True, dir_okay=False), required=True)
@click.option("--task-kwargs", default=None, help="JSON kwargs (plain state dicts)")
@click.option(
    "--enhancer", "enhancers", multiple=True, type=click.Path(exists=True, dir_okay=False)
)
@click.option("--input", "inputs", multiple=True, type=click.Choice(["degraded", "clean"]))
@click.option("--split", default="test", show_default=True)
@click.option("--limit", type=int, default=None)
@click.option("--batch-size", type=int, default=1, show_default=True)
@click.option("--boxes", type=click.Path(exists=True), default=None)
@click.option("--boxes-image-size", type=int, nargs=2, default=None)
@click.option("--size", type=int, nargs=2, default=None, help="W H to resize folder images")
@click.option("--out", type=click.Path(dir_okay=False), default=None, help="JSON path (+ .md)")
@click.option(
    "--lane-json",
    type=click.Path(file_okay=False),
    default=None,
    help="also write TuSimple-format gt.json / pred_<input>.json here",
)
@click.option("--device", default="cpu", show_default=True)
@click.option("--threads", type=int, default=None)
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
    """Task metrics on the test split for bad-weather / clean input and for each enhancer."""
    from enhance.taskdriven import evaluate_task, load_enhancer

    set_threads(threads)
    task = tbase.load_task(task_checkpoint, task_name, **_kwargs(task_kwargs))
    data = Path(data)
    if (data / "manifest.json").is_file():
        ds = tbase.TaskShardDataset(
            data, task, split, limit=limit, **_context(task_name, boxes, boxes_image_size)
        )
        kind = f"shards ({split} split)"
        if not inputs and not enhancers:
            inputs = ("degraded", "clean")
    elif task_name == "detection":
        from enhance.tasks.boxes import BoxFolderDataset

        ds = BoxFolderDataset(data, task.class_map, size, limit)
        kind = "real bad-weather folder (VOC boxes, no clean pair)"
        if "clean" in inputs:
            raise click.UsageError(f"{data}: a real-image folder has no clean images")
        if not inputs and not enhancers:
            inputs = ("degraded",)
    else:
        raise click.UsageError(f"{data}: no manifest.json (not a shard folder)")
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
        label = f"{mname} ({Path(path).name})"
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
    out = Path(out) if out else Path(f"eval-{task_name}.json")
    _write(
        out, doc, metrics_markdown(f"{task_name} on {data} ({kind})", rows, _protocol_notes(task))
    )
    if lane_json and task_name == "lane":
        write_lane_files(Path(lane_json), raw)
    click.echo(json.dumps(doc["rows"]))
    click.echo(f"wrote {out} and {out.with_suffix('.md')}", err=True)


def write_lane_files(folder: Path, raw: dict) -> None:
    """TuSimple-format ``gt.json`` and one ``pred_<input>.json`` per row (raw_file = index)."""
    folder.mkdir(parents=True, exist_ok=True)
    gt_written = False
    for name, (preds, labels) in raw.items():
        rows_p, rows_g = [], []
        for p_batch, lab in zip(preds, labels, strict=True):
            for j, p in enumerate(p_batch):
                key = f"{lab['source'][j]}#{int(lab['index'][j])}"
                gt = tlane.gt_lane_list(lab["lanes"][j].numpy())
                hs = lab["h_samples"][j].tolist()
                rows_g.append({"lanes": gt, "h_samples": hs, "raw_file": key})
                rows_p.append(
                    {"lanes": p["lanes"], "h_samples": hs, "raw_file": key, "run_time": 0}
                )
        safe = "".join(c if c.isalnum() else "_" for c in name)
        tlane.write_tusimple_json(folder / f"pred_{safe}.json", rows_p)
        if not gt_written:
            tlane.write_tusimple_json(folder / "gt.json", rows_g)
            gt_written = True


@task_commands.command("lane-eval")
@click.argument("pred", type=click.Path(exists=True, dir_okay=False))
@click.argument("gt", type=click.Path(exists=True, dir_okay=False))
@click.option("--pixel-thresh", type=float, default=tlane.PIXEL_THRESH, show_default=True)
@click.option(
    "--image-width",
    type=int,
    default=None,
    help="scale the threshold by WIDTH / 1280 (lanes at a resized width)",
)
@click.option("--json", "as_json", is_flag=True, help="print the official JSON list")
def lane_eval_cmd(pred, gt, pixel_thresh, image_width, as_json):
    """TuSimple lane benchmark (official evaluate/lane.py) on PRED.json against GT.json."""
    thresh = pixel_thresh * (image_width / tlane.REFERENCE_WIDTH if image_width else 1.0)
    try:
        res = tlane.bench_one_submit(pred, gt, thresh)
    except (ValueError, KeyError) as e:
        raise click.ClickException(str(e)) from e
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


def main() -> None:  # pragma: no cover - python -m enhance.task_cli
    task_commands(prog_name="enhance-task")


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
