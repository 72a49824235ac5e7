"""Faults that used to pass silently (issue 10, part 5): each test reproduces one.

A run whose every frame was skipped, a shard folder without shards, TuSimple labels of the
full-size images used with resized copies, input smaller than --size, a relative --split path,
and the preview caption of a long source path.
"""

from __future__ import annotations

import json
import logging

import cv2
import numpy as np
import pytest
from click.testing import CliRunner

from weathergen import pipeline
from weathergen.cli import main
from weathergen.datasets.base import DatasetError
from weathergen.datasets.tusimple import TusimpleDataset
from weathergen.pipeline import SynthConfig, SynthesisError, run
from weathergen.preview import caption_scale, path_lines

SYNTH = ["synth", "--size", "32x16", "--quiet"]


def images(folder, n, size, corrupt=False):
    """``n`` PNGs of ``size`` (W, H) in ``folder`` (or files that are not images)."""
    folder.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(0)
    for i in range(n):
        path = folder / f"frame{i}.png"
        if corrupt:
            path.write_bytes(b"not a png")
        else:
            cv2.imwrite(str(path), rng.integers(0, 255, (size[1], size[0], 3), dtype=np.uint8))


def test_every_frame_skipped_fails_and_verify_says_no_shards(tmp_path):
    images(tmp_path / "bad", 2, (64, 32), corrupt=True)
    out = tmp_path / "shards"
    args = [*SYNTH, "--dataset", "folder", "--root", str(tmp_path / "bad"), "--out", str(out)]
    r = CliRunner().invoke(main, [*args, "--on-error", "skip"])
    assert r.exit_code == 1, r.output
    assert r.stderr.startswith("error: every frame was skipped (2 of 2)")
    assert "frame0.png: not a readable image" in r.stderr and str(out / "manifest.json") in r.stderr
    assert len(json.loads((out / "manifest.json").read_text())["skipped"]) == 2
    r = CliRunner().invoke(main, ["verify", str(out)])
    assert r.exit_code == 1 and not r.stdout.startswith("ok")
    assert f"{out / 'manifest.json'}: lists no shards" in r.stderr
    assert "2 frames were skipped" in r.stderr


def test_a_run_without_frames_fails(tmp_path):
    (tmp_path / "kitti").mkdir()
    (tmp_path / "empty.txt").write_text("\n")
    split = str(tmp_path / "empty.txt")
    cfg = SynthConfig(dataset="kitti", root=str(tmp_path / "kitti"), splits=(split,), size=(32, 16))
    with pytest.raises(
        SynthesisError, match=r"nothing to synthesise: the kitti splits .*empty\.txt list no frames"
    ):
        run(cfg, tmp_path / "shards", progress=False)


def tusimple_root(tmp_path, image_size, label_x):
    root = tmp_path / "tusimple"
    images(root / "clips" / "a", 1, image_size)
    rows = [160, 400, 710]
    label = {"lanes": [[label_x, label_x - 100, -2]], "h_samples": rows}
    label["raw_file"] = "clips/a/frame0.png"
    (root / "labels.json").write_text(json.dumps(label) + "\n")
    return root


def test_tusimple_labels_outside_the_image_name_the_file(tmp_path):
    root = tusimple_root(tmp_path, (640, 360), 1200)  # labels of the 1280 x 720 original
    ds = TusimpleDataset(root, str(root / "labels.json"), size=(64, 32))
    with pytest.raises(DatasetError) as e:
        ds.load(0)
    assert e.value.path == str(root / "labels.json")
    assert "line 1: lane points reach x = 1200, y = 710" in e.value.problem
    assert "outside the 640 x 360 image clips/a/frame0.png" in e.value.problem


def test_tusimple_labels_inside_the_image_load(tmp_path):
    root = tusimple_root(tmp_path, (1280, 720), 1279)  # the last column rounds to 64 at 64 px
    frame = TusimpleDataset(root, str(root / "labels.json"), size=(64, 32)).load(0)
    assert frame.lanes.max() == 63 and frame.h_samples.max() == 31


def test_input_smaller_than_size_warns_once(tmp_path, caplog):
    images(tmp_path / "small", 3, (24, 12))
    cfg = SynthConfig(dataset="folder", root=str(tmp_path / "small"), size=(32, 16), shard_size=1)
    with caplog.at_level(logging.WARNING, logger="weathergen"):
        summary = run(cfg, tmp_path / "shards", progress=False)
    warned = [r.getMessage() for r in caplog.records if r.levelno == logging.WARNING]
    assert warned == ["input 24 x 12 (all) -> --size 32 x 16: frames are upsampled 1.33x"]
    assert summary["shards"] == 3 and summary["upsampled_shards"] == 3


def test_input_larger_than_size_does_not_warn(tmp_path, caplog):
    images(tmp_path / "large", 1, (64, 32))
    cfg = SynthConfig(dataset="folder", root=str(tmp_path / "large"), size=(32, 16))
    with caplog.at_level(logging.WARNING, logger="weathergen"):
        run(cfg, tmp_path / "shards", progress=False)
    assert not [r for r in caplog.records if r.levelno >= logging.WARNING]


def test_cli_shows_the_upsampling_warning(tmp_path):
    images(tmp_path / "small", 1, (24, 12))
    args = [*SYNTH, "--dataset", "folder", "--root", str(tmp_path / "small")]
    r = CliRunner().invoke(main, [*args, "--out", str(tmp_path / "shards")])
    assert r.exit_code == 0, r.output
    assert "warning: input 24 x 12 (all) -> --size 32 x 16: frames are upsampled" in r.stderr


def test_relative_split_is_looked_up_under_root_then_cwd(tmp_path, monkeypatch):
    root = tusimple_root(tmp_path, (1280, 720), 600)
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    monkeypatch.chdir(elsewhere)
    args = [*SYNTH, "--dataset", "tusimple", "--root", str(root), "--split", "labels.json"]
    r = CliRunner().invoke(main, [*args, "--out", "a"])
    assert r.exit_code == 0, r.output
    assert f"--split labels.json: using {root / 'labels.json'} (relative to --root)" in r.stderr
    # a copy in the working directory too: --root still wins, and the message says so
    (elsewhere / "labels.json").write_text((root / "labels.json").read_text())
    pipeline._DATASETS.clear()  # each CLI run is a new process; this one reopens the split
    r = CliRunner().invoke(main, [*args, "--out", "b"])
    assert f"{elsewhere / 'labels.json'} also exists and was not used" in r.stderr
    # only in the working directory (raw_file stays relative to --root)
    (root / "labels.json").unlink()
    pipeline._DATASETS.clear()
    r = CliRunner().invoke(main, [*args, "--out", "c"])
    assert r.exit_code == 0, r.output
    assert f"using {elsewhere / 'labels.json'} (relative to the working directory)" in r.stderr
    (elsewhere / "labels.json").unlink()
    pipeline._DATASETS.clear()
    r = CliRunner().invoke(main, [*args, "--out", "d"])
    assert r.exit_code == 1
    assert f"looked at {root / 'labels.json'} and {elsewhere / 'labels.json'}" in r.stderr


SOURCE = "2011_09_26/2011_09_26_drive_0022_sync/image_02/data/0000000473.png"


@pytest.mark.parametrize("width", [96, 160, 240, 384])
def test_preview_caption_breaks_the_path_at_separators(width):
    lines = path_lines("clean: ", SOURCE, width)
    assert lines[0].startswith("clean: ") and 1 <= len(lines) <= 3
    text = "".join(lines)[len("clean: ") :]
    shown = text.removeprefix(".../")
    assert SOURCE.endswith(shown) and (shown == SOURCE or SOURCE.endswith("/" + shown))
    assert text.startswith(".../") == (shown != SOURCE)
    for line in lines[:-1]:
        assert line.endswith("/")  # every break is right after a separator
    scale = caption_scale(width)
    for line in lines:
        wide = cv2.getTextSize(line, cv2.FONT_HERSHEY_SIMPLEX, scale, 1)[0][0] > width - 12
        assert not wide or "/" not in line.rstrip("/")  # only a lone, too-long name overflows


def test_contact_sheet_captions_the_source_with_path_lines(tmp_path, monkeypatch):
    from weathergen import preview
    from weathergen.shards import open_shards

    folder = tmp_path / "frames" / "2011_09_26_drive_0022_sync" / "image_02" / "data"
    images(folder, 1, (64, 32))
    cfg = SynthConfig(dataset="folder", root=str(tmp_path / "frames"), size=(64, 32))
    run(cfg, tmp_path / "shards", progress=False)
    captions = []
    real = preview._caption
    monkeypatch.setattr(
        preview, "_caption", lambda img, lines, w: captions.append(lines) or real(img, lines, w)
    )
    preview.contact_sheet(open_shards(tmp_path / "shards"), [0], tile_width=120)
    source = "2011_09_26_drive_0022_sync/image_02/data/frame0.png"
    assert captions[0] == path_lines("clean: ", source, 120) and len(captions[0]) > 1
