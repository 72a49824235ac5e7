"""Cost counting in the paper's (thop 0.0.31) convention, and Table 4."""

from __future__ import annotations

import pytest
import torch
from torch import nn
from torch.utils.flop_counter import FlopCounterMode

from enhance.cost import TABLE4, count_cost, format_table4, table4_rows
from enhance.models import build


class Tiny(nn.Module):
    def __init__(self):
        super().__init__()
        self.conv = nn.Conv2d(3, 8, 3, padding=1)  # with bias
        self.bn = nn.BatchNorm2d(8)
        self.relu = nn.ReLU()
        self.pw = nn.Conv2d(8, 4, 1, bias=False)
        self.dw = nn.Conv2d(4, 4, 3, padding=1, groups=4, bias=False)
        self.act = nn.LeakyReLU(0.2)

    def forward(self, x):
        x = self.relu(self.bn(self.conv(x)))
        return self.act(self.dw(self.pw(x)))


def test_tiny_net_by_hand():
    w, h = 12, 10
    px = w * h
    expected = (
        px * 8 * (3 * 9 + 1)  # conv 3x3 + bias: per output element Cin*k*k + 1
        + 2 * px * 8  # BatchNorm: 2 per element
        + 0  # ReLU
        + px * 4 * 8  # 1x1, no bias
        + px * 4 * 9  # depthwise 3x3: Cin/groups = 1
        + px * 4  # LeakyReLU: 1 per element
    )
    m = Tiny()
    for dev in ("meta", "cpu"):
        c = count_cost(m, (w, h), device=dev)
        assert c["macs"] == expected
        assert c["flops"] == 2 * expected
        assert c["params"] == 8 * 27 + 8 + 16 + 32 + 36
    assert next(m.parameters()).device.type == "cpu" and m.training  # the model is untouched


def test_repeated_module_counted_per_call():
    conv = nn.Conv2d(3, 3, 1, bias=False)

    class Twice(nn.Module):
        def __init__(self):
            super().__init__()
            self.conv = conv

        def forward(self, x):
            return self.conv(self.conv(x))

    assert count_cost(Twice(), (8, 4))["macs"] == 2 * 32 * 3 * 3


def test_flops_are_twice_macs_per_flop_counter():
    # bias-free convs (standard, depthwise, dilated) and a linear: flop_counter counts 2 per MAC
    net = nn.Sequential(
        nn.Conv2d(3, 16, 3, padding=1, bias=False),
        nn.Conv2d(16, 16, 3, padding=2, dilation=2, groups=16, bias=False),
        nn.Conv2d(16, 8, 1, bias=False),
        nn.AdaptiveAvgPool2d(1),
        nn.Flatten(),
        nn.Linear(8, 5, bias=False),
    )
    x = torch.rand(1, 3, 16, 24)
    with FlopCounterMode(display=False) as fc, torch.no_grad():
        net(x)
    c = count_cost(net, (24, 16))
    pool = (16 * 24 + 1) * 8  # thop counts the adaptive pool; flop_counter does not
    assert fc.get_total_flops() == c["flops"] - 2 * pool


def test_flops_vs_flop_counter_prenet():
    m = build("prenet").eval()
    x = torch.rand(1, 3, 16, 32)
    with FlopCounterMode(display=False) as fc, torch.no_grad():
        m(x)
    c = count_cost(m, (32, 16))
    # only the conv biases (1 per output element, ~0.3% here) separate the two
    assert 1.0 < c["flops"] / fc.get_total_flops() < 1.005


def test_macs_scale_with_area():
    m = build("ours71")
    small = count_cost(m, (256, 128))["macs"]
    assert count_cost(m, (1024, 512))["macs"] == 16 * small


@pytest.mark.parametrize("name", ["prenet", "rescan", "deraindrop"])
def test_table4_baselines_reproduced(name):
    c = count_cost(build(name))  # 1 x 3 x 512 x 1024 on the meta device
    assert round(c["macs"] / 1e9, 2) == TABLE4[name]["gmacs"]
    # Table 4's params are loose to 0.01 M (PReNet's 168,963 is printed 0.16, RESCAN's 149,823 0.15)
    assert abs(c["params"] / 1e6 - TABLE4[name]["mparams"]) < 0.01


@pytest.mark.parametrize("name", ["ours71", "ours33"])
def test_table4_ours_within_10_percent(name):
    c = count_cost(build(name))  # per single recursive stage, as in Table 4
    assert abs(c["macs"] / 1e9 / TABLE4[name]["gmacs"] - 1) < 0.10
    full = count_cost(build(name), paper_convention=False)  # all 3 stages
    assert full["macs"] == 3 * c["macs"]


def test_format_table4():
    rows = table4_rows()
    assert [r["model"] for r in rows] == list(TABLE4)
    md = format_table4(rows)
    lines = md.splitlines()
    assert lines[2].startswith("| model | params") and len(lines) == 4 + len(TABLE4)
    assert "| prenet | 168,963 |" in md
    prenet = next(r for r in rows if r["model"] == "prenet")
    assert prenet["gflops"] == 2 * prenet["gmacs"]


@pytest.mark.parametrize("name", TABLE4)
def test_meta_device_count_equals_real_forward(name):
    m = build(name)
    assert count_cost(m, (64, 32), device="cpu") == count_cost(m, (64, 32))
