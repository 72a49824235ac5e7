"""``enhance apply``: frame sources, original-size PNG outputs, errors, backends, tiling."""

from __future__ import annotations

import json
import re

import cv2
import numpy as np
import pytest
import torch
from click.testing import CliRunner
from torch.nn import functional as F

from enhance.cli import main
from enhance.engine.checkpoint import CKPT_FORMAT, atomic_torch_save
from enhance.inference.apply import ApplyOptions, apply, list_images
from enhance.inference.frame import enhance_image, tile_windows
from enhance.models import build, pin_kwargs

pytestmark = pytest.mark.usefixtures("one_thread")

# one stage, explicit residual form: x + Conv11(h) (unscaled); a zero Conv11 makes it the identity
TINY = {"stages": 1, "n_layers": [4, 2], "growth": [8, 16], "residual": True, "head_scale": 1.0}
W, H = 70, 45  # neither a multiple of 4: padding and crop-back are exercised


def _model(identity: bool = False) -> torch.nn.Module:
    torch.manual_seed(0)
    model = build("ours33", **TINY)
    head = model.stage.head
    with torch.no_grad():
        if identity:
            head.weight.zero_()
            head.bias.zero_()
        else:  # a small, channel-mixing correction: outputs stay mostly inside [0, 1]
            torch.nn.init.normal_(head.weight, std=0.05)
            head.bias.uniform_(-0.05, 0.05)
    model.train()  # non-trivial BatchNorm running statistics
    with torch.no_grad():
        model(torch.rand(2, 3, 32, 32))
    return model.eval()


def _checkpoint(path, identity: bool = False) -> torch.nn.Module:
    model = _model(identity)
    atomic_torch_save(
        {
            "format": CKPT_FORMAT,
            "model_name": "ours33",
            "model_kwargs": json.dumps(pin_kwargs("ours33", TINY)),
            "config": "{}",
            "model": model.state_dict(),
            "step": 0,
        },
        path,
    )
    return model


def _image(seed: int, w: int = W, h: int = H) -> np.ndarray:
    """uint8 h x w x 3 BGR, smooth enough to survive JPEG, channels distinct."""
    rng = np.random.default_rng(seed)
    small = rng.integers(0, 256, (h // 4 + 1, w // 4 + 1, 3), dtype=np.uint8)
    return cv2.resize(small, (w, h), interpolation=cv2.INTER_LINEAR)


def _rgb(path) -> np.ndarray:
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    assert img is not None, path
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def _direct(model, rgb_uint8: np.ndarray) -> np.ndarray:
    """model(x) computed here: reflect pad to multiples of 4, crop back, clamp, round."""
    x = torch.from_numpy(rgb_uint8.astype(np.float32) / 255.0).permute(2, 0, 1)[None]
    h, w = x.shape[-2:]
    xp = F.pad(x, (0, -w % 4, 0, -h % 4), mode="reflect")
    with torch.no_grad():
        y = model(xp)[..., :h, :w].clamp(0, 1)[0].permute(1, 2, 0).numpy()
    return np.rint(y * 255.0).astype(np.uint8)


def _run(*args):
    res = CliRunner().invoke(main, ["apply", "--quiet", "--device", "cpu", *map(str, args)])
    return res, res.output  # stdout and stderr


def _no_temp_files(folder) -> bool:
    return not [p for p in folder.rglob("*") if p.name.startswith(".")]


def test_folder_identity_same_names_original_size(tmp_path):
    ck = tmp_path / "id.pt"
    _checkpoint(ck, identity=True)
    src = tmp_path / "frames"
    (src / "sub").mkdir(parents=True)
    cv2.imwrite(str(src / "a.png"), _image(1))
    cv2.imwrite(str(src / "b.jpg"), _image(2))
    cv2.imwrite(str(src / "g.bmp"), _image(3)[:, :, 0])  # gray -> RGB
    cv2.imwrite(str(src / "sub" / "c.tif"), _image(4, 33, 21))
    (src / ".junk.png").write_bytes(b"not an image")  # hidden: left out
    out = tmp_path / "out"
    res, text = _run(src, "--checkpoint", ck, "--out", out)
    assert res.exit_code == 0, text
    assert sorted(p.name for p in out.iterdir()) == ["a.png", "b.png", "g.png"]
    assert "wrote 3 frames" in text
    for name, inp in (("a", "a.png"), ("b", "b.jpg")):
        got = _rgb(out / f"{name}.png")
        assert got.shape == (H, W, 3) and got.dtype == np.uint8
        np.testing.assert_array_equal(got, _rgb(src / inp))  # the identity net: output = input
    gray = cv2.imread(str(src / "g.bmp"), cv2.IMREAD_UNCHANGED)
    np.testing.assert_array_equal(_rgb(out / "g.png"), np.repeat(gray[:, :, None], 3, axis=2))

    # --recursive keeps the relative path; existing outputs are kept (resume), not redone
    before = (out / "a.png").stat().st_mtime_ns
    res, text = _run(src, "--checkpoint", ck, "--out", out, "--recursive")
    assert res.exit_code == 0, text
    assert "wrote 1 frames" in text and "kept 3 existing" in text
    assert _rgb(out / "sub" / "c.png").shape == (21, 33, 3)
    assert (out / "a.png").stat().st_mtime_ns == before
    res, text = _run(src, "--checkpoint", ck, "--out", out, "--recursive", "--overwrite")
    assert res.exit_code == 0 and "wrote 4 frames" in text, text
    assert _no_temp_files(out)


def test_checkpoint_output_equals_model(tmp_path):
    """Guards the BGR -> RGB conversion (the model mixes channels), padding and crop-back."""
    ck = tmp_path / "m.pt"
    model = _checkpoint(ck)
    img = tmp_path / "cam.png"
    cv2.imwrite(str(img), _image(5))
    res, text = _run(img, "--checkpoint", ck, "--out", tmp_path / "out")
    assert res.exit_code == 0, text
    got = _rgb(tmp_path / "out" / "cam.png")
    want = _direct(model, _rgb(img))
    assert got.shape == (H, W, 3)
    assert np.abs(want.astype(int) - _rgb(img)).max() > 10  # really not the identity
    np.testing.assert_array_equal(got, want)
    # whole frames (--stream-rows 0; also the CPU default at this width) and streamed ones give
    # the same PNG
    res, text = _run(img, "--checkpoint", ck, "--out", tmp_path / "w", "--stream-rows", 0)
    assert res.exit_code == 0, text
    np.testing.assert_array_equal(_rgb(tmp_path / "w" / "cam.png"), want)
    res, text = _run(img, "--checkpoint", ck, "--out", tmp_path / "s", "--stream-rows", 5)
    assert res.exit_code == 0, text  # 5-row strips: float rounding may move a level
    assert np.abs(_rgb(tmp_path / "s" / "cam.png").astype(int) - want).max() <= 1
    # tiled through the CLI: 24 px tiles, 16 px halo (> the 9 px receptive-field radius)
    res, text = _run(img, "--checkpoint", ck, "--out", tmp_path / "t", "--tile", 24)
    assert res.exit_code == 0, text
    assert np.abs(_rgb(tmp_path / "t" / "cam.png").astype(int) - want).max() <= 1


def test_16_bit_png(tmp_path):
    ck = tmp_path / "id.pt"
    _checkpoint(ck, identity=True)
    rng = np.random.default_rng(6)
    deep = rng.integers(0, 65536, (H, W, 3), dtype=np.uint16)
    cv2.imwrite(str(tmp_path / "deep.png"), deep)
    res, text = _run(tmp_path / "deep.png", "--checkpoint", ck, "--out", tmp_path / "o8")
    assert res.exit_code == 0, text
    got8 = cv2.imread(str(tmp_path / "o8" / "deep.png"), cv2.IMREAD_UNCHANGED)
    assert got8.dtype == np.uint8
    np.testing.assert_array_equal(got8, np.rint(deep.astype(np.float32) / 65535 * 255))
    args = ("--checkpoint", ck, "--out", tmp_path / "o16", "--bit-depth", 16)
    res, text = _run(tmp_path / "deep.png", *args)
    assert res.exit_code == 0, text
    got16 = cv2.imread(str(tmp_path / "o16" / "deep.png"), cv2.IMREAD_UNCHANGED)
    assert got16.dtype == np.uint16
    np.testing.assert_array_equal(got16, deep)


def test_video_to_frames_and_to_video(tmp_path):
    ck = tmp_path / "id.pt"
    _checkpoint(ck, identity=True)
    clip = tmp_path / "clip.avi"
    vw, vh = W, 46  # the MJPG decoder keeps even sizes
    writer = cv2.VideoWriter(str(clip), cv2.VideoWriter_fourcc(*"MJPG"), 12, (vw, vh))
    assert writer.isOpened()
    for i in range(3):
        writer.write(_image(10 + i, vw, vh))
    writer.release()
    cap = cv2.VideoCapture(str(clip))
    decoded = [cv2.cvtColor(cap.read()[1], cv2.COLOR_BGR2RGB) for _ in range(3)]
    cap.release()

    res, text = _run(clip, "--checkpoint", ck, "--out", tmp_path / "out")
    assert res.exit_code == 0, text
    frames = sorted((tmp_path / "out" / "clip").iterdir())
    assert [p.name for p in frames] == ["000000.png", "000001.png", "000002.png"]
    for p, want in zip(frames, decoded, strict=True):
        np.testing.assert_array_equal(_rgb(p), want)

    res, text = _run(clip, "--checkpoint", ck, "--out", tmp_path / "vid", "--video-out")
    assert res.exit_code == 0 and "wrote 3 frames" in text, text
    cap = cv2.VideoCapture(str(tmp_path / "vid" / "clip.mkv"))
    assert cap.get(cv2.CAP_PROP_FPS) == pytest.approx(12)
    for want in decoded:  # FFV1: lossless
        ok, frame = cap.read()
        assert ok
        np.testing.assert_array_equal(cv2.cvtColor(frame, cv2.COLOR_BGR2RGB), want)
    assert not cap.read()[0]
    cap.release()
    assert _no_temp_files(tmp_path / "vid")


def _corrupt_folder(tmp_path):
    src = tmp_path / "frames"
    src.mkdir()
    cv2.imwrite(str(src / "a.png"), _image(1))
    good = cv2.imencode(".jpg", _image(2))[1].tobytes()
    (src / "broken.jpg").write_bytes(good[: len(good) // 3])  # truncated JPEG
    (src / "c.png").write_bytes(b"\x89PNG\r\n\x1a\n garbage")
    return src


def test_corrupt_frame_fails_with_its_name(tmp_path):
    ck = tmp_path / "id.pt"
    _checkpoint(ck, identity=True)
    src = _corrupt_folder(tmp_path)
    out = tmp_path / "out"
    res, text = _run(src, "--checkpoint", ck, "--out", out)
    assert res.exit_code != 0
    assert text.startswith("error:") and "broken.jpg" in text and "corrupt" in text, text
    assert "--on-error skip lists such inputs in skipped.json" in text
    assert (out / "a.png").is_file() and _no_temp_files(out)  # sorted: a.png came first
    assert not (out / "broken.png").exists() and not (out / "c.png").exists()
    assert not (out / "skipped.json").exists()


def test_on_error_skip_records_and_goes_on(tmp_path):
    ck = tmp_path / "id.pt"
    _checkpoint(ck, identity=True)
    src = _corrupt_folder(tmp_path)
    (src / "d.png").write_bytes(b"")  # empty file
    cv2.imwrite(str(src / "e.png"), _image(3))
    out = tmp_path / "out"
    res, text = _run(src, "--checkpoint", ck, "--out", out, "--on-error", "skip")
    assert res.exit_code == 0, text
    skipped = json.loads((out / "skipped.json").read_text())
    assert [s["file"] for s in skipped] == [str(src / n) for n in ("broken.jpg", "c.png", "d.png")]
    assert all(s["reason"] for s in skipped)
    assert "warning: skipped" in text and "skipped 3 unreadable" in text and "wrote 2" in text
    assert sorted(p.name for p in out.iterdir()) == ["a.png", "e.png", "skipped.json"]
    np.testing.assert_array_equal(_rgb(out / "e.png"), _rgb(src / "e.png"))


def test_bad_checkpoint_and_bad_input(tmp_path):
    img = tmp_path / "x.png"
    cv2.imwrite(str(img), _image(1))
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"definitely not a checkpoint")
    res, text = _run(img, "--checkpoint", bad, "--out", tmp_path / "out")
    assert res.exit_code == 1 and "error:" in text and "bad.pt" in text, text
    res, text = _run(img, "--checkpoint", tmp_path / "missing.pt", "--out", tmp_path / "out")
    assert res.exit_code == 2 and "missing.pt" in text, text
    ck = tmp_path / "id.pt"
    _checkpoint(ck, identity=True)
    res, text = _run(tmp_path, "--checkpoint", ck, "--out", tmp_path)
    assert res.exit_code == 1 and "input folder" in text, text
    res, text = _run(ck, "--checkpoint", ck, "--out", tmp_path / "out")
    assert res.exit_code == 1 and "not an image" in text, text
    (tmp_path / "broken.mp4").write_bytes(b"\x00\x00\x00\x18ftypmp42 not really a video")
    res, text = _run(tmp_path / "broken.mp4", "--checkpoint", ck, "--out", tmp_path / "out")
    assert res.exit_code == 1 and "error:" in text and "broken.mp4" in text, text


def test_onnxruntime_backend_matches_torch(tmp_path):
    pytest.importorskip("onnxruntime")
    ck = tmp_path / "m.pt"
    _checkpoint(ck)
    src = tmp_path / "frames"
    src.mkdir()
    for i in range(2):
        cv2.imwrite(str(src / f"f{i}.png"), _image(20 + i))
    res, text = _run(src, "--checkpoint", ck, "--out", tmp_path / "pt")
    assert res.exit_code == 0, text
    res, text = _run(src, "--checkpoint", ck, "--out", tmp_path / "ort", "--backend", "onnxruntime")
    assert res.exit_code == 0, text
    for i in range(2):
        a, b = _rgb(tmp_path / "pt" / f"f{i}.png"), _rgb(tmp_path / "ort" / f"f{i}.png")
        assert a.shape == b.shape == (H, W, 3)
        assert np.abs(a.astype(int) - b).max() <= 1  # within one 8-bit level
    # an exported .onnx as --checkpoint (backend auto -> onnxruntime)
    from enhance.inference.export import export_model

    onnx = tmp_path / "m.onnx"
    export_model(_model(), onnx, "onnx", size=(32, 32), check=False, exporter="legacy")
    res, text = _run(src / "f0.png", "--checkpoint", onnx, "--out", tmp_path / "file")
    assert res.exit_code == 0, text
    got = _rgb(tmp_path / "file" / "f0.png")
    assert np.abs(got.astype(int) - _rgb(tmp_path / "pt" / "f0.png")).max() <= 1


def test_tile_windows_partition():
    assert tile_windows(10, 0, 4) == [(0, 10, 0, 10)]
    assert tile_windows(10, 4, 2) == [(0, 4, 0, 6), (4, 8, 2, 10), (8, 10, 6, 10)]
    wins = tile_windows(72, 24, 16)
    assert [c for w in wins for c in range(w[0], w[1])] == list(range(72))  # cores partition


def test_name_collisions(tmp_path):
    src = tmp_path / "in"
    src.mkdir()
    for name in ("a.jpg", "a.png", "b.JPG"):
        (src / name).write_bytes(b"")
    pairs = list_images(src, tmp_path / "out")
    assert [(s.name, d.name) for s, d in pairs] == [
        ("a.jpg", "a.jpg.png"),
        ("a.png", "a.png.png"),
        ("b.JPG", "b.png"),
    ]


def test_tiling_agrees_with_whole_frame():
    model = _model()
    rng = np.random.default_rng(7)
    img = rng.random((H, W, 3), dtype=np.float32)
    x = torch.from_numpy(img).permute(2, 0, 1)[None]
    whole = enhance_image(model, img, tile=0)
    # tile = 0 is one forward pass of the reflect-padded frame, cropped back (the runner uses the
    # fused deploy form: equal to the eval-mode model within float rounding)
    with torch.no_grad():
        ref = model(F.pad(x, (0, 2, 0, 3), mode="reflect"))[0, :, :H, :W].clamp(0, 1)
    assert whole.shape == (H, W, 3)
    assert np.abs(whole - ref.permute(1, 2, 0).numpy()).max() < 1e-5
    assert np.abs(whole - img).max() > 0.05  # the model does something
    # multiples of 4 need no padding: model(x)
    with torch.no_grad():
        direct = model(x[..., :44, :68]).clamp(0, 1)[0].permute(1, 2, 0).numpy()
    assert np.abs(enhance_image(model, img[:44, :68]) - direct).max() < 1e-5
    # a 16 px halo holds the tiny model's whole receptive field (radius 9 px): the tiled result
    # equals the whole frame's up to float rounding (tolerance 1e-5, i.e. 0.003 of a level)
    for tile in (16, 24, 40):
        tiled = enhance_image(model, img, tile=tile, overlap=16)
        assert tiled.shape == (H, W, 3)
        assert np.abs(tiled - whole).max() < 1e-5, tile
    # without a halo the borders differ: the check above is not vacuous
    assert np.abs(enhance_image(model, img, tile=24, overlap=0) - whole).max() > 1e-3


def test_out_of_memory_names_the_frame_and_hints_tile(tmp_path):
    def runner(x: torch.Tensor) -> torch.Tensor:  # any callable N x 3 x h x w -> same
        raise RuntimeError("CUDA out of memory. Tried to allocate 2.00 GiB")

    img = tmp_path / "big.png"
    cv2.imwrite(str(img), _image(1))
    with pytest.raises(MemoryError, match=r"big\.png: out of memory at 70x45; try --tile 512"):
        apply(runner, img, tmp_path / "out", ApplyOptions(progress=False))
    assert list((tmp_path / "out").iterdir()) == []


def test_torch_backend_streams_rows_by_default_on_the_cpu(tmp_path):
    from enhance.inference.frame import load_runner
    from enhance.inference.stream import DEFAULT_STREAM_ROWS

    ck = tmp_path / "m.pt"
    _checkpoint(ck)
    runner, info = load_runner(ck, device="cpu")
    assert runner.streamed and info["stream_rows"] == DEFAULT_STREAM_ROWS
    runner, info = load_runner(ck, device="cpu", stream_rows=0)
    assert not runner.streamed and info["stream_rows"] == 0
    with pytest.raises(ValueError, match="--stream-rows applies to --backend torch"):
        load_runner(ck, backend="onnxruntime", stream_rows=8)


OV_SKIP = "OpenVINO is the optional [openvino] extra: pip install 'weathergen-enhance[openvino]'"


def test_openvino_backend_matches_torch(tmp_path):
    """--backend openvino on a checkpoint, and an exported IR as --checkpoint (auto ->
    openvino): the same PNGs as the torch backend to one 8-bit level; one inference thread
    with --threads 1."""
    pytest.importorskip("openvino", reason=OV_SKIP)
    from enhance.inference.frame import load_runner

    ck = tmp_path / "m.pt"
    _checkpoint(ck)
    src = tmp_path / "frames"
    src.mkdir()
    for i in range(2):
        cv2.imwrite(str(src / f"f{i}.png"), _image(30 + i))
    res, text = _run(src, "--checkpoint", ck, "--out", tmp_path / "pt", "--threads", 1)
    assert res.exit_code == 0, text
    args = ("--out", tmp_path / "ov", "--backend", "openvino", "--threads", 1)
    res, text = _run(src, "--checkpoint", ck, *args)
    assert res.exit_code == 0, text
    src_rgb = _rgb(src / "f0.png")
    for i in range(2):
        a, b = _rgb(tmp_path / "pt" / f"f{i}.png"), _rgb(tmp_path / "ov" / f"f{i}.png")
        assert a.shape == b.shape == (H, W, 3)
        assert np.abs(a.astype(int) - b).max() <= 1  # within one 8-bit level
    assert np.abs(_rgb(tmp_path / "pt" / "f0.png").astype(int) - src_rgb).max() > 10
    from enhance.inference.export import export_model

    xml = tmp_path / "m.xml"
    export_model(_model(), xml, "openvino", size=(32, 32), exporter="legacy")
    res, text = _run(src / "f0.png", "--checkpoint", xml, "--out", tmp_path / "ir", "--threads", 1)
    assert res.exit_code == 0, text
    got = _rgb(tmp_path / "ir" / "f0.png")
    assert np.abs(got.astype(int) - _rgb(tmp_path / "pt" / "f0.png")).max() <= 1
    runner, info = load_runner(xml, threads=1)
    assert info["backend"] == "openvino" and runner.threads == 1
    res, text = _run(
        src / "f0.png", "--checkpoint", xml, "--out", tmp_path / "x", "--backend", "torch"
    )
    assert res.exit_code == 1 and "runs with --backend openvino" in text, text


def test_openvino_backend_missing_is_one_line(tmp_path, monkeypatch):
    import sys

    monkeypatch.setitem(sys.modules, "openvino", None)  # import openvino -> ImportError
    ck = tmp_path / "m.pt"
    _checkpoint(ck)
    img = tmp_path / "cam.png"
    cv2.imwrite(str(img), _image(5))
    res, text = _run(img, "--checkpoint", ck, "--out", tmp_path / "out", "--backend", "openvino")
    assert res.exit_code == 1, text
    lines = text.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: --backend openvino needs OpenVINO")
    assert "pip install 'weathergen-enhance[openvino]'" in lines[0]
    assert not (tmp_path / "out").exists()


def test_a_big_frame_shows_its_progress_within_the_frame(tmp_path, monkeypatch, capsys):
    """``enhance apply`` on an 8000x6000 image ran for minutes with no progress within the
    frame (issue 26): strips and tiles report as they finish, and a frame at or above
    FRAME_PROGRESS_MEGAPIXELS shows them on the bar; one that runs in one opaque pass says so."""
    import enhance.inference.apply
    from enhance.inference.frame import load_runner

    ck = tmp_path / "m.pt"
    _checkpoint(ck)
    runner, _ = load_runner(ck, device="cpu", stream_rows=16)
    image = _image(3).astype(np.float32) / 255.0  # 70 x 45: padded to 72 x 48
    whole = enhance_image(runner, image)
    calls: list[tuple[int, int]] = []
    assert np.array_equal(enhance_image(runner, image, progress=lambda *a: calls.append(a)), whole)
    done = [d for d, _ in calls]
    assert len(calls) >= 3 and done == sorted(done) and calls[-1] == (48, 48), calls
    calls.clear()
    enhance_image(runner, image, tile=16, progress=lambda *a: calls.append(a))
    assert calls == [(k, 15) for k in range(1, 16)]  # 3 x 5 tiles of 16 px

    img = tmp_path / "big.png"
    cv2.imwrite(str(img), _image(3))
    monkeypatch.setattr(
        enhance.inference.apply, "FRAME_PROGRESS_MEGAPIXELS", 0.003
    )  # 70 x 45 = 0.00315
    apply(runner, img, tmp_path / "out", ApplyOptions())
    # the frame counter says frames done (0 of 1 while the frame runs), the postfix its rows
    assert re.search(
        r" 0/1 \[[^]]*, frame 100% \(rows 48/48, ~0 s left\)]", capsys.readouterr().err
    )
    notes: list[str] = []
    plain = lambda x: x  # noqa: E731 - a runner with no progress inside: one opaque pass
    apply(plain, img, tmp_path / "plain", ApplyOptions(), warn=notes.append)
    apply(plain, img, tmp_path / "plain", ApplyOptions(overwrite=True), warn=notes.append)
    assert (
        notes
        == [
            f"note: {img}: 70x45 (0.0 MP) runs as one pass with no progress within the frame; "
            "--tile 1024 reports each tile"
        ]
        * 2
    )  # once per run and size
    monkeypatch.setattr(
        enhance.inference.apply, "FRAME_PROGRESS_MEGAPIXELS", 0.004
    )  # under it: quiet
    apply(plain, img, tmp_path / "small", ApplyOptions(), warn=notes.append)
    assert len(notes) == 2 and "frame " not in capsys.readouterr().err


@pytest.mark.parametrize("bit_depth", [8, 16])
def test_outputs_are_the_png_bytes_of_the_bgr_encoder_at_level_3(tmp_path, bit_depth):
    """apply writes through weathergen.imageio.write_png (RGB): the files are byte for byte
    what encoding the BGR array at zlib level 3 gives, 8-bit and 16-bit."""
    from enhance.inference.frame import load_runner, quantize

    ck = tmp_path / "m.pt"
    model = _checkpoint(ck)
    cv2.imwrite(str(tmp_path / "a.png"), _image(5))
    runner, _ = load_runner(ck, device="cpu")
    apply(
        runner,
        tmp_path / "a.png",
        tmp_path / "o",
        ApplyOptions(progress=False, bit_depth=bit_depth),
    )
    rgb = cv2.cvtColor(_image(5), cv2.COLOR_BGR2RGB).astype(np.float32) / 255.0
    q = quantize(enhance_image(model, rgb), bit_depth)
    assert q.dtype == (np.uint8 if bit_depth == 8 else np.uint16)
    ok, buf = cv2.imencode(
        ".png", cv2.cvtColor(q, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_PNG_COMPRESSION, 3]
    )
    assert ok and (tmp_path / "o" / "a.png").read_bytes() == buf.tobytes()


def test_a_failed_png_write_leaves_no_output_and_names_the_file(tmp_path, monkeypatch):
    import runkit.atomicio
    import weathergen.imageio
    from enhance.inference.frame import load_runner

    ck = tmp_path / "m.pt"
    _checkpoint(ck)
    cv2.imwrite(str(tmp_path / "a.png"), _image(6))
    out = tmp_path / "o"
    monkeypatch.setattr(weathergen.imageio.cv2, "imencode", lambda *a, **k: (False, None))
    res, text = _run(tmp_path / "a.png", "--checkpoint", ck, "--out", out)
    assert res.exit_code != 0 and f"{out / 'a.png'}: PNG encoding failed" in text, text
    monkeypatch.undo()

    def killed(*a):
        raise KeyboardInterrupt  # a kill between the temporary file and the rename

    runner, _ = load_runner(ck, device="cpu")
    monkeypatch.setattr(runkit.atomicio.os, "replace", killed)
    with pytest.raises(KeyboardInterrupt):
        apply(runner, tmp_path / "a.png", out, ApplyOptions(progress=False))
    assert not (out / "a.png").exists() and _no_temp_files(out)
