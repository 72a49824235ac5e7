"""PSNR / SSIM agree with scikit-image; the evaluation scores what it says it scores."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from skimage.metrics import peak_signal_noise_ratio, structural_similarity
from torch import nn

from enhance.data import PairDataset
from enhance.evaluate import evaluate_model, format_markdown
from enhance.metrics import PSNR_CAP, psnr, psnr_ssim, ssim


def _pairs(seed: int = 7, h: int = 48, w: int = 64):
    rng = np.random.default_rng(seed)
    base = rng.integers(0, 256, (h, w, 3), dtype=np.uint8)
    yy, xx = np.mgrid[:h, :w]
    smooth = np.stack([(xx * 4) % 256, (yy * 5) % 256, (xx + yy) * 2 % 256], -1).astype(np.uint8)
    noisy = np.clip(smooth + rng.normal(0, 12, smooth.shape), 0, 255).astype(np.uint8)
    dark = (smooth * 0.6).astype(np.uint8)
    return [(smooth, noisy), (smooth, dark), (base, smooth), (noisy, base)]


def _sk_ssim(a, b):
    return structural_similarity(
        a,
        b,
        channel_axis=-1,
        gaussian_weights=True,
        sigma=1.5,
        use_sample_covariance=False,
        data_range=255,
    )


@pytest.mark.parametrize("k", range(4))
def test_ssim_psnr_agree_with_skimage(k):
    a, b = _pairs()[k]
    p, s = psnr_ssim(a, b)
    assert s == pytest.approx(_sk_ssim(a, b), abs=1e-4)
    assert p == pytest.approx(peak_signal_noise_ratio(a, b, data_range=255), abs=1e-6)


def test_batch_and_tensor_inputs():
    pairs = _pairs()
    a = torch.from_numpy(np.stack([p[0] for p in pairs])).permute(0, 3, 1, 2)
    b = torch.from_numpy(np.stack([p[1] for p in pairs])).permute(0, 3, 1, 2)
    got = ssim(a, b)
    want = [_sk_ssim(x, y) for x, y in pairs]
    assert got.shape == (4,)
    np.testing.assert_allclose(got.numpy(), want, atol=1e-4)
    img = pairs[0][0]
    assert float(psnr(img, img)[0]) == PSNR_CAP
    assert float(ssim(img, img)[0]) == pytest.approx(1.0, abs=1e-9)


class Halfway(nn.Module):
    """A fixed 'enhancer': the mean of the input and a constant grey."""

    def forward(self, x):
        return 0.5 * x + 0.25


def test_evaluate_scores_against_skimage(demo_shards, tmp_path):
    res = evaluate_model(Halfway(), demo_shards, "test", save_images=2, image_dir=tmp_path)
    data = PairDataset(demo_shards, "test")
    sk_model, sk_id, sk_psnr, sk_id_psnr, hand_psnr = [], [], [], [], []
    for i in range(len(data)):
        deg, clean = data.shards.pair(i)
        out = np.clip(np.round((0.5 * deg / 255.0 + 0.25) * 255), 0, 255).astype(np.uint8)
        sk_model.append(_sk_ssim(out, clean))
        sk_id.append(_sk_ssim(deg, clean))
        sk_psnr.append(peak_signal_noise_ratio(clean, out, data_range=255))
        sk_id_psnr.append(peak_signal_noise_ratio(clean, deg, data_range=255))
        mse = np.mean((out.astype(np.float64) - clean.astype(np.float64)) ** 2)
        hand_psnr.append(10 * np.log10(255.0**2 / mse))
    assert res["images"] == len(data)
    assert res["model"]["ssim"] == pytest.approx(np.mean(sk_model), abs=1e-4)
    assert res["identity"]["ssim"] == pytest.approx(np.mean(sk_id), abs=1e-4)
    # PSNR of the output against the clean image (not the degraded one), per image and on average
    assert res["model"]["psnr"] == pytest.approx(np.mean(sk_psnr), abs=1e-6)
    assert res["model"]["psnr"] == pytest.approx(np.mean(hand_psnr), abs=1e-6)
    assert res["identity"]["psnr"] == pytest.approx(np.mean(sk_id_psnr), abs=1e-6)
    assert [r["psnr"] for r in res["per_image"]] == pytest.approx(sk_psnr, abs=1e-6)
    assert abs(np.mean(sk_psnr) - np.mean(sk_id_psnr)) > 0.5  # the two are told apart
    assert res["size"] == [128, 64]
    assert len(list(tmp_path.glob("*.png"))) == 2
    md = format_markdown([res])
    assert "bad weather input" in md and "| demo | test |" in md
    json.dumps(res)  # serialisable


def test_psnr_of_a_known_pair_by_hand():
    """MSE by hand: 0 vs 10 everywhere is an MSE of 100; a quarter of the pixels off by 20 in one
    channel of three is an MSE of 400 / 12."""
    a = np.zeros((16, 16, 3), np.uint8)
    assert float(psnr(a, a + 10)[0]) == pytest.approx(10 * np.log10(255**2 / 100), abs=1e-9)
    b = a.copy()
    b[:8, :8, 1] = 20
    assert float(psnr(a, b)[0]) == pytest.approx(10 * np.log10(255**2 * 12 / 400), abs=1e-9)
    assert float(psnr(a, a + 10)[0]) == pytest.approx(28.1308, abs=1e-4)


def test_evaluate_leaves_a_training_model_in_training_mode(demo_shards):
    """The evaluation runs in eval mode and hands the model back in the mode it was given."""
    seen = []

    class Recorder(Halfway):
        def forward(self, x):
            seen.append(self.training)
            return super().forward(x)

    model = Recorder().train()
    evaluate_model(model, demo_shards, "test", limit=1, progress=False)
    assert seen == [False] and model.training
    model.eval()
    evaluate_model(model, demo_shards, "test", limit=1, progress=False)
    assert not model.training
