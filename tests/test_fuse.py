"""enhance.inference.fuse: BatchNorm folding and fused convolutions equal the eval-mode model."""

from __future__ import annotations

import pytest
import torch
from torch import nn

from enhance.inference.fuse import (
    ConcatConv2d,
    FusedConv2d,
    count_fused,
    deploy,
    folded_conv_params,
)
from enhance.models import build

pytestmark = pytest.mark.usefixtures("one_thread")

TINY = {"stages": 2, "n_layers": [4, 2], "growth": [8, 16]}


def _trained_like(model: nn.Module, seed: int = 0) -> nn.Module:
    """BatchNorm statistics and affine terms far from their defaults, a non-zero output head:
    what a trained checkpoint holds (folding a default BN is the identity and proves nothing)."""
    g = torch.Generator().manual_seed(seed)
    for m in model.modules():
        if isinstance(m, nn.BatchNorm2d):
            m.running_mean.copy_(torch.rand(m.num_features, generator=g) - 0.5)
            m.running_var.copy_(0.2 + 2 * torch.rand(m.num_features, generator=g))
            m.weight.data.copy_(0.5 + torch.rand(m.num_features, generator=g))
            m.bias.data.copy_(0.2 * torch.rand(m.num_features, generator=g) - 0.1)
        elif isinstance(m, nn.Conv2d) and m.out_channels == 3:
            m.weight.data.copy_(0.05 * torch.randn(m.weight.shape, generator=g))
    return model.eval()


@pytest.mark.parametrize("memory", [torch.contiguous_format, torch.channels_last])
def test_deploy_ours_equals_eval_model(memory):
    model = _trained_like(build("ours33", **TINY)).to(memory_format=memory)
    fused = deploy(model)
    assert not any(isinstance(m, nn.BatchNorm2d) for m in fused.modules())
    assert count_fused(fused) > 0 and any(isinstance(m, ConcatConv2d) for m in fused.modules())
    x = torch.rand(2, 3, 24, 40).contiguous(memory_format=memory)
    with torch.no_grad():
        ref, got = model(x), fused(x)
    assert (ref - x).abs().max() > 0.05  # the network really changes the image
    assert (got - ref).abs().max() < 1e-5


def test_deploy_leaves_the_original_untouched():
    model = _trained_like(build("ours33", **TINY))
    before = {k: v.clone() for k, v in model.state_dict().items()}
    deploy(model)
    after = model.state_dict()
    assert all(torch.equal(before[k], after[k]) for k in before)
    assert any(isinstance(m, nn.BatchNorm2d) for m in model.modules())


def test_deploy_prenet_fuses_activations():
    model = build("prenet", iterations=2).eval()
    fused = deploy(model)
    acts = {m.act for m in fused.modules() if isinstance(m, FusedConv2d)}
    assert {"relu", "sigmoid", "tanh"} <= acts
    x = torch.rand(1, 3, 20, 28)
    with torch.no_grad():
        assert (fused(x) - model(x)).abs().max() < 1e-5


def test_folded_params_match_conv_then_bn():
    conv = nn.Conv2d(5, 7, 3, padding=1, bias=True)
    bn = _trained_like(nn.Sequential(nn.BatchNorm2d(7)))[0]
    w, b = folded_conv_params(conv, bn)
    x = torch.randn(2, 5, 9, 11)
    with torch.no_grad():
        ref = bn(conv(x))
        got = nn.functional.conv2d(x, w, b, padding=1)
    assert (got - ref).abs().max() < 1e-5


@pytest.mark.parametrize("split", [False, True])
def test_concat_conv_both_paths_equal_cat_then_conv(split):
    conv = nn.Conv2d(12, 6, 1, bias=False)
    bn = _trained_like(nn.Sequential(nn.BatchNorm2d(6)))[0]
    layer = ConcatConv2d(conv, bn, "relu", [4, 3, 5])
    layer.split = split
    parts = [
        torch.randn(1, c, 10, 14).contiguous(memory_format=torch.channels_last) for c in (4, 3, 5)
    ]
    with torch.no_grad():
        ref = torch.relu(bn(conv(torch.cat(parts, 1))))
        got = layer(parts)
    assert (got - ref).abs().max() < 1e-5


def test_deploy_under_bf16_autocast_stays_close():
    model = _trained_like(build("ours33", **TINY)).to(memory_format=torch.channels_last)
    fused = deploy(model)
    x = torch.rand(1, 3, 32, 48).contiguous(memory_format=torch.channels_last)
    with torch.no_grad():
        ref = model(x)
        with torch.autocast("cpu", dtype=torch.bfloat16):
            got = fused(x).float()
    assert (got - ref).abs().max() < 3e-2  # bf16 keeps 8 bits of mantissa


def test_grad_checkpoint_matches_plain_training_step():
    """Activation checkpointing changes memory only: the same loss, gradients and BatchNorm
    running statistics (updated once, not twice, by the recomputation)."""
    x = torch.rand(2, 3, 24, 24)
    y = torch.rand(2, 3, 24, 24)
    results = []
    for ckpt in (False, True):
        torch.manual_seed(0)
        model = build("ours33", grad_checkpoint=ckpt, **TINY).train()
        torch.nn.init.normal_(model.stage.head.weight, std=0.05)
        loss = (model(x) - y).abs().mean()
        loss.backward()
        grads = [p.grad.clone() for p in model.parameters()]
        buffers = [b.clone() for b in model.buffers()]
        results.append((loss.detach(), grads, buffers))
    (l0, g0, b0), (l1, g1, b1) = results
    assert torch.equal(l0, l1)
    assert all((a - b).abs().max() < 1e-6 for a, b in zip(g0, g1, strict=True))
    assert all(torch.equal(a, b) for a, b in zip(b0, b1, strict=True))
