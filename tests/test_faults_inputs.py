"""Faults of issue 11, items 6-11: a --resume given other settings, paths that leave their folder,
--on-error skip on bad split / label lines, option ranges, one error line instead of a traceback,
and the shards' format version."""

from __future__ import annotations

import dataclasses
import json
import shutil
from pathlib import Path

import h5py
import numpy as np
import pytest
import torch
from click.testing import CliRunner

from enhance.cli import main as enhance_main
from tests.conftest import TINY, TINY_ARGS
from weathergen.cli import main as weathergen_main
from weathergen.datasets import DatasetError
from weathergen.paths import leaves_folder
from weathergen.pipeline import SynthConfig, run
from weathergen.shards import (
    FORMAT_VERSION,
    ShardError,
    merge,
    open_shards,
    seal_file,
    verify,
)

TRAIN = ["--model", "ours33", *TINY_ARGS, "--crop", "16", "--batch-size", "4", "--workers", "0"]


def one_error_line(res, code: int = 1) -> str:
    """The single ``error:`` line, last on stderr, of a failed in-process CLI run (no
    traceback; INFO lines such as which split file was used may come before it)."""
    assert res.exit_code == code, res.output
    assert "Traceback" not in res.output and res.stdout == "", res.output
    lines = res.stderr.strip().splitlines()
    assert [ln.startswith("error: ") for ln in lines].count(True) == 1, res.stderr
    assert lines[-1].startswith("error: "), res.stderr
    return lines[-1]


def copy(src: Path, dst: Path) -> Path:
    shutil.copytree(src, dst)
    return dst


def edit_manifest(folder: Path, change) -> None:
    path = folder / "manifest.json"
    doc = json.loads(path.read_text())
    change(doc)
    path.write_text(json.dumps(doc))


@pytest.fixture(scope="module")
def trained(tmp_path_factory, shards) -> Path:
    """A run folder of the tiny ours33 after one step on ``shards`` (crop 16, batch 4)."""
    out = tmp_path_factory.mktemp("run") / "r"
    args = ["train", str(shards), *TRAIN, "--max-steps", "1", "--quiet", "--out", str(out)]
    res = CliRunner().invoke(enhance_main, args)
    assert res.exit_code == 0, res.output
    return out


# -- 6. --resume takes what the user typed ------------------------------------------------------


def test_resume_refuses_settings_that_differ_from_the_stored_run(trained, shards, tmp_path):
    other = copy(shards, tmp_path / "other")
    args = ["train", str(other), "--model", "prenet", "--crop", "32", "--batch-size", "2"]
    args += ["--lr", "0.5", "--max-steps", "2", "--resume", "--out", str(trained), "--quiet"]
    line = one_error_line(CliRunner().invoke(enhance_main, args))
    for given in (
        "--model 'prenet' (stored: 'ours33')",
        "--crop 32 (stored: 16)",
        "--batch-size 2 (stored: 4)",
        "--lr 0.5 (stored: 0.0001)",
        f"SHARDS '{other}' (stored: '{shards}')",
    ):
        assert given in line
    assert "--max-steps" not in line.split("was given")[1].split("Only")[0]  # allowed
    assert "Only --epochs, --max-steps, --max-time, --workers" in line


def test_resume_with_allowed_overrides_names_the_stored_model(trained, shards, tmp_path):
    run_dir = copy(trained, tmp_path / "r")
    res = CliRunner().invoke(  # no --model: the default ours71 must not be what it reports
        enhance_main, ["train", str(shards), "--resume", "--max-steps", "2", "--out", str(run_dir)]
    )
    assert res.exit_code == 0, res.output
    plan, *_, summary = res.stdout.splitlines()
    assert plan.startswith("memory plan: one step of 4 x 16x16 (ours33,")  # planned for it
    assert summary.startswith("trained ours33: 2 steps")
    retyped = ["train", str(shards), *TRAIN, "--resume", "--max-steps", "3", "--quiet"]
    res = CliRunner().invoke(enhance_main, [*retyped, "--out", str(run_dir)])
    assert res.exit_code == 0, res.output  # the stored values typed again are no conflict


# -- 7. paths that leave their folder -----------------------------------------------------------


@pytest.mark.parametrize(
    "name, leaves",
    [
        ("train-00000.h5", False),
        ("clips/0313-1/20/1.jpg", False),
        ("a/../b.h5", True),
        ("../ref1/train-00000.h5", True),
        ("/etc/passwd", True),
        ("..\\x.h5", True),
        ("C:/x.h5", True),
        ("", True),
    ],
)
def test_leaves_folder(name, leaves):
    assert leaves_folder(name) is leaves


def test_a_manifest_entry_outside_the_folder_is_refused(shards, tmp_path):
    ref = copy(shards, tmp_path / "ref1")
    mine = copy(shards, tmp_path / "mine")

    def escape(doc):
        doc["shards"][0]["file"] = "../ref1/train-00000.h5"

    edit_manifest(mine, escape)
    (mine / "train-00000.h5").unlink()
    assert (ref / "train-00000.h5").is_file()
    problems = verify(mine)
    assert problems and "shard entry 0 ('../ref1/train-00000.h5')" in problems[0]
    assert "leaves the folder" in problems[0]
    with pytest.raises(ShardError, match=r"manifest\.json: shard entry 0 .* leaves the folder"):
        open_shards(mine, "train")


@pytest.mark.parametrize("entry", [True, False])
def test_merge_writes_nothing_outside_out(tmp_path, entry):
    """A crafted part manifest names ``../escape.h5`` as a task (and, with ``entry``, as the
    file of its shard entry): merge refuses it before writing anything."""
    parts = tmp_path / "parts"
    cfg = SynthConfig(
        dataset="demo", size=(64, 32), shard_size=2, limit=2, dataset_options={"n_frames": 2}
    )
    for k in range(2):
        run(cfg, parts, progress=False, num_shards=2, shard_index=k)
    part = parts / "manifest-part-0-of-2.json"
    doc = json.loads(part.read_text())
    name = doc["tasks"][0]
    doc["tasks"][0] = doc["planned"][0][0] = "../escape.h5"
    for e in doc["shards"]:
        if entry and e["file"] == name:
            e["file"] = "../escape.h5"
    part.write_text(json.dumps(doc))
    shutil.copy(parts / name, tmp_path / "escape.h5")
    with pytest.raises(
        ShardError, match=r"manifest-part-0-of-2\.json: .*'\.\./escape\.h5'.* leaves"
    ):
        merge([parts], tmp_path / "out")
    assert not (tmp_path / "out").exists()


def tusimple_root(tmp_path: Path, lines: list) -> Path:
    """A TuSimple root with one 128 x 72 image and ``labels.json`` of ``lines`` (dicts are
    written as JSON, strings as they are)."""
    import cv2

    root = tmp_path / "tusimple"
    (root / "clips").mkdir(parents=True)
    cv2.imwrite(str(root / "clips" / "a.jpg"), np.full((72, 128, 3), 90, np.uint8))
    text = [json.dumps(x) if isinstance(x, dict) else x for x in lines]
    (root / "labels.json").write_text("\n".join(text) + "\n")
    return root


LANE = {"lanes": [[30, 50, 60]], "h_samples": [40, 50, 60], "raw_file": "clips/a.jpg"}


def test_label_and_split_lines_that_leave_the_root_are_refused(tmp_path):
    from weathergen.datasets.kitti import KittiDataset
    from weathergen.datasets.tusimple import TusimpleDataset

    root = tusimple_root(tmp_path, [LANE, {**LANE, "raw_file": "../../outside.jpg"}])
    with pytest.raises(DatasetError, match=r"labels\.json: line 2: raw_file '\.\./\.\./outside"):
        TusimpleDataset(root, split=str(root / "labels.json"))
    kitti = tmp_path / "kitti"
    kitti.mkdir()
    (kitti / "s.txt").write_text("2011_09_26/drive_0001_sync 3 l\n../../../x/drive 4 r\n")
    with pytest.raises(DatasetError, match=r"s\.txt: line 2: drive folder '\.\./\.\./\.\./x"):
        KittiDataset(kitti, split=str(kitti / "s.txt"))


# -- 8. --on-error skip skips bad split and label lines -----------------------------------------


def test_skip_records_bad_label_lines_in_the_manifest(tmp_path):
    root = tusimple_root(tmp_path, [LANE, "{broken", {**LANE, "raw_file": "../x.jpg"}, LANE])
    args = ["synth", "--dataset", "tusimple", "--root", str(root), "--split", "labels.json"]
    args += ["--size", "64x32", "--quiet", "--out", str(tmp_path / "out")]
    line = one_error_line(CliRunner().invoke(weathergen_main, args))
    assert "labels.json: line 2: not valid JSON" in line
    res = CliRunner().invoke(weathergen_main, [*args, "--on-error", "skip"])
    assert res.exit_code == 0, res.output
    assert "2 clean" in res.stdout and "2 skipped" in res.stdout
    skipped = json.loads((tmp_path / "out" / "manifest.json").read_text())["skipped"]
    assert [(s["split"], s["line"]) for s in skipped] == [("labels", 2), ("labels", 3)]
    assert skipped[0]["file"] == str(root / "labels.json")
    assert "leaves the dataset root" in skipped[1]["error"]
    assert verify(tmp_path / "out") == []


def test_skip_records_bad_kitti_split_lines(tmp_path):
    from weathergen.pipeline import skipped_lines

    root = tmp_path / "kitti"
    root.mkdir()
    (root / "s.txt").write_text("2011_09_26/drive_0001_sync 3 l\nnot a line\n2011/d 4 r\n")
    cfg = SynthConfig(dataset="kitti", root=str(root), splits=(str(root / "s.txt"),))
    with pytest.raises(DatasetError, match=r"s\.txt: line 2: expected"):
        skipped_lines(cfg)
    skip = dataclasses.replace(cfg, on_error="skip")
    assert skipped_lines(skip) == [
        {
            "split": "s",
            "file": str(root / "s.txt"),
            "line": 2,
            "error": "line 2: expected '<date>/<drive> <frame> <l|r>', got 'not a line'",
        }
    ]


def test_merge_keeps_the_skipped_lines(tmp_path):
    root = tusimple_root(tmp_path, [LANE, "{broken", LANE])
    splits = ("labels.json",)
    cfg = SynthConfig("tusimple", str(root), splits, (64, 32), shard_size=1, on_error="skip")
    run(cfg, tmp_path / "one", progress=False)
    for k in range(2):
        run(cfg, tmp_path / "parts", progress=False, num_shards=2, shard_index=k)
    merge([tmp_path / "parts"])
    one, merged = (
        json.loads((tmp_path / d / "manifest.json").read_text()) for d in ("one", "parts")
    )
    assert merged["skipped"] == one["skipped"] and [s["line"] for s in one["skipped"]] == [2]


# -- 9. option ranges ---------------------------------------------------------------------------

SYNTH = ["synth", "--size", "64x32", "--limit", "2", "--demo-frames", "2", "--quiet"]


@pytest.mark.parametrize(
    "option, value",
    [
        ("--shard-size", "-2"),
        ("--shard-size", "0"),
        ("--limit", "-1"),
        ("--variants", "0"),
        ("--seed", "-1"),
        ("--demo-frames", "-4"),
        ("--size", "1x1"),
        ("--workers", "0"),
        ("--retries", "-1"),
        ("--num-shards", "0"),
        ("--shard-index", "-1"),
    ],
)
def test_synth_option_out_of_range_is_a_usage_error_naming_it(option, value, tmp_path):
    args = [*SYNTH, "--protocol", "all", option, value, "--out", str(tmp_path / "o")]
    res = CliRunner().invoke(weathergen_main, args)
    assert res.exit_code == 2 and f"Invalid value for '{option}'" in res.output, res.output
    assert not (tmp_path / "o").exists()


@pytest.mark.parametrize(
    "option, value", [("--seed", "-1"), ("--lr", "0"), ("--lr-gamma", "-1"), ("--workers", "-2")]
)
def test_train_option_out_of_range_is_a_usage_error_naming_it(option, value, shards, tmp_path):
    args = ["train", str(shards), *TRAIN, option, value, "--out", str(tmp_path / "r")]
    res = CliRunner().invoke(enhance_main, args)
    assert res.exit_code == 2 and f"Invalid value for '{option}'" in res.output, res.output


def test_a_tiny_input_image_or_a_huge_lane_x_is_an_error_naming_the_file(tmp_path):
    import cv2

    from weathergen.imageio import read_rgb

    cv2.imwrite(str(tmp_path / "dot.png"), np.zeros((1, 1, 3), np.uint8))
    with pytest.raises(DatasetError, match=r"dot\.png: 1 x 1 px, under 8 px a side"):
        read_rgb(tmp_path / "dot.png")
    root = tusimple_root(tmp_path, [{**LANE, "lanes": [[1e300, 50, 60]]}])
    args = ["synth", "--dataset", "tusimple", "--root", str(root), "--split", "labels.json"]
    args += ["--size", "64x32", "--out", str(tmp_path / "o"), "--quiet"]
    res = CliRunner().invoke(weathergen_main, args)
    line = one_error_line(res)
    assert "labels.json: line 1: lane points reach x = 1e+300" in line


# -- 10. one error line, not a traceback --------------------------------------------------------


def truncate(path: Path) -> None:
    path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])


@pytest.fixture(scope="module")
def broken(tmp_path_factory, shards) -> dict[str, Path]:
    """Shard folders with one fault each: a truncated shard, an entry without its split, no
    train split, an older layout (no 'intrinsics'), and an empty folder."""
    base = tmp_path_factory.mktemp("broken")
    out = {name: copy(shards, base / name) for name in ("truncated", "nokeys", "notrain", "old")}
    truncate(out["truncated"] / "train-00000.h5")
    edit_manifest(out["nokeys"], lambda d: d["shards"][0].pop("split"))
    edit_manifest(
        out["notrain"],
        lambda d: d.update(shards=[e for e in d["shards"] if e["split"] != "train"]),
    )
    with h5py.File(out["old"] / "train-00000.h5", "a") as f:
        del f["intrinsics"]
    out["empty"] = base / "empty"
    out["empty"].mkdir()
    return out


@pytest.mark.parametrize(
    "case, expected",
    [
        ("truncated", "train-00000.h5: not a readable HDF5 file (Unable to synchronously open"),
        ("nokeys", "manifest.json: shard entry 0 ('train-00000.h5') lacks split"),
    ],
)
def test_inspect_on_a_broken_folder_is_one_error_line(broken, case, expected):
    res = CliRunner().invoke(weathergen_main, ["inspect", str(broken[case])])
    line = one_error_line(res)
    assert str(broken[case]) in line and expected in line


@pytest.mark.parametrize(
    "case, expected",
    [
        ("empty", "manifest.json: no manifest"),
        ("notrain", "no shards for split 'train' (have ['test'])"),
        ("truncated", "train-00000.h5: not a readable HDF5 file"),
        ("old", "train-00000.h5: lacks intrinsics (an older or foreign shard layout)"),
    ],
)
def test_train_on_a_broken_folder_is_one_error_line(broken, case, expected, tmp_path):
    args = ["train", str(broken[case]), *TRAIN, "--max-steps", "1", "--quiet"]
    line = one_error_line(CliRunner().invoke(enhance_main, [*args, "--out", str(tmp_path / "r")]))
    assert str(broken[case]) in line and expected in line


@pytest.fixture(scope="module")
def foreign(tmp_path_factory) -> dict[str, Path]:
    """Checkpoints that do not build their model: ours33 weights under prenet's name, a model
    name nobody registered, ours33's keywords for prenet, and a file that is no checkpoint."""
    from enhance.models import build

    base = tmp_path_factory.mktemp("ckpt")
    sd = build("ours33", **TINY).state_dict()
    docs = {
        "weights": {"model": "prenet", "state_dict": sd},
        "unknown": {"model": "nosuchnet", "state_dict": sd},
        "kwargs": {"model": "prenet", "state_dict": sd, "model_kwargs": TINY},
        "other": {"weights": torch.zeros(3)},
    }
    out = {}
    for name, doc in docs.items():
        out[name] = base / f"{name}.pt"
        torch.save(doc, out[name])
    return out


@pytest.mark.parametrize(
    "case, expected",
    [
        ("weights", "its weights are not those of prenet (32 missing, e.g. 'conv0.0.weight'"),
        ("unknown", "unknown model 'nosuchnet'; known: deraindrop, ours33"),
        ("kwargs", "do not build prenet (PReNet.__init__() got an unexpected keyword"),
        ("other", "not an enhancer checkpoint"),
    ],
)
def test_eval_and_export_of_a_foreign_checkpoint_are_one_error_line(
    foreign, shards, case, expected, tmp_path
):
    ck = str(foreign[case])
    for args in (
        ["eval", str(shards), "--checkpoint", ck, "--quiet", "--out", str(tmp_path / "e")],
        ["export", "--checkpoint", ck, "--no-check", "--out", str(tmp_path / "x.onnx")],
    ):
        line = one_error_line(CliRunner().invoke(enhance_main, args))
        assert line.startswith(f"error: {ck}: ") and expected in line


def test_eval_task_on_an_enhancer_or_foreign_checkpoint_is_one_error_line(trained, foreign, shards):
    for ck, expected in (
        (trained / "last.pt", "an enhancer training checkpoint (ours33), not a task network"),
        (foreign["other"], "its weights are not those of the depth task (148 missing"),
    ):
        args = ["eval-task", str(shards), "--task", "depth", "--task-checkpoint", str(ck)]
        line = one_error_line(CliRunner().invoke(enhance_main, args))
        assert line.startswith(f"error: {ck}: ") and expected in line


# -- 11. format versions ------------------------------------------------------------------------


def test_shards_carry_the_format_version_and_readers_refuse_another_major(shards, tmp_path):
    with h5py.File(shards / "train-00000.h5") as f:
        assert f.attrs["format_version"] == FORMAT_VERSION == "1.5"
    assert json.loads((shards / "manifest.json").read_text())["format_version"] == "1.5"
    v99 = copy(shards, tmp_path / "v99")
    with h5py.File(v99 / "train-00000.h5", "a") as f:
        f.attrs["format_version"] = "99.0"
    expected = r"train-00000\.h5: format version 99\.0 is not one this weathergen reads \(1\.x\)"
    with pytest.raises(ShardError, match=expected):
        open_shards(v99, "train").pair(0)
    assert any("format version 99.0" in p for p in verify(v99, checksums=False))
    with h5py.File(v99 / "train-00000.h5", "a") as f:
        f.attrs["format_version"] = "1.7"  # a later minor version only adds
    seal_file(v99 / "train-00000.h5")  # as that version would have written it
    open_shards(v99, "train").pair(0)
    edit_manifest(v99, lambda d: d.update(format_version=99))
    with pytest.raises(ShardError, match=r"manifest\.json: format version 99 is not one"):
        open_shards(v99)
    res = CliRunner().invoke(weathergen_main, ["inspect", str(v99)])
    assert "manifest.json: format version 99" in one_error_line(res)


def test_crop_0_typed_on_resume_matches_an_older_runs_stored_none():
    """Runs before the one crop rule stored full frames as None; ``--crop 0`` typed again on
    their resume is the same setting, and another crop is still refused."""
    from enhance.engine.config import TrainConfig, resume_conflicts

    stored = TrainConfig(shards="s", out="o", crop=None)
    given = TrainConfig(shards="s", out="o", crop=0, explicit=("crop",))
    assert resume_conflicts(stored, given) == []
    given = TrainConfig(shards="s", out="o", crop=32, explicit=("crop",))
    assert resume_conflicts(stored, given) == ["--crop 32 (stored: None)"]
