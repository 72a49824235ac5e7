"""The README runs: every command of its fenced ``bash`` blocks and its ``python`` snippet.

The commands are run as a user would type them, in README order, in one temporary folder (so a
command can use what an earlier one wrote: ``shards/``, ``runs/ours33/best.pt``, ...), with the
``weathergen`` / ``enhance`` of this interpreter's environment on PATH and ``OMP_NUM_THREADS=1``.
The first command of each of the two programs runs as its console script in a fresh process, the
later ones through the same click entry point in the test's process (saving a fresh torch,
dynamo and matplotlib import, ~5 s, per command); ``python`` commands always run in a process.
Only the sizes are made tiny, by the documented table ``SUBSTITUTIONS`` below. A command is
either run or listed in ``SKIPPED`` with its reason; one that is neither (a new kind of command)
fails the test, and so does a ``SKIPPED`` entry that no longer matches any README command.
Folders and files a user brings (``my_images/``, ``camera/``, ``camera.json``) are made by
``INPUTS`` before the first command that names them.
"""

from __future__ import annotations

import json
import math
import os
import re
import shlex
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[1]
README = REPO / "README.md"
BIN = Path(sys.executable).parent
TINY_SIZE = "64x32"

# README command (regex on the command line as written) -> why the test does not run it.
# Make targets are still checked with `make -n TARGET` (the target exists and expands).
SKIPPED: dict[str, str] = {
    r"^make demo$": "creates .venv and synthesises 24 frames at 1024x512 (minutes); its four "
    "commands (synth demo, verify, inspect, preview) are README commands run here",
    r"^make test$": "the whole suite (this test is part of it)",
    r"^make bench": "benchmarks: minutes to tens of minutes, run by hand (benchmarks/)",
    r"^(\S+=\S+ )*make reproduce-table[2-5]( reproduce-table[2-5])*$": "the paper's tables: "
    "20 min to hours; tests/test_reproduce.py checks their planning and table writing, and "
    "table4 end to end",
    r"--dataset (kitti|tusimple)": "needs the KITTI / TuSimple download; "
    "tests/test_datasets_real.py runs both readers on the ../shared/data samples, "
    "tests/test_kitti_object.py the object-benchmark reader on a layout built from them",
    r"^enhance reproduce table4 ": "run as written, in-process, by tests/test_reproduce.py "
    "(test_cli_table4_writes_markdown_json_csv); a fresh process spends ~20 s warming up the "
    "meta-device kernels that `enhance cost --all` (run here) already exercises",
    r"examples/train_demo\.py": "synthesises 8 + 8 frames at 256 x 128, trains, scores all 32 "
    "test pairs and exports to ONNX: 409 s with --steps 1 on a 2-core CPU at load ~15, over the "
    "test's share; test_each_example_takes_help_and_writes_nothing runs it with --help, and its "
    "API calls are the ones the enhance commands run here make",
    r"Depth-Anything-V2|depth_anything_v2": "exports Depth Anything V2 to ONNX on the user's "
    "machine (its repository and weights are downloaded); tests/test_depth_model.py runs "
    "synth --depth-model with tiny ONNX networks built in the test",
    r"examples/train_online\.py": "40 training steps of ours33 on weather rendered on the fly "
    "(minutes on one core); its --help runs below, and tests/test_transforms.py / "
    "tests/test_train_online.py run the same transform, dataset and training paths",
}

# What the test changes in a README command before running it (and why it stays the same run).
SUBSTITUTIONS = """
weathergen synth     --size WxH -> 64x32 (added when absent: the default is 1024x512)
weathergen synth     --demo-frames N -> 2 (added for --dataset demo when absent)
weathergen synth     --workers N -> 1 (one core)
enhance train        --max-steps N -> ceil(N / 20) (added as 2 when absent; the CPU-sized
                     40 / 60 keep the resume example's first run / continuation as 2 / 3)
enhance pretrain-task --steps N -> ceil(N / 100)
enhance train        --crop N -> 32 (the frames are 64x32); added when absent (full frames),
                     except with --task (the README's task-driven runs are full frames)
enhance train        --batch-size N -> 2 (added when absent: the default is 8)
enhance train        --val-samples N -> 2
enhance train        --memory-budget N -> N + 16 (later commands run in the test's process,
                     which holds more than a fresh one; tests/test_memplan.py tests the budget)
enhance eval         --save-images N -> 1
enhance apply        --tile N -> 32
enhance export       --size 64x32 and --exporter legacy added when absent (the default dynamo
                     exporter takes ~40 s of CPU; tests/test_export.py runs it)
enhance *            --threads 1 added where the command takes --threads
.venv/bin/python     -> this interpreter; examples/ -> the repository's examples/
"""

PROGRAMS = ("weathergen", "enhance", ".venv/bin/python")  # what the runner runs; make: SKIPPED
THREADED = {"train", "eval", "apply", "pretrain-task", "eval-task"}


@dataclass
class Command:
    line: str  # as written (continuations joined, comment removed)
    env: dict[str, str]
    argv: list[str]
    comment: str = ""  # the line's comment, after its `#`


def readme_blocks(text: str | None = None) -> list[tuple[str, str]]:
    """(language, body) of every fenced block, in order."""
    text = README.read_text() if text is None else text
    return [(m[1], m[2]) for m in re.finditer(r"^```(\w*)\n(.*?)^```", text, re.M | re.S)]


def bash_commands(body: str) -> list[Command]:
    """The commands of one bash block: backslash continuations joined, comments dropped,
    leading VAR=value words taken as environment."""
    out = []
    for line in re.sub(r"\\\n", " ", body).splitlines():
        words = shlex.split(line, comments=True)
        if not words:
            continue
        env = {}
        while words and re.fullmatch(r"[A-Z_][A-Z0-9_]*=\S*", words[0]):
            k, v = words.pop(0).split("=", 1)
            env[k] = v
        text = " ".join(f"{k}={v}" for k, v in env.items()) + (" " if env else "")
        comment = re.search(r"(?:^|\s)#\s*(.*)$", line)
        out.append(Command(text + shlex.join(words), env, words, comment[1] if comment else ""))
    return out


def skip_reason(cmd: Command) -> str | None:
    for pattern, reason in SKIPPED.items():
        if re.search(pattern, cmd.line):
            return reason
    return None


def _set(argv: list[str], option: str, value, add: bool = False) -> list[str]:
    """argv with ``option``'s value replaced by ``value(old)`` (or added when ``add``)."""
    argv = list(argv)
    if option in argv:
        i = argv.index(option) + 1
        argv[i] = str(value(argv[i]) if callable(value) else value)
    elif add:
        argv += [option, str(value(None) if callable(value) else value)]
    return argv


def _hundredth(n: str | None) -> int:
    return 2 if n is None else max(1, math.ceil(int(n) / 100))


def _twentieth(n: str | None) -> int:
    return 2 if n is None else max(1, math.ceil(int(n) / 20))


def tiny(cmd: Command) -> list[str]:
    """The argv the test runs: ``SUBSTITUTIONS`` applied."""
    a = list(cmd.argv)
    if a[0] == ".venv/bin/python":
        a[0] = sys.executable
        a[1:] = [str(REPO / w) if w.startswith("examples/") else w for w in a[1:]]
        return a
    if a[:2] == ["weathergen", "synth"]:
        a = _set(a, "--size", TINY_SIZE, add=True)
        a = _set(a, "--workers", 1)
        if "--dataset" not in a or a[a.index("--dataset") + 1] == "demo":
            a = _set(a, "--demo-frames", 2, add=True)
    if a[0] == "enhance":
        sub = a[1]
        if sub == "train":
            a = _set(a, "--max-steps", _twentieth, add=True)
            a = _set(a, "--crop", 32, add="--task" not in a)
            a = _set(a, "--batch-size", 2, add=True)
            a = _set(a, "--val-samples", 2)
            a = _set(a, "--memory-budget", lambda v: float(v) + 16)
        if sub == "pretrain-task":
            a = _set(a, "--steps", _hundredth)
        if sub == "eval":
            a = _set(a, "--save-images", 1)
        if sub == "apply":
            a = _set(a, "--tile", 32)
        if sub == "export":
            a = _set(a, "--size", TINY_SIZE, add=True)
            a = _set(a, "--exporter", "legacy", add=True)
        if sub in THREADED:
            a = _set(a, "--threads", 1, add=True)
    a[0] = str(BIN / a[0]) if a[0] in ("weathergen", "enhance") else a[0]
    return a


def _images(folder: Path, n: int, size: tuple[int, int]) -> None:
    """``n`` smooth RGB PNGs of ``size`` (W, H): what a user's own frames stand in for."""
    import cv2

    folder.mkdir(parents=True, exist_ok=True)
    w, h = size
    rng = np.random.default_rng(0)
    yy, xx = np.mgrid[0:h, 0:w]
    for i in range(n):
        img = np.stack([(xx * (3 + i) + yy * c * 5) % 256 for c in range(3)], -1)
        img = np.clip(img + rng.normal(0, 8, img.shape), 0, 255).astype(np.uint8)
        cv2.imwrite(str(folder / f"frame{i:02d}.png"), img)


# folder or file a README command reads but no README command makes -> how the test makes it
KITTI_K = {"K": [[721.5377, 0, 609.5593], [0, 721.5377, 172.854], [0, 0, 1]]}
INPUTS = {
    "my_images/": lambda d: _images(d / "my_images", 3, (1242, 375)),  # KITTI's size
    "camera/": lambda d: _images(d / "camera", 2, (80, 48)),
    "camera.json": lambda d: (d / "camera.json").write_text(json.dumps(KITTI_K)),
}


def _run(argv: list[str], cwd: Path, env: dict, label: str) -> None:
    t0 = time.perf_counter()
    res = subprocess.run(argv, cwd=cwd, env=env, capture_output=True, text=True, timeout=600)
    assert res.returncode == 0, (
        f"README command failed (exit {res.returncode}): {label}\nran: {shlex.join(argv)}\n"
        f"--- stdout\n{res.stdout[-3000:]}\n--- stderr\n{res.stderr[-5000:]}"
    )
    print(f"{time.perf_counter() - t0:6.1f} s  {label}")  # shown by pytest -s


def _run_in_process(argv: list[str], env: dict, label: str) -> None:
    """A ``weathergen`` / ``enhance`` command through its click entry point in this process
    (cwd already set): the same parsing, exit codes and output as the console script, without
    a fresh interpreter importing torch, dynamo and matplotlib again (~5 s a command)."""
    from click.testing import CliRunner

    from enhance.cli import main as enhance_main
    from weathergen.cli import main as weathergen_main

    program = {"weathergen": weathergen_main, "enhance": enhance_main}[Path(argv[0]).name]
    t0 = time.perf_counter()
    res = CliRunner().invoke(program, argv[1:], env=env, catch_exceptions=False)
    assert res.exit_code == 0, (
        f"README command failed (exit {res.exit_code}): {label}\nran: {shlex.join(argv)}\n"
        f"--- output\n{res.output[-5000:]}"
    )
    print(f"{time.perf_counter() - t0:6.1f} s  {label} (in process)")


def test_every_readme_command_is_run_or_skipped():
    """Static checks (no command is run): each README command is one the runner knows or one
    skipped with a reason; each skip still matches a README command; no CPU example asks for
    emulated bf16; the API snippet is there."""
    commands, langs = [], []
    for lang, body in readme_blocks():
        langs.append(lang)
        if lang == "bash":
            commands += bash_commands(body)
    assert set(langs) <= {"bash", "python"}, f"a fenced block the test cannot run: {langs}"
    assert langs.count("python") >= 1 and len(commands) > 20
    unknown = [c.line for c in commands if not skip_reason(c) and c.argv[0] not in PROGRAMS]
    assert not unknown, f"README commands neither run nor in SKIPPED: {unknown}"
    stale = [p for p in SKIPPED if not any(re.search(p, c.line) for c in commands)]
    assert not stale, f"SKIPPED entries that match no README command: {stale}"
    bf16 = [c.line for c in commands if "--amp bf16" in c.line]
    assert not bf16, f"--amp bf16 is emulated (slow) on most CPUs; use --amp auto: {bf16}"


def click_command(argv: list[str]):
    """(the click command a ``weathergen`` / ``enhance`` argv names, or None; the index of its
    first argument), through nested groups (``enhance reproduce table4``)."""
    import click

    from enhance.cli import main as enhance_main
    from weathergen.cli import main as weathergen_main

    sub, k = {"weathergen": weathergen_main, "enhance": enhance_main}[Path(argv[0]).name], 1
    while isinstance(sub, click.Group):
        sub, k = sub.get_command(click.Context(sub), argv[k]), k + 1
    return sub, k


def parse_only(cmd: Command) -> None:
    """Parse a README command as its program would, here (paths it reads must exist), without
    running it: unknown options, bad values and missing files fail."""
    import click

    sub, k = click_command(cmd.argv)
    assert sub is not None, f"no such command: {cmd.line}"
    try:
        sub.make_context(cmd.argv[k - 1], list(cmd.argv[k:]))
    except click.ClickException as e:
        pytest.fail(f"README command does not parse: {cmd.line}\n{e.format_message()}")


def _out(cmd: Command) -> str | None:
    return cmd.argv[cmd.argv.index("--out") + 1] if "--out" in cmd.argv else None


# the README's training and evaluation examples: each states its time (issue 31 item 1)
TIMED = (("enhance", "train"), ("enhance", "eval"), ("enhance", "eval-task"))
TIMED += (("enhance", "pretrain-task"), (".venv/bin/python", "examples/train_demo.py"))
MEASURED = re.compile(r"\b\d+(\.\d+)? (s|min|h)\b.*peak RSS [\d.]+ [MG]iB.*load ~[\d.]+")
ESTIMATE = re.compile(r"\bestimate\b.*?~[\d.]+ (s|min|h)\b")


def timed(cmd: Command) -> bool:
    return tuple(cmd.argv[:2]) in TIMED


def test_each_training_and_eval_example_states_its_time_and_has_a_cpu_sized_variant():
    """Every README training / evaluation command says how long it runs: measured (wall time,
    peak RSS and the load of the machine it ran on: "2 min 10 s, peak RSS 1.2 GiB (2-core CPU,
    load ~4)"), or, where that is hours, an estimate (per step measured x steps) followed at
    once by its CPU-sized variant (comment "CPU-sized: ..."), the same program and sub-command,
    measured.  A new long example without its time or its CPU-sized variant fails here."""
    blocks = [bash_commands(b) for lang, b in readme_blocks() if lang == "bash"]
    n = 0
    for cmds in blocks:
        for i, cmd in enumerate(cmds):
            if not timed(cmd):
                continue
            n += 1
            if ESTIMATE.search(cmd.comment):
                nxt = cmds[i + 1] if i + 1 < len(cmds) else None
                assert nxt is not None and nxt.argv[:2] == cmd.argv[:2], (
                    f"an estimated (long) README command needs its CPU-sized variant on the next "
                    f"line: {cmd.line}"
                )
                assert nxt.comment.startswith("CPU-sized"), (cmd.line, nxt.line, nxt.comment)
            else:
                assert MEASURED.search(cmd.comment), (
                    f"README command states no measured time / peak RSS / load, nor an "
                    f"estimate: {cmd.line}  # {cmd.comment}"
                )
    assert n >= 15, n


def test_readme_options_exist():
    """Every ``--option`` a README ``weathergen`` / ``enhance`` command types is an option of
    that sub-command (no command is run: a renamed option fails `make test-fast` too)."""
    bad = []
    for lang, body in readme_blocks():
        for cmd in bash_commands(body) if lang == "bash" else []:
            if cmd.argv[0] not in ("weathergen", "enhance"):
                continue
            sub, k = click_command(cmd.argv)
            if sub is None:
                bad.append(f"{cmd.line}: no sub-command {cmd.argv[k - 1]!r}")
                continue
            names = {o for p in sub.params for o in (*p.opts, *p.secondary_opts)}
            bad += [
                f"{cmd.line}: {w.split('=')[0]}"
                for w in cmd.argv[k:]
                if w.startswith("--") and w.split("=")[0] not in names
            ]
    assert not bad, f"README options the commands do not have: {bad}"


def test_parser_handles_env_continuations_and_comments():
    body = "SCALE=cpu make reproduce-table2   # a comment\n\n# only a comment\n"
    body += "enhance train shards/ --model ours33 \\\n    --max-steps 400 --out 'runs/a b'\n"
    cmds = bash_commands(body)
    assert [c.env for c in cmds] == [{"SCALE": "cpu"}, {}]
    assert cmds[0].line == "SCALE=cpu make reproduce-table2" and skip_reason(cmds[0])
    argv = tiny(cmds[1])
    assert argv[argv.index("--max-steps") + 1] == "20" and "runs/a b" in argv
    assert argv[argv.index("--threads") + 1] == "1" and argv[0] == str(BIN / "enhance")


def test_parse_only_fails_on_what_the_program_would_refuse(tmp_path, monkeypatch):
    """The long commands are parsed, not run: an unknown option, a value out of range and a
    missing input each fail, as the program itself would refuse them."""
    monkeypatch.chdir(tmp_path)
    (tmp_path / "shards").mkdir()
    parse_only(bash_commands("enhance train shards/ --model ours33 --max-steps 200\n")[0])
    for line in (
        "enhance train shards/ --model ours33 --max-step 200",
        "enhance train shards/ --model ours33 --max-steps 0",
        "enhance eval shards/ --checkpoint runs/none/best.pt",
    ):
        with pytest.raises(pytest.fail.Exception, match="does not parse"):
            parse_only(bash_commands(line + "\n")[0])


@pytest.mark.slow
def test_readme_runs(tmp_path, monkeypatch):
    """Every README command and the API snippet, in README order, at the tiny sizes. The first
    command of each program runs as its console script in a fresh process; the later ones
    through the same click entry point in this process (see ``_run_in_process``)."""
    monkeypatch.chdir(tmp_path)
    env = {**os.environ, "OMP_NUM_THREADS": "1", "WEATHERGEN_TRACEBACK": "1"}
    env["PATH"] = f"{BIN}{os.pathsep}{env.get('PATH', '')}"
    made: set[str] = set()
    started: set[str] = set()  # programs whose console script already ran once
    ran: list[Command | str] = []
    parsed: list[Command] = []  # long commands, run as their CPU-sized variants
    skipped = 0
    for n, (lang, body) in enumerate(readme_blocks()):
        if lang == "python":
            script = tmp_path / f"readme_snippet_{n}.py"
            script.write_text(body)
            _run([sys.executable, str(script)], tmp_path, env, f"```python block {n}")
            ran.append(f"python block {n}")
            continue
        cmds = bash_commands(body)
        for i, cmd in enumerate(cmds):
            variant = cmds[i + 1] if i + 1 < len(cmds) else None
            if variant is not None and variant.comment.startswith("CPU-sized"):
                # a long command: parsed here (its inputs exist: the CPU-sized commands before
                # it made them), run as its CPU-sized variant, next, into the same --out
                assert variant.argv[:2] == cmd.argv[:2] and _out(variant) == _out(cmd), (
                    cmd.line,
                    variant.line,
                )
                parse_only(cmd)
                parsed.append(cmd)
                continue
            if skip_reason(cmd):
                skipped += 1
                if cmd.argv[0] == "make":  # the target exists and its recipe expands
                    dry = ["make", "-n", "-C", str(REPO), *cmd.argv[1:]]
                    _run(dry, tmp_path, {**env, **cmd.env}, f"(make -n) {cmd.line}")
                continue
            for folder, make in INPUTS.items():
                if folder not in made and folder in cmd.argv:
                    make(tmp_path)
                    made.add(folder)
            argv = tiny(cmd)
            if cmd.argv[0] in ("weathergen", "enhance") and cmd.argv[0] in started:
                _run_in_process(argv, cmd.env, cmd.line)
            else:
                _run(argv, tmp_path, {**env, **cmd.env}, cmd.line)
                started.add(cmd.argv[0])
            ran.append(cmd)
    assert len(ran) > 20 and skipped > 0 and len(parsed) >= 8, (len(ran), skipped, len(parsed))
    # what the README says these commands write
    assert (tmp_path / "runs/ours33/eval-test/eval.json").is_file()
    assert (tmp_path / "runs/ours33/eval-test/eval.md").is_file()
    assert (tmp_path / "runs/ours33/eval-test/images/test-00000.png").is_file()
    log = json.loads((tmp_path / "runs/ours33/log.json").read_text())
    assert [s["step"] for s in log["steps"]] == [1, 2, 3]  # trained 2, resumed to 3
    assert (tmp_path / "runs/ours33/best.onnx").is_file()
    assert (tmp_path / "runs/task-lane/task.pt").is_file()
    # "the output is the same bytes whichever way it was run" (workers, parts + merge, Dask)
    sums = {
        d: [
            (s["file"], s["sha256"])
            for s in json.loads((tmp_path / d / "manifest.json").read_text())["shards"]
        ]
        for d in ("shards", "shards_merged", "shards_dask")
    }
    assert sums["shards"] == sums["shards_merged"] == sums["shards_dask"], sums
    assert sorted(p.name for p in (tmp_path / "enhanced").iterdir()) == [
        "frame00.png",
        "frame01.png",
    ]
    # eval-task: one row per --input (degraded, clean) plus one per --enhancer, beside the first
    rows = json.loads((tmp_path / "runs/ours33/eval-lane-test.json").read_text())["rows"]
    eval_task = next(
        c for c in ran if isinstance(c, Command) and c.argv[:2] == ["enhance", "eval-task"]
    )
    n_enhancers = eval_task.argv.count("--enhancer")
    assert len(rows) == 2 + n_enhancers, (
        f"eval-task rows {list(rows)}: one per --enhancer expected (rows are keyed by model name "
        "and file name in enhance/cli/task.py, so two best.pt of one model collide)"
    )
    assert (tmp_path / "runs/ours33/eval-lane-test.md").is_file()


@pytest.mark.parametrize("example", sorted(p.name for p in (REPO / "examples").glob("*.py")))
def test_each_example_takes_help_and_writes_nothing(example, tmp_path):
    """``examples/train_demo.py --help`` trained into a folder named ``--help``."""
    res = subprocess.run(
        [sys.executable, str(REPO / "examples" / example), "--help"],
        cwd=tmp_path,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert res.returncode == 0, res.stderr
    assert res.stdout.startswith("usage: "), res.stdout
    assert not list(tmp_path.iterdir()), list(tmp_path.iterdir())
