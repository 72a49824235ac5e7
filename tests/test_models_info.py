"""Model metadata in the registry (``ModelInfo``) and the one padding function it drives."""

from __future__ import annotations

import dataclasses

import pytest
import torch
from torch.nn import functional as F

from enhance.models import ModelInfo, build, frame_padding, list_models, model_info, pad_for
from enhance.padding import crop_back, pad_to_multiple

# what each registered model was measured to need / is trained with by default
EXPECTED = {
    "deraindrop": (4, "deraindrop", False),
    "ours33": (1, "charbonnier", True),
    "ours71": (1, "charbonnier", True),
    "prenet": (1, "neg_ssim", True),
    "rescan": (1, "rescan_mse", False),
}


def test_every_registered_model_declares_its_info():
    assert sorted(EXPECTED) == list_models()
    for name, (multiple, loss, streamable) in EXPECTED.items():
        info = model_info(name)
        assert isinstance(info, ModelInfo)
        assert (info.input_multiple, info.default_loss, info.streamable) == (
            multiple,
            loss,
            streamable,
        )
        assert (info.pad_multiple, info.pad_mode) == (4, "reflect")  # today's eval / apply
    with pytest.raises(KeyError, match="unknown model 'no-such-model'; known: deraindrop"):
        model_info("no-such-model")
    with pytest.raises(dataclasses.FrozenInstanceError):
        model_info("ours33").input_multiple = 8  # type: ignore[misc]


def test_model_info_rejects_inconsistent_padding():
    with pytest.raises(ValueError, match="pad_multiple 6 must be a multiple of input_multiple 4"):
        ModelInfo(input_multiple=4, pad_multiple=6)
    with pytest.raises(ValueError, match="pad_mode must be one of reflect, replicate"):
        ModelInfo(pad_mode="zeros")


def test_the_trainer_and_losses_read_the_info():
    from enhance.engine.config import TrainConfig
    from enhance.losses import LOSSES, resolve_loss

    for name in list_models():
        info = model_info(name)
        assert resolve_loss("auto", name) == info.default_loss
        assert info.default_loss in LOSSES
        assert TrainConfig(shards="s", model=name).lr == info.default_lr == 1e-4  # section IV-A
    assert resolve_loss("auto", "not-registered") == "charbonnier"
    assert resolve_loss("mse", "deraindrop") == "mse"


@pytest.mark.parametrize("name", sorted(EXPECTED))
def test_streamable_is_what_the_stream_tracer_finds(name):
    from enhance.inference.stream import NotStreamable, StreamedModel

    net = build(name).eval()
    if model_info(name).streamable:
        StreamedModel(net)
    else:
        with pytest.raises(NotStreamable):
            StreamedModel(net)


@pytest.mark.parametrize("name", sorted(EXPECTED))
@pytest.mark.parametrize("h, w", [(30, 33), (29, 32), (32, 36)])
def test_pad_for_pads_to_the_declared_multiple_by_the_declared_border(name, h, w):
    info = model_info(name)
    x = torch.rand(2, 3, h, w)
    xp, size = pad_for(name, x)
    m = info.pad_multiple
    assert size == (h, w)
    assert xp.shape[-2] % m == 0 and xp.shape[-1] % m == 0
    assert xp.shape[-2] - h < m and xp.shape[-1] - w < m
    pads = (0, xp.shape[-1] - w, 0, xp.shape[-2] - h)
    assert torch.equal(xp, F.pad(x, pads, mode=info.pad_mode) if any(pads) else x)
    assert torch.equal(crop_back(xp, size), x)
    assert torch.equal(pad_for(None, x)[0], xp)  # every model pads alike: frame_padding
    assert frame_padding() == (m, info.pad_mode)


def test_a_side_too_short_to_reflect_is_replicated():
    x = torch.rand(1, 3, 2, 9)  # 2 rows: a pad of 2 cannot reflect
    xp, size = pad_to_multiple(x, 4, "reflect")
    assert xp.shape[-2:] == (4, 12) and size == (2, 9)
    assert torch.equal(xp, F.pad(x, (0, 3, 0, 2), mode="replicate"))
    xr, _ = pad_to_multiple(torch.rand(1, 3, 5, 9), 4, "replicate")
    assert torch.equal(xr[..., 5:, :9], xr[..., 4:5, :9].expand(-1, -1, 3, -1))
    with pytest.raises(ValueError, match="pad mode must be one of reflect, replicate"):
        pad_to_multiple(x, 4, "constant")


@torch.no_grad()
def test_the_declared_multiples_are_needed():
    """deraindrop fails off its input multiple; the others run at any size, but their border
    outputs differ from the padded frame's, so the pad multiple is part of their outputs."""
    torch.manual_seed(0)
    x = torch.rand(1, 3, 30, 33)
    with pytest.raises(
        ValueError, match=r"DeRaindrop needs H and W multiples of 4, got \(30, 33\)"
    ):
        build("deraindrop").eval()(x)
    for name in ("prenet", "rescan", "ours33"):
        net = build(name).eval()
        for p in net.parameters():  # ours untrained is the identity: give it some function
            p.add_(torch.randn_like(p) * 0.05)
        xp, size = pad_for(name, x)
        padded = crop_back(net(xp), size)
        assert net(x).shape == x.shape
        assert (net(x) - padded).abs().max() > 1e-3, name


@torch.no_grad()
def test_table5_enhancer_outputs_are_padded_as_enhance_eval_pads():
    """paper.tasks.enhance_images: each frame reflect-padded to 4 and cropped back (as enhance
    eval); at the paper's sizes (multiples of 32, as the edge replication to 32 it had) no
    padding happens at all, so those outputs are the model's own."""
    from paper.tasks import enhance_images

    torch.manual_seed(0)
    net = build("ours33").eval()
    for p in net.parameters():
        p.add_(torch.randn_like(p) * 0.05)
    base = [{"degraded": torch.rand(3, 30, 33)}, {"degraded": torch.rand(3, 32, 64)}]
    odd, round_ = enhance_images(net, base, [0, 1], "none", "cpu")
    x = base[0]["degraded"][None]
    ref = net(F.pad(x, (0, 3, 0, 2), mode="reflect"))[0, :, :30, :33].clamp(0, 1)
    assert odd.shape == (3, 30, 33) and round_.shape == (3, 32, 64)
    assert (odd - ref).abs().max() < 1e-5
    assert (round_ - net(base[1]["degraded"][None])[0].clamp(0, 1)).abs().max() < 1e-5


def test_a_run_without_lr_trains_at_the_models_registered_lr(monkeypatch, shards, tmp_path):
    """TrainConfig's lr and ``enhance train``'s --lr default to ``ModelInfo.default_lr``: change
    the registered fact and both follow it; a given lr still wins."""
    import json

    from click.testing import CliRunner

    from enhance.cli import main
    from enhance.engine.config import TrainConfig
    from enhance.models import registry
    from tests.conftest import TINY_ARGS

    info = dataclasses.replace(model_info("ours33"), default_lr=3e-4)
    monkeypatch.setitem(registry._INFO, "ours33", info)
    assert TrainConfig(shards="s", model="ours33").lr == 3e-4
    assert TrainConfig(shards="s", model="ours33", lr=5e-5).lr == 5e-5
    run = tmp_path / "run"
    args = ["train", str(shards), "--model", "ours33", *TINY_ARGS, "--crop", "16"]
    args += ["--batch-size", "2", "--max-steps", "1", "--quiet", "--out", str(run)]
    res = CliRunner().invoke(main, args)
    assert res.exit_code == 0, res.output
    assert json.loads((run / "config.json").read_text())["lr"] == 3e-4
