"""Issue 26: every byte of a shard is checked, a damaged shard is always redone, and no file is
used under another's name.

Each failure as the issue's trials found it: one byte flipped in a ``source`` string (the global
heap), in a digit of the ``camera`` or ``config`` attribute, in the superblock (offset 17), a
B-tree node, the symbol-table node (SNOD) or the file's last byte; with and without a manifest;
a shard under another shard's name; train and eval over such folders.
"""

from __future__ import annotations

import json
import re
import shutil
import warnings
from pathlib import Path

import pytest
from click.testing import CliRunner

from tests.conftest import files_bytes
from tests.conftest import tiny_synth_config as cfg
from weathergen.pipeline import SynthConfig, run
from weathergen.shards import ShardError, open_shards, verify


@pytest.fixture(scope="module")
def good(tmp_path_factory) -> Path:
    """One train and one test shard of 2 demo frames at 64 x 32; never written into."""
    out = tmp_path_factory.mktemp("good")
    run(cfg(), out, progress=False)
    return out


def copy(src: Path, dst: Path) -> Path:
    shutil.copytree(src, dst)
    return dst


def flip(path: Path, offset: int, mask: int = 0xFF) -> None:
    data = bytearray(path.read_bytes())
    data[offset] ^= mask
    path.write_bytes(bytes(data))


def digit_after(data: bytes, key: bytes) -> int:
    """Offset of the first digit of the JSON value of ``key`` (``"fx": 91.4...``)."""
    m = re.compile(re.escape(key) + rb'": ?-?(\d)').search(data)
    assert m is not None, key
    return m.start(1)


def superblock_at(data: bytes) -> int:
    """Where a shard's HDF5 superblock starts: after the 512-byte userblock from format 1.3."""
    return data.index(b"\x89HDF\r\n\x1a\n")


def place(path: Path, where: str) -> tuple[int, int]:
    """(offset, xor mask) of the byte the issue flipped at ``where``."""
    data = path.read_bytes()
    if where == "superblock":
        return superblock_at(data) + 17, 0xFF  # the high byte of the group leaf node K
    if where == "btree":
        return data.index(b"TREE") + 32, 0xFF  # the root group B-tree's first child address
    if where == "snod":
        return data.index(b"SNOD") + 8 + 8, 0xFF  # its first entry's object header address
    if where == "last-byte":
        return len(data) - 1, 0xFF
    if where == "source":
        split = path.name.split("-")[0].encode()  # 'demo/train/000001' -> 'demo/tRain/000001'
        return data.index(b"demo/" + split + b"/000001") + 6, 0x20
    if where == "camera":
        return digit_after(data, b'"fx'), 0x01  # fx 91.4 -> 81.4 (one bit)
    if where == "config":
        return digit_after(data, b'"n_frames'), 0x03  # n_frames 2 -> 1
    raise AssertionError(where)


PLACES = ["superblock", "btree", "snod", "last-byte", "source", "camera", "config"]


def read_everything(shards) -> list:
    """What a reader returns for every sample, strings and attributes included."""
    out = []
    for k in range(len(shards.files)):
        out.append(shards.attrs(k))
    for i in range(len(shards)):
        s = shards.sample(i)
        out.append((s["source"], s["intrinsics"].tolist(), shards.depth_record(i)))
    return out


@pytest.mark.parametrize("where", PLACES)
def test_a_flipped_byte_fails_the_reader_naming_the_shard(good, tmp_path, where):
    out = copy(good, tmp_path / "s")
    shard = out / "train-00000.h5"
    flip(shard, *place(shard, where))
    with pytest.raises(ShardError, match=re.escape(str(shard)) + ": ") as err:
        read_everything(open_shards(out, "train"))
    assert "Unable to" not in str(err.value).split("(")[0]  # a message of ours, then HDF5's
    problems = verify(out)
    assert problems and all(str(shard) in p for p in problems), problems
    # the other shard still reads
    read_everything(open_shards(out, "test"))


@pytest.mark.parametrize("manifest", [True, False], ids=["manifest", "no-manifest"])
@pytest.mark.parametrize("where", PLACES)
def test_a_rerun_redoes_a_shard_flipped_anywhere(good, tmp_path, where, manifest):
    """With no manifest (a run killed between its last shard and the manifest) the shard was
    kept and blessed (strings, attributes) or the rerun failed with a raw h5py message
    (metadata), or a flipped config digit said 'written with a different configuration'."""
    out = copy(good, tmp_path / "s")
    if not manifest:
        (out / "manifest.json").unlink()
    shard = out / "train-00000.h5"
    flip(shard, *place(shard, where))
    with pytest.warns(RuntimeWarning, match=re.escape(str(shard)) + ": .*synthesising it again"):
        summary = run(cfg(), out, progress=False)
    assert summary["resumed_frames"] == 2  # the test shard kept, the train shard redone
    assert files_bytes(out) == files_bytes(good)
    assert verify(out) == []


def test_a_flipped_attribute_names_what_differs(good, tmp_path):
    out = copy(good, tmp_path / "s")
    shard = out / "train-00000.h5"
    flip(shard, *place(shard, "camera"))
    with pytest.raises(ShardError, match=r"content digest mismatch in attribute camera"):
        open_shards(out, "train").attrs(0)
    out2 = copy(good, tmp_path / "s2")
    shard2 = out2 / "train-00000.h5"
    flip(shard2, *place(shard2, "source"))
    with pytest.raises(ShardError, match=r"content digest mismatch in dataset source"):
        open_shards(out2, "train").source(1)


def test_the_digest_is_in_the_file_and_the_manifest(good):
    import h5py

    doc = json.loads((good / "manifest.json").read_text())
    for entry in doc["shards"]:
        with h5py.File(good / entry["file"]) as f:
            assert f.attrs["content_sha256"] == entry["content_sha256"]
            assert [int(x) for x in f.attrs["frame_range"]] == entry["frame_range"] == [0, 2]
            assert int(f.attrs["shard_index"]) == entry["shard_index"] == 0


# -- train and eval over a damaged folder --------------------------------------------------------


def one_error_line(result) -> str:
    lines = [ln for ln in result.stderr.splitlines() if ln.strip()]
    assert result.exit_code == 1, (result.exit_code, result.output)
    assert len(lines) == 1 and lines[0].startswith("error: "), lines
    return lines[0]


@pytest.mark.parametrize("where", ["superblock", "snod", "source", "config"])
def test_train_and_eval_over_a_damaged_shard_are_one_error_line_naming_it(
    good, checkpoint, tmp_path, where
):
    from enhance.cli import main as enhance_main
    from tests.conftest import TINY_ARGS

    out = copy(good, tmp_path / "s")
    for name in ("train-00000.h5", "test-00000.h5"):
        flip(out / name, *place(out / name, where))
    args = ["train", str(out), "--model", "ours33", *TINY_ARGS, "--crop", "16"]
    args += ["--batch-size", "2", "--workers", "0", "--max-steps", "1", "--quiet"]
    run_dir = tmp_path / "run"
    line = one_error_line(CliRunner().invoke(enhance_main, [*args, "--out", str(run_dir)]))
    assert str(out / "train-00000.h5") in line, line
    ckpt = checkpoint
    res = CliRunner().invoke(
        enhance_main,
        ["eval", str(out), "--checkpoint", str(ckpt), "--out", str(tmp_path / "e"), "--quiet"],
    )
    assert str(out / "test-00000.h5") in one_error_line(res)


@pytest.fixture(scope="module")
def checkpoint(good, tmp_path_factory) -> Path:
    """A tiny ours33 trained one step on ``good``: its best / last checkpoint."""
    from enhance.cli import main as enhance_main
    from tests.conftest import TINY_ARGS

    run_dir = tmp_path_factory.mktemp("run") / "r"
    args = ["train", str(good), "--model", "ours33", *TINY_ARGS, "--crop", "16", "--quiet"]
    args += ["--batch-size", "2", "--workers", "0", "--max-steps", "1", "--out", str(run_dir)]
    res = CliRunner().invoke(enhance_main, args)
    assert res.exit_code == 0, res.output
    return run_dir / "last.pt"


# -- 2. a shard under another shard's name -------------------------------------------------------


def test_a_shard_copied_under_another_name_is_refused_by_the_reader_verify_and_eval(
    good, checkpoint, tmp_path
):
    """``cp S/train-00000.h5 S/test-00000.h5``: eval scored training frames as test images."""
    from enhance.cli import main as enhance_main

    out = copy(good, tmp_path / "s")
    shutil.copyfile(out / "train-00000.h5", out / "test-00000.h5")
    test = out / "test-00000.h5"
    expected = re.escape(
        f"{test}: holds split 'train' shard 0 (frames 0..1), but its name says split 'test' shard 0"
    )
    with pytest.raises(ShardError, match=expected):
        open_shards(out, "test").pair(0)
    problems = verify(out)
    assert any(re.match(expected, p) for p in problems), problems
    assert any("the manifest lists it as split 'test' shard 0" in p for p in problems), problems
    ckpt = checkpoint
    res = CliRunner().invoke(
        enhance_main,
        ["eval", str(out), "--checkpoint", str(ckpt), "--out", str(tmp_path / "e"), "--quiet"],
    )
    line = one_error_line(res)
    assert str(test) in line and "holds split 'train'" in line


def test_two_swapped_train_shards_are_refused_and_redone(tmp_path):
    out = tmp_path / "s"
    two = cfg(shard_size=1)
    run(two, out, progress=False)
    good_bytes = files_bytes(out)
    a, b = out / "train-00000.h5", out / "train-00001.h5"
    tmp = out / "swap"
    a.rename(tmp)
    b.rename(a)
    tmp.rename(b)
    with pytest.raises(ShardError, match=re.escape(f"{a}: holds split 'train' shard 1")):
        open_shards(out, "train").pair(0)
    assert any("its name says split 'train' shard 0" in p for p in verify(out))
    (out / "manifest.json").unlink()  # no manifest to compare with: the names still tell
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        run(two, out, progress=False)
    said = [str(w.message) for w in caught]
    assert any(f"{a}: holds split 'train' shard 1" in m for m in said), said
    assert files_bytes(out) == good_bytes and verify(out) == []


def test_a_manifest_entry_that_disagrees_with_its_shard_is_named(good, tmp_path):
    out = copy(good, tmp_path / "s")
    path = out / "manifest.json"
    doc = json.loads(path.read_text())
    doc["shards"][0]["frame_range"] = [2, 4]
    path.write_text(json.dumps(doc))
    shard = out / doc["shards"][0]["file"]
    with pytest.raises(ShardError, match=re.escape(f"{shard}: holds split")):
        open_shards(out, doc["shards"][0]["split"]).pair(0)
    assert any("(frame_range differ)" in p for p in verify(out))


# -- 3. workers die with their run ----------------------------------------------------------------

KILL_SIZE = (192, 96)
KILL_FLAGS = ["--size", "192x96", "--demo-frames", "6", "--shard-size", "1", "--quiet"]


def kill_cfg() -> SynthConfig:
    return SynthConfig(
        dataset="demo", size=KILL_SIZE, shard_size=1, dataset_options={"n_frames": 6}
    )


@pytest.fixture(scope="module")
def kill_ref(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("kill_ref")
    run(kill_cfg(), out, progress=False)
    return out


def _start_synth(out: Path, *extra: str):
    import os
    import subprocess
    import sys

    from tests.conftest import REPO

    env = {**os.environ, "PYTHONPATH": str(REPO), "OMP_NUM_THREADS": "1"}
    err = open(out.parent / f"{out.name}.stderr", "w")  # noqa: SIM115  (closed by the caller)
    cmd = [sys.executable, "-m", "weathergen.cli", "synth", *KILL_FLAGS, "--out", str(out)]
    return subprocess.Popen([*cmd, *extra], env=env, stderr=err), err


def _kill_after_first_shard(proc, out: Path) -> list[str]:
    """SIGKILL ``proc`` as soon as its first shard is in ``out``; the shards there just after."""
    import signal
    import time

    deadline = time.monotonic() + 120
    while not list(out.glob("*.h5")) and proc.poll() is None and time.monotonic() < deadline:
        time.sleep(0.005)
    assert proc.poll() is None, "synth ended before the kill"
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    return sorted(p.name for p in out.glob("*.h5"))


def test_pool_workers_die_with_the_killed_parent_and_rename_nothing(kill_ref, tmp_path):
    """kill -9 of ``synth --workers 2``: its workers ran on for ~0.5-2 s, renamed their shards
    into the folder without its lock and printed BrokenPipeError tracebacks."""
    import time

    import psutil

    out = tmp_path / "out"
    proc, err = _start_synth(out, "--workers", "2")
    deadline = time.monotonic() + 60
    workers: list = []
    while len(workers) < 2 and time.monotonic() < deadline:
        kids = psutil.Process(proc.pid).children()
        workers = [k for k in kids if "resource_tracker" not in " ".join(k.cmdline())]
        time.sleep(0.01)
    assert len(workers) == 2
    at_kill = _kill_after_first_shard(proc, out)

    def running(p) -> bool:  # an exited worker may stay a zombie: nobody reaps it here
        try:
            return p.status() != psutil.STATUS_ZOMBIE
        except psutil.NoSuchProcess:
            return False

    deadline = time.monotonic() + 1.0
    while any(running(p) for p in workers) and time.monotonic() < deadline:
        time.sleep(0.01)
    assert not any(running(p) for p in workers), "pool workers outlived their parent"
    time.sleep(1.0)  # what a worker left running would have finished by now
    err.close()
    assert sorted(p.name for p in out.glob("*.h5")) == at_kill
    stderr = (tmp_path / "out.stderr").read_text()
    assert "Traceback" not in stderr, stderr
    run(kill_cfg(), out, progress=False)  # at once: the folder is free
    assert files_bytes(out) == files_bytes(kill_ref) and verify(out) == []


def test_a_dask_task_whose_client_died_renames_nothing(kill_ref, tmp_path):
    pytest.importorskip("distributed")
    import time

    from dask.distributed import LocalCluster

    out = tmp_path / "out"
    with LocalCluster(
        n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None
    ) as cluster:
        proc, err = _start_synth(out, "--scheduler", cluster.scheduler_address)
        at_kill = _kill_after_first_shard(proc, out)
        time.sleep(2.0)  # the tasks in flight have finished or stopped by now
        err.close()
        assert sorted(p.name for p in out.glob("*.h5")) == at_kill
        assert not list(out.glob(".*.tmp-*"))  # a stopped task drops its temporary file
    run(kill_cfg(), out, progress=False)
    assert files_bytes(out) == files_bytes(kill_ref) and verify(out) == []


def test_a_rerun_waits_for_the_workers_of_a_dead_run_instead_of_refusing(tmp_path):
    """The lock of a run killed here is held on by its workers until they exit (ms): a rerun
    started at once waits for them; a live holder is still refused."""
    import os
    import subprocess
    import sys
    import time

    from runkit.runlock import FolderBusy, FolderLock
    from tests.conftest import REPO

    script = (
        "import os, signal, sys, time; from runkit.runlock import FolderLock; "
        "lock = FolderLock(sys.argv[1]).acquire()\n"
        "if os.fork() == 0:\n    time.sleep(0.6); os._exit(0)\n"  # a worker holding the lock
        "print('held', flush=True); os.kill(os.getpid(), signal.SIGKILL)"
    )
    proc = subprocess.Popen(
        [sys.executable, "-c", script, str(tmp_path)],
        env={**os.environ, "PYTHONPATH": str(REPO)},
        stdout=subprocess.PIPE,
        text=True,
    )
    assert proc.stdout is not None and proc.stdout.readline() == "held\n"
    proc.wait()
    t0 = time.monotonic()
    with FolderLock(tmp_path):
        waited = time.monotonic() - t0
    assert 0.1 < waited < 5, waited
    with FolderLock(tmp_path), pytest.raises(FolderBusy, match="in use by another run"):
        FolderLock(tmp_path).acquire()  # a live holder: refused at once


# -- 4. the smaller ones --------------------------------------------------------------------------


def test_a_huge_size_is_refused_before_any_allocation_naming_size_and_memory(tmp_path):
    """``--size 100000x50000`` tried an 18.6 GiB allocation with no estimate."""
    from weathergen.cli import main

    res = CliRunner().invoke(main, ["synth", "--size", "100000x50000", "--out", str(tmp_path)])
    line = one_error_line(res)
    assert line.startswith("error: --size 100000x50000: rendering needs about 1117.6 GiB")
    assert re.search(r"only [\d.]+ GiB of memory is available", line), line
    assert not list(tmp_path.glob("*.h5"))
    res = CliRunner().invoke(
        main, ["synth", "--size", "100000x50000", "--workers", "2", "--out", str(tmp_path)]
    )
    assert "2235.2 GiB (2 workers at once)" in one_error_line(res)


@pytest.mark.parametrize("saved", [False, True], ids=["before-first-checkpoint", "after"])
def test_the_interrupt_hint_says_what_is_on_disk(good, tmp_path, monkeypatch, saved):
    """A Ctrl-C before the first step said 'last.pt stays as saved; continue ... --resume'."""
    import enhance.train
    from enhance.cli import main as enhance_main
    from tests.conftest import TINY_ARGS

    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(enhance.train, "launch", interrupted)
    out = tmp_path / "run"
    out.mkdir()
    if saved:
        (out / "last.pt").write_bytes(b"a checkpoint")
    args = ["train", "--model", "ours33", *TINY_ARGS, "--out", str(out), "--quiet"]
    res = CliRunner().invoke(enhance_main, [args[0], str(good), *args[1:]])
    assert res.exit_code == 130, res.output
    last = res.stderr.strip().splitlines()[-1]
    if saved:
        assert last.endswith("last.pt stays as saved; continue with the same command and --resume")
    else:
        assert "last.pt" in last and "stays as saved" not in last and "--resume" not in last
        assert "no " + str(out / "last.pt") + " was saved" in last
    from enhance.cli.enhancer import interrupt_hint

    # --resume with no checkpoint is an error, so the hint for it drops --resume
    again = interrupt_hint(out, resume=True, finished_step=False)
    assert again.endswith(
        "continue with the same command" if saved else "without --resume to start afresh"
    )


def test_a_file_that_is_no_checkpoint_is_one_clear_error_line(good, tmp_path):
    """A text file given to eval said 'IndexError: pop from empty list'; a pickled object
    passed on torch's advice to load it with weights_only=False, the unsafe thing."""
    import datetime

    import torch

    from enhance.cli import main as enhance_main

    text = tmp_path / "notes.txt"
    text.write_text("IndexError\nnot a checkpoint\n")
    pickled = tmp_path / "pickled.pt"
    torch.save({"when": datetime.datetime(2026, 1, 1)}, str(pickled))
    noise = tmp_path / "noise.pt"
    noise.write_bytes(bytes(range(256)) * 4)
    expected = {
        text: "not a checkpoint of this project (a text file, not a PyTorch archive)",
        pickled: "not a checkpoint of this project: it holds pickled Python objects "
        "(datetime.datetime)",
        noise: "not a checkpoint of this project (1024 bytes of another format",
    }
    for path, message in expected.items():
        args = ["eval", str(good), "--checkpoint", str(path), "--out", str(tmp_path / "e")]
        line = one_error_line(CliRunner().invoke(enhance_main, [*args, "--quiet"]))
        assert line.startswith(f"error: {path}: {message}"), line
        assert "weights_only" not in line and "Error:" not in line, line
    # the task networks (enhance.engine.checkpoint.read_checkpoint, under --task-checkpoint)
    # says the same, not torch's advice
    from enhance.tasks.base import load_task

    for path, message in expected.items():
        with pytest.raises(ValueError) as e:
            load_task(path, "depth")
        assert str(e.value).startswith(f"{path}: {message}"), e.value
        assert "weights_only" not in str(e.value)


# -- 5. the byte-flip sweep ----------------------------------------------------------------------


def test_a_flip_in_every_region_of_a_shard_is_caught_by_reader_verify_and_rerun(tmp_path):
    """benchmarks/flipsweep.py on a tiny shard, one flip a region (one bit of its middle byte),
    in this process (~8 s): every region is detected by the reader and by verify and redone by
    the rerun, with and without the manifest, slack (bytes HDF5 never reads) and the userblock
    holding the whole-file checksum (format 1.3) included."""
    from benchmarks import flipsweep

    results, _ = flipsweep.sweep(tmp_path, size=(64, 32), per_region=1, in_process=True)
    names = [r.region.name for r in results]
    for expected in [
        "userblock: checksum header",
        "userblock: zero padding",
        "superblock",
        "group B-tree (TREE)",
        "local heap (HEAP)",
        "symbol-table nodes (SNOD)",
        "attribute messages (root object header)",
        "global heap (GCOL): source strings",
        "global heap (GCOL): attribute strings",
        "chunk B-trees (TREE)",
        "chunks: degraded",
        "chunks: source",
    ]:
        assert expected in names, names
    assert any(n.startswith("the file's last byte") for n in names), names
    for r in results:
        (t,) = r.trials
        got = (t["reader"], t["verify"], t["rerun"], t["rerun_no_manifest"])
        assert got == ("detected", "detected", "redone", "redone"), (r.region.name, t)
    assert names[-1].startswith("slack"), names


def test_every_bit_of_the_superblock_is_checked(good, tmp_path):
    """HDF5 reads on past a flipped bit in 36 of the superblock's 96 bytes (reserved bytes, the
    B-tree K, the root entry's name offset, cache type and scratch pad): the values read were
    unchanged, and with no manifest the rerun kept the file. Each bit now fails the reader."""
    out = copy(good, tmp_path / "s")
    shard = out / "train-00000.h5"
    original = shard.read_bytes()
    missed = []
    for offset in range(superblock_at(original), superblock_at(original) + 96):
        for bit in (0, 7):
            flip(shard, offset, 1 << bit)
            try:
                open_shards(out, "train").attrs(0)
                missed.append((offset, bit))
            except ShardError as e:
                assert str(e).startswith(f"{shard}: "), e
            shard.write_bytes(original)
    assert missed == []


# -- 6. the whole-file checksum (format 1.3) -----------------------------------------------------


def ignored_offsets(shard: Path) -> dict[str, int]:
    """Bytes HDF5 does not interpret on reading, where a flip read on silently through every
    check of format 1.2: the root object header's reference count, and the first, a middle and
    the last slack byte of the sweep's map (unused slots, free space, padding, gaps)."""
    from benchmarks.flipsweep import shard_regions

    data = shard.read_bytes()
    base = superblock_at(data)
    (slack,) = [r for r in shard_regions(shard) if r.name.startswith("slack")]
    mid = slack.ranges[len(slack.ranges) // 2][0]
    return {
        "root reference count": base + int.from_bytes(data[base + 64 : base + 72], "little") + 4,
        "first slack byte": slack.ranges[0][0],
        "middle slack byte": mid,
        "last slack byte": slack.ranges[-1][1] - 1,
    }


CHECKSUM_MESSAGE = "its bytes differ from the checksum it was written with"


@pytest.mark.parametrize(
    "what", ["root reference count", "first slack byte", "middle slack byte", "last slack byte"]
)
def test_a_flip_in_bytes_hdf5_ignores_fails_the_reader_and_a_rerun_without_manifest_redoes_it(
    good, tmp_path, monkeypatch, what
):
    """The sweep's 32 of 193 flips that format 1.2 read on (values unchanged) and that a rerun
    with no manifest kept, its bytes changed: the reader, verify and that rerun now see them."""
    from weathergen import shards as shards_module

    out = copy(good, tmp_path / "s")
    shard = out / "train-00000.h5"
    flip(shard, ignored_offsets(shard)[what], 0x01)
    with monkeypatch.context() as m:  # the checks of format 1.2 alone: nothing read differs
        m.setattr(shards_module, "_check_file_checksum", lambda f, path: None)
        assert repr(read_everything(open_shards(out, "train"))) == repr(
            read_everything(open_shards(good, "train"))
        )
    with pytest.raises(ShardError) as err:
        read_everything(open_shards(out, "train"))
    assert str(err.value).startswith(f"{shard}: {CHECKSUM_MESSAGE}"), err.value
    assert "\n" not in str(err.value)
    assert any(str(shard) in p and CHECKSUM_MESSAGE in p for p in verify(out)), verify(out)
    (out / "manifest.json").unlink()
    with pytest.warns(RuntimeWarning, match=re.escape(f"{shard}: {CHECKSUM_MESSAGE}")):
        summary = run(cfg(), out, progress=False)
    assert summary["resumed_frames"] == 2  # the test shard kept, the train shard redone
    assert files_bytes(out) == files_bytes(good)
    assert verify(out) == []


@pytest.mark.parametrize(
    "offset, part",
    [
        (0, "magic"),
        (17, "format"),
        (26, "algorithm"),
        (33, "length"),
        (40, "checksum"),
        (71, "checksum"),
        (72, "padding"),
        (300, "padding"),
        (511, "padding"),
    ],
)
def test_every_part_of_the_checksum_header_is_checked(good, tmp_path, offset, part):
    """The userblock (the first 512 bytes): its fields and its zero padding, each byte read."""
    out = copy(good, tmp_path / "s")
    shard = out / "train-00000.h5"
    assert superblock_at(shard.read_bytes()) == 512
    flip(shard, offset, 0x10)
    with pytest.raises(ShardError, match="^" + re.escape(f"{shard}: ")) as err:
        open_shards(out, "train").attrs(0)
    assert "checksum" in str(err.value), err.value
    assert any(str(shard) in p for p in verify(out))
    (out / "manifest.json").unlink()
    with pytest.warns(RuntimeWarning, match=re.escape(str(shard)) + ": .*synthesising it again"):
        run(cfg(), out, progress=False)
    assert files_bytes(out) == files_bytes(good)


def test_shards_of_format_1_2_still_read_and_a_rerun_brings_them_to_1_3(
    good, tmp_path, monkeypatch
):
    """A shard written before the checksum (format 1.2: no userblock) opens, checked as before
    (content digest, chunk checksums), and verify passes; one that says 1.3 but has no
    checksum is damaged. A rerun rewrites 1.2 shards as 1.3."""
    import h5py

    from weathergen import shards as shards_module

    old = tmp_path / "old"
    with monkeypatch.context() as m:
        m.setattr(shards_module, "FORMAT_VERSION", "1.2")
        run(cfg(), old, progress=False)
    shard = old / "train-00000.h5"
    assert superblock_at(shard.read_bytes()) == 0
    with h5py.File(shard) as f:
        assert f.attrs["format_version"] == "1.2" and f.userblock_size == 0
    samples = read_everything(open_shards(old, "train"))[1:]  # after the one shard's attrs
    assert repr(samples) == repr(read_everything(open_shards(good, "train"))[1:])
    assert verify(old) == []
    lied = copy(old, tmp_path / "lied")
    with h5py.File(lied / "train-00000.h5", "a") as f:
        f.attrs["format_version"] = "1.3"
    shards_module.seal_file(lied / "train-00000.h5")
    with pytest.raises(ShardError, match=r"train-00000\.h5: lacks its whole-file checksum"):
        open_shards(lied, "train").attrs(0)
    with pytest.warns(RuntimeWarning, match="without a whole-file checksum; synthesising it"):
        run(cfg(), old, progress=False)
    assert files_bytes(old) == files_bytes(good)


def test_a_shard_is_hashed_once_per_process_and_workers_are_handed_the_result(
    good, tmp_path, monkeypatch
):
    """Reopening an unchanged shard (a DataLoader worker, every epoch) does not hash its bytes
    again; a changed one is hashed and fails; a pickled ShardSet carries what was checked."""
    import os
    import pickle
    import time

    from weathergen import shards as shards_module

    out = copy(good, tmp_path / "s")
    past = time.time() - 60
    for p in out.glob("*.h5"):
        os.utime(p, (past, past))
    monkeypatch.setattr(shards_module, "_CHECKED", {})
    hashed = []
    real = shards_module._body_digest
    monkeypatch.setattr(
        shards_module, "_body_digest", lambda fh, fields: hashed.append(fh.name) or real(fh, fields)
    )
    s = open_shards(out, "train")
    s.check_files()
    s.pair(0)
    open_shards(out, "train").pair(1)
    assert len(hashed) == 1, hashed
    state = pickle.dumps(s)
    shards_module._CHECKED.clear()
    pickle.loads(state).pair(0)  # a worker: handed the result, no hashing
    assert len(hashed) == 1, hashed
    shard = out / "train-00000.h5"
    flip(shard, ignored_offsets(shard)["middle slack byte"], 0x01)
    os.utime(shard, (past, past))  # even with its old time stamps (its ctime changed)
    with pytest.raises(ShardError, match=CHECKSUM_MESSAGE):
        open_shards(out, "train").pair(0)
    assert len(hashed) == 2, hashed
