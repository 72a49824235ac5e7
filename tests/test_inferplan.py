"""``enhance.inference.plan``: a frame is checked against the memory budget before it runs, tiled
when it does not fit whole, refused (naming the need and the budget) when no tile fits."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
import torch
from click.testing import CliRunner

import enhance.inference.plan as inferplan
from enhance.cli import main
from enhance.engine.memplan import measure_peak
from enhance.inference.apply import ApplyOptions, apply
from enhance.inference.frame import TorchRunner, enhance_image
from enhance.inference.plan import FrameDoesNotFit, FramePeak, plan_frame, probe
from tests.test_apply import _checkpoint, _image, _model, _rgb

pytestmark = pytest.mark.usefixtures("one_thread")
GIB = 2**30


def expected_need(peak: dict, w: int, h: int, tile: int, overlap: int = 32) -> float:
    """The model written out here: margin x (workspace + per column x W + per pixel x W x H) of
    the frame, or of one window (tile + 2 halo, clipped) plus the frame's copies."""
    m = 1.15
    if tile == 0:
        return m * (peak["ws"] + peak["col"] * w + peak["px"] * w * h)
    side = tile + 2 * overlap
    tw, th = min(w, side), min(h, side)
    window = m * (peak["ws"] + peak["col"] * tw + peak["px"] * tw * th)
    return window + m * peak["frame"] * w * h


PEAK = {"ws": 1e8, "col": 0.0, "px": 2000.0, "frame": 50.0}
FRAME_PEAK = FramePeak(PEAK["ws"], PEAK["col"], PEAK["px"], PEAK["frame"])


def test_a_frame_that_fits_runs_whole_else_in_the_largest_tile_that_fits():
    w, h = 4000, 3000
    assert plan_frame(FRAME_PEAK, w, h, (1e12, "test")).tile == 0
    for budget in (4e9, 8e9, 2e9):
        fits = [t for t in (2048, 1536, 1024, 768, 512, 384, 256, 128)
                if expected_need(PEAK, w, h, t) <= budget]  # fmt: skip
        plan = plan_frame(FRAME_PEAK, w, h, (budget, "test"))
        assert plan.tile == fits[0], budget
        assert plan.estimate == pytest.approx(expected_need(PEAK, w, h, fits[0]))
        assert plan.estimate <= budget < expected_need(PEAK, w, h, 0)
    # a --tile that fits is kept; one that does not is made smaller
    assert plan_frame(FRAME_PEAK, w, h, (4e9, "test"), tile=512).tile == 512
    assert plan_frame(FRAME_PEAK, w, h, (4e9, "test"), tile=2048).tile == 1024


def test_a_frame_that_fits_in_no_tile_is_refused_naming_need_and_budget():
    # the frame's own copies (50 B/px x 48 MP = 2.6 GiB with the margin) are over 2 GiB
    with pytest.raises(FrameDoesNotFit) as e:
        plan_frame(FRAME_PEAK, 8000, 6000, (2 * GIB, "available memory"))
    text = str(e.value)
    assert text.startswith("8000x6000 needs ~")
    assert "in tiles of 128 px" in text and "copies ~2.6 GiB" in text
    assert "over the budget of 2.0 GiB (available memory)" in text


def test_a_row_streamed_runner_is_never_tiled_below_the_width_it_streams_at():
    """Tiles under 768 px would run whole, holding more than the streamed strips."""
    streamed = FramePeak(1e8, 1.5e5, 55.0, 55.0, min_tile=768)
    peak = {"ws": 1e8, "col": 1.5e5, "px": 55.0, "frame": 55.0}
    w, h = 8000, 6000
    budget = (expected_need(peak, w, h, 768) + expected_need(peak, w, h, 1024)) / 2
    assert plan_frame(streamed, w, h, (budget, "test")).tile == 768
    with pytest.raises(FrameDoesNotFit, match="in tiles of 768 px"):
        plan_frame(streamed, w, h, (expected_need(peak, w, h, 768) * 0.99, "test"))


def test_a_wide_short_frame_is_tiled_in_windows_clipped_to_the_frame():
    """A 6000 x 200 panorama: a 2048 px tile's window is 2112 x 200 (clipped to the frame, not
    2112 x 2112), and tiles up to the longer side are tried, so it runs in 2048 px tiles where
    the clipped windows fit (and 128 px tiles are not the only choice below its height)."""
    w, h = 6000, 200
    assert expected_need(PEAK, w, h, 2048) < 1.2e9 < expected_need(PEAK, w, h, 0)
    for budget in (1.2e9, 1.0e9, 6e8):
        fits = [t for t in (2048, 1536, 1024, 768, 512, 384, 256, 128)
                if expected_need(PEAK, w, h, t) <= budget]  # fmt: skip
        plan = plan_frame(FRAME_PEAK, w, h, (budget, "test"))
        assert plan.tile == fits[0] and fits[0] > 200, (budget, plan)
        assert plan.estimate == pytest.approx(expected_need(PEAK, w, h, fits[0]))


def test_the_planner_keeps_one_plan_per_size_tile_and_overlap(monkeypatch):
    """Two requests for the same frame size with another --tile / overlap get their own plans
    (one probe for the run)."""
    probes = []

    def fake_probe(runner, device):
        probes.append(1)
        return FRAME_PEAK

    monkeypatch.setattr(inferplan, "probe", fake_probe)
    planner = inferplan.Planner(lambda x: x, budget_gb=1000.0)
    whole = planner.plan(4000, 3000, 0, 32)
    tiled = planner.plan(4000, 3000, 512, 32)
    halo = planner.plan(4000, 3000, 512, 64)
    assert (whole.tile, whole.asked_tile) == (0, 0)
    assert (tiled.tile, tiled.asked_tile) == (512, 512)
    assert tiled.estimate == pytest.approx(expected_need(PEAK, 4000, 3000, 512))
    assert halo.estimate == pytest.approx(expected_need(PEAK, 4000, 3000, 512, overlap=64))
    assert planner.plan(4000, 3000, 512, 32) is tiled and len(probes) == 1


@pytest.mark.parametrize("streamed", [False, True], ids=["whole", "streamed"])
def test_the_probe_fits_its_model_to_the_measured_peaks(monkeypatch, streamed):
    """The probe's arithmetic on given peaks (bytes): the identity frame's copies C over
    1024 x 512 give the per-pixel copies; then the two probe frames.  Whole frames: per pixel
    = the rise over the added area, never below the frame's copies; streamed: per pixel = the
    copies, per column = the rise the copies leave over the added width."""
    copies, p1 = 50.0 * 1024 * 512, 2.0e8
    p2 = p1 + (5.0e7 if streamed else 1.0e6)
    peaks = iter([copies, p1, p2])
    monkeypatch.setattr(inferplan, "measure_peak", lambda fn, device: next(peaks))

    class Identity:
        def __call__(self, x):
            return x

    runner = Identity()
    runner.streamed = streamed
    peak = probe(runner, torch.device("cpu"))
    assert peak.frame_per_px == pytest.approx(50.0)
    if streamed:  # probes 768 x 128 and 1536 x 128
        col = (p2 - p1 - 50.0 * 768 * 128) / 768
        assert col > 0 and peak.per_column == pytest.approx(col)
        assert peak.per_px == pytest.approx(50.0) and peak.min_tile == 768
        assert peak.workspace == pytest.approx(p1 - col * 768 - 50.0 * 768 * 128)
    else:  # probes 256 x 128 and 512 x 256: a rise of 1e6 over 98304 px is under 50 B/px
        assert 1.0e6 / (512 * 256 - 256 * 128) < 50.0
        assert peak.per_column == 0.0 and peak.per_px == pytest.approx(50.0)
        assert peak.workspace == pytest.approx(p1 - 50.0 * 256 * 128) and peak.min_tile == 0


def _big_image(tmp_path, w=300, h=200):
    path = tmp_path / "in" / "big.png"
    path.parent.mkdir()
    cv2.imwrite(str(path), _image(3, w, h))
    return path


def test_apply_tiles_a_frame_over_the_budget_and_says_so(tmp_path, monkeypatch):
    """300 x 200 with 1e5 B/px: whole ~6.4 GiB, 128 px tiles (192 px windows) ~4 GiB."""
    monkeypatch.setattr(inferplan, "probe", lambda runner, device: FramePeak(0, 0, 1e5, 50.0))
    model = _model()
    src = _big_image(tmp_path)
    runner = TorchRunner(model, "cpu", stream_rows=0)
    shapes = []

    def recording(x: torch.Tensor) -> torch.Tensor:
        shapes.append(tuple(x.shape[-2:]))
        return runner(x)

    notes = []
    opts = ApplyOptions(progress=False, memory_budget=5.0)
    apply(recording, src, tmp_path / "out", opts, warn=notes.append)
    assert len(notes) == 1 and notes[0].startswith("memory plan: ")
    assert "(300x200) does not fit whole in the budget of 5.0 GiB (--memory-budget)" in notes[0]
    assert "tiles of 128 px" in notes[0]
    assert max(h * w for h, w in shapes) <= 192 * 192 and len(shapes) == 6
    # the tiny net's receptive field (radius 9 px) is inside the 32 px halo: as the whole frame
    whole = enhance_image(runner, _rgb(src).astype(np.float32) / 255)
    out = _rgb(tmp_path / "out" / "big.png").astype(np.float32) / 255
    assert np.abs(out - whole).max() <= 1 / 255 + 1e-6


def test_apply_refuses_a_frame_that_fits_in_no_tile_before_running_it(tmp_path, monkeypatch):
    monkeypatch.setattr(inferplan, "probe", lambda runner, device: FramePeak(0, 0, 1e5, 1e5))
    ck = tmp_path / "m.pt"
    _checkpoint(ck)
    src = _big_image(tmp_path)
    args = ["apply", str(src.parent), "--checkpoint", str(ck), "--out", str(tmp_path / "out")]
    res = CliRunner().invoke(main, [*args, "--memory-budget", "1", "--quiet"])
    assert res.exit_code == 1, res.output
    line = res.output.strip().splitlines()[-1]
    assert line.startswith(f"error: {src}: 300x200 needs ~6.4 GiB whole"), line
    assert "over the budget of 1.0 GiB (--memory-budget)" in line
    assert not (tmp_path / "out" / "big.png").exists()


def test_small_frames_without_a_budget_are_not_probed(tmp_path, monkeypatch):
    def no_probe(runner, device):
        raise AssertionError("probed a 70 x 45 frame")

    monkeypatch.setattr(inferplan, "probe", no_probe)
    src = tmp_path / "a.png"
    cv2.imwrite(str(src), _image(1))
    apply(TorchRunner(_model(), "cpu"), src, tmp_path / "out", ApplyOptions(progress=False))
    assert (tmp_path / "out" / "a.png").is_file()


def _probe_and_measure(stream_rows: int | None) -> dict:
    """The probe's estimate and the measured peak of frames larger than the probe's (run in a
    fresh process by the test below)."""
    torch.set_num_threads(1)
    runner = TorchRunner(_model(), "cpu", stream_rows=stream_rows)
    peak = probe(runner, torch.device("cpu"))
    # streamed: one frame its line buffers dominate, one its own copies dominate
    sizes = [(3072, 256), (768, 2048)] if stream_rows is None else [(1024, 512)]
    rows = []
    for w, h in sizes:
        image = np.full((h, w, 3), 0.5, np.float32)
        measured = measure_peak(lambda im=image: enhance_image(runner, im), torch.device("cpu"))
        rows.append((w, h, measured, peak.whole(w, h)))
    return {"frame_per_px": peak.frame_per_px, "per_column": peak.per_column, "rows": rows}


@pytest.mark.parametrize("stream_rows", [None, 0], ids=["streamed", "whole"])
def test_the_probe_bounds_a_larger_frame_s_measured_peak(stream_rows):
    """The estimate from the probe's small frames against the measured peak of a frame four
    times the largest probe: above it (the plan errs safe), and within 4x of it.  Measured in a
    fresh process, with the C allocator as ``enhance apply`` has it: a test worker that ran
    synthesis before holds freed memory resident (``weathergen.effects.util.keep_freed_memory``),
    which hides the probe's rise and not the larger frame's."""
    import json
    import subprocess
    import sys
    from pathlib import Path

    code = (
        "import json; from tests.test_inferplan import _probe_and_measure; "
        f"print(json.dumps(_probe_and_measure({stream_rows!r})))"
    )
    repo = Path(__file__).resolve().parents[1]
    res = subprocess.run(
        [sys.executable, "-c", code], cwd=repo, capture_output=True, text=True, check=True
    )
    doc = json.loads(res.stdout.strip().splitlines()[-1])
    assert doc["frame_per_px"] > 20  # float32 RGB in, padded, out: at least 12 B/px each
    assert (doc["per_column"] > 0) == (stream_rows is None)
    for w, h, measured, estimate in doc["rows"]:
        assert measured <= estimate <= 4 * measured, (w, h, measured, estimate)
