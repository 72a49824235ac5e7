"""``enhance.inference.stream``: row-streamed inference equals the whole-frame forward, with memory
bounded
by the width, and refuses what it cannot stream."""

from __future__ import annotations

import gc

import pytest
import torch
from torch import nn

from enhance.inference import rowgemm
from enhance.inference.frame import TorchRunner
from enhance.inference.fuse import ConcatConv2d, deploy
from enhance.inference.stream import AUTO_MIN_WIDTH, NotStreamable, StreamedModel, _Node, _Pool
from enhance.models import build

pytestmark = pytest.mark.usefixtures("one_thread")

# two stages of a small ours net: harmonic links (lags differ between a layer's inputs), the
# block skip add, the 3x3 between blocks and the stage recursion (the bad image read by both)
TINY = {"stages": 2, "n_layers": [4, 2], "growth": [8, 16]}


def _trained_like(model: nn.Module, seed: int = 0) -> nn.Module:
    """Moved BatchNorm statistics and a non-zero head, as after training."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for m in model.modules():
            if isinstance(m, nn.BatchNorm2d):
                m.running_mean.copy_(torch.rand(m.num_features, generator=g) * 0.4 - 0.2)
                m.running_var.copy_(torch.rand(m.num_features, generator=g) * 1.5 + 0.5)
                m.weight.copy_(torch.rand(m.num_features, generator=g) + 0.5)
                m.bias.copy_(torch.rand(m.num_features, generator=g) * 0.2 - 0.1)
        for p in model.parameters():
            if not p.any():  # the zero-initialised head
                p.copy_(torch.randn(p.shape, generator=g) * 0.05)
    return model.eval()


def _frames(n: int, h: int, w: int, seed: int = 1) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return torch.rand(n, 3, h, w, generator=g).contiguous(memory_format=torch.channels_last)


@pytest.mark.parametrize(
    "name, kw", [("ours33", TINY), ("prenet", {"iterations": 2, "num_res_blocks": 2})]
)
@pytest.mark.parametrize("fused", [False, True])
def test_streamed_equals_whole_frame(name, kw, fused):
    model = _trained_like(build(name, **kw))
    net = (deploy(model) if fused else model).to(memory_format=torch.channels_last)
    x = _frames(2, 37, 29)  # odd height: a partial last strip; batch 2: strided row slices
    with torch.no_grad():
        whole = net(x)
    assert (whole - x).abs().max() > 0.02  # the net does something
    # 1 row, strips smaller and larger than the receptive field, and one strip for everything
    for rows in (1, 4, 9, 64):
        got = StreamedModel(net, rows)(x)
        assert got.shape == whole.shape
        assert (got - whole).abs().max() < 1e-5, rows


def test_full_ours71_streams_exactly():
    """The real 71-layer net (3 stages, 5 blocks, 16-layer harmonic links)."""
    net = deploy(_trained_like(build("ours71"))).to(memory_format=torch.channels_last)
    x = _frames(1, 24, 20)
    with torch.no_grad():
        whole = net(x)
    assert (StreamedModel(net, 5)(x) - whole).abs().max() < 1e-5


def test_buffers_do_not_grow_with_the_frame_height():
    net = deploy(_trained_like(build("ours33", **TINY))).to(memory_format=torch.channels_last)
    streamed = StreamedModel(net, 4)
    peaks, nbytes = {}, {}
    for h, w in ((96, 16), (384, 16), (96, 32)):
        streamed(_frames(1, h, w))
        peaks[h, w], nbytes[h, w] = streamed.peak_rows, streamed.peak_bytes
    # the buffers' bytes: the same at 4x the height, twice at twice the width
    assert nbytes[384, 16] == nbytes[96, 16] > 0
    assert nbytes[96, 32] == 2 * nbytes[96, 16]
    peaks = {h: peaks[h, 16] for h in (96, 384)}
    # the rows held by all line buffers together: the same at 4x the height, and far less than
    # the whole frame's live maps (every node's output, all rows)
    assert peaks[384] == peaks[96]
    nodes = len(streamed._nodes()[0])
    assert peaks[384] < 0.2 * nodes * 384


def test_a_forward_frees_its_line_buffers_without_the_garbage_collector():
    """Frame after frame (a video), each forward's nodes and buffers must go when it returns: left
    to the cyclic collector, ours71's piled up by ~45 MB per 1024 x 256 frame."""
    net = deploy(_trained_like(build("ours33", **TINY))).to(memory_format=torch.channels_last)
    streamed = StreamedModel(net, 4)
    x = _frames(1, 24, 16)
    gc.collect()
    gc.disable()
    try:
        outs = [streamed(x) for _ in range(3)]
        alive = sum(isinstance(o, (_Node, _Pool)) for o in gc.get_objects())
    finally:
        gc.enable()
    assert alive == 0, f"{alive} stream nodes / pools outlive their forward"
    assert all(torch.equal(o, outs[0]) for o in outs)


def test_not_streamable_models_are_refused_and_run_whole():
    for name in ("rescan", "deraindrop"):  # SE global pooling; down-sampling / attention
        with pytest.raises(NotStreamable):
            StreamedModel(build(name).eval())
    runner = TorchRunner(build("rescan"), "cpu")  # auto: falls back to whole frames
    assert not runner.streamed and "whole frames" in runner.stream_note
    strided = nn.Sequential(nn.Conv2d(3, 3, 3, stride=2, padding=1))
    with pytest.raises(NotStreamable, match="stride"):
        StreamedModel(strided)
    with pytest.raises(NotStreamable, match="padding"):
        StreamedModel(nn.Sequential(nn.Conv2d(3, 3, 3, padding=0)))


def test_runner_streams_on_the_cpu_by_default():
    model = _trained_like(build("ours33", **TINY))
    auto, whole = TorchRunner(model, "cpu"), TorchRunner(model, "cpu", stream_rows=0)
    assert auto.streamed and not whole.streamed
    assert auto.model.min_width == AUTO_MIN_WIDTH  # narrow frames run whole (faster there)
    assert TorchRunner(model, "cpu", stream_rows=8).model.min_width == 0  # asked: always
    x = torch.rand(1, 3, 44, 36)
    assert (auto(x) - whole(x)).abs().max() < 1e-5


def test_frames_narrower_than_min_width_run_whole():
    net = deploy(_trained_like(build("ours33", **TINY))).to(memory_format=torch.channels_last)
    x = _frames(1, 40, 24)
    narrow = StreamedModel(net, 4, min_width=25)
    with torch.no_grad():
        assert torch.equal(narrow(x), net(x))
    assert narrow.peak_rows == 0  # never streamed
    wide = StreamedModel(net, 4, min_width=24)
    wide(x)
    assert wide.peak_rows > 0


def test_row_gemm_sums_channel_parts_and_row_pieces_like_the_convolution():
    """A 1x1 conv-BN-ReLU over a 3-part concat, its input split into row pieces at other rows
    per part, written into rows 5-17 of a larger buffer: the convolution's output there, the
    buffer's other rows untouched."""
    g = torch.Generator().manual_seed(3)
    conv = nn.Conv2d(12, 7, 1, bias=False)
    bn = _trained_like(nn.Sequential(nn.BatchNorm2d(7)))[0]
    cat_conv = ConcatConv2d(conv, bn, "relu", [3, 5, 4])
    parts = [
        torch.randn(2, c, 12, 9, generator=g).contiguous(memory_format=torch.channels_last)
        for c in (3, 5, 4)
    ]
    with torch.no_grad():
        want = cat_conv.full(torch.cat(parts, 1))
    cuts = [(0, 12), (0, 4, 12), (0, 1, 7, 12)]  # part i split at these rows of the strip
    pieces = [
        [(40 + a, p[:, :, a:b]) for a, b in zip(c[:-1], c[1:], strict=True)]
        for p, c in zip(parts, cuts, strict=True)
    ]
    buf = torch.full((2, 7, 30, 9), 7.0).contiguous(memory_format=torch.channels_last)
    g_ = rowgemm.row_gemm_of(cat_conv)
    assert g_ is not None and [w.shape[0] for w in g_.weights] == [3, 5, 4]
    rowgemm.run_into(g_, buf[:, :, 5:17], pieces, 40)
    assert (buf[:, :, 5:17] - want).abs().max() < 1e-5
    assert (buf[:, :, :5] == 7).all() and (buf[:, :, 17:] == 7).all()
    assert rowgemm.row_gemm_of(nn.Conv2d(4, 4, 3, padding=1)) is None  # not 1x1
    assert rowgemm.row_gemm_of(nn.Conv2d(4, 4, 1, stride=2)) is None


def test_streamed_ours_runs_its_1x1_convolutions_as_gemms_in_float32_only():
    """On the CPU in float32 the 1x1 convolutions stream as matrix products into line buffers
    (and still equal the whole frame, above); under autocast they run as modules."""
    net = deploy(_trained_like(build("ours33", **TINY))).to(memory_format=torch.channels_last)
    streamed = StreamedModel(net, 4)
    x = _frames(1, 20, 16)
    nodes, _ = streamed._nodes(gemm=rowgemm.applies(x))
    gemms = [n for n in nodes if n.gemm is not None]
    assert len(gemms) >= 8 and any(n.parts and len(n.parts) > 1 for n in gemms)
    assert not any(n.call is not None and isinstance(n.call, nn.Identity) for n in nodes)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        assert not rowgemm.applies(x)
    assert not rowgemm.applies(x.double())
