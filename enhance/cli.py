"""Command line: ``enhance train | eval | cost | export | reproduce``."""

from __future__ import annotations

import json
import sys

import click

from enhance.threads import passive_wait_policy, set_threads

passive_wait_policy()  # before torch is imported


def _size(text: str) -> tuple[int, int]:
    try:
        w, h = (int(x) for x in text.lower().split("x"))
    except ValueError as e:
        raise click.BadParameter(f"expected WIDTHxHEIGHT such as 1024x512, got {text!r}") from e
    if w < 8 or h < 8:
        raise click.BadParameter("size must be at least 8x8")
    return w, h


def _model_args(items: tuple[str, ...]) -> dict:
    out = {}
    for item in items:
        if "=" not in item:
            raise click.BadParameter(f"--model-arg expects KEY=VALUE, got {item!r}")
        k, v = item.split("=", 1)
        try:
            out[k] = json.loads(v)
        except json.JSONDecodeError:
            out[k] = v
    return out


def _task_options(kw: dict, resume: bool, out: str):
    """Pop the --task options from ``kw``: a TaskOptions, or None for plain training (also when
    resuming a task-driven run without --task: its stored options are used)."""
    keys = ("task", "task_checkpoint", "task_kwargs", "alpha", "beta", "no_fie", "boxes")
    t = {k: kw.pop(k) for k in keys}
    init = kw.pop("init_checkpoint")
    from enhance.taskdriven import DEFAULT_BETA, TaskOptions, is_task_driven_run

    if t["task"] is None:
        if resume and is_task_driven_run(out):
            return TaskOptions(task="", task_checkpoint="")  # replaced by the stored options
        if any(t[k] is not None for k in keys[1:-2]) or t["no_fie"] or init:
            raise click.UsageError("--task-checkpoint/--alpha/--beta/--no-fie/--init need --task")
        return None
    if t["task_checkpoint"] is None and not resume:
        raise click.UsageError("--task needs --task-checkpoint (enhance pretrain-task writes one)")
    try:
        task_kwargs = json.loads(t["task_kwargs"]) if t["task_kwargs"] else {}
    except json.JSONDecodeError as e:
        raise click.BadParameter(f"not JSON: {e}", param_hint="--task-kwargs") from e
    return TaskOptions(
        task=t["task"],
        task_checkpoint=t["task_checkpoint"] or "",
        alpha=t["alpha"],
        beta=DEFAULT_BETA if t["beta"] is None else t["beta"],
        use_fie=not t["no_fie"],
        task_kwargs=task_kwargs,
        boxes=t["boxes"],
        init=init,
    )


THREADS = click.option(
    "--threads",
    type=click.IntRange(min=1),
    default=None,
    help="torch CPU threads (default: the idle cores, see enhance/threads.py)",
)
DEVICES = click.Choice(["auto", "cpu", "cuda"] + [f"cuda:{i}" for i in range(8)])
AMP = click.Choice(["none", "bf16", "fp16"])


@click.group()
@click.version_option(package_name="weathergen-enhance")
def main() -> None:
    """Task-driven image enhancement: train, evaluate, count cost, export."""


@main.command()
@click.argument("shards", type=click.Path(exists=True, file_okay=False))
@click.option("--model", default="ours71", show_default=True, help="enhance.models name")
@click.option("--model-arg", "model_args", multiple=True, help="KEY=VALUE (JSON) model keyword")
@click.option("--out", default=None, help="run folder (default runs/<model>)")
@click.option("--epochs", default=100, show_default=True)
@click.option("--milestones", default="30,50,80", show_default=True, help="lr drop epochs")
@click.option("--lr-gamma", default=0.2, show_default=True, help="lr factor at a milestone")
@click.option("--lr", default=1e-4, show_default=True)
@click.option("--batch-size", default=8, show_default=True)
@click.option("--crop", default=0, show_default=True, help="random square crop; 0 = full frames")
@click.option("--no-flip", is_flag=True, help="no random flips")
@click.option(
    "--loss",
    default="auto",
    show_default=True,
    help="auto (each model's own) | charbonnier | charbonnier_stages | neg_ssim | rescan_mse | "
    "deraindrop | mse",
)
@click.option("--max-steps", type=int, default=None, help="stop after this many steps in all")
@click.option("--max-time", type=float, default=None, help="stop after this many seconds")
@click.option("--device", type=DEVICES, default="auto", show_default=True)
@click.option("--amp", type=AMP, default="none", show_default=True, help="autocast precision")
@click.option(
    "--channels-last/--no-channels-last",
    default=None,
    help="memory format (default: channels_last)",
)
@click.option("--workers", default=-1, show_default=True, help="DataLoader workers; -1 = auto")
@click.option("--seed", default=0, show_default=True)
@click.option("--save-every", default=0, show_default=True, help="also save last.pt every N steps")
@click.option("--val-samples", default=0, show_default=True, help="test pairs scored per epoch")
@click.option("--grad-clip", type=float, default=None, help="clip the gradient norm")
@THREADS
@click.option("--resume", is_flag=True, help="continue the run in --out from its last.pt")
@click.option("--quiet", is_flag=True, help="no progress bar")
@click.option(
    "--nproc",
    type=click.IntRange(min=1),
    default=1,
    show_default=True,
    help="DDP processes on this machine (loopback; gloo on CPU, nccl on CUDA); --batch-size "
    "stays the global batch (each process takes batch-size / nproc). Under torchrun, leave it.",
)
@click.option(
    "--task",
    type=click.Choice(["depth", "lane", "detection"]),
    default=None,
    help="task-driven training: L_R + alpha L_HT + beta L_FI with this frozen task network",
)
@click.option(
    "--task-checkpoint",
    type=click.Path(exists=True, dir_okay=False),
    default=None,
    help="the task network (enhance pretrain-task's task.pt or a plain state dict)",
)
@click.option("--task-kwargs", default=None, help="JSON keyword arguments of the task")
@click.option("--alpha", type=float, default=None, help="L_HT weight (default: the paper's)")
@click.option("--beta", type=float, default=None, help="L_FI weight (default 0.01)")
@click.option("--no-fie", is_flag=True, help="task-driven without the FIE / L_FI")
@click.option("--boxes", type=click.Path(exists=True), default=None, help="detection labels")
@click.option(
    "--init",
    "init_checkpoint",
    type=click.Path(exists=True, dir_okay=False),
    default=None,
    help="task-driven: start the enhancer from this checkpoint's weights",
)
def train(shards, model, model_args, out, milestones, no_flip, threads, resume, quiet, nproc, **kw):
    """Train a model on the train split of a shard folder (the paper's recipe by default).

    With --task: task-driven training against a frozen task network (enhance.taskdriven)."""

    task_opts = _task_options(kw, resume, out or f"runs/{model}")

    from enhance.models import list_models
    from enhance.train import NonFiniteLoss, TrainConfig
    from enhance.train import train as run_train

    if model not in list_models():
        raise click.BadParameter(f"unknown model {model!r}; known: {', '.join(list_models())}")
    if nproc == 1:
        set_threads(threads)
    try:
        ms = tuple(int(x) for x in milestones.split(",") if x.strip())
    except ValueError as e:
        raise click.BadParameter(f"--milestones: {e}") from e
    cfg = TrainConfig(
        shards=shards,
        model=model,
        model_kwargs=_model_args(model_args),
        out=out or f"runs/{model}",
        milestones=ms,
        flip=not no_flip,
        crop=kw.pop("crop") or None,
        progress=not quiet,
        **kw,
    )
    try:
        if nproc > 1 and task_opts is not None:
            raise ValueError("task-driven training (--task) runs in one process: drop --nproc")
        if nproc > 1:
            from enhance.train import launch

            summary = launch(cfg, resume=resume, nproc=nproc, threads=threads)
        elif task_opts is not None:
            from enhance.taskdriven import train_task_driven

            summary = train_task_driven(cfg, task_opts, resume=resume)
        else:
            summary = run_train(cfg, resume=resume)
    except NonFiniteLoss as e:
        click.echo(f"error: {e}", err=True)
        sys.exit(3)
    except (FileExistsError, FileNotFoundError, ValueError) as e:
        click.echo(f"error: {e}", err=True)
        sys.exit(2)
    if summary.get("rank", 0) != 0:
        return  # under torchrun only rank 0 reports
    click.echo(
        f"trained {model}: {summary['steps']} steps, {summary['epochs_done']} epochs, "
        f"stopped on {summary['stopped']}, loss {summary['first_loss']:.4f} -> "
        f"{summary['final_loss']:.4f} ({summary['loss']}), {summary['seconds']:.1f} s; "
        f"run folder {summary['run_dir']}"
    )


@main.command(name="eval")
@click.argument("shards", nargs=-1, required=True, type=click.Path(exists=True, file_okay=False))
@click.option("--checkpoint", required=True, type=click.Path(exists=True, dir_okay=False))
@click.option("--out", default=None, help="folder for eval.json / eval.md / images")
@click.option("--split", default="test", show_default=True)
@click.option("--device", type=DEVICES, default="auto", show_default=True)
@click.option("--amp", type=AMP, default="none", show_default=True)
@click.option("--limit", type=int, default=None, help="score only the first N pairs")
@click.option("--save-images", default=0, show_default=True, help="side-by-side PNGs to write")
@THREADS
@click.option("--quiet", is_flag=True)
def eval_cmd(shards, checkpoint, out, split, device, amp, limit, save_images, threads, quiet):
    """PSNR / SSIM of a checkpoint and of the bad-weather input on the test split."""
    from enhance.evaluate import evaluate_checkpoint, format_markdown

    set_threads(threads)

    try:
        doc = evaluate_checkpoint(
            list(shards),
            checkpoint,
            out=out,
            split=split,
            device=device,
            amp=amp,
            limit=limit,
            save_images=save_images,
            progress=not quiet,
        )
    except (ValueError, OSError) as e:
        click.echo(f"error: {e}", err=True)
        sys.exit(2)
    click.echo(format_markdown(doc["results"]), nl=False)
    click.echo(f"wrote {doc['out']}/eval.json and eval.md")


@main.command()
@click.option("--model", "models", multiple=True, help="model name (repeatable)")
@click.option("--all", "all_models", is_flag=True, help="every registered model")
@click.option("--size", default="1024x512", show_default=True, help="WIDTHxHEIGHT")
@click.option("--format", "fmt", type=click.Choice(["md", "json"]), default="md", show_default=True)
def cost(models, all_models, size, fmt):
    """Parameters and MACs (Table 4's thop convention) next to the paper's Table 4."""
    from enhance.models import list_models
    from enhance.reproduce import cost_rows, format_cost_md

    if all_models or not models:
        from enhance.cost import TABLE4

        models = [m for m in TABLE4 if m in list_models()] + [
            m for m in list_models() if m not in TABLE4
        ]
    for m in models:
        if m not in list_models():
            raise click.BadParameter(f"unknown model {m!r}; known: {', '.join(list_models())}")
    rows = cost_rows(list(models), _size(size))
    if fmt == "json":
        click.echo(json.dumps(rows, indent=1))
    else:
        click.echo(format_cost_md(rows, _size(size)))


@main.command()
@click.option("--checkpoint", required=True, type=click.Path(exists=True, dir_okay=False))
@click.option("--format", "fmt", type=click.Choice(["onnx", "torchscript"]), default="onnx")
@click.option("--out", default=None, help="output file (default: beside the checkpoint)")
@click.option("--size", default="256x128", show_default=True, help="example input WIDTHxHEIGHT")
@click.option("--no-check", is_flag=True, help="skip the comparison with PyTorch")
@click.option("--static", is_flag=True, help="ONNX: fixed input shape (faster export)")
@click.option(
    "--exporter", type=click.Choice(["dynamo", "legacy"]), default="dynamo", show_default=True
)
def export(checkpoint, fmt, out, size, no_check, static, exporter):
    """Export a checkpoint to ONNX or TorchScript and compare its outputs with PyTorch.

    The file is run on random inputs and compared with PyTorch float32 (contiguous and
    channels_last) and a float64 copy of the model; on a failed check it is kept as
    NAME.mismatch.EXT instead of the requested name and the exit status is 1."""
    from enhance.export import export_checkpoint

    res = export_checkpoint(
        checkpoint, fmt, out, _size(size), not no_check, dynamic=not static, exporter=exporter
    )
    if "verdict" not in res:
        click.echo(f"wrote {res['path']} ({res['model']}, {fmt}; not checked)")
        return
    runtime = "onnxruntime" if fmt == "onnx" else "torch.jit"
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
    from pathlib import Path

    stale = (
        " (the file already there is left as it was)"
        if Path(res["requested_path"]).exists()
        else ""
    )
    click.echo(
        f"not written to {res['requested_path']}{stale}; the file is kept as {res['path']} "
        "(--no-check writes it without the check)",
        err=True,
    )
    sys.exit(1)


@main.command()
@click.argument("what", type=click.Choice(["table2", "table4", "figure1"]))
@click.option(
    "--scale",
    type=click.Choice(["smoke", "cpu", "full"]),
    default="smoke",
    show_default=True,
    help="smoke: <20 min on 2 CPU cores; cpu: <2 h, two seeds; full: the paper's protocol",
)
@click.option("--out", default="results", show_default=True)
@click.option("--work", default=None, help="folder for shards and runs (default OUT/work-SCALE)")
@click.option("--device", type=DEVICES, default="auto", show_default=True)
def reproduce(what, scale, out, work, device):
    """Reproduce Table 2 (train + eval), Table 4 (cost) or Figure 1 (from table2.json)."""
    from enhance import reproduce as rep

    set_threads(None)

    if what == "table2":
        rep.table2(scale=scale, out=out, work=work, device=device)
    elif what == "table4":
        rep.table4(out=out)
    else:
        rep.figure1(out=out)


@main.command(name="apply")
@click.argument("source", metavar="INPUT", type=click.Path(exists=True))
@click.option("--checkpoint", required=True, type=click.Path(exists=True, dir_okay=False))
@click.option("--out", required=True, type=click.Path(file_okay=False), help="output folder")
@click.option("--tile", type=click.IntRange(min=0), default=0, help="tile px; 0 = whole frame")
@click.option("--tile-overlap", type=click.IntRange(min=0), default=32, show_default=True)
@click.option("--backend", type=click.Choice(["auto", "torch", "onnxruntime"]), default="auto")
@click.option("--device", type=DEVICES, default="auto", show_default=True)
@click.option("--amp", type=AMP, default="none", show_default=True, help="torch autocast")
@click.option("--recursive", is_flag=True, help="folder INPUT: also its sub-folders")
@click.option("--video-out", is_flag=True, help="video INPUT: OUT/<stem>.mkv, not PNG frames")
@click.option("--bit-depth", type=click.Choice(["8", "16"]), default="8", show_default=True)
@click.option("--overwrite", is_flag=True, help="redo existing outputs (default: keep them)")
@click.option("--on-error", type=click.Choice(["error", "skip"]), default="error")
@THREADS
@click.option("--quiet", is_flag=True, help="no progress bar")
def apply_cmd(source, checkpoint, out, tile, tile_overlap, backend, device, amp, threads, **kw):
    """Enhance real frames (image folder, image or video) at their original size.

    Writes lossless PNGs OUT/<relative name>.png (a video: OUT/<stem>/000000.png ..., or with
    --video-out OUT/<stem>.mkv, FFV1 at the source fps).  Existing outputs are kept, so a rerun
    resumes.  --tile N: N x N tiles with a --tile-overlap halo (cropped).  --backend auto:
    onnxruntime for a .onnx file, else torch.  --on-error skip: unreadable inputs are listed in
    OUT/skipped.json and the run goes on.  See enhance/apply.py."""

    from enhance.apply import ApplyOptions, apply, format_summary
    from enhance.infer import load_runner

    threads = set_threads(threads)
    bits, quiet = int(kw.pop("bit_depth")), kw.pop("quiet")
    opts = ApplyOptions(tile=tile, overlap=tile_overlap, bit_depth=bits, progress=not quiet, **kw)
    try:
        runner, _ = load_runner(checkpoint, backend, device, amp, threads)
        summary = apply(runner, source, out, opts, warn=lambda m: click.echo(m, err=True))
    except (ValueError, OSError, MemoryError) as e:
        click.echo(f"error: {e}", err=True)
        sys.exit(2)
    click.echo(format_summary(summary))


# the task side's commands: enhance pretrain-task | eval-task | lane-eval
from enhance.task_cli import task_commands  # noqa: E402

for _cmd in task_commands.commands.values():
    main.add_command(_cmd)


if __name__ == "__main__":  # pragma: no cover
    main()
