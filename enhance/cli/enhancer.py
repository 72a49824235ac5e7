"""The enhancer commands: ``train``, ``eval``, ``cost``, ``export`` and ``apply``
(``enhance reproduce`` is a plugin from the paper package, see :mod:`enhance.cli.plugins`)."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import click
from click.core import ParameterSource

from enhance.cli.common import (
    LOSS,
    MODEL,
    NPROC,
    QUIET,
    SIZE,
    TASK,
    THREADS,
    amp_option,
    check_split,
    device_option,
    json_object,
    model_args,
)
from enhance.engine.config import DEFAULT_BETA, OPTION_NAMES, TaskOptions, TrainConfig, defaults
from enhance.threads import set_threads
from runkit.clitypes import RuntimeFailure, exit_interrupted
from runkit.interrupt import Interrupted

POSITIVE = click.FloatRange(min=0.0, min_open=True)
TRAIN = defaults()  # TrainConfig's defaults: the defaults of enhance train's options

TASK_OPTIONS = ("task", "task_checkpoint", "task_kwargs", "alpha", "beta", "no_fie", "boxes")


def _task_options(kw: dict, resume: bool):
    """Pop the --task options from ``kw``: a TaskOptions, or None without --task (plain
    training, or a resume: that continues whatever the run stored, task-driven or not)."""
    t = {k: kw.pop(k) for k in TASK_OPTIONS}
    init = kw.pop("init_checkpoint")
    boxes_size = kw.pop("boxes_image_size")
    if t["task"] is not None and kw.get("online"):
        raise click.UsageError(
            "--online renders weather for plain training; task-driven training (--task) reads "
            "the stored pairs with their labels"
        )
    if t["task"] is None:
        if any(t[k] is not None for k in TASK_OPTIONS[1:-2]) or t["no_fie"] or init or boxes_size:
            raise click.UsageError(
                "--task-checkpoint/--task-kwargs/--alpha/--beta/--no-fie/--init/"
                "--boxes-image-size need --task"
            )
        return None
    if t["task_checkpoint"] is None and not resume:
        raise click.UsageError("--task needs --task-checkpoint (enhance pretrain-task writes one)")
    return TaskOptions(
        task=t["task"],
        task_checkpoint=t["task_checkpoint"] or "",
        alpha=t["alpha"],
        beta=DEFAULT_BETA if t["beta"] is None else t["beta"],
        use_fie=not t["no_fie"],
        task_kwargs=json_object(t["task_kwargs"], "--task-kwargs"),
        boxes=t["boxes"],
        boxes_image_size=boxes_size,
        init=init,
    )


def typed_fields(ctx: click.Context) -> tuple[str, ...]:
    """The TrainConfig fields set by what was typed (not by a default): SHARDS and every option
    given on the command line or through the environment.  An option sets the field
    ``engine.config.OPTION_NAMES`` names it for, else the field of its own name."""
    field_of = {opt: name for name, opt in OPTION_NAMES.items()}
    fields = {f.name for f in dataclasses.fields(TrainConfig)}
    typed = []
    for param in ctx.command.params:
        source = ctx.get_parameter_source(param.name)
        if source not in (ParameterSource.COMMANDLINE, ParameterSource.ENVIRONMENT):
            continue
        flag = param.human_readable_name if isinstance(param, click.Argument) else param.opts[0]
        field = field_of.get(flag, param.name)
        if field in fields:
            typed.append(field)
        if field == "milestones":  # the option sets the unit too
            typed.append("milestone_unit")
    return tuple(typed)


def parse_milestones(text: str) -> tuple[tuple[int, ...], str]:
    """``--milestones``: "30,50,80" (epochs) or "30%,50%,80%" (percent of the run's steps)
    -> (milestones, TrainConfig.milestone_unit)."""
    items = [x.strip() for x in text.split(",") if x.strip()]
    percent = [x.endswith("%") for x in items]
    if any(percent) and not all(percent):
        raise click.BadParameter(
            f"{text!r} mixes epochs and percents; give all as epochs or all with %",
            param_hint="--milestones",
        )
    try:
        ms = tuple(int(x.rstrip("%")) for x in items)
    except ValueError as e:
        raise click.BadParameter(
            f"not a comma-separated list of epochs or percents: {e}", param_hint="--milestones"
        ) from e
    if any(percent) and not all(0 < m < 100 for m in ms):
        raise click.BadParameter(
            f"{text!r}: percents of the run lie strictly between 0 and 100",
            param_hint="--milestones",
        )
    return ms, "percent" if any(percent) else "epoch"


@click.command()
@click.argument("shards", type=click.Path(exists=True, file_okay=False))
@click.option(
    "--model", type=MODEL, default=TRAIN["model"], help="enhancer (enhance.models registry)"
)
@click.option(
    "--model-arg",
    "model_args_",
    multiple=True,
    help="KEY=VALUE model keyword, VALUE as JSON (e.g. stages=1); repeatable",
)
@click.option("--out", default=None, help="run folder (default: runs/<model>)")
@click.option(
    "--split",
    "train_split",
    default=TRAIN["train_split"],
    help="split of SHARDS to train on (folder shards: all; `weathergen inspect` lists them)",
)
@click.option(
    "--val-split",
    default=TRAIN["val_split"],
    help="split scored each epoch by --val-samples (folder shards: all)",
)
@click.option("--epochs", type=click.IntRange(min=1), default=TRAIN["epochs"], help="epochs in all")
@click.option(
    "--milestones",
    default=",".join(map(str, TRAIN["milestones"])),
    help="epochs at which the lr is multiplied, or percent of the run's steps (30%,50%,80%: "
    "of min(epochs x batches, --max-steps), for a run stopped by --max-steps)",
)
@click.option(
    "--lr-gamma", type=POSITIVE, default=TRAIN["lr_gamma"], help="lr factor at each milestone"
)
@click.option(
    "--lr",
    type=POSITIVE,
    default=TRAIN["lr"],
    show_default="the model's ModelInfo.default_lr",
    help="Adam learning rate",
)
@click.option(
    "--batch-size",
    type=click.IntRange(min=1),
    default=TRAIN["batch_size"],
    help="pairs per step (the global batch with --nproc)",
)
@click.option(
    "--crop",
    type=click.IntRange(min=0),
    default=TRAIN["crop"],
    help="random N x N crop in px (--task lane: N rows of the full width); 0 = full frames",
)
@click.option("--no-flip", is_flag=True, help="no random horizontal flips")
@click.option(
    "--loss", type=LOSS, default=TRAIN["loss"], help="training loss; auto = the model's own"
)
@click.option(
    "--max-steps",
    type=click.IntRange(min=1),
    default=TRAIN["max_steps"],
    help="stop after this many steps in all (default: run all epochs)",
)
@click.option(
    "--max-time",
    type=click.FloatRange(min=0, min_open=True),
    default=TRAIN["max_time"],
    help="stop after this many seconds of this invocation (default: no limit)",
)
@device_option()
@amp_option()
@click.option(
    "--channels-last/--no-channels-last",
    default=TRAIN["channels_last"],
    help="memory format (default: channels_last)",
)
@click.option(
    "--workers",
    type=click.IntRange(min=-1),
    default=TRAIN["workers"],
    help="DataLoader workers; -1 = 0 on CPU, 4 on CUDA",
)
@click.option(
    "--seed",
    type=click.IntRange(min=0),
    default=TRAIN["seed"],
    help="seed of the init, data order and crops",
)
@click.option(
    "--save-every",
    type=click.IntRange(min=0),
    default=TRAIN["save_every"],
    help="also save last.pt every N steps (0 = at epoch ends only)",
)
@click.option(
    "--val-samples",
    type=click.IntRange(min=0),
    default=TRAIN["val_samples"],
    help="pairs of --val-split scored per epoch (0 = none; best.pt then by loss)",
)
@click.option(
    "--grad-clip",
    type=click.FloatRange(min=0, min_open=True),
    default=TRAIN["grad_clip"],
    help="clip the gradient norm to this (default: no clipping)",
)
@click.option(
    "--memory-budget",
    type=POSITIVE,
    default=TRAIN["memory_budget"],
    help="GB (GiB) the process's peak memory may reach (default: what it holds + 90% of the "
    "memory available); a step over it trains in micro-batches / checkpointed",
)
@click.option(
    "--no-auto-fit",
    is_flag=True,
    help="a step over the memory budget is an error naming the options that fit, instead of "
    "micro-batches / checkpointing",
)
@click.option(
    "--online",
    is_flag=True,
    help="render new weather on the fly from the split's clean frames + depth (the shards' "
    "sampling ranges; new draws every epoch, nothing written) instead of its stored pairs",
)
@THREADS
@click.option("--resume", is_flag=True, help="continue the run in --out from its last.pt")
@click.option("--quiet", is_flag=True, help="no progress bar")
@NPROC
@click.option(
    "--task",
    type=TASK,
    default=None,
    help="task-driven training: L_R + alpha L_HT + beta L_FI with this frozen task network "
    "(from the enhance.tasks registry)",
)
@click.option(
    "--task-checkpoint",
    type=click.Path(exists=True, dir_okay=False),
    default=None,
    help="the task network (enhance pretrain-task's task.pt or a plain state dict)",
)
@click.option("--task-kwargs", default=None, help="JSON object of keyword arguments of the task")
@click.option(
    "--alpha",
    type=float,
    default=None,
    help="L_HT weight (default: the task's paper value: depth 0.05, lane 0.01, detection 0.002)",
)
@click.option("--beta", type=float, default=None, help=f"L_FI weight (default {DEFAULT_BETA:g})")
@click.option("--no-fie", is_flag=True, help="task-driven without the FIE / L_FI")
@click.option(
    "--boxes",
    type=click.Path(exists=True),
    default=None,
    help="detection labels: KITTI label_2 folder, VOC XML folder or COCO JSON",
)
@click.option(
    "--boxes-image-size",
    type=SIZE,
    default=None,
    help="WxH the KITTI label_2 boxes refer to (default: KITTI's 1242x375)",
)
@click.option(
    "--init",
    "init_checkpoint",
    type=click.Path(exists=True, dir_okay=False),
    default=None,
    help="task-driven: start the enhancer from this checkpoint's weights",
)
def train(
    shards,
    model,
    model_args_,
    out,
    milestones,
    no_flip,
    no_auto_fit,
    threads,
    resume,
    quiet,
    nproc,
    **kw,
):
    """Train a model on the train split of a shard folder (the paper's recipe by default).

    With --task: task-driven training against a frozen task network (enhance.taskdriven).
    A run folder that already holds a run needs --resume (or another --out); --resume
    continues the run as stored, task-driven or not, without its --task options."""
    out = out or f"runs/{model}"
    task_opts = _task_options(kw, resume)
    ms, unit = parse_milestones(milestones)
    if not resume:  # a resumed run keeps its stored splits
        check_split(shards, kw["train_split"], "--split")
        if kw["val_samples"]:
            check_split(shards, kw["val_split"], "--val-split")

    from enhance.train import launch

    if nproc == 1:
        set_threads(threads)
    cfg = TrainConfig(
        shards=shards,
        model=model,
        model_kwargs=model_args(model_args_),
        out=out,
        milestones=ms,
        milestone_unit=unit,
        flip=not no_flip,
        auto_fit=not no_auto_fit,
        crop=kw.pop("crop"),
        progress=not quiet,
        task=task_opts,
        explicit=typed_fields(click.get_current_context()),
        **kw,
    )
    # library errors (FileExistsError without --resume, NonFiniteLoss, ShardError...): exit 1
    try:
        summary = launch(cfg, resume=resume, nproc=nproc, threads=threads)
    except KeyboardInterrupt as e:  # Ctrl-C, SIGTERM
        exit_interrupted(e, interrupt_hint(Path(out), resume, isinstance(e, Interrupted)))
    if summary.get("rank", 0) != 0:
        return  # under torchrun only rank 0 reports
    click.echo(
        f"trained {summary['model']}: {summary['steps']} steps, {summary['epochs_done']} epochs, "
        f"stopped on {summary['stopped']}, loss {summary['first_loss']:.4f} -> "
        f"{summary['final_loss']:.4f} ({summary['loss']}), {summary['seconds']:.1f} s; "
        f"run folder {summary['run_dir']}: last.pt step {summary['steps']}, best.pt step "
        f"{summary['best_step']} ({summary['best_by']} {summary['best_metric']:.4g})"
    )


def interrupt_hint(out: Path, resume: bool, finished_step: bool) -> str:
    """What an interrupted ``enhance train`` tells the user, true to what is on disk now: the
    checkpoint to continue from, or that none was saved (stopped before its first step ended,
    so the same command, without ``--resume``, starts the run afresh: ``--resume`` with no
    checkpoint is an error)."""
    from enhance.engine.checkpoint import previous_path

    last = out / "last.pt"
    if last.is_file() or previous_path(last).is_file():
        saved = "holds the last finished step" if finished_step else "stays as saved"
        again = "the same command" if resume else "the same command and --resume"
        return f"{last} {saved}; continue with {again}"
    again = "the same command without --resume" if resume else "the same command again"
    return f"stopped before the first checkpoint, no {last} was saved; run {again} to start afresh"


def default_eval_out(checkpoint: str, split: str) -> Path:
    """``enhance eval``'s folder without ``--out``: ``<checkpoint's folder>/eval-<split>``."""
    return Path(checkpoint).resolve().parent / f"eval-{split}"


@click.command(name="eval")
@click.argument("shards", nargs=-1, required=True, type=click.Path(exists=True, file_okay=False))
@click.option(
    "--checkpoint",
    required=True,
    type=click.Path(exists=True, dir_okay=False),
    help="enhancer checkpoint (a run's best.pt or last.pt)",
)
@click.option(
    "--out",
    default=None,
    help="folder for eval.json / eval.md / images (default: eval-<split> beside the checkpoint)",
)
@click.option("--split", default="test", help="split of each shard folder (folder shards: all)")
@device_option()
@amp_option()
@click.option(
    "--limit", type=click.IntRange(min=1), default=None, help="score only the first N pairs"
)
@click.option(
    "--save-images", type=click.IntRange(min=0), default=0, help="side-by-side PNGs to write"
)
@THREADS
@QUIET
def eval_cmd(shards, checkpoint, out, split, device, amp, limit, save_images, threads, quiet):
    """PSNR / SSIM of a checkpoint and of the bad-weather input on one split (test by default).

    Writes eval.json and eval.md (and --save-images PNGs) into --out, by default the folder
    eval-<split> beside the checkpoint (runs/M/best.pt -> runs/M/eval-test/)."""
    for s in shards:
        check_split(s, split)
    from enhance.evaluate import evaluate_checkpoint, format_markdown

    set_threads(threads)
    out_dir = Path(out) if out else default_eval_out(checkpoint, split)
    doc = evaluate_checkpoint(
        list(shards),
        checkpoint,
        out=out_dir,
        split=split,
        device=device,
        amp=amp,
        limit=limit,
        save_images=save_images,
        progress=not quiet,
    )
    click.echo(format_markdown(doc["results"]), nl=False)
    click.echo(f"wrote eval.json and eval.md to {doc.get('out', out_dir)}")


@click.command()
@click.option("--model", "models", type=MODEL, multiple=True, help="model (repeatable)")
@click.option(
    "--all", "all_models", is_flag=True, help="every registered model (also without --model)"
)
@click.option("--size", type=SIZE, default="1024x512", help="input WIDTHxHEIGHT")
@click.option(
    "--format", "fmt", type=click.Choice(["md", "json"]), default="md", help="output format"
)
def cost(models, all_models, size, fmt):
    """Parameters and MACs (Table 4's thop convention) next to the paper's Table 4."""
    from enhance.cost import TABLE4, format_table4, table4_rows
    from enhance.models import build, list_models

    if all_models or not models:
        models = [m for m in TABLE4 if m in list_models()] + [
            m for m in list_models() if m not in TABLE4
        ]
    rows = table4_rows({m: build(m) for m in models}, size)
    for r in rows:
        r["size"] = list(size)
    if fmt == "json":
        click.echo(json.dumps(rows, indent=1))
    else:
        click.echo(format_table4(rows, size))


@click.command()
@click.option(
    "--checkpoint",
    required=True,
    type=click.Path(exists=True, dir_okay=False),
    help="enhancer checkpoint to export",
)
@click.option(
    "--format",
    "fmt",
    type=click.Choice(["onnx", "openvino", "torchscript"]),
    default="onnx",
    help="file format (openvino: OpenVINO IR NAME.xml + NAME.bin, the optional [openvino] extra)",
)
@click.option(
    "--out",
    default=None,
    help="output file (default: the checkpoint's name, .onnx / .xml / .ts)",
)
@click.option("--size", type=SIZE, default="256x128", help="example input WIDTHxHEIGHT")
@click.option("--no-check", is_flag=True, help="skip the comparison with PyTorch")
@click.option("--static", is_flag=True, help="ONNX / OpenVINO: fixed input shape (faster export)")
@click.option(
    "--exporter",
    type=click.Choice(["dynamo", "legacy"]),
    default="dynamo",
    help="ONNX exporter of torch.onnx (OpenVINO IR: of the ONNX file it is converted from)",
)
def export(checkpoint, fmt, out, size, no_check, static, exporter):
    """Export a checkpoint to ONNX, OpenVINO IR or TorchScript and compare it with PyTorch.

    The export runs on the CPU.  The file is run on random inputs and compared with PyTorch
    float32 (contiguous and channels_last) and a float64 copy of the model; on a failed check
    it is kept as NAME.mismatch.EXT instead of the requested name and the exit status is 1."""
    from enhance.inference.export import export_checkpoint

    res = export_checkpoint(
        checkpoint, fmt, out, size, not no_check, dynamic=not static, exporter=exporter
    )
    if "verdict" not in res:
        click.echo(f"wrote {res['path']} ({res['model']}, {fmt}; not checked)")
        return
    runtime = {"onnx": "onnxruntime", "openvino": "OpenVINO"}.get(fmt, "torch.jit")
    numbers = (
        f"{runtime} vs PyTorch max |diff| {res['max_abs_diff']:.2e}, vs float64 "
        f"{res['runtime_vs_fp64']:.2e}; PyTorch float32 vs float64 {res['torch_vs_fp64']:.2e} "
        f"(tolerance {res['atol']:.0e}): {res['verdict']}"
    )
    lo, hi = res["fp64_output_range"]
    fp32 = (
        f"PyTorch's own float32 rounding moves this model's output by {res['torch_vs_fp64']:.2e}"
        f" (contiguous vs channels_last {res['torch_channels_last_vs_contiguous']:.2e}; float64"
        f" output range [{lo:.3g}, {hi:.3g}] for inputs in [0, 1]), so no float32 runtime can"
        f" match it to {res['atol']:.0e}; {runtime} is about as close to the float64 output"
        " as PyTorch"
    )
    if res["ok"]:
        click.echo(f"wrote {res['path']} ({res['model']}, {fmt}); {numbers}")
        if res["verdict"] != "OK":
            click.echo(f"note: {fp32}.")
        return
    click.echo(f"{res['model']}, {fmt}: {numbers}", err=True)
    if res["verdict"] == "ILL-CONDITIONED":
        click.echo(f"the model is ill-conditioned in float32: {fp32}.", err=True)
    stale = (
        " (the file already there is left as it was)"
        if Path(res["requested_path"]).exists()
        else ""
    )
    raise RuntimeFailure(
        f"not written to {res['requested_path']}{stale}; the file is kept as {res['path']} "
        "(--no-check writes it without the check)"
    )


@click.command(name="apply")
@click.argument("source", metavar="INPUT", type=click.Path(exists=True))
@click.option(
    "--checkpoint",
    required=True,
    type=click.Path(exists=True, dir_okay=False),
    help="enhancer checkpoint, or an exported .onnx / OpenVINO .xml file",
)
@click.option("--out", required=True, type=click.Path(file_okay=False), help="output folder")
@click.option(
    "--tile", type=click.IntRange(min=0), default=0, help="tile size in px; 0 = whole frame"
)
@click.option(
    "--tile-overlap", type=click.IntRange(min=0), default=32, help="halo of each tile in px"
)
@click.option(
    "--stream-rows",
    type=click.IntRange(min=0),
    default=None,
    show_default="16 on the CPU for ours / PReNet and frames >= 768 px wide, else 0",
    help="torch backend: rows per strip of row-streamed inference (exact; memory grows with "
    "the width, not the area); 0 = whole frames",
)
@click.option(
    "--backend",
    type=click.Choice(["auto", "torch", "onnxruntime", "openvino"]),
    default="auto",
    help="auto = onnxruntime for a .onnx file, openvino for an OpenVINO IR .xml, else torch "
    "(openvino: CPU, the optional [openvino] extra)",
)
@device_option()
@amp_option("torch autocast precision (fp16 needs CUDA)")
@click.option("--recursive", is_flag=True, help="folder INPUT: also its sub-folders")
@click.option("--video-out", is_flag=True, help="video INPUT: OUT/<stem>.mkv, not PNG frames")
@click.option(
    "--bit-depth", type=click.Choice(["8", "16"]), default="8", help="bits per PNG channel"
)
@click.option("--overwrite", is_flag=True, help="redo existing outputs (default: keep them)")
@click.option(
    "--on-error",
    type=click.Choice(["error", "skip"]),
    default="error",
    help="skip = list unreadable inputs in OUT/skipped.json and go on",
)
@click.option(
    "--memory-budget",
    type=POSITIVE,
    default=None,
    help="GB (GiB) a frame's peak may reach (default: what the process holds + 90% of the "
    "memory available, checked for frames over 1 megapixel); a frame over it runs in the "
    "largest tiles that fit",
)
@THREADS
@click.option("--quiet", is_flag=True, help="no progress bar")
def apply_cmd(
    source, checkpoint, out, tile, tile_overlap, stream_rows, backend, device, amp, threads, **kw
):
    """Enhance real frames (image folder, image or video) at their original size.

    Writes lossless PNGs OUT/<relative name>.png (a video: OUT/<stem>/000000.png ..., or with
    --video-out OUT/<stem>.mkv, FFV1 at the source fps).  Existing outputs are kept, so a rerun
    resumes.  --tile N: N x N tiles with a --tile-overlap halo (cropped; approximate where the
    receptive field is wider than the halo).  --stream-rows: the torch backend runs each frame
    in strips of rows, every layer keeping only the rows the next still reads (exact, bounded
    memory at any frame size; see enhance/inference/stream.py).  --backend auto:
    onnxruntime for a .onnx file, openvino for a .xml IR, else torch; --backend openvino runs a
    checkpoint, an .onnx or an IR with OpenVINO's CPU plugin (float32, --threads threads).
    --on-error skip: unreadable inputs are listed in OUT/skipped.json and the run goes on.  See
    enhance/inference/apply.py."""

    from enhance.inference.apply import (
        SKIPPED_JSON,
        ApplyOptions,
        FrameError,
        apply,
        format_summary,
    )
    from enhance.inference.frame import load_runner

    threads = set_threads(threads)
    bits, quiet = int(kw.pop("bit_depth")), kw.pop("quiet")
    opts = ApplyOptions(tile=tile, overlap=tile_overlap, bit_depth=bits, progress=not quiet, **kw)
    runner, info = load_runner(checkpoint, backend, device, amp, threads, stream_rows=stream_rows)
    if stream_rows and info.get("stream_note"):
        click.echo(f"warning: --stream-rows {stream_rows}: {info['stream_note']}", err=True)
    try:
        summary = apply(runner, source, out, opts, warn=lambda m: click.echo(m, err=True))
    except FrameError as e:
        raise FrameError(
            e.file, f"{e.reason} (--on-error skip lists such inputs in {SKIPPED_JSON} and goes on)"
        ) from None
    click.echo(format_summary(summary))


COMMANDS = (train, eval_cmd, cost, export, apply_cmd)
