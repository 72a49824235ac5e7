"""Issue 24 parts 4 and 5: shards record where each frame's depth came from; the resize warning
names a stretch, every input size and how ``--size WIDTHx0`` keeps the aspect.

Small folders of random images (prior depth, or a depth PNG), the session's demo shards and
two KITTI LiDAR frames of the shared samples (``integration``, skipped when absent).
"""

from __future__ import annotations

import json
import logging
import math
import shutil
from dataclasses import replace
from pathlib import Path

import click
import cv2
import h5py
import numpy as np
import pytest
from click.testing import CliRunner

from runkit.clitypes import SIZE
from tests.conftest import shared_data
from weathergen.cli import FRAME_SIZE, main
from weathergen.datasets.folder import FolderDataset
from weathergen.pipeline import SynthConfig, keep_aspect_height, run
from weathergen.shards import (
    DEPTH_RECORD_DTYPE,
    FORMAT_VERSION,
    ShardError,
    check_chunks,
    check_schema,
    depth_record_row,
    open_shards,
    seal_file,
    verify,
    write_file_checksum,
)

KITTI = shared_data() / "kitti_raw"
DRIVE_A = "2011_09_26/2011_09_26_drive_unknownA_sync"
NUMBERS = [n for n in DEPTH_RECORD_DTYPE.names or () if DEPTH_RECORD_DTYPE[n].kind == "f"]


def image(path: Path, size: tuple[int, int], seed: int = 0) -> None:
    """A random RGB PNG of ``size`` = (W, H) at ``path``."""
    path.parent.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    cv2.imwrite(str(path), rng.integers(0, 255, (size[1], size[0], 3), dtype=np.uint8))


def folder(root: Path, sizes: list[tuple[int, int]]) -> Path:
    """Images ``f0.png``, ``f1.png``... of the given (W, H) sizes under ``root``."""
    for i, size in enumerate(sizes):
        image(root / f"f{i}.png", size, seed=i)
    return root


def synth(root: Path, out: Path, size: tuple[int, int] = (64, 32), workers: int = 1) -> dict:
    """``run`` of the folder ``root`` at ``size``, one frame per shard."""
    cfg = SynthConfig(dataset="folder", root=str(root), size=size, shard_size=1)
    return run(cfg, out, workers=workers, progress=False)


def warnings_of(caplog) -> list[str]:
    return [r.getMessage() for r in caplog.records if r.levelno == logging.WARNING]


def flip_record(path: Path, name: str = "depth_record") -> None:
    """Change the first stored byte of ``name``'s first row (its chunk's zero padding would not
    do: Fletcher-32 cannot tell a 16-bit word 0x0000 from 0xFFFF)."""
    with h5py.File(path) as f:
        info = f[name].id.get_chunk_info_by_coord((0,))
    data = bytearray(path.read_bytes())
    data[info.byte_offset] ^= 0x5A
    path.write_bytes(bytes(data))


# -- the record: synth -> shards -> reader -------------------------------------------------------


def test_prior_frames_record_the_prior_and_its_horizon(tmp_path):
    root = folder(tmp_path / "img", [(96, 48), (96, 48)])
    synth(root, tmp_path / "out")
    s = open_shards(tmp_path / "out")
    ds = FolderDataset(root, size=(64, 32))
    for i in range(len(s)):
        rec = s.depth_record(i)
        extra = ds.load(s.clean_id(i)).extra
        assert rec["depth_source"] == "prior" == extra["depth_source"]
        assert rec["horizon_v"] == pytest.approx(extra["horizon_v"]) and 0 < rec["horizon_v"] < 32
        assert rec["horizon_source"] == extra["horizon_source"] != ""
        assert rec["depth_model_kind"] == ""
        assert all(math.isnan(rec[n]) for n in NUMBERS if n.startswith("depth_model"))
    records = s.depth_records()
    assert records.dtype == DEPTH_RECORD_DTYPE and len(records) == s.n_clean == 2
    assert verify(tmp_path / "out") == []


def test_a_depth_png_records_file_and_the_others_prior(tmp_path):
    root = folder(tmp_path / "img", [(96, 48), (96, 48)])
    depth = np.full((48, 96), 10 * 256, np.uint16)
    depth[:24] = 0  # no depth in the top half: sky
    (root / "depth").mkdir()
    cv2.imwrite(str(root / "depth" / "f0.png"), depth)
    synth(root, tmp_path / "out")
    s = open_shards(tmp_path / "out")
    by_source = {s.source(i): s.depth_record(i) for i in range(len(s))}
    assert by_source["f0.png"]["depth_source"] == "file"
    assert math.isnan(by_source["f0.png"]["horizon_v"])
    assert by_source["f0.png"]["horizon_source"] == ""
    assert by_source["f1.png"]["depth_source"] == "prior"


def test_demo_frames_record_the_scene(shards):
    s = open_shards(shards, "test")
    assert {s.depth_record(i)["depth_source"] for i in range(len(s))} == {"scene"}
    assert math.isnan(s.depth_record(0)["horizon_v"])


@pytest.mark.integration
@pytest.mark.skipif(not KITTI.is_dir(), reason="KITTI sample data absent")
def test_kitti_lidar_frames_record_lidar_at_the_kept_aspect(tmp_path, caplog):
    split = tmp_path / "two.txt"
    split.write_text(f"{DRIVE_A} 0 l\n{DRIVE_A} 1 l\n")
    cfg = SynthConfig(dataset="kitti", root=str(KITTI), splits=(str(split),), size=(128, 0))
    with caplog.at_level(logging.INFO, logger="weathergen"):
        summary = run(cfg, tmp_path / "out", progress=False)
    assert summary["size"] == (128, 40)  # 128 * 375 / 1242 = 38.6 -> a multiple of 8
    assert warnings_of(caplog) == []  # the aspect is kept: no stretch to warn about
    assert any("--size 128x0: 128 x 40 keeps the aspect" in m for m in caplog.messages)
    s = open_shards(tmp_path / "out")
    assert s.pair(0)[1].shape == (40, 128, 3)
    assert [r.decode() for r in s.depth_records()["depth_source"]] == ["lidar", "lidar"]
    assert math.isnan(s.depth_record(0)["horizon_v"])
    caplog.clear()
    with caplog.at_level(logging.WARNING, logger="weathergen"):
        run(replace(cfg, size=(128, 64)), tmp_path / "o2", progress=False)
    assert warnings_of(caplog) == [
        "input 1242 x 375 (two) -> --size 128 x 64: frames are stretched 1.66x vertically "
        "(aspect 3.31 -> 2.00); --size 128x0 keeps the aspect (128 x 40, the height rounded to "
        "a multiple of 8)"
    ]


def test_a_record_longer_than_its_field_is_refused():
    with pytest.raises(ValueError, match="depth_model_kind 'x+' is longer than 32 bytes"):
        depth_record_row({"depth_model_kind": "x" * 33}, "frame")
    row = depth_record_row({"horizon_v": None, "depth_source": "model"})[0]
    assert row["depth_source"] == b"model" and math.isnan(row["horizon_v"])
    assert depth_record_row({})[0]["depth_source"] == b"unknown"


# -- integrity ----------------------------------------------------------------------------------


def test_a_flipped_byte_in_the_record_is_caught_by_verify_and_the_reader(tmp_path):
    root = folder(tmp_path / "img", [(96, 48), (96, 48)])
    synth(root, tmp_path / "out")
    shard = tmp_path / "out" / "all-00000.h5"
    flip_record(shard)
    assert any("checksum mismatch" in p for p in verify(tmp_path / "out"))
    assert [p for p in check_chunks(shard) if "'depth_record' rows 0..0 are corrupt" in p]
    s = open_shards(tmp_path / "out")
    # the shard's content digest reads the record when the shard is opened
    with pytest.raises(ShardError, match=r"all-00000\.h5: 'depth_record' is corrupt"):
        s.depth_record(0)
    with pytest.raises(ShardError, match=r"all-00000\.h5: 'depth_record' is corrupt"):
        s.depth_records()
    s.depth_record(4)  # the other shard's record still reads
    r = CliRunner().invoke(main, ["inspect", str(tmp_path / "out"), "--streak-samples", "0"])
    assert r.exit_code == 1 and "depth_record" in r.stderr


def test_an_old_shard_reads_as_unknown_and_a_new_one_must_have_the_record(tmp_path, shards):
    out = tmp_path / "old"
    shutil.copytree(shards, out)
    for path in sorted(out.glob("*.h5")):
        with h5py.File(path, "r+") as f:
            del f["depth_record"]
            f.attrs["format_version"] = "1.0"
            del f.attrs["content_sha256"], f.attrs["content_digests"]  # 1.0 had no digest
        write_file_checksum(path, "1.0")  # nor a checksum: this one's header matches the edit
    doc = json.loads((out / "manifest.json").read_text())
    for entry in doc["shards"]:
        del entry["content_sha256"]  # nor had its manifest
    (out / "manifest.json").write_text(json.dumps(doc))
    old = out / "test-00000.h5"
    assert check_schema(old) == []
    s = open_shards(out, "test")
    assert s.depth_record(0)["depth_source"] == "unknown"
    assert {r.decode() for r in s.depth_records()["depth_source"]} == {"unknown"}
    r = CliRunner().invoke(main, ["inspect", str(out), "--format", "json", "--streak-samples", "0"])
    assert r.exit_code == 0, r.output
    assert json.loads(r.output)["splits"]["test"]["depth_sources"]["unknown"]["share"] == 1.0
    s.close()
    with h5py.File(old, "r+") as f:
        f.attrs["format_version"] = FORMAT_VERSION
    seal_file(old)
    assert check_schema(old) == [
        f"{old}: missing dataset 'depth_record' (every shard of format 1.1 on has one)"
    ]


# -- inspect ------------------------------------------------------------------------------------


def test_inspect_shows_each_sources_share_and_sky(tmp_path):
    root = folder(tmp_path / "img", [(96, 48), (96, 48), (96, 48)])
    depth = np.full((48, 96), 10 * 256, np.uint16)
    depth[:24] = 0  # the top half is sky: sky share 0.5 exactly
    (root / "depth").mkdir()
    cv2.imwrite(str(root / "depth" / "f0.png"), depth)
    synth(root, tmp_path / "out")
    args = ["inspect", str(tmp_path / "out"), "--streak-samples", "0"]
    r = CliRunner().invoke(main, [*args, "--format", "json"])
    assert r.exit_code == 0, r.output
    sources = json.loads(r.output)["splits"]["all"]["depth_sources"]
    assert list(sources) == ["prior", "file"]  # most frequent first
    assert sources["prior"]["frames"] == 2 and sources["prior"]["share"] == pytest.approx(2 / 3)
    assert sources["file"]["frames"] == 1 and sources["file"]["share"] == pytest.approx(1 / 3)
    assert sources["file"]["sky_fraction"] == {"min": 0.5, "mean": 0.5, "max": 0.5}
    r = CliRunner().invoke(main, args)
    assert r.exit_code == 0, r.output
    assert "| depth source | frames | share | sky min | sky mean | sky max |" in r.output
    assert "| file | 1 | 33.3% | 0.5 | 0.5 | 0.5 |" in r.output
    assert "| prior | 2 | 66.7% |" in r.output


# -- the resize warning and --size WIDTHx0 ----------------------------------------------------


def test_a_stretch_is_named_with_the_aspect_once(tmp_path, caplog):
    root = folder(tmp_path / "img", [(120, 40)] * 3)
    with caplog.at_level(logging.WARNING, logger="weathergen"):
        summary = synth(root, tmp_path / "out")
    assert summary["shards"] == 3 and summary["input_sizes"] == [(120, 40)]
    assert warnings_of(caplog) == [
        "input 120 x 40 (all) -> --size 64 x 32: frames are stretched 1.50x vertically "
        "(aspect 3.00 -> 2.00); --size 64x0 keeps the aspect (64 x 24, the height rounded to a "
        "multiple of 8)"
    ]


def test_every_distinct_input_size_is_named(tmp_path, caplog):
    root = folder(tmp_path / "img", [(120, 40), (60, 40), (120, 40), (60, 40), (128, 64)])
    with caplog.at_level(logging.WARNING, logger="weathergen"):
        summary = synth(root, tmp_path / "out", workers=2)
    assert summary["input_sizes"] == [(60, 40), (120, 40), (128, 64)]
    assert sorted(warnings_of(caplog)) == [
        "input 120 x 40 (all) -> --size 64 x 32: frames are stretched 1.50x vertically "
        "(aspect 3.00 -> 2.00); --size 64x0 keeps the aspect (64 x 24, the height rounded to a "
        "multiple of 8)",
        "input 60 x 40 (all) -> --size 64 x 32: frames are stretched 1.33x horizontally "
        "(aspect 1.50 -> 2.00) and upsampled 1.07x horizontally; --size 64x0 keeps the aspect "
        "(64 x 40, the height rounded to a multiple of 8)",
    ]  # 128 x 64 only shrinks evenly: nothing to say


def test_size_width_x0_keeps_the_first_frames_aspect_and_resumes_bit_identically(tmp_path, caplog):
    root = folder(tmp_path / "img", [(120, 40), (60, 40), (120, 40)])
    with caplog.at_level(logging.WARNING, logger="weathergen"):
        summary = synth(root, tmp_path / "whole", size=(64, 0))
    assert summary["size"] == (64, 24)  # 64 * 40 / 120 = 21.3 -> 24
    assert warnings_of(caplog) == [
        "input 60 x 40 (all) -> --size 64 x 24: frames are stretched 1.78x horizontally "
        "(aspect 1.50 -> 2.67) and upsampled 1.07x horizontally; --size 64x0 gave 64 x 24 from "
        "the first frame's aspect, not theirs"
    ]
    assert keep_aspect_height(16, (512, 256)) == 16  # never below --size's 16 px
    s = open_shards(tmp_path / "whole")
    assert s.pair(0)[1].shape == (24, 64, 3) and s.attrs()["config"]["size"] == [64, 24]
    whole = {p.name: p.read_bytes() for p in sorted((tmp_path / "whole").glob("*.h5"))}
    # an interrupted run: one shard and no manifest yet
    part = tmp_path / "part"
    synth(root, part, size=(64, 0))
    (part / "manifest.json").unlink()
    (part / "all-00002.h5").unlink()
    (part / "all-00001.h5").unlink()
    resumed = synth(root, part, size=(64, 0))
    assert resumed["resumed_frames"] == 1
    assert {p.name: p.read_bytes() for p in sorted(part.glob("*.h5"))} == whole
    man = [json.loads((d / "manifest.json").read_text()) for d in (tmp_path / "whole", part)]
    assert man[0] == man[1] and man[0]["config"]["size"] == [64, 24]


def test_the_cli_takes_width_x0_only_for_synth(tmp_path):
    assert FRAME_SIZE.convert("1024x0", None, None) == (1024, 0)
    with pytest.raises(click.BadParameter, match="at least 8 px"):
        SIZE.convert("1024x0", None, None)  # enhance's sizes: no aspect to keep
    with pytest.raises(click.BadParameter, match=r"or a height of 0: keep the aspect, 16x0"):
        FRAME_SIZE.convert("16x8", None, None)
    with pytest.raises(click.BadParameter, match=r"at least 16 px$"):
        FRAME_SIZE.convert("8x0", None, None)  # no width to keep the aspect at
    root = folder(tmp_path / "img", [(120, 40)])
    out = tmp_path / "out"
    r = CliRunner().invoke(
        main,
        ["synth", "--dataset", "folder", "--root", str(root), "--out", str(out)]
        + ["--size", "64x0", "--quiet"],
    )
    assert r.exit_code == 0, r.output
    assert "64 x 24 keeps the aspect of the first frame, f0.png (120 x 40" in r.stderr
    assert open_shards(out).pair(0)[1].shape == (24, 64, 3)
    r = CliRunner().invoke(main, ["synth", "--out", str(tmp_path / "d"), "--size", "64x0"])
    assert r.exit_code == 2 and "demo frames are rendered at any size" in r.stderr  # usage
    r = CliRunner().invoke(main, ["synth", "--help"])
    assert "WIDTHx0 keeps the aspect" in " ".join(r.output.split())
