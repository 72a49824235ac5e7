import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import h5py
import numpy as np
import pytest

from tests.conftest import files_bytes
from weathergen.effects.compose import render_variant
from weathergen.pipeline import SynthConfig, run
from weathergen.sampling import SamplingConfig, from_row
from weathergen.shards import ShardError, open_shards, verify

SIZE = (128, 64)


def cfg(**kw) -> SynthConfig:
    base = dict(dataset="demo", size=SIZE, shard_size=2, limit=3, dataset_options={"n_frames": 3})
    base.update(kw)
    return SynthConfig(**base)


def test_synth_writes_the_schema_and_reader_round_trips(tmp_path):
    summary = run(cfg(), tmp_path, progress=False)
    assert summary["shards"] == 4 and summary["clean"] == 6 and summary["degraded"] == 24
    assert verify(tmp_path) == []
    man = json.loads((tmp_path / "manifest.json").read_text())
    assert {s["split"] for s in man["shards"]} == {"train", "test"}
    with h5py.File(tmp_path / "train-00000.h5") as f:
        assert f["clean"].dtype == np.uint8 and f["clean"].shape == (2, 64, 128, 3)
        assert f["degraded"].shape == (8, 64, 128, 3) and f["clean_index"][:].tolist() == [
            0,
            0,
            0,
            0,
            1,
            1,
            1,
            1,
        ]
        assert f["depth"].dtype == np.float32 and f["lanes"].shape == (2, 6, 56)
        assert f["clean"].chunks == (1, 64, 128, 3)
        for a in ("split", "dataset", "size", "camera", "config", "version"):
            assert a in f.attrs
        names = f["params"].dtype.names
        for field in (
            "variant",
            "seed",
            "rain_rate_mm_h",
            "rain_angle_deg",
            "n_drops",
            "beta",
            "airlight",
        ):
            assert field in names
    s = open_shards(tmp_path, "test")
    assert len(s) == 12 and s.n_clean == 3
    sample = s[5]
    assert sample["degraded"].shape == (64, 128, 3) and sample["source"].startswith("demo/test/")
    # A stored row plus the clean frame and depth regenerate the degraded image exactly.
    cam = s.camera(5)
    again = render_variant(sample["clean"], sample["depth"], cam, from_row(sample["params"]))
    np.testing.assert_array_equal(again, sample["degraded"])


def test_workers_and_reruns_give_identical_bytes(tmp_path):
    a, b = tmp_path / "a", tmp_path / "b"
    run(cfg(), a, workers=1, progress=False)
    run(cfg(), b, workers=2, progress=False)
    assert files_bytes(a) == files_bytes(b)
    before = files_bytes(a)
    summary = run(cfg(), a, progress=False)  # everything finished: all resumed
    assert summary["resumed_frames"] == 6 and files_bytes(a) == before


def test_a_rerun_reads_each_kept_shard_through_once_for_its_sha256(tmp_path, monkeypatch):
    import weathergen.pipeline as pipeline
    import weathergen.shards as shards

    run(cfg(), tmp_path, progress=False)
    manifest = (tmp_path / "manifest.json").read_text()
    hashed = []
    for module in (pipeline, shards):
        real = module.sha256_file
        monkeypatch.setattr(module, "sha256_file", lambda p, real=real: hashed.append(p) or real(p))
    summary = run(cfg(), tmp_path, progress=False)
    kept = sorted(p.name for p in tmp_path.glob("*.h5"))
    assert summary["resumed_frames"] == 6 and len(kept) > 1
    assert sorted(Path(p).name for p in hashed) == kept  # once each, not twice
    assert (tmp_path / "manifest.json").read_text() == manifest  # the same sha256 recorded


def test_verify_reports_corruption_and_missing_files(tmp_path):
    run(cfg(), tmp_path, progress=False)
    target = tmp_path / "train-00001.h5"
    data = bytearray(target.read_bytes())
    data[-100] ^= 0xFF
    target.write_bytes(bytes(data))
    (tmp_path / "test-00000.h5").unlink()
    problems = verify(tmp_path)
    assert any("train-00001.h5: checksum mismatch" in p for p in problems)
    assert any("test-00000.h5: listed in the manifest but missing" in p for p in problems)
    assert verify(tmp_path / "nowhere")[0].endswith(
        "no manifest (the synthesis did not finish, or wrong folder)"
    )


def test_resume_refuses_a_different_configuration(tmp_path):
    run(cfg(), tmp_path, progress=False)
    with pytest.raises(ShardError, match="different configuration"):
        run(cfg(seed=9), tmp_path, progress=False)


def test_reader_rejects_unknown_split(tmp_path):
    run(cfg(splits=("train",)), tmp_path, progress=False)
    with pytest.raises(ShardError, match="no shards for split 'val'"):
        open_shards(tmp_path, "val")


def test_kill_9_then_rerun_is_byte_identical(tmp_path):
    args = [
        "--dataset",
        "demo",
        "--size",
        "256x128",
        "--shard-size",
        "2",
        "--demo-frames",
        "12",
        "--split",
        "train",
        "--quiet",
    ]
    ref, part = tmp_path / "ref", tmp_path / "part"
    cli = [sys.executable, "-m", "weathergen.cli", "synth"]
    subprocess.run(cli + args + ["--out", str(ref)], check=True)
    proc = subprocess.Popen(cli + args + ["--out", str(part)])
    deadline = time.time() + 60
    while time.time() < deadline and not list(part.glob("train-*.h5")):
        time.sleep(0.005)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    finished = list(part.glob("train-*.h5"))
    assert finished, "no shard finished before the kill"
    if not (part / "manifest.json").exists():
        assert len(finished) < 6  # killed mid-run: no manifest, only complete shards
    subprocess.run(cli + args + ["--out", str(part)], check=True)
    assert files_bytes(part) == files_bytes(ref)
    assert not list(part.glob(".*tmp*"))
    assert verify(part) == []


def test_protocol_option_changes_variant_count(tmp_path):
    run(
        cfg(sampling=SamplingConfig(protocol="haze", n_variants=2), splits=("train",)),
        tmp_path,
        progress=False,
    )
    s = open_shards(tmp_path)
    assert len(s) == 6 and np.all(s.params()["rain_rate_mm_h"] == 0)


@pytest.mark.parametrize("compression", ["none", "zstd"])
def test_a_corrupt_image_chunk_fails_on_read_naming_the_shard(tmp_path, compression):
    """One byte flipped inside one stored degraded image: reading through the public reader
    is an error that names the shard file and the image's rows (not silently wrong pixels, and
    not a bare HDF5 filter error): the whole-file checksum (format 1.3) refuses the shard."""
    run(cfg(compression=compression), tmp_path, progress=False)
    shards = open_shards(tmp_path, "train")
    k, row = shards.locate(1)
    path = shards.files[k]
    shards.close()
    with h5py.File(path, "r") as f:
        chunk = f["degraded"].id.get_chunk_info_by_coord((row, 0, 0, 0))
    data = bytearray(path.read_bytes())
    data[chunk.byte_offset + chunk.size // 2] ^= 0x5A
    path.write_bytes(bytes(data))
    shards = open_shards(tmp_path, "train")
    rows = rf"'degraded' rows {row}\.\.{row} are corrupt"
    for index in (0, 1):
        with pytest.raises(ShardError, match=re.escape(f"{path}: its bytes differ") + ".*" + rows):
            shards.pair(index)
