"""Dask-distributed synthesis, array-job parts and their merge, and worker faults."""

import json
import os
import re
import shutil
import signal
import sys
import threading
import time
from pathlib import Path

import pytest
from click.testing import CliRunner

from tests.conftest import files_bytes
from weathergen.cli import main
from weathergen.pipeline import SynthConfig, run
from weathergen.shards import ShardError, merge, part_manifest_name, verify

try:  # imported first, so that dask.config.set() below restores distributed's defaults
    import distributed  # noqa: F401

    HAVE_DASK = True
except ImportError:
    HAVE_DASK = False
needs_dask = pytest.mark.skipif(not HAVE_DASK, reason="dask.distributed not installed")

SIZE = (128, 64)
# Same run as the CLI flags below: 3 frames per demo split, 2 per shard = 4 shards.
SMALL = ["--size", "128x64", "--shard-size", "2", "--demo-frames", "3", "--quiet"]


def cfg(**kw) -> SynthConfig:
    base = dict(dataset="demo", size=SIZE, shard_size=2, dataset_options={"n_frames": 3})
    base.update(kw)
    return SynthConfig(**base)


@pytest.fixture(scope="module")
def ref(tmp_path_factory) -> Path:
    """The single-machine run everything else must reproduce byte for byte."""
    out = tmp_path_factory.mktemp("ref")
    run(cfg(), out, progress=False)
    return out


def same_as(ref: Path, out: Path) -> None:
    assert files_bytes(out) == files_bytes(ref)
    assert (out / "manifest.json").read_bytes() == (ref / "manifest.json").read_bytes()
    assert verify(out) == []
    assert not list(out.glob(".*tmp*"))


def test_shard_bytes_do_not_depend_on_when_python_drops_handles(ref, tmp_path):
    """Worst case of a sampling profiler (a Dask worker runs one): every stack frame, with its
    locals (h5py handles among them), is kept alive until the shard is finished."""
    from weathergen.pipeline import plan, synth_shard

    kept = []

    def keep(frame, event, arg):
        if event == "return":
            kept.append(frame)

    task = plan(cfg())[0]
    sys.setprofile(keep)
    try:
        synth_shard(task, cfg(), tmp_path)
    finally:
        sys.setprofile(None)
    assert len(kept) > 100
    kept.clear()
    assert (tmp_path / task.name).read_bytes() == (ref / task.name).read_bytes()


# --- Dask ---------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def cluster():
    """Two single-threaded worker processes, reached like a remote cluster (tcp address)."""
    if not HAVE_DASK:
        pytest.skip("dask.distributed not installed")
    from dask.distributed import LocalCluster

    with LocalCluster(
        n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None
    ) as c:
        yield c


@needs_dask
def test_local_cluster_is_byte_identical_to_the_single_machine_run(tmp_path):
    import dask

    ref = tmp_path / "ref"
    run(cfg(shard_size=1, dataset_options={"n_frames": 4}), ref, progress=False)
    flags = ["--size", "128x64", "--shard-size", "1", "--demo-frames", "4", "--quiet"]
    out = tmp_path / "dask"
    # The workers' sampling profiler holds stack frames (and their h5py handles) at random
    # moments; at 1 ms it would reorder the HDF5 layout of a writer that relied on handles
    # closing promptly. The shards must not care.
    with dask.config.set({"distributed.worker.profile.interval": "1ms"}):
        r = CliRunner().invoke(
            main, ["synth", *flags, "--out", str(out), "--scheduler", "local", "--workers", "2"]
        )
    assert r.exit_code == 0, r.output
    assert "wrote 8 shards" in r.output
    same_as(ref, out)


@needs_dask
def test_a_worker_killed_mid_shard_costs_only_that_shard(tmp_path, cluster):
    # Bigger shards, so that one is surely in progress when the test looks.
    c = cfg(shard_size=4, dataset_options={"n_frames": 8})
    ref = tmp_path / "ref"
    run(c, ref, progress=False)
    out = tmp_path / "out"
    out.mkdir()
    done, errors = [], []

    def synth():
        try:
            done.append(run(c, out, progress=False, scheduler=cluster.scheduler_address))
        except BaseException as e:  # noqa: BLE001 - reported by the main thread
            errors.append(e)

    th = threading.Thread(target=synth)
    th.start()
    killed = None
    deadline = time.time() + 30
    while killed is None and th.is_alive() and time.time() < deadline:
        for tmp in out.glob(".*.h5.tmp-*"):
            pid = int(tmp.name.rsplit("-", 1)[1])
            assert pid != os.getpid()  # written by a worker process, not by the client
            try:
                os.kill(pid, signal.SIGKILL)
            except ProcessLookupError:
                continue
            time.sleep(0.05)
            if tmp.exists():  # it died with the shard half-written
                killed = tmp
                assert not (out / "manifest.json").exists()
            break
        time.sleep(0.002)
    th.join(timeout=60)
    assert not errors, errors
    assert killed is not None, "no shard was caught in progress"
    assert done and done[0]["shards"] == 4
    # The dead worker's temporary file is not listed and is gone; the shard was redone.
    assert not killed.exists()
    man = json.loads((out / "manifest.json").read_text())
    assert killed.name not in {e["file"] for e in man["shards"]}
    same_as(ref, out)
    cluster.wait_for_workers(2, timeout=30)  # the nanny restarted it


@needs_dask
def test_a_task_that_raises_is_retried(ref, tmp_path, cluster):
    from dask.distributed import Client

    marker = tmp_path / "failed-once"

    def flaky():
        import weathergen.pipeline as p

        real = p.synth_shard

        def synth_shard(task, cfg, out_dir, progress=None, guard=None):
            try:
                fd = os.open(marker, os.O_CREAT | os.O_EXCL)  # the first attempt in the cluster
            except FileExistsError:
                return real(task, cfg, out_dir, progress, guard)
            os.close(fd)
            raise OSError("transient: stale NFS handle")

        p._real_synth_shard = real
        p.synth_shard = synth_shard

    def restore():
        import weathergen.pipeline as p

        p.synth_shard = getattr(p, "_real_synth_shard", p.synth_shard)

    with Client(cluster) as client:
        client.run(flaky)
        try:
            out = tmp_path / "out"
            run(cfg(), out, progress=False, scheduler=cluster.scheduler_address, retries=1)
        finally:
            client.run(restore)
    assert marker.exists()
    same_as(ref, out)
    with Client(cluster) as client:
        client.run(flaky)
        marker.unlink()
        try:
            with pytest.raises(OSError, match="stale NFS handle"):
                run(
                    cfg(),
                    tmp_path / "b",
                    progress=False,
                    scheduler=cluster.scheduler_address,
                    retries=0,
                )
        finally:
            client.run(restore)


@needs_dask
def test_bad_frames_through_dask_skip_or_raise_like_a_single_run(tmp_path, cluster):
    import cv2
    import numpy as np

    from weathergen.datasets import DatasetError

    root = tmp_path / "imgs"
    root.mkdir()
    rng = np.random.default_rng(0)
    for i in range(3):
        cv2.imwrite(str(root / f"{i}.png"), rng.integers(0, 255, (64, 128, 3), np.uint8))
    (root / "3.png").write_bytes(b"not an image")
    c = cfg(dataset="folder", root=str(root), dataset_options={}, on_error="skip")
    run(c, tmp_path / "ref", progress=False)
    out = tmp_path / "dask"
    run(c, out, progress=False, scheduler=cluster.scheduler_address)
    same_as(tmp_path / "ref", out)
    assert json.loads((out / "manifest.json").read_text())["skipped"][0]["file"].endswith("3.png")
    with pytest.raises(DatasetError, match=r"3\.png: not a readable image"):
        run(
            cfg(dataset="folder", root=str(root), dataset_options={}),
            tmp_path / "raise",
            progress=False,
            scheduler=cluster.scheduler_address,
        )


def test_unreachable_scheduler_is_a_clear_error(tmp_path):
    if not HAVE_DASK:
        pytest.skip("dask.distributed not installed")
    import dask

    with dask.config.set({"distributed.comm.timeouts.connect": "1s"}):
        r = CliRunner().invoke(
            main, ["synth", *SMALL, "--out", str(tmp_path), "--scheduler", "tcp://127.0.0.1:9"]
        )
    assert r.exit_code == 1 and "cannot reach the Dask scheduler at tcp://127.0.0.1:9" in r.output


# --- array jobs and merge -------------------------------------------------------------------


def parts(tmp_path: Path, n: int, shared: bool = False, **kw) -> list[Path]:
    dirs = []
    for i in range(n):
        d = tmp_path / ("parts" if shared else f"part{i}")
        run(cfg(**kw), d, progress=False, num_shards=n, shard_index=i)
        dirs.append(d)
    return dirs


def test_array_parts_merge_into_the_single_run(ref, tmp_path):
    dirs = parts(tmp_path, 3)
    # Round-robin: planned shard k belongs to part k % 3.
    assert [sorted(p.name for p in d.glob("*.h5")) for d in dirs] == [
        ["test-00001.h5", "train-00000.h5"],
        ["train-00001.h5"],
        ["test-00000.h5"],
    ]
    for i, d in enumerate(dirs):
        assert (d / part_manifest_name(i, 3)).is_file() and not (d / "manifest.json").exists()
    out = tmp_path / "merged"
    r = CliRunner().invoke(main, ["merge", *map(str, dirs), "--out", str(out)])
    assert r.exit_code == 0, r.output
    assert r.output.startswith("merged 4 shards")
    same_as(ref, out)
    from weathergen.shards import check_file_checksum

    # format 1.3 shards, their whole-file checksum intact (False: a shard without one)
    assert all(check_file_checksum(p) for p in sorted(out.glob("*.h5")))
    r = CliRunner().invoke(main, ["verify", str(out)])
    assert r.exit_code == 0 and r.output.startswith("ok: 4 shards")


def test_parts_sharing_a_folder_merge_in_place(ref, tmp_path):
    d = parts(tmp_path, 2, shared=True)[0]
    r = CliRunner().invoke(main, ["verify", str(d)])
    assert r.exit_code == 1 and "weathergen merge" in r.output
    r = CliRunner().invoke(main, ["merge", str(d)])
    assert r.exit_code == 0, r.output
    same_as(ref, d)


def test_a_part_keeps_other_parts_temporary_files(tmp_path):
    d = tmp_path / "parts"
    d.mkdir()
    theirs = d / ".train-00001.h5.tmp-999999"  # part 1 of 2, still being written elsewhere
    mine = d / ".train-00000.h5.tmp-999999"  # a dead writer of part 0
    theirs.write_bytes(b"x")
    mine.write_bytes(b"x")
    run(cfg(), d, progress=False, num_shards=2, shard_index=0)
    assert theirs.exists() and not mine.exists()


def test_synth_cli_parts_and_bad_shard_index(tmp_path):
    r = CliRunner().invoke(
        main, ["synth", *SMALL, "--out", str(tmp_path), "--num-shards", "2", "--shard-index", "1"]
    )
    assert r.exit_code == 0, r.output
    assert r.output.startswith("part 1 of 2 (4 shards planned in all")
    assert (tmp_path / "manifest-part-1-of-2.json").is_file()
    r = CliRunner().invoke(
        main, ["synth", *SMALL, "--out", str(tmp_path), "--num-shards", "2", "--shard-index", "2"]
    )
    assert r.exit_code == 2 and "--shard-index must be in 0..1" in r.output


def test_merge_names_what_is_wrong(tmp_path):
    a0, a1, a2 = parts(tmp_path, 3)

    # A part missing.
    with pytest.raises(ShardError, match=r"missing part\(s\) \[1\] of 3: no manifest-part-1-of-3"):
        merge([a0, a2], tmp_path / "m")
    # The same part twice.
    dup = tmp_path / "dup"
    shutil.copytree(a1, dup)
    with pytest.raises(ShardError, match=r"part 1 of 3 twice: .*part1.* and .*dup"):
        merge([a0, a1, a2, dup], tmp_path / "m")
    # A part of another configuration (seed).
    other = tmp_path / "other"
    run(cfg(seed=7), other, progress=False, num_shards=3, shard_index=1)
    with pytest.raises(ShardError, match=r"other.*come from different runs: config differs \(seed"):
        merge([a0, other, a2], tmp_path / "m")
    # A part of a run split differently.
    run(cfg(), tmp_path / "two", progress=False, num_shards=2, shard_index=1)
    with pytest.raises(ShardError, match="parts of different --num-shards runs"):
        merge([a0, a1, a2, tmp_path / "two"], tmp_path / "m")
    # A shard claimed by two parts.
    path = a1 / part_manifest_name(1, 3)
    doc = json.loads(path.read_text())
    good = path.read_text()
    doc["tasks"].append("train-00000.h5")
    path.write_text(json.dumps(doc))
    with pytest.raises(ShardError, match=r"train-00000.h5 belongs to two parts: .*part0.*part1"):
        merge([a0, a1, a2], tmp_path / "m")
    path.write_text(good)
    # A listed shard file missing or changed.
    (a2 / "test-00000.h5").rename(tmp_path / "away.h5")
    with pytest.raises(ShardError, match=r"part2/test-00000.h5: listed in .*part-2-of-3.json"):
        merge([a0, a1, a2], tmp_path / "m")
    (tmp_path / "away.h5").rename(a2 / "test-00000.h5")
    with (a2 / "test-00000.h5").open("r+b") as f:
        f.seek(-100, 2)
        f.write(b"\0" * 10)
    with pytest.raises(ShardError, match=r"part2/test-00000.h5: checksum differs"):
        merge([a0, a1, a2], tmp_path / "m")
    # Several folders and nowhere to put them; no parts at all.
    r = CliRunner().invoke(main, ["merge", str(a0), str(a1)])
    assert r.exit_code == 2 and "--out" in r.output
    assert not (tmp_path / "m").exists()  # nothing written by any failed merge
    (tmp_path / "empty").mkdir()
    r = CliRunner().invoke(main, ["merge", str(tmp_path / "empty")])
    assert r.exit_code == 1 and "no part manifests" in r.output
    r = CliRunner().invoke(main, ["merge", str(tmp_path / "nowhere")])
    assert r.exit_code == 1 and "nowhere: not a folder" in r.output


def test_merge_modes_link_and_move(ref, tmp_path):
    dirs = parts(tmp_path, 2)
    linked = tmp_path / "linked"
    merge(dirs, linked, mode="link")
    same_as(ref, linked)
    assert (linked / "train-00000.h5").stat().st_ino == (dirs[0] / "train-00000.h5").stat().st_ino
    moved = tmp_path / "moved"
    merge(dirs, moved, mode="move")
    same_as(ref, moved)
    assert not list(dirs[0].glob("*.h5"))
    merge(dirs, moved, mode="move")  # again: the files are already there
    same_as(ref, moved)


def test_a_second_merge_replaces_a_destination_shard_damaged_in_place(ref, tmp_path):
    """A merged shard changed on disk without changing its size (a flipped block): merging
    again must not take it for already in place (its SHA-256 differs from the part's entry),
    but copy it again, so the folder verifies and equals the single run."""
    dirs = parts(tmp_path, 2)
    out = tmp_path / "merged"
    merge(dirs, out)
    shard = out / "train-00000.h5"
    size = shard.stat().st_size
    with shard.open("r+b") as f:
        f.seek(size // 2)
        block = f.read(64)
        f.seek(size // 2)
        f.write(bytes(b ^ 0xFF for b in block))
    assert shard.stat().st_size == size and verify(out) != []
    merge(dirs, out)
    same_as(ref, out)


def test_part_manifest_records_the_plan(tmp_path):
    (d,) = parts(tmp_path, 1, shared=True)  # one part = an ordinary run
    assert (d / "manifest.json").is_file() and not list(d.glob("manifest-part-*"))
    run(cfg(), tmp_path / "p", progress=False, num_shards=4, shard_index=3)
    doc = json.loads((tmp_path / "p" / part_manifest_name(3, 4)).read_text())
    assert [p[0] for p in doc["planned"]] == [
        "train-00000.h5",
        "train-00001.h5",
        "test-00000.h5",
        "test-00001.h5",
    ]
    assert doc["tasks"] == ["test-00001.h5"] and doc["part"]["index"] == 3
    assert re.fullmatch(r"[0-9a-f]{64}", doc["shards"][0]["sha256"])
