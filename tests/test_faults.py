"""Faults of issue 11: damaged shards, two runs in one folder, a full disk (or ``ulimit -f``)."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
from pathlib import Path

import h5py
import pytest
from click.testing import CliRunner

from runkit.runlock import LOCK_NAME, FolderBusy, FolderLock, part_lock_name
from tests.conftest import files_bytes
from tests.conftest import tiny_synth_config as cfg
from weathergen.pipeline import run
from weathergen.shards import ShardError, open_shards, verify

REPO = Path(__file__).resolve().parents[1]
SYNTH = ["synth", "--size", "64x32", "--shard-size", "2", "--limit", "2", "--demo-frames", "2"]


def temps(d: Path) -> list[str]:
    return sorted(p.name for p in d.glob(".*.tmp-*"))


def flip_chunk(path: Path, name: str, row: int, n: int = 64) -> None:
    """Invert ``n`` bytes in the middle of the stored chunk of ``name[row]``."""
    with h5py.File(path) as f:
        ds = f[name]
        info = ds.id.get_chunk_info_by_coord((row,) + (0,) * (ds.ndim - 1))
    data = bytearray(path.read_bytes())
    mid = info.byte_offset + info.size // 2
    for i in range(mid, mid + min(n, info.size // 4)):
        data[i] ^= 0xFF
    path.write_bytes(bytes(data))


def flip_text(path: Path, text: bytes) -> None:
    """Change bytes that no chunk checksum covers (a ``source`` string in HDF5's heap)."""
    data = path.read_bytes()
    at = data.index(text)
    path.write_bytes(data[:at] + text.upper() + data[at + len(text) :])


def limited(limit: int, *cmd: str, cwd: Path) -> subprocess.CompletedProcess:
    """``cmd`` under a file size limit of ``limit`` bytes (SIGXFSZ ignored: writes fail EFBIG),
    how a full disk looks to the process."""
    pre = (
        "import resource, signal, sys; signal.signal(signal.SIGXFSZ, signal.SIG_IGN); "
        f"resource.setrlimit(resource.RLIMIT_FSIZE, ({limit}, {limit})); "
        "sys.argv = sys.argv[1:]; import runpy; runpy.run_module(sys.argv[0], run_name='__main__')"
    )
    env = {**os.environ, "PYTHONPATH": str(REPO), "OMP_NUM_THREADS": "1"}
    return subprocess.run(
        [sys.executable, "-c", pre, *cmd], cwd=cwd, env=env, capture_output=True, text=True
    )


# -- 1. damaged shards --------------------------------------------------------------------------


def test_a_damaged_chunk_fails_to_read_naming_the_shard_and_the_image(tmp_path, monkeypatch):
    """Format 1.3: the whole-file checksum refuses the shard at open, naming the damaged rows;
    a shard of format 1.2 (no whole-file checksum) fails at the image read, naming the sample,
    while its other chunks still read."""
    from weathergen import shards as shards_module

    run(cfg(), tmp_path / "new", progress=False)
    shard = tmp_path / "new" / "train-00000.h5"
    flip_chunk(shard, "degraded", 5)
    s = open_shards(tmp_path / "new", "train")
    differ = r"train-00000\.h5: its bytes differ from the checksum it was written with: "
    for read in (s.pair, s.sample, s.pair):  # 4: the file as a whole is refused
        with pytest.raises(ShardError, match=differ + r"'degraded' rows 5\.\.5 are corrupt"):
            read(5 if read is not s.pair else 4)
    assert any("checksum mismatch" in p for p in verify(tmp_path / "new"))
    with monkeypatch.context() as m:
        m.setattr(shards_module, "FORMAT_VERSION", "1.2")
        run(cfg(), tmp_path / "old", progress=False)
    shard = tmp_path / "old" / "train-00000.h5"
    flip_chunk(shard, "degraded", 5)
    s = open_shards(tmp_path / "old", "train")
    for read in (s.pair, s.sample):
        with pytest.raises(ShardError, match=r"train-00000\.h5: degraded image 5 \(sample 5\)"):
            read(5)
    s.pair(4)  # the other chunks still read
    assert any("checksum mismatch" in p for p in verify(tmp_path / "old"))


def test_a_rerun_redoes_a_shard_whose_bytes_differ_from_the_manifest(tmp_path):
    run(cfg(), tmp_path, progress=False)
    good = files_bytes(tmp_path)
    listed = json.loads((tmp_path / "manifest.json").read_text())["shards"]
    flip_text(tmp_path / "train-00000.h5", b"demo/train/000001")  # past every chunk checksum
    with pytest.warns(RuntimeWarning, match="SHA-256 differs from the manifest"):
        summary = run(cfg(), tmp_path, progress=False)
    assert summary["resumed_frames"] == 2  # test-00000.h5 kept, train-00000.h5 redone
    assert files_bytes(tmp_path) == good
    assert json.loads((tmp_path / "manifest.json").read_text())["shards"] == listed
    assert verify(tmp_path) == []


def test_a_rerun_redoes_a_damaged_shard_no_manifest_lists(tmp_path):
    """An interrupted first run has no manifest yet: the whole-file checksum decides (and the
    chunk checksums name the damaged rows)."""
    run(cfg(), tmp_path, progress=False)
    good = files_bytes(tmp_path)
    (tmp_path / "manifest.json").unlink()
    flip_chunk(tmp_path / "test-00000.h5", "clean", 1)
    differ = r"its bytes differ from the checksum it was written with: "
    with pytest.warns(RuntimeWarning, match=rf"test-00000\.h5: {differ}'clean' rows 1\.\.1 are"):
        run(cfg(), tmp_path, progress=False)
    assert files_bytes(tmp_path) == good and verify(tmp_path) == []


def test_training_and_eval_on_a_damaged_shard_name_the_shard_and_the_image(tmp_path):
    from enhance.cli import main
    from enhance.evaluate import evaluate_model
    from enhance.models import build
    from tests.conftest import TINY, TINY_ARGS

    data = tmp_path / "shards"
    run(cfg(), data, progress=False)
    flip_chunk(data / "train-00000.h5", "degraded", 2)
    flip_chunk(data / "test-00000.h5", "clean", 0)
    args = ["train", str(data), "--model", "ours33", *TINY_ARGS, "--out", str(tmp_path / "r")]
    args += ["--crop", "16", "--batch-size", "8", "--max-steps", "2", "--quiet", "--workers", "1"]
    res = CliRunner().invoke(main, args)
    assert res.exit_code == 1, res.output
    assert res.stderr.startswith("error: ") and "Traceback" not in res.stderr
    # the loader checks every shard's whole-file checksum before its worker starts
    differ = "its bytes differ from the checksum it was written with: "
    assert f"train-00000.h5: {differ}'degraded' rows 2..2 are corrupt" in res.stderr
    assert "DataLoader worker" not in res.stderr  # found in the parent, before any worker
    with pytest.raises(ShardError, match=rf"test-00000\.h5: {differ}'clean' rows 0\.\.0"):
        evaluate_model(build("ours33", **TINY), data, "test", progress=False)


# -- 2. one run per folder ----------------------------------------------------------------------


def test_a_held_folder_refuses_synth_naming_the_holder_and_keeps_its_temporary_files(tmp_path):
    from weathergen.cli import main

    mine = tmp_path / ".train-00000.h5.tmp-99999"  # a shard the holder is writing
    with FolderLock(tmp_path):
        mine.write_bytes(b"in progress")
        res = CliRunner().invoke(main, [*SYNTH, "--out", str(tmp_path), "--quiet"])
        assert res.exit_code == 1 and "Traceback" not in res.output
        assert res.stderr.startswith(f"error: {tmp_path} is in use by another run (pid ")
        assert f"pid {os.getpid()} on host {socket.gethostname()}" in res.stderr
        assert mine.exists() and not list(tmp_path.glob("*.h5"))
        with pytest.raises(FolderBusy):
            run(cfg(seed=8), tmp_path, progress=False)
    run(cfg(), tmp_path, progress=False)  # released: the next run owns the folder
    assert not mine.exists() and verify(tmp_path) == []


def test_a_lock_left_by_a_killed_run_is_taken_over(tmp_path):
    holder = subprocess.Popen(
        [
            sys.executable,
            "-c",
            "import sys, time; from runkit.runlock import FolderLock; "
            "lock = FolderLock(sys.argv[1]).acquire(); print('held', flush=True); time.sleep(60)",
            str(tmp_path),
        ],
        env={**os.environ, "PYTHONPATH": str(REPO)},
        stdout=subprocess.PIPE,
        text=True,
    )
    try:
        assert holder.stdout is not None and holder.stdout.readline() == "held\n"
        with pytest.raises(FolderBusy, match=f"pid {holder.pid} on host"):
            FolderLock(tmp_path).acquire()
    finally:
        holder.send_signal(signal.SIGKILL)
        holder.wait()
    assert f'"pid": {holder.pid}' in (tmp_path / LOCK_NAME).read_text()  # its record stays
    run(cfg(), tmp_path, progress=False)
    assert verify(tmp_path) == []


def test_after_taking_over_a_stale_lock_the_refusal_names_the_new_holder(tmp_path):
    """A lock file a dead run left behind (its record still in it, longer than ours): the run
    that takes it over replaces the record, so the next run's refusal names the new holder's pid,
    not "holder unknown" (two records in one file parse as neither)."""
    stale = {"pid": 999999, "host": "elsewhere", "command": "weathergen synth " + "x" * 200}
    stale["since"] = "2020-01-01 00:00:00 UTC"
    (tmp_path / LOCK_NAME).write_text(json.dumps(stale))
    with FolderLock(tmp_path):
        record = json.loads((tmp_path / LOCK_NAME).read_text())
        assert record["pid"] == os.getpid() and record["host"] == socket.gethostname()
        with pytest.raises(FolderBusy) as busy:
            FolderLock(tmp_path).acquire()
    message = str(busy.value)
    assert f"pid {os.getpid()} on host {socket.gethostname()}" in message, message
    assert "holder unknown" not in message and "999999" not in message


def test_array_parts_share_a_folder_but_nothing_else_does(tmp_path):
    run(cfg(), tmp_path, progress=False, num_shards=2, shard_index=0)
    with FolderLock(tmp_path, part=(0, 2)):  # part 0 running again
        run(cfg(), tmp_path, progress=False, num_shards=2, shard_index=1)  # the other part
        for other in (
            lambda: run(cfg(), tmp_path, progress=False),  # the whole run
            lambda: run(cfg(), tmp_path, progress=False, num_shards=2, shard_index=0),  # twice
            lambda: run(cfg(), tmp_path, progress=False, num_shards=3, shard_index=1),
        ):
            with pytest.raises(FolderBusy, match=f"pid {os.getpid()}"):
                other()
        with pytest.raises(FolderBusy, match=r"array-job parts: part-0-of-2 by pid"):
            from weathergen.shards import merge

            merge([tmp_path])
    assert not (tmp_path / part_lock_name(0, 2)).read_text()  # released, record cleared


def test_two_trainings_into_one_folder_refuse(shards, tmp_path):
    from enhance.engine.loop import prepare_run
    from tests.conftest import tiny_config

    first = prepare_run(tiny_config(shards, tmp_path))
    with pytest.raises(FolderBusy, match=f"{tmp_path} is in use by another run \\(pid "):
        prepare_run(tiny_config(shards, tmp_path))
    first.release()
    prepare_run(tiny_config(shards, tmp_path)).release()


def test_a_training_that_fails_before_its_first_step_frees_the_folder(shards, tmp_path):
    from enhance.engine.loop import prepare_run
    from enhance.train import train
    from tests.conftest import tiny_config

    bad = tiny_config(shards, tmp_path, model="deraindrop", model_kwargs={}, crop=30)
    with pytest.raises(ValueError, match="multiple of 4") as failed:
        train(bad)  # ``failed`` keeps the frames alive, and with them the RunStart
    prepare_run(tiny_config(shards, tmp_path)).release()
    assert failed.value


# -- 3. out of space ----------------------------------------------------------------------------


def test_synth_out_of_space_is_one_error_line_and_resumes_byte_identical(tmp_path):
    ref = tmp_path / "ref"
    run(cfg(), ref, progress=False)
    out = tmp_path / "out"
    size = min(p.stat().st_size for p in ref.glob("*.h5"))
    for limit in (size // 3, size - 1):  # while appending frames / while closing the file
        res = limited(limit, "weathergen.cli", *SYNTH, "--out", "out", "--quiet", cwd=tmp_path)
        assert res.returncode == 1, res.stderr  # not 139 (a segfault at exit)
        assert res.stderr.startswith("error: out/train-00000.h5: no space left on device (")
        assert "file size limit" in res.stderr and "Traceback" not in res.stderr
        assert temps(out) == [] and not list(out.glob("*.h5"))
    run(cfg(), out, progress=False)  # space again: resume
    assert files_bytes(out) == files_bytes(ref)


def test_a_manifest_that_does_not_fit_is_one_error_line(tmp_path):
    run(cfg(), tmp_path / "out", progress=False)
    (tmp_path / "out" / "manifest.json").unlink()
    res = limited(600, "weathergen.cli", *SYNTH, "--out", "out", "--quiet", cwd=tmp_path)
    assert res.returncode == 1 and "Traceback" not in res.stderr, res.stderr
    assert res.stderr.startswith("error: out/manifest.json: no space left on device (")
    assert temps(tmp_path / "out") == []


def test_a_manifest_write_that_fails_halfway_leaves_the_old_manifest(tmp_path):
    """The manifest is replaced atomically: a rewrite that runs out of room halfway (a file size
    limit below the new manifest's size) fails naming the file and leaves the previous manifest
    whole and readable, with no temporary file beside it.  A plain write would leave a torn one."""
    from weathergen.shards import read_manifest, write_manifest

    meta = {"dataset": "demo", "version": "1", "config": {"note": "old"}}
    old = write_manifest(tmp_path, [], meta).read_bytes()
    script = (
        "import resource, signal, sys; from weathergen.shards import write_manifest; "
        "signal.signal(signal.SIGXFSZ, signal.SIG_IGN); "
        f"resource.setrlimit(resource.RLIMIT_FSIZE, ({len(old) + 40}, {len(old) + 40})); "
        "write_manifest(sys.argv[1], [], {'dataset': 'demo', 'version': '1', "
        "'config': {'note': 'new ' * 500}})"
    )
    env = {**os.environ, "PYTHONPATH": str(REPO), "OMP_NUM_THREADS": "1"}
    res = subprocess.run(
        [sys.executable, "-c", script, str(tmp_path)], env=env, capture_output=True, text=True
    )
    assert res.returncode == 1 and "OutOfSpace" in res.stderr, res.stderr
    assert "no space left on device" in res.stderr and "manifest.json" in res.stderr
    assert (tmp_path / "manifest.json").read_bytes() == old
    assert read_manifest(tmp_path)["config"] == {"note": "old"}
    assert temps(tmp_path) == []


def test_a_checkpoint_that_does_not_fit_is_one_error_line(shards, tmp_path):
    from tests.conftest import TINY_ARGS

    args = ["train", str(shards), "--model", "ours33", *TINY_ARGS, "--out", "run"]
    args += ["--crop", "16", "--batch-size", "4", "--max-steps", "1", "--quiet", "--workers", "0"]
    res = limited(20_000, "enhance", *args, cwd=tmp_path)
    assert res.returncode == 1 and "Traceback" not in res.stderr, res.stderr
    assert res.stderr.startswith("error: run/last.pt: no space left on device (")
    assert temps(tmp_path / "run") == [] and not (tmp_path / "run" / "last.pt").exists()


def test_out_of_space_survives_pickling_to_the_client(tmp_path):
    """A pool or Dask worker's OutOfSpace reaches the client as itself."""
    import errno
    import pickle

    from runkit.atomicio import OutOfSpace, out_of_space

    e = out_of_space(tmp_path / "x.h5", OSError(errno.ENOSPC, "No space left on device"))
    assert isinstance(e, OutOfSpace) and "B free there" in str(e)
    back = pickle.loads(pickle.dumps(e))
    assert type(back) is OutOfSpace and str(back) == str(e) and back.filename == e.filename
    assert out_of_space(tmp_path, OSError(errno.EACCES, "Permission denied")) is None


def test_a_log_row_that_does_not_fit_names_the_log(tmp_path):
    import csv
    import errno

    from enhance.engine.logging import Logger
    from runkit.atomicio import OutOfSpace
    from runkit.clitypes import describe

    class Full:
        def write(self, text):
            raise OSError(errno.ENOSPC, "No space left on device")

    log = Logger(tmp_path, None)
    log._writer = csv.writer(Full())
    with pytest.raises(OutOfSpace) as e:
        log.step({c: 0 for c in Logger.COLUMNS})
    log.close()
    expected = f"{tmp_path / 'log.csv'}: no space left on device (the file system is full; "
    assert describe(e.value).startswith(expected)
