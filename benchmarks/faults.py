"""Fault injection (issue 11): kill, corrupt, fill the disk, run concurrently, interrupt.

Every case runs the real command lines (``python -m weathergen.cli`` / ``python -m enhance``) in
subprocesses on tiny demo shards in a temporary folder, injects one fault, and records what the
user sees (the ``error:`` / ``warning:`` line, or ``ok``) and what the fault cost, checked
against an undisturbed reference run (bytes of the shards, weights of the checkpoint). The table
is printed and written as Markdown to ``benchmarks/FAULTS.md`` (``--out`` to change).

    make faults            # or: python benchmarks/faults.py [--out FILE] [--keep] [--no-sweep]

With the byte-flip sweep over every region of a shard (benchmarks/flipsweep.py) after the cases.

A few minutes on a 2-core CPU; not part of the test suite (tests/test_faults*.py test each
fault alone, fast).
"""

from __future__ import annotations

import argparse
import csv
import datetime
import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
SYNTH = ["--size", "128x64", "--demo-frames", "6", "--shard-size", "2", "--quiet"]
TINY_ARGS = ["--model-arg", "stages=1", "--model-arg", "n_layers=[4,2]"]
TINY_ARGS += ["--model-arg", "growth=[8,16]"]
TRAIN = ["--model", "ours33", *TINY_ARGS, "--crop", "16", "--batch-size", "2", "--workers", "0"]
STEPS = 24
# a file size limit with SIGXFSZ ignored: a write past it fails with EFBIG, as on a full disk
LIMITED = (
    "import resource, signal, sys; signal.signal(signal.SIGXFSZ, signal.SIG_IGN); "
    "n = int(sys.argv.pop(1)); resource.setrlimit(resource.RLIMIT_FSIZE, (n, n)); "
    "sys.argv = sys.argv[1:]; import runpy; runpy.run_module(sys.argv[0], run_name='__main__')"
)


@dataclass
class Row:
    case: str
    outcome: str
    lost: str


def env() -> dict:
    e = dict(os.environ, PYTHONPATH=str(REPO), OMP_NUM_THREADS="1")
    e.pop("WORLD_SIZE", None)
    return e


def command(tool: str, *args: str, limit: int | None = None) -> list[str]:
    module = {"weathergen": "weathergen.cli", "enhance": "enhance"}[tool]
    if limit is None:
        return [sys.executable, "-m", module, *args]
    return [sys.executable, "-c", LIMITED, str(limit), module, *args]


def call(tool: str, *args: str, cwd: Path, limit: int | None = None) -> tuple[int, str, str]:
    """(exit status, stdout, stderr) of one command line."""
    r = subprocess.run(
        command(tool, *args, limit=limit), cwd=cwd, env=env(), capture_output=True, text=True
    )
    return r.returncode, r.stdout, r.stderr


def said(stderr: str, prefix: str = "error: ") -> str:
    """The first line of ``stderr`` that starts with ``prefix`` (else its last line)."""
    lines = [ln.strip() for ln in stderr.splitlines() if ln.strip()]
    hit = next((ln for ln in lines if ln.startswith(prefix)), None)
    return hit or (lines[-1] if lines else "(nothing)")


def line_with(stderr: str, needle: str) -> str:
    """The line of ``stderr`` that contains ``needle``, without a warning's ``file:line:
    Category:`` prefix (else the ``error:`` line)."""
    hit = next((ln.strip() for ln in stderr.splitlines() if needle in ln), None)
    if hit is None:
        return said(stderr)
    return "warning: " + hit.split("Warning: ", 1)[1] if "Warning: " in hit else hit


def short(text: str, width: int = 150) -> str:
    text = text.replace("|", "/")
    return text if len(text) <= width else text[: width - 3] + "..."


def shard_bytes(folder: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted(folder.glob("*.h5"))}


def same_as(folder: Path, ref: Path) -> str:
    """'byte-identical to an undisturbed run' or how it differs."""
    a, b = shard_bytes(folder), shard_bytes(ref)
    if a == b:
        return "byte-identical to an undisturbed run"
    return f"DIFFERS from an undisturbed run ({sorted(set(a) ^ set(b)) or 'bytes'})"


def resumed(stdout: str) -> int:
    """The 'N frames resumed' of a synth summary line."""
    words = stdout.split()
    return int(words[words.index("frames") - 1]) if "resumed;" in words else -1


def flip_chunk(path: Path, name: str, row: int) -> None:
    """Invert 64 bytes in the middle of the stored chunk of ``name[row]``."""
    import h5py

    with h5py.File(path) as f:
        ds = f[name]
        info = ds.id.get_chunk_info_by_coord((row,) + (0,) * (ds.ndim - 1))
    data = bytearray(path.read_bytes())
    mid = info.byte_offset + info.size // 2
    for i in range(mid, mid + 64):
        data[i] ^= 0xFF
    path.write_bytes(bytes(data))


# -- the cases ----------------------------------------------------------------------------------


def kill_synth(work: Path, ref: Path) -> Row:
    out = work / "killed"
    proc = subprocess.Popen(command("weathergen", "synth", *SYNTH, "--out", str(out)), env=env())
    deadline = time.monotonic() + 120
    while proc.poll() is None and time.monotonic() < deadline:
        if len(list(out.glob("*.h5"))) >= 2:
            break
        time.sleep(0.02)
    if proc.poll() is not None:
        return Row("kill -9 mid-synth, rerun", "not run: synth ended before the kill", "-")
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    kept = len(list(out.glob("*.h5")))
    code, stdout, stderr = call("weathergen", "synth", *SYNTH, "--out", str(out), cwd=work)
    if code:
        return Row("kill -9 mid-synth, rerun", said(stderr), "rerun failed")
    frames = 12 - resumed(stdout)
    return Row(
        "kill -9 mid-synth, rerun",
        f"ok: killed with {kept} shards done, rerun {same_as(out, ref)}",
        f"none; {frames} of 12 frames rendered again (the shards not finished)",
    )


def damaged_shard(work: Path, ref: Path) -> list[Row]:
    out = work / "flipped"
    shutil.copytree(ref, out)
    flip_chunk(out / "train-00001.h5", "degraded", 3)
    rows = []
    code, _, stderr = call(
        "weathergen",
        "preview",
        str(out),
        "--split",
        "train",
        "--start",
        "2",
        "--frames",
        "1",
        "--out",
        str(work / "p.png"),
        cwd=work,
    )
    rows.append(Row("flipped bytes in a shard: read (preview)", said(stderr), "none (detected)"))
    code, _, stderr = call("weathergen", "verify", str(out), cwd=work)
    rows.append(Row("flipped bytes in a shard: verify", said(stderr, "problem: "), "none"))
    code, stdout, stderr = call("weathergen", "synth", *SYNTH, "--out", str(out), cwd=work)
    outcome = line_with(stderr, "synthesising it again") if not code else said(stderr)
    rows.append(
        Row(
            "flipped bytes in a shard: rerun synth",
            f"{outcome}; {same_as(out, ref)}",
            f"1 shard redone ({12 - resumed(stdout)} frames)",
        )
    )
    return rows


def full_disk_synth(work: Path, ref: Path) -> Row:
    out = work / "full"
    limit = min(p.stat().st_size for p in ref.glob("*.h5")) // 2
    code, _, stderr = call("weathergen", "synth", *SYNTH, "--out", str(out), cwd=work, limit=limit)
    line = said(stderr)
    temps = list(out.glob(".*.tmp-*"))
    code2, _, stderr2 = call("weathergen", "synth", *SYNTH, "--out", str(out), cwd=work)
    after = same_as(out, ref) if not code2 else said(stderr2)
    return Row(
        f"disk full during synth (ulimit -f {limit} B), exit {code}",
        f"{line}; {len(temps)} temporary files left; rerun with room {after}",
        "none (the shard being written is redone)",
    )


def full_disk_checkpoint(work: Path, shards: Path) -> Row:
    run = work / "run-full"
    code, _, stderr = call(
        "enhance",
        "train",
        str(shards),
        *TRAIN,
        "--max-steps",
        "1",
        "--quiet",
        "--out",
        str(run),
        cwd=work,
        limit=20_000,
    )
    left = sorted(p.name for p in run.glob("*.pt")) if run.is_dir() else []
    return Row(
        f"disk full writing a checkpoint (ulimit -f 20000 B), exit {code}",
        f"{said(stderr)}; checkpoints left: {left or 'none'}",
        "the 1 step trained (no checkpoint existed yet); rerun with room",
    )


def concurrent_synths(work: Path, ref: Path) -> Row:
    out = work / "twice"
    procs = [
        subprocess.Popen(
            command("weathergen", "synth", *SYNTH, "--out", str(out)),
            env=env(),
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        for _ in range(2)
    ]
    results = [(p.wait(), *p.communicate()) for p in procs]
    codes = sorted(r[0] for r in results)
    loser = next((r for r in results if r[0]), None)
    outcome = said(loser[2]) if loser else "both finished (one after the other)"
    return Row(
        f"two synths into one folder at once, exits {codes}",
        f"{outcome}; the folder {same_as(out, ref)}",
        "none",
    )


def log_rows(run: Path) -> list[dict]:
    path = run / "log.csv"
    return list(csv.DictReader(open(path))) if path.is_file() else []


def weights_equal(a: Path, b: Path) -> bool:
    import torch

    ca, cb = (torch.load(p, map_location="cpu", weights_only=True) for p in (a, b))
    return ca["step"] == cb["step"] and all(
        torch.equal(ca["model"][k], cb["model"][k]) for k in ca["model"]
    )


def sigint_training(work: Path, shards: Path) -> tuple[Row, Path]:
    full = work / "run-full-steps"
    call(
        "enhance",
        "train",
        str(shards),
        *TRAIN,
        "--max-steps",
        str(STEPS),
        "--quiet",
        "--out",
        str(full),
        cwd=work,
    )
    part = work / "run-interrupted"
    args = ["train", str(shards), *TRAIN, "--max-steps", str(STEPS), "--quiet", "--out", str(part)]
    proc = subprocess.Popen(
        command("enhance", *args),
        env=env(),
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    deadline = time.monotonic() + 240
    while len(log_rows(part)) < 4 and proc.poll() is None and time.monotonic() < deadline:
        time.sleep(0.02)
    proc.send_signal(signal.SIGINT)
    _, stderr = proc.communicate(timeout=240)
    import torch

    stopped = int(torch.load(part / "last.pt", weights_only=True)["step"])
    code, _, stderr2 = call("enhance", *args, "--resume", cwd=work)
    exact = weights_equal(full / "last.pt", part / "last.pt") if not code else False
    verdict = "weights identical to an uninterrupted run" if exact else "NOT identical"
    line = said(stderr, "interrupt: ")
    return (
        Row(
            f"SIGINT mid-training (exit {proc.returncode}), --resume",
            f"{line}; stopped at step {stopped}, resumed to {STEPS}: {verdict}"
            + ("" if not code else f"; {said(stderr2)}"),
            "none (the step in flight finished and was saved)",
        ),
        full,
    )


def damaged_log(work: Path, shards: Path, finished: Path) -> Row:
    run = work / "run-damaged-log"
    shutil.copytree(finished, run)
    log = run / "log.csv"
    lines = log.read_text().splitlines()
    lines[3] = lines[3][: len(lines[3]) // 2]  # a row cut in half, as a killed write leaves it
    log.write_text("\n".join(lines) + "\n")
    code, _, stderr = call(
        "enhance",
        "train",
        str(shards),
        *TRAIN,
        "--max-steps",
        str(STEPS + 2),
        "--quiet",
        "--resume",
        "--out",
        str(run),
        cwd=work,
    )
    kept = len(log_rows(run))
    outcome = said(stderr) if code else line_with(stderr, "damaged")
    return Row(
        f"damaged log.csv, --resume (exit {code})",
        outcome,
        f"1 log row (log.csv holds {kept} of {STEPS + 2} steps); weights none",
    )


def escaping_entry(work: Path, ref: Path) -> list[Row]:
    out = work / "escape"
    shutil.copytree(ref, out)
    path = out / "manifest.json"
    doc = json.loads(path.read_text())
    doc["shards"][0]["file"] = f"../{ref.name}/{doc['shards'][0]['file']}"
    path.write_text(json.dumps(doc))
    _, _, stderr = call("weathergen", "verify", str(out), cwd=work)
    rows = [Row("manifest entry '../ref/…': verify", said(stderr, "problem: "), "none")]
    _, _, stderr = call("weathergen", "inspect", str(out), cwd=work)
    rows.append(Row("manifest entry '../ref/…': inspect", said(stderr), "none"))
    return rows


def resume_conflict(work: Path, shards: Path, finished: Path) -> Row:
    run = work / "run-conflict"
    shutil.copytree(finished, run)
    code, _, stderr = call(
        "enhance",
        "train",
        str(shards),
        "--model",
        "prenet",
        "--crop",
        "32",
        "--resume",
        "--max-steps",
        str(STEPS + 1),
        "--out",
        str(run),
        cwd=work,
    )
    return Row(f"--resume with another --model / --crop (exit {code})", said(stderr), "none")


def flip_sweep(work: Path) -> str:
    """The byte-flip sweep (benchmarks/flipsweep.py) as a Markdown section."""
    sys.path.insert(0, str(REPO))  # this tree's weathergen in this process too
    from benchmarks import flipsweep

    work.mkdir()
    t0 = time.perf_counter()
    results, size = flipsweep.sweep(work, log=lambda line: print(line, file=sys.stderr))
    flips = sum(len(r.trials) for r in results)
    w, h = flipsweep.SIZE
    return "\n".join(
        [
            "",
            "## Byte-flip sweep over every region of a shard",
            "",
            f"benchmarks/flipsweep.py (`make faults`, or alone `python benchmarks/flipsweep.py`), "
            f"{time.perf_counter() - t0:.0f} s: {flips} flips of one bit (bit i % 8 of the i-th "
            f"offset), {flipsweep.PER_REGION} a region spread evenly over its bytes, each in a "
            f"fresh copy of a folder of {flipsweep.FRAMES} + {flipsweep.FRAMES} demo frames at "
            f"{w} x {h} (one shard a split). Regions are byte ranges of the HDF5 file found with "
            "h5py's low-level API (object header addresses, chunk offsets) and the format's "
            "signatures (TREE, HEAP, SNOD, GCOL); slack is every byte no region covers. Reader: "
            "`open_shards` reading every value raises an error naming the file (`unchanged`: it "
            "returned exactly the undisturbed values); verify: `weathergen verify`'s check names "
            "the file; rerun: `synth` into the folder rewrites the shard byte-identical to the "
            "undisturbed one, with the manifest and with it deleted (a run killed before writing "
            "it).",
            "",
            flipsweep.sweep_table(results, size, flipsweep.SIZE),
            flipsweep.sweep_summary(results),
        ]
    )


def table(rows: list[Row], seconds: float, work: Path) -> str:
    stamp = datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%d %H:%M UTC")
    head = [
        "# Fault injection (`make faults`)",
        "",
        f"benchmarks/faults.py, {stamp}, {seconds:.0f} s; tiny demo shards (6 + 6 frames, "
        "128 x 64, 2 per shard) and the tiny ours33 (crop 16, batch 2). Outcome: the line the "
        "user sees ($TMP: the temporary folder); data lost: what the fault cost once the "
        "command is rerun.",
        "",
        "| case | outcome | data lost |",
        "|---|---|---|",
    ]
    tmp = str(work)  # the temporary folder, as $TMP
    body = [f"| {r.case} | {short(r.outcome.replace(tmp, '$TMP'), 400)} | {r.lost} |" for r in rows]
    return "\n".join(head + body) + "\n"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", default=str(REPO / "benchmarks" / "FAULTS.md"))
    ap.add_argument("--keep", action="store_true", help="keep the temporary folder")
    ap.add_argument("--no-sweep", action="store_true", help="leave out the byte-flip sweep")
    ns = ap.parse_args()
    t0 = time.perf_counter()
    work = Path(tempfile.mkdtemp(prefix="weathergen-faults-"))
    try:
        ref = work / "ref"
        code, _, stderr = call("weathergen", "synth", *SYNTH, "--out", str(ref), cwd=work)
        if code:
            sys.exit(f"reference synth failed: {said(stderr)}")
        cases: list[Callable[[], Row | list[Row]]] = [
            lambda: kill_synth(work, ref),
            lambda: damaged_shard(work, ref),
            lambda: full_disk_synth(work, ref),
            lambda: concurrent_synths(work, ref),
            lambda: escaping_entry(work, ref),
            lambda: full_disk_checkpoint(work, ref),
        ]
        rows: list[Row] = []
        for case in cases:
            got = case()
            rows += got if isinstance(got, list) else [got]
            print(f"  {rows[-1].case}: {short(rows[-1].outcome, 100)}", file=sys.stderr)
        row, finished = sigint_training(work, ref)
        rows.append(row)
        rows.append(damaged_log(work, ref, finished))
        rows.append(resume_conflict(work, ref, finished))
        text = table(rows, time.perf_counter() - t0, work)
        if not ns.no_sweep:
            text += flip_sweep(work / "sweep")
    finally:
        if ns.keep:
            print(f"kept {work}", file=sys.stderr)
        else:
            shutil.rmtree(work, ignore_errors=True)
    Path(ns.out).write_text(text)
    print(text)


if __name__ == "__main__":
    main()
