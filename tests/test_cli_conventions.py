"""The conventions both command lines share (runkit.clitypes, enhance.cli): help and defaults
on every option, --device auto, one SIZE type, exit 1 / 2, --split, registry task choices,
default output folders, and plugin commands from the ``enhance.commands`` entry points."""

from __future__ import annotations

import importlib.metadata
import json
import subprocess
import sys
from pathlib import Path

import click
import numpy as np
import pytest
from click.testing import CliRunner

from enhance.cli import main as enhance_main
from runkit.clitypes import SIZE, CLIGroup, RuntimeFailure, Size
from tests.conftest import TINY_ARGS as TINY
from weathergen.cli import main as weathergen_main

GROUP = "enhance.commands"


@pytest.fixture
def no_plugins(monkeypatch):
    monkeypatch.setattr(importlib.metadata, "entry_points", lambda **kw: [])


def all_commands():
    """(path, command, context) of every command of both CLIs, groups included."""
    out = []
    for name, root in (("weathergen", weathergen_main), ("enhance", enhance_main)):
        stack = [(name, root, root.make_context(name, [], resilient_parsing=True))]
        while stack:
            path, cmd, ctx = stack.pop()
            out.append((path, cmd, ctx))
            if isinstance(cmd, click.Group):
                for sub in cmd.list_commands(ctx):
                    c = cmd.get_command(ctx, sub)
                    sub_ctx = c.make_context(sub, [], parent=ctx, resilient_parsing=True)
                    stack.append((f"{path} {sub}", c, sub_ctx))
    return out


def options(cmd):
    return [p for p in cmd.params if isinstance(p, click.Option)]


def test_every_option_has_help_and_shows_its_default(no_plugins):
    commands = all_commands()
    names = {path for path, _, _ in commands}
    assert {"weathergen synth", "weathergen merge", "enhance train", "enhance eval-task"} <= names
    assert {"enhance pretrain-task", "enhance apply", "enhance export", "enhance cost"} <= names
    missing_help, missing_default = [], []
    for path, cmd, ctx in commands:
        for opt in options(cmd):
            if not (opt.help or "").strip():
                missing_help.append(f"{path} {opt.opts[0]}")
            default = opt.default
            unset = (  # None, click's UNSET sentinel, an off flag, an empty multiple
                not isinstance(default, (str, int, float, tuple, list))
                or default is False
                or (isinstance(default, (tuple, list)) and not default)
            )
            if unset or opt.hidden:
                continue
            record = opt.get_help_record(ctx)
            if record is None or "default:" not in record[1]:
                missing_default.append(f"{path} {opt.opts[0]}")
    assert not missing_help, f"options without help: {missing_help}"
    assert not missing_default, f"options whose default is not shown: {missing_default}"


def test_device_defaults_to_auto_everywhere(no_plugins):
    with_device = []
    for path, cmd, _ in all_commands():
        for opt in options(cmd):
            if opt.name == "device":
                with_device.append(path.split(" ", 1)[1])
                assert opt.default == "auto", path
                assert "auto" in opt.type.choices and "cpu" in opt.type.choices
    assert {"train", "eval", "pretrain-task", "eval-task", "apply"} <= set(with_device)
    from paper.cli import reproduce  # the plugin behind `enhance reproduce`

    for name, sub in reproduce.commands.items():
        device = [o for o in sub.params if o.name == "device"]
        assert not device or device[0].default == "auto", name


def test_resolve_device(monkeypatch):
    import torch

    from enhance.cli.common import resolve_device

    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    assert resolve_device("auto") == "cpu" and resolve_device("cpu") == "cpu"
    with pytest.raises(RuntimeFailure, match="CUDA is not available"):
        resolve_device("cuda:1")
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    assert resolve_device("auto") == "cuda"


def test_one_size_type_for_every_size_option(no_plugins):
    sized = []
    for path, cmd, _ in all_commands():
        for opt in options(cmd):
            if opt.name.endswith("size") and not isinstance(opt.type, click.types.IntParamType):
                assert isinstance(opt.type, Size), f"{path} {opt.opts[0]}: {opt.type!r}"
                sized.append(f"{path} {opt.opts[0]}")
            assert not (opt.nargs == 2 and "size" in opt.name), f"{path} {opt.opts[0]}"
    assert {
        "weathergen synth --size",
        "enhance cost --size",
        "enhance export --size",
        "enhance eval-task --size",
        "enhance eval-task --boxes-image-size",
        "enhance pretrain-task --boxes-image-size",
        "enhance train --boxes-image-size",
    } <= set(sized)


def test_size_type_parses_and_explains():
    assert SIZE.convert("512x256", None, None) == (512, 256)
    assert SIZE.convert(" 64X32 ", None, None) == (64, 32)
    assert SIZE.convert((64, 32), None, None) == (64, 32)
    for bad in ("big", "512", "512x", "x256", "1x2x3", "512*256", "5.5x3"):
        with pytest.raises(click.BadParameter, match="expected WIDTHxHEIGHT such as 1024x512"):
            SIZE.convert(bad, None, None)
    with pytest.raises(click.BadParameter, match="at least 16 px"):
        Size(minimum=16).convert("8x64", None, None)
    r = CliRunner().invoke(enhance_main, ["export", "--checkpoint", __file__, "--size", "64"])
    assert r.exit_code == 2 and "Invalid value for '--size'" in r.output


# --- exit codes -------------------------------------------------------------------------------


@click.group(cls=CLIGroup)
def fake_cli():
    """A group raising what the libraries raise."""


def _errors():
    from enhance.train import NonFiniteLoss
    from weathergen.datasets import DatasetError
    from weathergen.shards import ShardError

    return {
        "missing": FileNotFoundError(2, "No such file or directory", "/runs/x/best.pt"),
        "exists": FileExistsError("runs/x already holds a run (last.pt); pass --resume"),
        "shard": ShardError("shards: no shards for split 'x' (have ['all'])"),
        "dataset": DatasetError("a/b.png", "unreadable image"),
        "value": ValueError("--amp fp16 needs CUDA; on CPU use --amp bf16"),
        "nan": NonFiniteLoss("training loss became nan at step 3"),
        "os": OSError("disk quota exceeded"),
        "key": KeyError("unknown task 'x'; known: depth, detection, lane"),
        "memory": MemoryError(),
        "multiline": RuntimeError("Error(s) in loading state_dict:\n\tMissing key(s): a"),
        "bug": TypeError("an actual bug"),
    }


@fake_cli.command()
@click.argument("kind")
def boom(kind):
    raise _errors()[kind]


@fake_cli.command()
@click.option("--size", type=SIZE, required=True, help="a size")
def sized(size):
    click.echo(f"{size}")


EXPECTED = {
    "missing": "/runs/x/best.pt: No such file or directory",
    "exists": "runs/x already holds a run (last.pt); pass --resume",
    "shard": "shards: no shards for split 'x' (have ['all'])",
    "dataset": "a/b.png: unreadable image",
    "value": "--amp fp16 needs CUDA; on CPU use --amp bf16",
    "nan": "training loss became nan at step 3",
    "os": "disk quota exceeded",
    "key": "unknown task 'x'; known: depth, detection, lane",
    "memory": "out of memory",
    "multiline": "Error(s) in loading state_dict: Missing key(s): a",
}


@pytest.mark.parametrize("kind", sorted(EXPECTED))
def test_runtime_failures_exit_1_with_one_error_line(kind):
    r = CliRunner().invoke(fake_cli, ["boom", kind])
    assert r.exit_code == 1, r.output
    assert r.stderr == f"error: {EXPECTED[kind]}\n" and r.stdout == ""
    assert "Traceback" not in r.output


def test_bugs_keep_their_traceback_and_usage_errors_exit_2(monkeypatch):
    r = CliRunner().invoke(fake_cli, ["boom", "bug"])
    assert isinstance(r.exception, TypeError)  # not turned into an error: line
    r = CliRunner().invoke(fake_cli, ["boom"])  # missing argument
    assert r.exit_code == 2 and "Missing argument" in r.output
    r = CliRunner().invoke(fake_cli, ["sized", "--size", "big"])
    assert r.exit_code == 2 and "WIDTHxHEIGHT" in r.output
    r = CliRunner().invoke(fake_cli, ["sized", "--size", "64x32"])
    assert r.exit_code == 0 and r.output == "(64, 32)\n"
    monkeypatch.setenv("WEATHERGEN_TRACEBACK", "1")
    r = CliRunner().invoke(fake_cli, ["boom", "value"])
    assert isinstance(r.exception, ValueError)


def test_cli_imports_stay_light():
    code = (
        "import sys, weathergen.cli, runkit.clitypes\n"
        "bad = [m for m in sys.modules if m == 'torch' or m.split('.')[0] == 'enhance']\n"
        "assert not bad, bad\n"
        "import enhance.cli\n"
        "assert 'torch' not in sys.modules\n"
    )
    subprocess.run([sys.executable, "-c", code], check=True)


# --- --split, task choices, default outputs ----------------------------------------------------


@pytest.fixture(scope="module")
def folder_shards(tmp_path_factory):
    """Shards of a plain image folder: one split, 'all' (2 frames, 8 pairs, 64 x 32)."""
    from weathergen.imageio import write_png

    root = tmp_path_factory.mktemp("folder")
    images = root / "images"
    images.mkdir()
    rng = np.random.default_rng(0)
    for i in range(2):
        write_png(images / f"{i}.png", rng.integers(0, 255, (32, 64, 3), np.uint8))
    out = root / "shards"
    r = CliRunner().invoke(
        weathergen_main,
        ["synth", "--dataset", "folder", "--root", str(images), "--out", str(out)]
        + ["--size", "64x32", "--quiet"],
    )
    assert r.exit_code == 0, r.output
    return out


@pytest.mark.slow
def test_split_on_train_eval_and_eval_task(folder_shards, tmp_path, one_thread):
    from enhance.tasks import build_task, save_task

    runner = CliRunner()
    run = tmp_path / "run"
    args = ["train", str(folder_shards), "--model", "ours33", *TINY, "--out", str(run)]
    args += ["--crop", "32", "--batch-size", "2", "--max-steps", "1", "--quiet"]
    have = "(have ['all'])"
    r = runner.invoke(enhance_main, args)
    assert r.exit_code == 1, r.output
    assert r.stderr == (
        f"error: {folder_shards}: no shards for split 'train' {have}; choose one with --split\n"
    )
    r = runner.invoke(enhance_main, [*args, "--split", "all", "--val-samples", "2"])
    assert r.exit_code == 1 and "no shards for split 'test'" in r.stderr
    assert "--val-split" in r.stderr and not run.exists()
    r = runner.invoke(
        enhance_main, [*args, "--split", "all", "--val-split", "all"] + ["--val-samples", "2"]
    )
    assert r.exit_code == 0, r.output
    assert "trained ours33: 1 steps" in r.output
    ck = run / "last.pt"

    r = runner.invoke(enhance_main, ["eval", str(folder_shards), "--checkpoint", str(ck)])
    assert r.exit_code == 1 and "no shards for split 'test' (have ['all'])" in r.stderr
    assert "Traceback" not in r.output
    r = runner.invoke(
        enhance_main,
        ["eval", str(folder_shards), "--checkpoint", str(ck), "--split", "all", "--quiet"],
    )
    assert r.exit_code == 0, r.output
    doc = json.loads((run / "eval-all" / "eval.json").read_text())
    assert doc["results"][0]["split"] == "all" and doc["results"][0]["images"] == 8

    depth = tmp_path / "depth.pt"
    save_task(build_task("depth"), depth)
    task_args = ["eval-task", str(folder_shards), "--task", "depth", "--task-checkpoint"]
    task_args += [str(depth), "--limit", "1", "--out", str(tmp_path / "d.json")]
    r = runner.invoke(enhance_main, task_args)
    assert r.exit_code == 1 and "no shards for split 'test' (have ['all'])" in r.stderr
    r = runner.invoke(enhance_main, [*task_args, "--split", "all"])
    assert r.exit_code == 0, r.output
    rows = json.loads((tmp_path / "d.json").read_text())["rows"]
    assert list(rows) == ["degraded", "clean"] and rows["clean"]["n"] == 1


def test_task_choices_come_from_the_registry(shards, monkeypatch, no_plugins):
    from enhance.tasks import base, list_tasks

    for path, cmd, _ in all_commands():
        for opt in options(cmd):
            if opt.name in ("task", "task_name"):
                assert tuple(opt.type.choices) == tuple(list_tasks()), path
    monkeypatch.setitem(base._TASKS, "toy", lambda **kw: None)
    r = CliRunner().invoke(enhance_main, ["train", str(shards), "--task", "toy", "--out", "x"])
    assert r.exit_code == 2 and "--task needs --task-checkpoint" in r.output  # toy accepted
    r = CliRunner().invoke(enhance_main, ["train", str(shards), "--task", "nope", "--out", "x"])
    assert r.exit_code == 2 and "'nope' is not one of" in r.output and "'toy'" in r.output


def test_eval_task_rows_and_default_output_folder(shards, tmp_path, monkeypatch, one_thread):
    import torch

    from enhance.models import build
    from enhance.tasks import build_task, save_task

    (tmp_path / "task").mkdir()
    (tmp_path / "enh").mkdir()
    task_ck = tmp_path / "task" / "lane.pt"
    save_task(build_task("lane", hidden=32), task_ck)
    enh = tmp_path / "enh" / "enh.pt"
    net = build("ours33", stages=1)
    torch.save(
        {"model": "ours33", "model_kwargs": {"stages": 1}, "state_dict": net.state_dict()}, enh
    )
    cwd = tmp_path / "cwd"
    cwd.mkdir()
    monkeypatch.chdir(cwd)
    base = ["eval-task", str(shards), "--task", "lane", "--task-checkpoint", str(task_ck)]
    base += ["--limit", "2"]

    r = CliRunner().invoke(enhance_main, [*base, "--enhancer", str(enh)])
    assert r.exit_code == 0, r.output
    out = tmp_path / "enh" / "eval-lane-test.json"  # beside the enhancer it evaluates
    assert f"wrote {out} and {out.with_suffix('.md')}" in r.stderr
    doc = json.loads(out.read_text())
    assert list(doc["rows"]) == ["degraded", "clean", "ours33 (enh.pt)"]
    assert all(row["n"] == 2 for row in doc["rows"].values())
    assert "| ours33 (enh.pt) |" in out.with_suffix(".md").read_text()

    r = CliRunner().invoke(enhance_main, [*base, "--input", "degraded", "--enhancer", str(enh)])
    assert r.exit_code == 0, r.output
    assert list(json.loads(out.read_text())["rows"]) == ["degraded", "ours33 (enh.pt)"]

    r = CliRunner().invoke(enhance_main, [*base, "--split", "train"])
    assert r.exit_code == 0, r.output
    beside_task = tmp_path / "task" / "eval-lane-train.json"
    assert list(json.loads(beside_task.read_text())["rows"]) == ["degraded", "clean"]
    assert list(cwd.iterdir()) == []  # nothing written into the working directory


def test_eval_task_runs_the_enhancer_as_enhance_eval_does(
    shards, tmp_path, monkeypatch, one_thread
):
    """eval-task runs each --enhancer through the very calls enhance eval makes: the model in
    ``enhance.evaluate.inference_form`` (BatchNorm folded, fused, streamed where the net
    allows), each frame through ``enhance.evaluate.enhance_images``.  Both commands on one
    checkpoint and the same test frames: eval-task's enhanced frames equal eval's within the
    1e-6 of fused inference (the same calls: bit for bit here), and the plain eval-mode model's
    within 1e-5.  Fails if eval-task goes back to calling the module itself (issue 31: 50-75 s
    per image against eval's 16 s).  The row's metrics are not compared: an untrained lane
    net's near-equal logits flip with float rounding."""
    import torch

    import enhance.evaluate
    from enhance.engine.checkpoint import load_enhancer
    from enhance.inference.stream import StreamedModel
    from enhance.tasks import build_task, save_task

    run, task_ck = tmp_path / "run", tmp_path / "lane.pt"
    save_task(build_task("lane", hidden=32), task_ck)
    args = ["train", str(shards), "--model", "ours33", *TINY, "--model-arg", "residual=none"]
    args += ["--crop", "32", "--batch-size", "2", "--max-steps", "1", "--quiet"]
    r = CliRunner().invoke(enhance_main, [*args, "--val-samples", "0", "--out", str(run)])
    assert r.exit_code == 0, r.output
    ck = run / "last.pt"
    forms, calls = [], {"eval": [], "eval-task": []}
    real_form, real_images = enhance.evaluate.inference_form, enhance.evaluate.enhance_images

    def form(model, device):
        forms.append(real_form(model, device))
        return forms[-1]

    def images(model, x, *a, **kw):
        y = real_images(model, x, *a, **kw)
        calls[command].append((model, x.detach().cpu().clone(), y.clone()))
        return y

    monkeypatch.setattr(enhance.evaluate, "inference_form", form)
    monkeypatch.setattr(enhance.evaluate, "enhance_images", images)
    command = "eval"
    r = CliRunner().invoke(
        enhance_main, ["eval", str(shards), "--checkpoint", str(ck), "--limit", "4", "--quiet"]
    )
    assert r.exit_code == 0, r.output
    command = "eval-task"
    args = ["eval-task", str(shards), "--task", "lane", "--task-checkpoint", str(task_ck)]
    args += ["--limit", "2", "--input", "degraded", "--enhancer", str(ck)]
    r = CliRunner().invoke(enhance_main, [*args, "--out", str(tmp_path / "ev.json")])
    assert r.exit_code == 0, r.output
    assert json.loads((tmp_path / "ev.json").read_text())["rows"]["ours33 (last.pt)"]["n"] == 2

    assert len(forms) == 2 and len(calls["eval-task"]) == 2, (len(forms), calls.keys())
    assert all(m is forms[1] for m, _, _ in calls["eval-task"])  # the inference form, not a copy
    assert sum(isinstance(m, torch.nn.BatchNorm2d) for m in forms[1].modules()) == 0  # folded
    assert type(forms[1]) is type(forms[0])  # the same form as eval's
    assert isinstance(forms[0], StreamedModel)  # row-streamed on the CPU, as ours33 allows
    plain, _ = load_enhancer(ck)  # what eval-task ran before
    for _, x, got in calls["eval-task"]:
        same = [y for _, x_eval, y in calls["eval"] if torch.equal(x_eval, x)]
        assert same, "eval-task enhanced a frame eval did not"
        assert (got - same[0]).abs().max() <= 1e-6
        with torch.no_grad():
            want = plain(x).clamp(0, 1)
        assert (got - want).abs().max() < 1e-5 and (want - x).abs().max() > 1e-2


# --- plugins -----------------------------------------------------------------------------------


@click.command()
def hello():
    """Say hello (a plugin command)."""
    click.echo("hello from a plugin")


@click.command()
@click.argument("what")
def fake_reproduce(what):
    """The paper package's reproduce."""
    click.echo(f"paper reproduce {what}")


@click.command()
def failing():
    """A plugin hitting a missing file."""
    raise FileNotFoundError(2, "No such file or directory", "results/table2.json")


NOT_A_COMMAND = object()


def _entry_points(*pairs):
    eps = [importlib.metadata.EntryPoint(name, value, GROUP) for name, value in pairs]
    eps.append(importlib.metadata.EntryPoint("other", f"{__name__}:hello", "other.group"))

    def entry_points(**kw):
        return [ep for ep in eps if ep.group == kw.get("group")]

    return entry_points


def test_plugin_commands_and_broken_plugins(monkeypatch):
    me = __name__
    monkeypatch.setattr(
        importlib.metadata,
        "entry_points",
        _entry_points(
            ("hello", f"{me}:hello"),
            ("broken", "no_such_module_for_enhance_tests:cmd"),
            ("notcmd", f"{me}:NOT_A_COMMAND"),
            ("train", f"{me}:hello"),  # may not replace a built-in
            ("reproduce", f"{me}:fake_reproduce"),  # as the paper package adds it
            ("failing", f"{me}:failing"),
        ),
    )
    runner = CliRunner()
    r = runner.invoke(enhance_main, ["--help"])
    assert r.exit_code == 0, r.output
    listed = r.stdout.split("Commands:")[1]
    assert "hello" in listed and "Say hello" in listed and "failing" in listed
    assert "broken" not in listed and "notcmd" not in listed
    assert "'broken' (no_such_module_for_enhance_tests:cmd) could not be loaded" in r.stderr
    assert "ModuleNotFoundError" in r.stderr and "'notcmd'" in r.stderr
    assert "'train'" in r.stderr and "built-in" in r.stderr
    r = runner.invoke(enhance_main, ["hello"])
    assert r.exit_code == 0 and r.stdout == "hello from a plugin\n"
    r = runner.invoke(enhance_main, ["reproduce", "table2"])
    assert r.exit_code == 0 and r.stdout == "paper reproduce table2\n"
    r = runner.invoke(enhance_main, ["failing"])
    assert r.exit_code == 1
    assert r.stderr.endswith("error: results/table2.json: No such file or directory\n")
    # the built-in commands work, without importing any plugin
    r = runner.invoke(enhance_main, ["cost", "--model", "prenet", "--format", "json"])
    assert r.exit_code == 0 and r.stderr == "", r.output
    assert json.loads(r.stdout)[0]["params"] == 168_963
    r = runner.invoke(enhance_main, ["nope"])
    assert r.exit_code == 2 and "No such command 'nope'" in r.output


def test_unreadable_entry_points_do_not_break_the_cli(monkeypatch):
    def broken(**kw):
        raise RuntimeError("bad metadata")

    monkeypatch.setattr(importlib.metadata, "entry_points", broken)
    r = CliRunner().invoke(enhance_main, ["--help"])
    assert r.exit_code == 0 and "train" in r.stdout
    assert "could not read the 'enhance.commands' entry points: bad metadata" in r.stderr


def test_console_scripts():
    text = (Path(__file__).resolve().parents[1] / "pyproject.toml").read_text()
    assert 'enhance = "enhance.cli:main"' in text and 'weathergen = "weathergen.cli:main"' in text
    assert isinstance(enhance_main, click.Group) and isinstance(weathergen_main, click.Group)


def test_pretrain_task_defaults(shards, tmp_path, monkeypatch, one_thread):
    monkeypatch.chdir(tmp_path)
    args = ["pretrain-task", str(shards), "--task", "lane", "--task-kwargs", '{"hidden": 32}']
    args += ["--steps", "1", "--batch-size", "2", "--eval-limit", "1", "--quiet"]
    r = CliRunner().invoke(enhance_main, [*args, "--split", "nope"])
    assert r.exit_code == 1, r.output
    assert r.stderr.strip() == (
        f"error: {shards}: no shards for split 'nope' (have ['test', 'train']); "
        "choose one with --split"
    )
    r = CliRunner().invoke(enhance_main, [*args, "--task-kwargs", "[1]"])
    assert r.exit_code == 2 and "must be a JSON object" in r.output
    r = CliRunner().invoke(enhance_main, args)  # no --out, no --device
    assert r.exit_code == 0, r.output
    run = tmp_path / "runs" / "task-lane"
    assert (run / "task.pt").is_file() and (run / "metrics.json").is_file()


def test_library_warnings_get_a_line_of_their_own_under_a_progress_bar(monkeypatch):
    """A warning logged (or warnings.warn-ed) while synth's tqdm bar is drawn starts its own
    line: the bar is cleared and redrawn below it, not glued to its end."""
    import io
    import logging
    import sys
    import warnings

    from tqdm import tqdm

    from weathergen.cli import report_library_logs

    err = io.StringIO()
    monkeypatch.setattr(sys, "stderr", err)
    monkeypatch.setattr(warnings, "showwarning", warnings.showwarning)
    report_library_logs()
    with tqdm(total=4, file=sys.stderr, desc="synth", mininterval=0) as bar:
        bar.update(1)
        logging.getLogger("weathergen.test").warning("first problem")
        warnings.warn("second problem", RuntimeWarning, stacklevel=1)
        bar.update(1)
    pieces = [p.strip() for p in err.getvalue().replace("\r", "\n").split("\n")]
    assert "warning: first problem" in pieces and "warning: second problem" in pieces
    assert not any("synth" in p and "problem" in p for p in pieces)


def test_the_alpha_help_states_each_task_s_default_as_the_tasks_hold_it(no_plugins):
    """`--alpha`'s help said only "the task's paper value"; its values must stay the tasks'."""
    import re

    from enhance.tasks import build_task, list_tasks

    (path, cmd, ctx) = next(c for c in all_commands() if c[0] == "enhance train")
    alpha = next(o for o in options(cmd) if o.opts[0] == "--alpha")
    stated = dict(re.findall(r"(\w+) ([\d.]+)", alpha.help.split("paper value:")[1]))
    held = {name: build_task(name).default_alpha for name in list_tasks()}
    assert {k: float(v) for k, v in stated.items()} == held
