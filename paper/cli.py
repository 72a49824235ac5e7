"""``enhance reproduce table2|table3|table4|table5|figure1`` (also ``python -m paper ...``).

Registered with the enhance CLI through the ``enhance.commands`` entry point (pyproject.toml).
Exit status (``runkit.clitypes``): 0 done; 1 the run failed (missing data, a missing Table 2
result, no CUDA, ...: ``error: <message>`` on stderr, ``WEATHERGEN_TRACEBACK=1`` for the
traceback); 2 usage (a bad option value, e.g. ``table3 --scale huge``).
"""

from __future__ import annotations

import os

import click

from enhance.threads import passive_wait_policy
from paper.scales import SCALES, TASK_SCALES
from runkit.clitypes import CLIGroup

passive_wait_policy()  # before torch is imported

DEVICES = click.Choice(["auto", "cpu", "cuda"] + [f"cuda:{i}" for i in range(8)])


SCALE_HELP = {
    "smoke": "smoke: minutes on a 2-core CPU",
    "cpu": "cpu: <2 h on a 2-core CPU, two seeds",
    "full": "full: the paper's protocol",
}


def _options(
    scales: tuple[str, ...],
    work: str = "OUT/work-SCALE",
    threads: str = "the idle cores",
    used: bool = True,
    scale_help: dict[str, str] | None = None,
):
    """--scale --out --work --device --threads (the same on every subcommand); ``scale_help``
    overrides SCALE_HELP's line of a scale."""
    unused = "" if used else " (not used by this command)"
    helps = {**SCALE_HELP, **(scale_help or {})}

    def deco(f):
        for opt in reversed(
            [
                click.option(
                    "--scale",
                    type=click.Choice(list(scales)),
                    default=lambda: os.environ.get("SCALE", "smoke"),
                    show_default="$SCALE, else smoke",
                    help="; ".join(helps[x] for x in scales) + " (paper/scales.py)" + unused,
                ),
                click.option(
                    "--out",
                    type=click.Path(file_okay=False),
                    default="results",
                    show_default=True,
                    help="results folder (tables, figures)",
                ),
                click.option(
                    "--work",
                    type=click.Path(file_okay=False),
                    default=None,
                    show_default=work,
                    help="folder for shards, runs and cached stages" + unused,
                ),
                click.option(
                    "--device",
                    type=DEVICES,
                    default="auto",
                    show_default=True,
                    help="torch device (auto: CUDA when available)" + unused,
                ),
                click.option(
                    "--threads",
                    type=click.IntRange(min=1),
                    default=None,
                    show_default=threads,
                    help="torch CPU threads",
                ),
            ]
        ):
            f = opt(f)
        return f

    return deco


def _run(name: str, scale, out, work, device, threads) -> None:
    from paper.runner import run

    run(name, scale=scale, out=out, work=work, device=device, threads=threads)


@click.group(name="reproduce", cls=CLIGroup)
def reproduce():
    """Reproduce the paper's tables and Figure 1 into OUT (Markdown, JSON, CSV, PNG).

    Runtime failures (ReproduceError, OSError, ValueError, ...) exit with status 1, usage
    errors with 2."""


@reproduce.command()
@_options(SCALES)
def table2(**kw):
    """Table 2: PSNR / SSIM; synthesise, train the five models, evaluate; also figure1.png."""
    _run("table2", **kw)


TASK_OPTS = dict(
    work="OUT/work-tasks-SCALE",
    threads="$TORCH_THREADS, else 1 at smoke",
    scale_help={"cpu": "cpu: ~75 min on a 2-core CPU, the tasks side by side (after table2 cpu)"},
)


@reproduce.command()
@_options(TASK_SCALES, **TASK_OPTS)
def table3(**kw):
    """Table 3: task metrics on bad-weather, enhanced and task-driven enhanced images."""
    _run("table3", **kw)


@reproduce.command()
@_options(SCALES, used=False)
def table4(**kw):
    """Table 4: parameters and MACs at 1024 x 512 beside the paper (no training)."""
    _run("table4", **kw)


@reproduce.command()
@_options(TASK_SCALES, **TASK_OPTS)
def table5(**kw):
    """Table 5: ablation (task net, + enhancer, + training, + joint training, + FIE)."""
    _run("table5", **kw)


@reproduce.command()
@_options(SCALES, used=False)
def figure1(scale, out, work, device, threads):
    """Figure 1: SSIM against cost from OUT/table2.json (written by table2 too)."""
    from paper.runner import set_threads
    from paper.table2 import figure1 as draw

    set_threads(None, scale, threads)
    click.echo(draw(out))
