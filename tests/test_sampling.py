import numpy as np
import pytest

from weathergen.camera import kitti_like
from weathergen.datasets.demo import DemoDataset
from weathergen.effects.compose import FrameRenderer, render_variant
from weathergen.sampling import (
    PARAMS_DTYPE,
    SamplingConfig,
    frame_seed,
    from_row,
    sample_variants,
    to_row,
)

CAMERA = kitti_like(1024, 512)


def test_paper_protocol_is_two_rain_by_one_drop_layer_by_two_haze():
    vps = sample_variants(SamplingConfig(), 42, CAMERA)
    assert [v.variant for v in vps] == [0, 1, 2, 3]
    assert {(v.rain.preset, v.haze_draw) for v in vps} == {
        ("light", 0),
        ("light", 1),
        ("heavy", 0),
        ("heavy", 1),
    }
    assert len({v.drops for v in vps}) == 1  # one drop layer for all four
    assert len({v.haze for v in vps}) == 2 and len({v.rain for v in vps}) == 2
    cfg = SamplingConfig()
    for v in vps:
        lo, hi = cfg.light_rain_mm_h if v.rain.preset == "light" else cfg.heavy_rain_mm_h
        assert lo <= v.rain.rate_mm_h <= hi
        assert cfg.beta_per_m[0] <= v.haze.beta <= cfg.beta_per_m[1]
        assert all(0.6 <= a <= 1.0 for a in v.haze.airlight)


@pytest.mark.parametrize("protocol", ["haze", "rain", "drops", "all"])
def test_single_effect_protocols(protocol):
    vps = sample_variants(SamplingConfig(protocol=protocol, n_variants=3), 7, CAMERA)
    assert len(vps) == 3
    for v in vps:
        assert (v.haze is not None) == (protocol in ("haze", "all"))
        assert (v.rain is not None) == (protocol in ("rain", "all"))
        assert (v.drops is not None) == (protocol in ("drops", "all"))


def test_seeds_depend_on_split_and_index_only():
    assert frame_seed(0, "train", 5) == frame_seed(0, "train", 5)
    assert len({frame_seed(0, "train", i) for i in range(100)}) == 100
    assert frame_seed(0, "train", 5) != frame_seed(0, "test", 5) != frame_seed(1, "train", 5)


def test_row_round_trip_regenerates_identical_bytes():
    frame = DemoDataset("test", (256, 128), n_frames=1).load(0)
    vps = sample_variants(SamplingConfig(), frame_seed(3, "test", 0), frame.camera)
    renderer = FrameRenderer(frame.image, frame.depth, frame.camera)
    for vp in vps:
        img, stats = renderer.render(vp)
        row = to_row(vp, 0, stats["n_streaks"])
        assert row.dtype == PARAMS_DTYPE
        back = from_row(row)
        assert back == vp
        np.testing.assert_array_equal(
            render_variant(frame.image, frame.depth, frame.camera, back), img
        )


def test_config_validation_and_json_round_trip():
    with pytest.raises(ValueError, match="protocol"):
        SamplingConfig(protocol="snow")
    with pytest.raises(ValueError, match="beta_per_m"):
        SamplingConfig(beta_per_m=(0.05, 0.01))
    cfg = SamplingConfig(protocol="rain", n_variants=2)
    assert SamplingConfig.from_json(cfg.to_json()) == cfg
