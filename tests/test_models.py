"""Enhancement models: registry, exact parameter counts, layer counts, forward/backward."""

from __future__ import annotations

import math

import pytest
import torch
from torch import nn

from enhance.models import build, list_models
from enhance.models.deraindrop import DeRaindropDiscriminator
from enhance.models.ours import HBlock, harmonic_links, harmonic_width

ALL = ["deraindrop", "ours33", "ours71", "prenet", "rescan"]


def n_params(m: nn.Module) -> int:
    return sum(p.numel() for p in m.parameters())


def test_registry_lists_and_builds():
    assert list_models() == ALL
    with pytest.raises(KeyError):
        build("no-such-model")


@pytest.mark.parametrize(
    "name, expected", [("prenet", 168_963), ("rescan", 149_823), ("deraindrop", 6_244_362)]
)
def test_baseline_parameter_counts_exact(name, expected):
    assert n_params(build(name)) == expected


@pytest.mark.parametrize("name, paper", [("ours71", 0.28e6), ("ours33", 0.11e6)])
def test_ours_parameters_within_10_percent_of_table4(name, paper):
    p = n_params(build(name))
    assert abs(p / paper - 1) < 0.10, p


def count_layers(model: nn.Module) -> int:
    """HarDNet's layer count: non-depthwise convolutions (groups == 1) of one recursive stage.

    The stage's weights are shared by the 3 recursive stages, so the modules are one stage.  Each
    harmonic layer (1x1 conv + depthwise 3x3) counts once, through its 1x1 conv; BN and ReLU do not
    count.
    """
    return sum(1 for m in model.modules() if isinstance(m, nn.Conv2d) and m.groups == 1)


@pytest.mark.parametrize("name, layers", [("ours71", 71), ("ours33", 33)])
def test_ours_layer_counts(name, layers):
    m = build(name)
    assert count_layers(m) == layers
    # the split of the count: Conv1 + block layers + 1x1 fuse convs + 3x3 mid convs + output conv
    blocks = m.stage.blocks
    nb = len(blocks)
    assert 1 + sum(len(b.layers) for b in blocks) + nb + (nb - 1) + 1 == layers


def test_harmonic_rule():
    assert harmonic_links(8) == [7, 6, 4, 0]
    assert harmonic_links(6) == [5, 4]
    assert harmonic_links(5) == [4]
    assert [harmonic_width(i, 14) for i in range(1, 9)] == [14, 22, 14, 36, 14, 22, 14, 58]
    assert harmonic_width(16, 16) == 104 and harmonic_width(16, 20) == 132
    assert harmonic_width(4, 40) == 102 and harmonic_width(2, 40) == 64
    b = HBlock(32, 8, 14)
    assert b.widths == [32, 14, 22, 14, 36, 14, 22, 14, 58] and b.out_channels == 58
    assert HBlock(32, 8, 14, last_width=32).out_channels == 32
    assert HBlock(32, 8, 14, block_output="odd_last").out_channels == 14 * 4 + 58
    assert HBlock(32, 8, 14, transition=True).out_channels == 32


@pytest.mark.parametrize("name", ALL)
def test_forward_backward_shapes(name):
    torch.manual_seed(0)
    m = build(name)
    x = torch.rand(1, 3, 32, 64)
    y = m(x)
    assert y.shape == x.shape
    # all stage outputs in the loss: DeRaindrop's side outputs frame1/frame2 only reach the image
    # through their own losses
    sum(o.square().mean() for o in m(x, return_all=True)).backward()
    grads = [p.grad for p in m.parameters()]
    assert all(g is not None and torch.isfinite(g).all() for g in grads)
    out = m.forward_features(x)
    assert out.image.shape == x.shape and out.features.shape[-2:] == x.shape[-2:]
    assert out.stage_outputs[-1] is out.image


@pytest.mark.parametrize(
    "name, n_out", [("ours71", 3), ("ours33", 3), ("prenet", 6), ("rescan", 4), ("deraindrop", 3)]
)
def test_return_all(name, n_out):
    m = build(name).eval()
    x = torch.rand(1, 3, 16, 32)
    with torch.no_grad():
        outs = m(x, return_all=True)
        assert len(outs) == n_out
        torch.testing.assert_close(outs[-1], m(x))


def test_ours_stages_and_features():
    m = build("ours33").eval()
    x = torch.rand(2, 3, 16, 24)
    with torch.no_grad():
        out = m.forward_features(x)
        assert len(out.stage_outputs) == 3 and out.features.shape == (2, 32, 16, 24)
        one = m(x, stages=1)
        torch.testing.assert_close(one, out.stage_outputs[0])
    assert n_params(build("ours33", stages=5)) == n_params(m)  # shared weights


def test_ours_table1_variant_concat_64():
    m = build("ours71", last_width=32)
    assert all(b.out_channels == 32 for b in m.stage.blocks)
    assert all(f[0].in_channels == 64 for f in m.stage.fuse)
    assert count_layers(m) == 71


def test_rescan_output_is_input_minus_rain():
    m = build("rescan").eval()
    x = torch.rand(1, 3, 16, 16)
    with torch.no_grad():
        out = m.forward_features(x)
    assert len(out.rain_layers) == 4
    for img, rain in zip(out.stage_outputs, out.rain_layers, strict=True):
        torch.testing.assert_close(img, x - rain)


def test_deraindrop_outputs():
    m = build("deraindrop").eval()
    x = torch.rand(1, 3, 32, 48)
    with torch.no_grad():
        out = m.forward_features(x)
    assert len(out.attention_maps) == 4 and out.attention_maps[0].shape == (1, 1, 32, 48)
    assert out.frame1.shape == (1, 3, 8, 12) and out.frame2.shape == (1, 3, 16, 24)
    assert out.features.shape == (1, 32, 32, 48)
    with pytest.raises(ValueError):
        m(torch.rand(1, 3, 30, 48))


def test_deraindrop_discriminator_layers_and_attention_gate():
    """The released layer list (5 x 5 convs 3-8-16-64-128-128-128, the 1-channel map, the two
    stride-4 convs 128-64-32, FC 32*14*14-1024-1), counted by hand; the map gates the features
    the probability is computed from (a zero map makes every input look the same)."""
    d = DeRaindropDiscriminator().eval()
    convs = [(3, 8), (8, 16), (16, 64), (64, 128), (128, 128), (128, 128), (128, 1)]
    convs += [(128, 64), (64, 32)]
    expected = sum(25 * i * o + o for i, o in convs) + (32 * 14 * 14 + 1) * 1024 + 1024 + 1
    assert sum(p.numel() for p in d.parameters()) == expected == 7_737_746
    x = torch.rand(2, 3, 32, 40, generator=torch.Generator().manual_seed(0), requires_grad=True)
    mask, prob = d(x)
    assert mask.shape == (2, 1, 32, 40) and prob.shape == (2, 1)
    assert ((prob > 0) & (prob < 1)).all()
    prob.sum().backward()
    assert x.grad.abs().sum() > 0 and d.conv1[0].weight.grad.abs().sum() > 0
    with torch.no_grad():
        d.conv_mask[0].weight.zero_()
        d.conv_mask[0].bias.zero_()
    x.grad = None
    mask, prob = d(x)
    prob.sum().backward()
    assert not mask.any() and not x.grad.any()  # nothing reaches the decision past the map


def test_official_state_dict_keys():
    assert {"conv0.0.weight", "res_conv5.2.bias", "conv_o.0.weight", "conv.0.weight"} <= set(
        build("prenet").state_dict()
    )
    assert {
        "rnns.0.conv_xz.weight",
        "rnns.4.se.fc.2.weight",
        "dec.1.fc.0.bias",
        "dec.3.weight",
    } <= set(build("rescan").state_dict())
    assert {
        "det_conv_mask.0.weight",
        "deconv2.0.weight",
        "outframe2.0.bias",
        "output.0.weight",
    } <= set(build("deraindrop").state_dict())


def test_ours_checkpoints_pin_their_output_form():
    """New checkpoints store the keywords that define ours' function, so a later change of
    defaults cannot change what they load as; one saved before that (no ``dw_relu``) loads with
    the defaults it was trained with."""
    from enhance.models import pin_kwargs, stored_kwargs

    pinned = pin_kwargs("ours33", {"stages": 2})
    assert pinned == {"stages": 2, "residual": "previous", "head_scale": 0.1, "dw_relu": False}
    assert stored_kwargs("ours33", pinned) == pinned
    legacy = stored_kwargs("ours71", {"residual": True})
    assert legacy == {"residual": "input", "head_scale": 1.0, "dw_relu": True}
    assert stored_kwargs("ours71", {}) == {"residual": "none", "head_scale": 1.0, "dw_relu": True}
    assert pin_kwargs("prenet", {"iterations": 2}) == {"iterations": 2}
    net = build("ours33", **legacy, n_layers=[4, 2], growth=[8, 16])
    assert net.residual == "input" and net.stage.head_scale == 1.0


# -- outputs pinned by hand: a known input through a network whose weights are set by hand ----

TINY_OURS = {"n_layers": [4, 2], "growth": [8, 16]}


def _zero_(module: nn.Module) -> None:
    with torch.no_grad():
        for p in module.parameters():
            p.zero_()


def _lstm_by_hand(bi, bf, bg, bo, steps):
    """h_t of a conv-LSTM whose gate convolutions have zero weights and biases b: the gates are
    i = s(bi), f = s(bf), g = tanh(bg), o = s(bo); c_t = f c_(t-1) + i g, h_t = o tanh(c_t)."""
    s = lambda v: 1.0 / (1.0 + math.exp(-v))  # noqa: E731
    i, f, g, o = s(bi), s(bf), math.tanh(bg), s(bo)
    c, hs = 0.0, []
    for _ in range(steps):
        c = f * c + i * g
        hs.append(o * math.tanh(c))
    return hs


@pytest.mark.parametrize("residual", ["previous", "input"])
def test_untrained_ours_is_exactly_the_identity(residual):
    """The design: a zero-initialised output conv, so every stage of the untrained net returns
    its input bit for bit (in training and eval mode)."""
    torch.manual_seed(0)
    m = build("ours33", residual=residual, **TINY_OURS)
    x = torch.rand(2, 3, 16, 24)
    for mode in (True, False):
        m.train(mode)
        with torch.no_grad():
            for y in m(x, return_all=True):
                assert torch.equal(y, x)


@pytest.mark.parametrize("residual", ["previous", "input", "none"])
def test_ours_output_form_with_a_constant_head(residual):
    """Output conv with zero weights and bias b: the correction of each stage is head_scale x b
    (0.1 b), so stage t returns x + 0.1 t b ("previous": each stage corrects the last), x + 0.1 b
    ("input": each corrects the input) or b itself ("none": no skip, no scale)."""
    torch.manual_seed(0)
    m = build("ours33", residual=residual, **TINY_OURS).eval()
    b = torch.tensor([0.2, -0.3, 0.5])
    with torch.no_grad():
        m.stage.head.weight.zero_()
        m.stage.head.bias.copy_(b)
        x = torch.rand(1, 3, 16, 24)
        outs = m(x, return_all=True)
    assert len(outs) == 3
    b4 = b.view(1, 3, 1, 1)
    for t, y in enumerate(outs, 1):
        want = {"previous": x + 0.1 * t * b4, "input": x + 0.1 * b4, "none": b4.expand_as(x)}
        torch.testing.assert_close(y, want[residual], rtol=0, atol=1e-6)


def test_prenet_lstm_and_skip_by_hand():
    """PReNet with every weight zero but the gate biases and one centre tap of the output conv:
    iteration t returns input + w h_t + b, h_t the conv-LSTM recursion computed by hand (the
    forget gate carries c from one iteration to the next; the input is added back each time)."""
    m = build("prenet", iterations=3).eval()
    _zero_(m)
    bi, bf, bg, bo = 0.3, -0.4, 0.8, 0.5
    w, b = torch.tensor([1.0, -2.0, 0.5]), torch.tensor([0.1, 0.0, -0.2])
    with torch.no_grad():
        for conv, bias in ((m.conv_i, bi), (m.conv_f, bf), (m.conv_g, bg), (m.conv_o, bo)):
            conv[0].bias.fill_(bias)
        m.conv[0].weight[:, 0, 1, 1] = w
        m.conv[0].bias.copy_(b)
        x = torch.rand(1, 3, 12, 16)
        outs = m(x, return_all=True)
    hs = _lstm_by_hand(bi, bf, bg, bo, 3)
    assert len(outs) == 3 and hs[1] != pytest.approx(hs[0], abs=1e-3)
    for y, h in zip(outs, hs, strict=True):
        want = x + (w * h + b).view(1, 3, 1, 1)
        torch.testing.assert_close(y, want, rtol=0, atol=1e-6)


def test_rescan_accumulates_the_rain_layers_by_hand():
    """RESCAN with a zero last decoder conv of bias b: stage i predicts b, accumulated over the
    stages (R_i = R_(i-1) + b), so stage i's image is x - i b."""
    m = build("rescan", stages=3).eval()
    b = torch.tensor([0.05, -0.1, 0.2])
    with torch.no_grad():
        m.dec[3].weight.zero_()
        m.dec[3].bias.copy_(b)
        x = torch.rand(1, 3, 12, 16)
        out = m.forward_features(x)
    assert len(out.stage_outputs) == 3
    for i, (img, rain) in enumerate(zip(out.stage_outputs, out.rain_layers, strict=True), 1):
        torch.testing.assert_close(rain, (i * b).view(1, 3, 1, 1).expand_as(x), rtol=0, atol=1e-6)
        torch.testing.assert_close(img, x - i * b.view(1, 3, 1, 1), rtol=0, atol=1e-6)


def test_deraindrop_attention_maps_by_hand():
    """DeRaindrop's attentive-recurrent net with every weight zero but the gate biases and the
    mask conv's centre tap w and bias b: A_t = w h_t + b, h_t the conv-LSTM by hand (4 steps)."""
    m = build("deraindrop").eval()
    _zero_(m)
    bi, bf, bg, bo = 0.2, 0.6, 0.9, -0.1
    w, b = 1.5, 0.05
    with torch.no_grad():
        for conv, bias in ((m.conv_i, bi), (m.conv_f, bf), (m.conv_g, bg), (m.conv_o, bo)):
            conv[0].bias.fill_(bias)
        m.det_conv_mask[0].weight[0, 0, 1, 1] = w
        m.det_conv_mask[0].bias.fill_(b)
        maps = m.attention(torch.rand(1, 3, 8, 12))
    hs = _lstm_by_hand(bi, bf, bg, bo, 4)
    assert len(maps) == 4
    for a, h in zip(maps, hs, strict=True):
        torch.testing.assert_close(a, torch.full((1, 1, 8, 12), w * h + b), rtol=0, atol=1e-6)
