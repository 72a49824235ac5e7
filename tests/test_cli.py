import json

import cv2
import numpy as np
import pytest
from click.testing import CliRunner

from tests.conftest import shared_data
from weathergen.cli import main
from weathergen.imageio import read_rgb
from weathergen.shards import open_shards

SMALL = ["--size", "128x64", "--shard-size", "2", "--demo-frames", "2", "--quiet"]


@pytest.fixture(scope="module")
def shards(tmp_path_factory):
    out = tmp_path_factory.mktemp("cli") / "shards"
    r = CliRunner().invoke(main, ["synth", "--dataset", "demo", "--out", str(out), *SMALL])
    assert r.exit_code == 0, r.output
    assert "wrote 2 shards" in r.output and "16 degraded images" in r.output
    return out


def test_verify_inspect_preview(shards, tmp_path):
    runner = CliRunner()
    r = runner.invoke(main, ["verify", str(shards)])
    assert r.exit_code == 0 and r.output.startswith("ok: 2 shards")
    r = runner.invoke(main, ["inspect", str(shards), "--format", "json"])
    info = json.loads(r.output)
    assert info["splits"]["train"]["clean"] == 2 and info["splits"]["test"]["degraded"] == 8
    lo, _, hi = info["splits"]["train"]["ranges"]["rain_rate_mm_h"]
    assert 5 <= lo and hi <= 100
    streaks = info["splits"]["test"]["streaks"]
    assert set(streaks) == {"light", "heavy"}
    assert streaks["heavy"]["gt_5dn"] > streaks["light"]["gt_5dn"]
    assert streaks["heavy"]["gt_5dn"] >= streaks["heavy"]["gt_20dn"]
    assert 0.05 < info["splits"]["test"]["sky_fraction"]["mean"] < 0.5  # demo frames' sky
    r = runner.invoke(main, ["inspect", str(shards)])
    assert "| beta |" in r.output and "| heavy |" in r.output and "| sky_fraction |" in r.output
    sheet = tmp_path / "sheet.png"
    args = ["preview", str(shards), "--out", str(sheet), "--split", "test", "--tile-width", "64"]
    r = runner.invoke(main, args)
    assert r.exit_code == 0, r.output
    # one row per clean frame: clean, its 4 variants, depth, 64 px tiles 4 px apart, each the
    # shard's image (INTER_AREA to 64 x 32) above its caption
    img = read_rgb(sheet)
    assert img.shape[1] == 6 * (64 + 4)
    test = open_shards(shards, "test")
    first = test.clean_groups()[0]
    tiles = [test.sample(first[0])["clean"]] + [test.sample(i)["degraded"] for i in first]
    assert len(tiles) == 5
    for k, tile in enumerate(tiles):
        want = cv2.resize(tile, (64, 32), interpolation=cv2.INTER_AREA)
        np.testing.assert_array_equal(img[:32, k * 68 : k * 68 + 64], want)
    assert (img[32:36, : 5 * 68] > 200).all()  # the caption strip starts white


def test_verify_fails_on_a_damaged_folder(shards, tmp_path):
    import shutil

    bad = tmp_path / "bad"
    shutil.copytree(shards, bad)
    (bad / "train-00000.h5").write_bytes(b"not hdf5")
    r = CliRunner().invoke(main, ["verify", str(bad)])
    assert r.exit_code == 1 and "train-00000.h5: checksum mismatch" in r.output


def test_bad_size_and_missing_root_give_clear_errors(tmp_path):
    r = CliRunner().invoke(main, ["synth", "--out", str(tmp_path), "--size", "big"])
    assert r.exit_code == 2 and "WIDTHxHEIGHT" in r.output
    r = CliRunner().invoke(main, ["synth", "--out", str(tmp_path), "--size", "8x8"])
    assert r.exit_code == 2 and "at least 16 px" in r.output
    r = CliRunner().invoke(main, ["synth", "--dataset", "kitti", "--out", str(tmp_path)])
    assert r.exit_code == 2 and "a dataset root folder is required" in r.output


def test_runtime_failures_exit_1_with_one_error_line(shards, tmp_path):
    empty = tmp_path / "empty"
    empty.mkdir()
    for args in (
        ["inspect", str(empty)],
        ["preview", str(empty), "--out", str(tmp_path / "p.png")],
    ):
        r = CliRunner().invoke(main, args)
        assert r.exit_code == 1, r.output
        assert r.stderr.splitlines() == [r.stderr.strip()] and "Traceback" not in r.output
        assert r.stderr.startswith("error: ") and "manifest" in r.stderr
    r = CliRunner().invoke(
        main, ["preview", str(shards), "--out", str(tmp_path / "p.png")] + ["--split", "nope"]
    )
    assert r.exit_code == 1
    assert (
        r.stderr.strip() == f"error: {shards}: no shards for split 'nope' (have ['test', 'train'])"
    )
    r = CliRunner().invoke(main, ["merge", str(empty)])
    assert r.exit_code == 1 and r.stderr.startswith("error: no part manifests")
    r = CliRunner().invoke(main, ["merge", str(empty), str(shards)])  # where to? a usage error
    assert r.exit_code == 2 and "--out" in r.output


KITTI = shared_data() / "kitti_raw"


@pytest.mark.integration
@pytest.mark.skipif(not KITTI.is_dir(), reason="KITTI sample data absent")
def test_kitti_missing_frame_is_named_or_skipped(tmp_path):
    split = tmp_path / "mine.txt"
    split.write_text(
        "2011_09_26/2011_09_26_drive_unknownA_sync 0 l\n"
        "2011_09_26/2011_09_26_drive_unknownA_sync 999 l\n"
    )
    args = [
        "synth",
        "--dataset",
        "kitti",
        "--root",
        str(KITTI),
        "--split",
        str(split),
        "--size",
        "256x128",
        "--quiet",
    ]
    r = CliRunner().invoke(main, [*args, "--out", str(tmp_path / "a")])
    assert r.exit_code == 1 and "0000000999.png" in r.output  # a runtime failure
    assert r.stderr.startswith("error: ") and "Traceback" not in r.output
    r = CliRunner().invoke(main, [*args, "--out", str(tmp_path / "b"), "--on-error", "skip"])
    assert r.exit_code == 0, r.output
    man = json.loads((tmp_path / "b" / "manifest.json").read_text())
    assert man["totals"]["clean"] == 1 and len(man["skipped"]) == 1
    assert "0000000999" in man["skipped"][0]["file"]
    assert [s["file"] for s in man["shards"]] == ["mine-00000.h5"]


TUSIMPLE = shared_data() / "tusimple"


@pytest.mark.integration
@pytest.mark.skipif(not TUSIMPLE.is_dir(), reason="TuSimple sample data absent")
def test_tusimple_sample_synthesises_with_rescaled_lanes(tmp_path):
    import numpy as np

    from weathergen.shards import open_shards, verify

    labels = TUSIMPLE / "label_data_sample.json"
    r = CliRunner().invoke(
        main,
        [
            "synth",
            "--dataset",
            "tusimple",
            "--root",
            str(TUSIMPLE),
            "--split",
            str(labels),
            "--size",
            "256x144",
            "--limit",
            "3",
            "--out",
            str(tmp_path),
            "--quiet",
        ],
    )
    assert r.exit_code == 0, r.output
    assert verify(tmp_path) == []
    s = open_shards(tmp_path)
    first = json.loads(labels.read_text().splitlines()[0])
    sample = s.sample(0)
    assert sample["source"] == first["raw_file"]
    gt = np.array(first["lanes"][0])
    got = sample["lanes"][0][: gt.size]
    valid = gt >= 0
    np.testing.assert_allclose(got[valid], gt[valid] * 256 / 1280, atol=1)
    assert np.all(got[~valid] == -2)
    np.testing.assert_allclose(
        sample["h_samples"][: len(first["h_samples"])],
        np.array(first["h_samples"]) * 144 / 720,
        atol=1,
    )
    assert np.isfinite(sample["depth"][-1]).all()  # the road in front is at a finite distance


@pytest.mark.integration
@pytest.mark.skipif(not KITTI.is_dir(), reason="KITTI sample data absent")
def test_kitti_stereo_drive_synthesises(tmp_path):
    import numpy as np

    from weathergen.shards import open_shards

    split = tmp_path / "stereo.txt"
    split.write_text("2011_09_26/2011_09_26_drive_unknownB_sync 0 l\n")
    r = CliRunner().invoke(
        main,
        [
            "synth",
            "--dataset",
            "kitti",
            "--root",
            str(KITTI),
            "--split",
            str(split),
            "--depth",
            "stereo",
            "--size",
            "256x128",
            "--out",
            str(tmp_path / "o"),
            "--quiet",
        ],
    )
    assert r.exit_code == 0, r.output
    s = open_shards(tmp_path / "o")
    depth = s.sample(0)["depth"]
    finite = depth[np.isfinite(depth)]
    assert len(s) == 4 and finite.size > 0.3 * depth.size and 2 < np.median(finite) < 80
