"""Command line: ``weathergen synth | render | merge | verify | inspect | preview``."""

from __future__ import annotations

import json
import logging
import sys
import warnings
from pathlib import Path

import click
import numpy as np

from runkit.atomicio import sha256_file
from runkit.clitypes import CLIGroup, Size, exit_interrupted
from weathergen.datasets import DATASETS, default_splits
from weathergen.layerstats import depth_sources, sky_fractions, sky_share, streak_visibility
from weathergen.render import PRESETS
from weathergen.sampling import LENS_PER, OPTICS, PROTOCOLS, SamplingConfig
from weathergen.shards import (
    COMPRESSIONS,
    MERGE_MODES,
    merge,
    open_shards,
    read_manifest,
    verify,
)

FRAME_SIZE = Size(minimum=16, keep_aspect=True)  # the synthesised frames; WIDTHx0 keeps the aspect
POSITIVE = click.FloatRange(min=0.0, min_open=True)
SEED = click.IntRange(min=0, max=2**63 - 1)  # numpy's SeedSequence takes non-negative ints
FOLDER_CAMERA = ("fx", "fy", "cx", "cy", "calib", "camera_height", "horizon", "depth_dir")
DEPTH_MODEL_DATASETS = ("tusimple", "folder", "kitti", "kitti-object")  # frames without a scan


def _horizon(ctx: click.Context, param: click.Parameter, value: str | None) -> str | None:
    """``auto`` or a fraction of the image height in (0, 1) (checked as the dataset will)."""
    from weathergen.datasets.folder import check_horizon

    if value is not None:
        try:
            check_horizon(value)
        except ValueError as err:
            raise click.BadParameter(str(err)) from None
    return value


def folder_camera_options(given: dict) -> dict:
    """FolderDataset options from the folder-camera CLI values (None = not given)."""
    names = {"camera_height": "camera_height_m"}
    opts = {names.get(k, k): v for k, v in given.items() if v is not None}
    pinned = [f"--{k}" for k in ("fx", "fy", "cx", "cy") if k in opts]
    if "calib" in opts and pinned:
        raise click.UsageError(f"--calib gives the intrinsics; drop {', '.join(pinned)}")
    return opts


SYNTH_DEPTH_MODEL_HELP = (
    "tusimple, folder, kitti, kitti-object: a monocular depth network (ONNX, run with "
    "onnxruntime) for the frames without a scan or depth map (kitti: --depth lidar frames "
    "without a velodyne file), put into metres by fitting it to the ground prior's road; "
    "nothing is downloaded (default: the ground prior alone)"
)


def camera_options(scope: str = "folder: ", depth_model_help: str = SYNTH_DEPTH_MODEL_HELP):
    """The camera and depth options of a command that reads images of its own (``synth
    --dataset folder``, ``render``): --fx --fy --cx --cy --calib --camera-height --horizon
    --depth-dir --depth-model --depth-model-kind, each help text starting with ``scope``; the
    command gets them as keyword arguments of the same names (:func:`folder_camera_options`
    turns the camera ones into dataset options)."""
    options = [
        click.option(
            "--fx",
            type=POSITIVE,
            metavar="PX",
            help=f"{scope}focal length in x, pixels at the images' own size (default 0.8 x the "
            "width, a 64 deg field of view, a typical dash camera; KITTI's is 0.58 x); --fy "
            "defaults to it",
        ),
        click.option(
            "--fy", type=POSITIVE, metavar="PX", help=f"{scope}focal length in y (default --fx)"
        ),
        click.option(
            "--cx",
            type=click.FloatRange(min=0.0),
            metavar="PX",
            help=f"{scope}principal point x (default the image centre)",
        ),
        click.option(
            "--cy",
            type=click.FloatRange(min=0.0),
            metavar="PX",
            help=f"{scope}principal point y (default the image centre)",
        ),
        click.option(
            "--calib",
            type=click.Path(exists=True, dir_okay=False),
            help=f"{scope}intrinsics from a file instead of --fx/--fy/--cx/--cy: a KITTI "
            'calib_cam_to_cam.txt (its P_rect_02 line), or K as JSON ({"K": 3x3}, or fx/fy/cx/cy '
            "keys) or as 9 numbers of text",
        ),
        click.option(
            "--camera-height",
            type=POSITIVE,
            metavar="M",
            help=f"{scope}camera height above the road in metres for the ground prior "
            "(default 1.65)",
        ),
        click.option(
            "--horizon",
            callback=_horizon,
            metavar="FRACTION|auto",
            help=f"{scope}horizon row as a fraction of the height for the ground prior; auto "
            "(default) = vanishing point of the image's lane-like lines, else the principal "
            "point's row",
        ),
        click.option(
            "--depth-dir",
            type=click.Path(exists=True, file_okay=False),
            help=f"{scope}16-bit depth PNGs (metres x 256) mirroring the image paths (default "
            "ROOT/depth); images without one get the obstacle-aware ground prior",
        ),
        click.option(
            "--depth-model",
            type=click.Path(exists=True, dir_okay=False),
            metavar="FILE.onnx",
            help=depth_model_help,
        ),
        click.option(
            "--depth-model-kind",
            type=click.Choice(["relative", "metric"]),
            default="relative",
            help="what --depth-model outputs: relative = affine-invariant inverse depth (Depth "
            "Anything V2, MiDaS; scale and shift fitted), metric = metres (a scale fitted)",
        ),
    ]

    def apply(f):
        for option in reversed(options):
            f = option(f)
        return f

    return apply


DEMO_DRIVE_FRAMES = 50  # frames of a demo drive under --sequences (5 s at 10 Hz)
NONNEGATIVE = click.FloatRange(min=0.0)


def weather_time_options(f):
    """The options of weather that evolves in time (``synth --sequences``, ``render``):
    --haze-drift, --haze-drift-sd, --wiper-period, --glass-exposure
    (:class:`~weathergen.sequences.SequenceConfig`; :func:`sequence_config` builds it)."""
    options = [
        click.option(
            "--haze-drift",
            type=NONNEGATIVE,
            default=0.0,
            metavar="S",
            help="correlation time (s) of a slow drift of the haze (ln beta an "
            "Ornstein-Uhlenbeck process); 0 (default) = beta and A constant",
        ),
        click.option(
            "--haze-drift-sd",
            type=NONNEGATIVE,
            default=0.3,
            help="stationary standard deviation of ln beta under --haze-drift",
        ),
        click.option(
            "--wiper-period",
            type=NONNEGATIVE,
            default=0.0,
            metavar="S",
            help="a wiper stroke clears the lens drops every S seconds (0: no wiper)",
        ),
        click.option(
            "--glass-exposure",
            type=NONNEGATIVE,
            default=0.02,
            help="share of the rain's drop flux (impacts per m^2 per s through a surface facing "
            "the rain) that reaches the glass: its orientation, speed and any hood",
        ),
    ]
    for option in reversed(options):
        f = option(f)
    return f


def sequence_config(haze_drift, haze_drift_sd, wiper_period, glass_exposure):
    """The :class:`~weathergen.sequences.SequenceConfig` of :func:`weather_time_options`."""
    from weathergen.sequences import SequenceConfig

    return SequenceConfig(
        haze_drift_s=haze_drift,
        haze_drift_sd=haze_drift_sd,
        glass_exposure=glass_exposure,
        wiper_period_s=wiper_period,
    )


def depth_model_options(path: str, kind: str) -> dict:
    """Dataset options of ``--depth-model PATH --depth-model-kind KIND``: the resolved path,
    the kind and the file's SHA-256 (in the run's configuration: a different file under this
    name cannot resume it)."""
    return {
        "depth_model": str(Path(path).resolve()),
        "depth_model_kind": kind,
        "depth_model_sha256": sha256_file(path),
    }


class EchoHandler(logging.Handler):
    """The library's log records as stderr lines: ``warning: ...`` from WARNING up, the bare
    message below (which split file was used, ...)."""

    def emit(self, record: logging.LogRecord) -> None:
        prefix = f"{record.levelname.lower()}: " if record.levelno >= logging.WARNING else ""
        echo_line(prefix + record.getMessage())


def echo_line(text: str) -> None:
    """One stderr line, on a line of its own under a running progress bar (``tqdm.write``
    clears the bar, writes, and draws the bar again below it)."""
    from tqdm import tqdm

    tqdm.write(text, file=sys.stderr)


def _show_warning(message, category, filename, lineno, file=None, line=None) -> None:
    """``warnings.showwarning`` for the CLI: ``warning: <message>`` on a line of its own."""
    echo_line(f"warning: {message}")


def report_library_logs() -> None:
    """Show the ``weathergen`` loggers' INFO and WARNING records on stderr (once per process)."""
    logger = logging.getLogger("weathergen")
    if not any(isinstance(h, EchoHandler) for h in logger.handlers):
        logger.addHandler(EchoHandler())
    logger.setLevel(logging.INFO)
    warnings.showwarning = _show_warning


@click.group(cls=CLIGroup)
@click.version_option(package_name="weathergen-enhance")
def main() -> None:
    """Physics-based bad-weather synthesis for driving datasets.

    Exit status: 0 = done, 1 = the run failed (one `error:` line naming the file or problem;
    verify: problems found), 2 = usage error (bad option or argument)."""


def _check_target(dataset, root, size, num_shards, shard_index) -> None:
    """UsageError for a part outside --num-shards, a demo --size without a height or another
    dataset without --root."""
    if num_shards < 1 or not 0 <= shard_index < num_shards:
        raise click.UsageError(
            f"--shard-index must be in 0..{num_shards - 1} and --num-shards at least 1 "
            f"(got --num-shards {num_shards} --shard-index {shard_index})"
        )

    if dataset == "demo" and size[1] == 0:
        raise click.UsageError(
            f"--size {size[0]}x0 keeps the aspect of the input images, but demo frames are "
            f"rendered at any size: give the height (e.g. --size {size[0]}x{size[0] // 2})"
        )
    if dataset != "demo" and root is None:
        raise click.UsageError(
            f"--dataset {dataset} needs --root: a dataset root folder is required"
        )


def _input_options(dataset, depth_mode, camera: dict, depth_model, depth_model_kind) -> dict:
    """The dataset options of --depth, the folder camera (``camera``: FOLDER_CAMERA -> value)
    and --depth-model / --depth-model-kind; UsageError where ``dataset`` takes none."""
    options = {}
    if depth_mode is not None:
        if dataset not in ("kitti", "kitti-object"):
            raise click.UsageError("--depth applies to --dataset kitti and kitti-object only")
        options["depth"] = depth_mode
    if dataset != "folder":
        extra = [f"--{k.replace('_', '-')}" for k, v in camera.items() if v is not None]
        if extra:
            raise click.UsageError(f"{', '.join(extra)}: for --dataset folder only")
    else:
        options.update(folder_camera_options(camera))
    if depth_model is not None:
        if dataset not in DEPTH_MODEL_DATASETS:
            raise click.UsageError(
                f"--depth-model applies to --dataset {', '.join(DEPTH_MODEL_DATASETS)} "
                f"(frames without a scan), not {dataset}"
            )
        if depth_mode not in (None, "lidar"):
            raise click.UsageError(
                f"--depth-model is for frames without a scan under --depth lidar; "
                f"--depth {depth_mode} gives every frame the stereo pair's depth, so the "
                "model would never run"
            )
        options.update(depth_model_options(depth_model, depth_model_kind))
    elif click.get_current_context().get_parameter_source("depth_model_kind") not in (
        click.core.ParameterSource.DEFAULT,
        None,
    ):
        raise click.UsageError("--depth-model-kind needs --depth-model")
    return options


def _time_options(dataset, sequences, fps, demo_drive) -> dict:
    """The dataset options of --fps and --demo-drive (a demo drive's length under
    --sequences); UsageError for weather over time without --sequences and for options
    ``dataset`` does not take."""
    options = {}
    ctx = click.get_current_context()
    timed = [
        f"--{name.replace('_', '-')}"
        for name in ("haze_drift", "haze_drift_sd", "wiper_period", "glass_exposure")
        if ctx.get_parameter_source(name) not in (click.core.ParameterSource.DEFAULT, None)
    ]
    if not sequences and timed:
        raise click.UsageError(f"{', '.join(timed)}: weather over time needs --sequences")
    if sequences and dataset == "kitti-object":
        raise click.UsageError(
            "--sequences: kitti-object frames are single images that belong to no sequence "
            "(no drive, clip or sub-folder); use --dataset kitti for KITTI raw drives"
        )
    if fps is not None:
        if dataset != "folder":
            raise click.UsageError(
                "--fps is for --dataset folder (kitti raw runs at 10 Hz, tusimple clips at 20, "
                "demo drives at 10)"
            )
        if not sequences:
            raise click.UsageError("--fps: the frame rate of sequences needs --sequences")
        options["fps"] = fps
    if demo_drive is not None and dataset != "demo":
        raise click.UsageError("--demo-drive is for --dataset demo")
    if dataset == "demo" and (demo_drive is not None or sequences):
        options["drive_frames"] = demo_drive or DEMO_DRIVE_FRAMES
    return options


def _summary_line(summary: dict, out, num_shards: int, shard_index: int) -> str:
    """What ``synth`` prints when done: shards, images, GB, skipped and resumed frames, time;
    for one part of several, which part and its manifest first."""
    gb = summary["bytes"] / 1e9
    part = ""
    if num_shards > 1:
        part = (
            f"part {shard_index} of {num_shards} ({summary['planned_shards']} shards planned "
            f"in all, manifest {Path(summary['manifest']).name}): "
        )
    return (
        f"{part}wrote {summary['shards']} shards to {out}: {summary['clean']} clean, "
        f"{summary['degraded']} degraded images, {gb:.2f} GB; {summary['skipped']} skipped; "
        f"{summary['resumed_frames']} frames resumed; {summary['seconds']:.1f} s "
        f"({summary['frames_per_s']:.2f} frames/s)"
    )


@main.command()
@click.option(
    "--dataset",
    type=click.Choice(DATASETS),
    default="demo",
    help="input dataset (demo: procedural scenes, nothing to download; kitti: KITTI raw; "
    "kitti-object: the KITTI 3D-object benchmark, training/ and testing/ as downloaded, "
    "label_2 boxes into the shards)",
)
@click.option(
    "--root",
    type=click.Path(file_okay=False),
    help="dataset root folder (required for all but demo)",
)
@click.option(
    "--split",
    "splits",
    multiple=True,
    help="split name or a split/label file, repeatable. Names: kitti and tusimple train/test, "
    "kitti-object any ImageSets/<name>.txt (train/val/test...) or training/testing for every "
    "frame of that folder, folder only 'all'. A relative file path is looked up under --root "
    "first, then in the working directory; the one used is printed (default: the dataset's "
    "splits: train + test, kitti-object train + val)",
)
@click.option("--out", required=True, type=click.Path(file_okay=False), help="output folder")
@click.option(
    "--workers",
    type=click.IntRange(min=1),
    default=1,
    help="worker processes (this machine's pool, or the LocalCluster of --scheduler local)",
)
@click.option(
    "--scheduler",
    default=None,
    metavar="tcp://HOST:PORT|local",
    help="run the shard tasks on a Dask cluster (pip install .[dask]); "
    "'local' starts a LocalCluster of --workers processes",
)
@click.option(
    "--retries",
    type=click.IntRange(min=0),
    default=2,
    help="with --scheduler: resubmit a shard task that raised this many times",
)
@click.option(
    "--num-shards",
    type=click.IntRange(min=1),
    default=1,
    help="split the run into this many array-job parts (planned shard k goes to part "
    "k % N); each writes manifest-part-I-of-N.json, join them with `weathergen merge`",
)
@click.option(
    "--shard-index",
    type=click.IntRange(min=0),
    default=0,
    help="which part this job runs, 0..N-1 (e.g. $SLURM_ARRAY_TASK_ID)",
)
@click.option(
    "--limit", type=click.IntRange(min=1), help="at most this many frames per split (default: all)"
)
@click.option(
    "--seed",
    type=SEED,
    default=0,
    help="base seed: each frame's seed is (seed, split, index)",
)
@click.option(
    "--size",
    type=FRAME_SIZE,
    default="1024x512",
    help="output WIDTHxHEIGHT; WIDTHx0 keeps the aspect of the first input frame (the height "
    "rounded to a multiple of 8, which the networks need; e.g. KITTI's 1242 x 375 at 1024x0 is "
    "1024 x 312). A warning names each input size that --size stretches or upsamples",
)
@click.option("--shard-size", type=click.IntRange(min=1), default=64, help="clean frames per shard")
@click.option(
    "--protocol",
    type=click.Choice(PROTOCOLS),
    default="paper",
    help="paper = 2 rain x 1 drop layer x 2 haze; or all/haze/rain/drops",
)
@click.option(
    "--variants",
    type=click.IntRange(min=1),
    default=4,
    help="degraded variants per clean frame (non-paper protocols)",
)
@click.option(
    "--optics",
    type=click.Choice(OPTICS),
    default="dashcam",
    help="the lens that sees the weather: dashcam = f-number drawn per frame (see --lens; per "
    "sequence with --sequences) in --f-number, focused near the hyperfocal distance, so lens "
    "drops are soft blobs; camera = the camera's own f/6 focused at 6 m (crisp drops, as "
    "before 1.5)",
)
@click.option(
    "--lens",
    "lens_per",
    type=click.Choice(LENS_PER),
    default="frame",
    help="dashcam optics: one lens per frame, shared by its variants (one camera takes the "
    "frame), or one per variant (as runs before this option; regenerates their shards)",
)
@click.option(
    "--f-number",
    "f_number",
    type=(POSITIVE, POSITIVE),
    default=(1.6, 2.8),
    metavar="LO HI",
    help="dashcam optics: the f-number range (log-uniform)",
)
@click.option(
    "--compression",
    type=click.Choice(COMPRESSIONS),
    default="zstd",
    help="HDF5 filter of the image datasets",
)
@click.option(
    "--on-error",
    type=click.Choice(["raise", "skip"]),
    default="raise",
    help="skip = record bad frames in the manifest and go on",
)
@click.option(
    "--depth",
    "depth_mode",
    type=click.Choice(["lidar", "stereo", "lidar+stereo"]),
    default=None,
    help="KITTI / KITTI object depth source (default lidar)",
)
@camera_options()
@click.option(
    "--demo-frames",
    type=click.IntRange(min=1),
    help="frames per demo split (default: the demo dataset's own count)",
)
@click.option(
    "--sequences",
    is_flag=True,
    help="sequence-coherent weather: the frames of a sequence (kitti: a drive; tusimple: a "
    "clip; folder: a sub-folder; demo: a procedural drive) share one weather state per variant, "
    "evolving in time from the frame rate (haze fixed or drifting, rain fixed with new "
    "streaks each frame, lens drops that persist, arrive, merge, slide and are wiped); not for "
    "kitti-object (single images)",
)
@click.option(
    "--fps",
    type=POSITIVE,
    help="folder: frames per second of the sequences (default 10; kitti raw is 10, tusimple "
    "clips 20, demo drives 10)",
)
@click.option(
    "--demo-drive",
    type=click.IntRange(min=1),
    metavar="N",
    help="demo: consecutive frames form procedural drives of N frames at 10 Hz instead of "
    f"independent scenes (default with --sequences: {DEMO_DRIVE_FRAMES})",
)
@weather_time_options
@click.option("--no-refine", is_flag=True, help="skip the guided-filter haze refinement")
@click.option("--quiet", is_flag=True, help="no progress bar")
def synth(
    dataset,
    root,
    splits,
    out,
    workers,
    scheduler,
    retries,
    num_shards,
    shard_index,
    limit,
    seed,
    size,
    shard_size,
    protocol,
    variants,
    optics,
    lens_per,
    f_number,
    compression,
    on_error,
    depth_mode,
    fx,
    fy,
    cx,
    cy,
    calib,
    camera_height,
    horizon,
    depth_dir,
    depth_model,
    depth_model_kind,
    demo_frames,
    sequences,
    fps,
    demo_drive,
    haze_drift,
    haze_drift_sd,
    wiper_period,
    glass_exposure,
    no_refine,
    quiet,
):
    """Synthesise paired clean/degraded HDF5 shards.

    Exit status 1 when nothing was written (every frame skipped, or no frame planned); a
    warning for each input size that --size stretches (another aspect) or upsamples."""
    from weathergen.pipeline import SynthConfig, run

    report_library_logs()

    _check_target(dataset, root, size, num_shards, shard_index)
    camera = dict(
        zip(FOLDER_CAMERA, (fx, fy, cx, cy, calib, camera_height, horizon, depth_dir), strict=True)
    )
    options = _input_options(dataset, depth_mode, camera, depth_model, depth_model_kind)
    if demo_frames is not None:
        options["n_frames"] = demo_frames
    options.update(_time_options(dataset, sequences, fps, demo_drive))
    if splits == ("all",) or not splits:
        splits = default_splits(dataset)
    cfg = SynthConfig(
        dataset=dataset,
        root=root,
        splits=tuple(splits),
        size=size,
        seed=seed,
        shard_size=shard_size,
        limit=limit,
        compression=compression,
        on_error=on_error,
        refine_haze=not no_refine,
        dataset_options=options,
        sampling=SamplingConfig(
            protocol=protocol,
            n_variants=variants,
            optics=optics,
            lens=lens_per,
            f_number=tuple(f_number),
        ),
        sequences=(
            sequence_config(haze_drift, haze_drift_sd, wiper_period, glass_exposure)
            if sequences
            else None
        ),
    )
    try:  # library errors: exit 1 with their message; SIGTERM raises as Ctrl-C (CLIGroup)
        summary = run(
            cfg,
            out,
            workers=workers,
            progress=not quiet,
            scheduler=scheduler,
            num_shards=num_shards,
            shard_index=shard_index,
            retries=retries,
        )
    except KeyboardInterrupt as e:
        exit_interrupted(
            e, f"the shards finished in {out} are kept; run the same command again to resume"
        )
    click.echo(_summary_line(summary, out, num_shards, shard_index))


RENDER_DEPTH_MODEL_HELP = (
    "a monocular depth network (ONNX, run with onnxruntime) for the frames without a "
    "--depth-dir map, put into metres by fitting it to the ground prior's road; nothing is "
    "downloaded (default: the obstacle-aware ground prior alone)"
)


@main.command(name="render")
@click.argument("source", metavar="INPUT", type=click.Path(exists=True))
@click.option(
    "--out",
    required=True,
    type=click.Path(),
    help="OUT.mkv: a lossless FFV1 video; any other path: a folder of PNG frames",
)
@click.option(
    "--preset",
    type=click.Choice(sorted(PRESETS)),
    default="rain",
    help="the weather to start from; the flags below override its values",
)
@click.option("--rain-rate", type=NONNEGATIVE, metavar="MM_H", help="rain rate, mm/h (0: none)")
@click.option(
    "--rain-angle",
    type=click.FloatRange(-60.0, 60.0),
    metavar="DEG",
    help="fall angle from vertical (wind), degrees",
)
@click.option("--exposure", type=POSITIVE, metavar="S", help="the camera's exposure, seconds")
@click.option(
    "--mor",
    type=NONNEGATIVE,
    metavar="M",
    help="haze: meteorological optical range in metres, ln(20)/beta (0: no haze)",
)
@click.option("--airlight", type=click.FloatRange(0.0, 1.0), help="haze: atmospheric light (0-1)")
@click.option(
    "--drops",
    type=click.IntRange(min=0),
    help="lens drops on the glass at the start (more arrive with the rain)",
)
@click.option(
    "--glass-distance", type=POSITIVE, metavar="M", help="glass in front of the lens, metres"
)
@click.option(
    "--f-number",
    type=click.FloatRange(0.5, 64.0),
    metavar="N",
    help="the lens's f-number (default 2.0, a dash camera's: the drops on the glass are blurred)",
)
@click.option(
    "--focus",
    type=NONNEGATIVE,
    metavar="M",
    help="distance the lens is focused at, metres (default 0: the hyperfocal distance)",
)
@click.option("--seed", type=SEED, default=0, help="the weather's seed")
@click.option(
    "--size",
    type=FRAME_SIZE,
    default=None,
    help="output WIDTHxHEIGHT (default: the input's size; WIDTHx0 keeps its aspect)",
)
@click.option(
    "--fps",
    type=POSITIVE,
    help="frames per second (default: the video's own; 10 for a folder of frames)",
)
@camera_options(scope="", depth_model_help=RENDER_DEPTH_MODEL_HELP)
@weather_time_options
@click.option("--limit", type=click.IntRange(min=1), help="only the first N frames")
@click.option(
    "--keep-frames", is_flag=True, help="with OUT.mkv: keep the PNG frames folder it was made from"
)
@click.option("--no-refine", is_flag=True, help="skip the guided-filter haze refinement")
@click.option("--quiet", is_flag=True, help="no progress bar")
def render_cmd(
    source,
    out,
    preset,
    rain_rate,
    rain_angle,
    exposure,
    mor,
    airlight,
    drops,
    glass_distance,
    f_number,
    focus,
    seed,
    size,
    fps,
    haze_drift,
    haze_drift_sd,
    wiper_period,
    glass_exposure,
    limit,
    keep_frames,
    no_refine,
    quiet,
    **camera_given,
):
    """Put coherent weather on a video file or a folder of frames.

    One weather state for the whole input, evolving at its frame rate: the haze holds (or
    drifts with --haze-drift), the rain keeps its rate and direction with new streaks every
    frame, and lens drops stay where they are, new ones arrive with the rain, merge, slide
    down and are wiped (--wiper-period). Depth from --depth-dir (16-bit PNGs, metres x 256,
    named as the frames, frame_NNNNNN.png for a video) or the monocular ground prior. Resumes
    an interrupted render (finished frames are kept); Ctrl-C stops it cleanly."""
    from dataclasses import replace

    from weathergen.render import RenderSettings, render

    report_library_logs()
    given = {
        "rain_rate_mm_h": rain_rate,
        "rain_angle_deg": rain_angle,
        "exposure_s": exposure,
        "mor_m": mor,
        "airlight": airlight,
        "drops": drops,
        "glass_distance_m": glass_distance,
        "f_number": f_number,
        "focus_m": focus,
    }
    weather = replace(PRESETS[preset], **{k: v for k, v in given.items() if v is not None})
    options = folder_camera_options({k: camera_given[k] for k in FOLDER_CAMERA})
    for key in ("calib", "depth_dir"):
        if key in options:
            options[key] = str(Path(options[key]).resolve())
    if camera_given["depth_model"] is not None:
        options.update(
            depth_model_options(camera_given["depth_model"], camera_given["depth_model_kind"])
        )
    settings = RenderSettings(
        input=str(Path(source).resolve()),
        weather=weather,
        sequence=sequence_config(haze_drift, haze_drift_sd, wiper_period, glass_exposure),
        seed=seed,
        size=size,
        fps=fps,
        refine_haze=not no_refine,
        camera=options,
    )
    try:
        summary = render(settings, out, progress=not quiet, limit=limit, keep_frames=keep_frames)
    except KeyboardInterrupt as e:
        exit_interrupted(
            e, f"the frames finished in {out} are kept; run the same command again to resume"
        )
    click.echo(
        f"wrote {summary['frames']} frames to {out} ({summary['rendered']} rendered, "
        f"{summary['resumed']} resumed) at {summary['fps']:g} fps; {summary['seconds']:.1f} s "
        f"({summary['frames_per_s']:.2f} frames/s)"
    )


@main.command(name="merge")
@click.argument("directories", nargs=-1, required=True, type=click.Path(file_okay=False))
@click.option(
    "--out",
    type=click.Path(file_okay=False),
    help="folder of the merged run (default: the only DIRECTORY given)",
)
@click.option(
    "--mode",
    type=click.Choice(MERGE_MODES),
    default="copy",
    help="how shard files from other folders get into --out "
    "(link = hard link, a copy across file systems)",
)
@click.option("--no-checksums", is_flag=True, help="check sizes only, not SHA-256 (faster)")
def merge_cmd(directories, out, mode, no_checksums):
    """Join the parts of a --num-shards run into one folder with one manifest.json."""
    if len(directories) > 1 and out is None:
        raise click.UsageError("merge: several folders given; say where to merge them with --out")
    path = merge(list(directories), out, mode=mode, checksums=not no_checksums)
    doc = read_manifest(path.parent)
    click.echo(
        f"merged {len(doc['shards'])} shards into {path.parent}: {doc['totals']['clean']} clean, "
        f"{doc['totals']['degraded']} degraded images"
    )


@main.command(name="verify")
@click.argument("directory", type=click.Path(exists=True, file_okay=False))
@click.option("--no-checksums", is_flag=True, help="schema only (faster)")
def verify_cmd(directory, no_checksums):
    """Check a shard folder's manifest, checksums and schema (exit 1 on any problem, and on a
    folder without shards)."""
    problems = verify(directory, checksums=not no_checksums)
    for p in problems:
        click.echo(f"problem: {p}", err=True)
    if problems:
        sys.exit(1)
    doc = read_manifest(directory)
    click.echo(f"ok: {len(doc['shards'])} shards, {doc['totals']['degraded']} degraded images")


def summarise(directory: str, streak_samples: int = 8) -> dict:
    """Counts per split, the range of every numeric parameter, the sky share of the frames, the
    share of each depth source (with its sky share) and the visibility of the streak layer per
    rain preset (``streak_samples`` re-rendered samples per preset; 0 skips it)."""
    doc = read_manifest(directory)
    splits: dict[str, dict] = {}
    out = {"dataset": doc.get("dataset"), "splits": splits, "skipped": len(doc.get("skipped", []))}
    for split in sorted({e["split"] for e in doc["shards"]}):
        s = open_shards(directory, split)
        p = s.params()
        ranges = {}
        for name in p.dtype.names or ():
            col = p[name]
            if col.dtype.kind not in "fiu" or name in ("seed", "rain_seed", "drops_seed"):
                continue
            col = col[np.isfinite(col)] if col.dtype.kind == "f" else col
            if col.size:
                ranges[name] = [float(col.min()), float(col.mean()), float(col.max())]
        sky = sky_fractions(s)
        presets = {
            k.decode() or "none": int(v)
            for k, v in zip(*np.unique(p["rain_preset"], return_counts=True), strict=True)
        }
        splits[split] = {
            "clean": s.n_clean,
            "degraded": len(s),
            "shards": len(s.files),
            "rain_presets": presets,
            "ranges": ranges,
            "sky_fraction": sky_share(s, sky),
            "depth_sources": depth_sources(s, sky),
            "streaks": streak_visibility(s, streak_samples) if streak_samples else {},
        }
        s.close()
    return out


@main.command()
@click.argument("directory", type=click.Path(exists=True, file_okay=False))
@click.option(
    "--format",
    "fmt",
    type=click.Choice(["md", "json"]),
    default="md",
    help="Markdown tables or one JSON document",
)
@click.option(
    "--streak-samples",
    type=click.IntRange(min=0),
    default=8,
    show_default=True,
    help="samples per rain preset whose streak layer is re-rendered for its statistics (0: skip)",
)
def inspect(directory, fmt, streak_samples):
    """Counts per split, parameter ranges (min / mean / max), the share of sky in the frames,
    where their depth came from (each depth source's share of the clean frames and its sky
    share; unknown for shards older than format 1.1) and how visible the rain streaks are: the
    fraction of pixels they change by more than 5, 10 and 20 DN (8-bit), per preset,
    re-rendered from the stored parameters."""
    info = summarise(directory, streak_samples)
    if fmt == "json":
        click.echo(json.dumps(info, indent=1))
        return
    click.echo(f"# {directory} ({info['dataset']}), {info['skipped']} skipped frames\n")
    for split, s in info["splits"].items():
        click.echo(
            f"## {split}: {s['clean']} clean, {s['degraded']} degraded, "
            f"{s['shards']} shards; rain presets {s['rain_presets']}\n"
        )
        click.echo("| parameter | min | mean | max |\n|---|---|---|---|")
        for name, (lo, mean, hi) in s["ranges"].items():
            click.echo(f"| {name} | {lo:.5g} | {mean:.5g} | {hi:.5g} |")
        if s["sky_fraction"]:
            sky = s["sky_fraction"]
            click.echo(
                f"| sky_fraction | {sky['min']:.5g} | {sky['mean']:.5g} | {sky['max']:.5g} |"
            )
        click.echo("")
        if s["depth_sources"]:
            click.echo("| depth source | frames | share | sky min | sky mean | sky max |")
            click.echo("|---|---|---|---|---|---|")
            for name, d in s["depth_sources"].items():
                sky = d["sky_fraction"]
                click.echo(
                    f"| {name} | {d['frames']} | {d['share']:.1%} | {sky['min']:.5g} "
                    f"| {sky['mean']:.5g} | {sky['max']:.5g} |"
                )
            click.echo("")
        if s["streaks"]:
            click.echo("| rain preset | samples | pixels > 5 DN | > 10 DN | > 20 DN |")
            click.echo("|---|---|---|---|---|")
            for preset, v in s["streaks"].items():
                click.echo(
                    f"| {preset} | {v['samples']} | {v['gt_5dn']:.2%} | {v['gt_10dn']:.2%} "
                    f"| {v['gt_20dn']:.2%} |"
                )
            click.echo("")


@main.command()
@click.argument("directory", type=click.Path(exists=True, file_okay=False))
@click.option("--out", required=True, type=click.Path(dir_okay=False), help="PNG to write")
@click.option("--split", default=None, help="split to show (default: all splits, in order)")
@click.option("--frames", type=click.IntRange(min=1), default=2, help="how many clean frames")
@click.option("--start", type=click.IntRange(min=0), default=0, help="first clean frame")
@click.option(
    "--tile-width", type=click.IntRange(min=16), default=384, help="width of each tile in px"
)
def preview(directory, out, split, frames, start, tile_width):
    """Contact sheet: clean, its degraded variants and depth, parameters under each."""
    from weathergen.imageio import write_png
    from weathergen.preview import contact_sheet

    shards = open_shards(directory, split)
    rows = list(range(start, min(shards.n_clean, start + frames)))
    sheet = contact_sheet(shards, rows, tile_width)
    Path(out).parent.mkdir(parents=True, exist_ok=True)
    write_png(out, sheet)
    click.echo(f"wrote {out} ({sheet.shape[1]}x{sheet.shape[0]}, {len(rows)} frames)")


if __name__ == "__main__":
    main()
