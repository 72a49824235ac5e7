"""Training: the loss goes down, resume is exact, NaN stops, checkpoints load weights-only."""

from __future__ import annotations

import csv
import json

import numpy as np
import pytest
import torch

from enhance import train as train_mod
from enhance.data import EpochSampler, PairDataset, epoch_order
from enhance.engine import NonFiniteLoss, load_checkpoint, lr_at
from enhance.losses import charbonnier, get_loss, loss_deraindrop
from enhance.models import build
from enhance.train import TrainConfig, train
from tests.conftest import TINY, tiny_config

pytestmark = pytest.mark.usefixtures("one_thread")


def _cfg(shards, out, **kw) -> TrainConfig:
    return tiny_config(
        shards, out, **{"crop": 48, "channels_last": True, "lr": 2e-3, "epochs": 50, **kw}
    )


def test_dataset_crops_flips_deterministic(demo_shards):
    ds = PairDataset(demo_shards, "train", crop=48, flip=True, seed=3)
    a, b = ds[(2, 5)], ds[(2, 5)]
    assert a[0].shape == (3, 48, 48) and a[0].dtype == torch.float32
    assert torch.equal(a[0], b[0]) and torch.equal(a[1], b[1])
    assert 0 <= float(a[0].min()) and float(a[0].max()) <= 1
    full = PairDataset(demo_shards, "test")
    assert full[0][0].shape == (3, 64, 128)
    order = [k for _, k in EpochSampler(len(ds), 3, 1, batch_size=2, start_batch=2)]
    assert order == list(epoch_order(len(ds), 3, 1)[4:])
    assert sorted(epoch_order(16, 3, 1)) == list(range(16))
    assert list(epoch_order(16, 3, 1)) != list(epoch_order(16, 3, 2))


def test_lr_schedule_paper_defaults():
    cfg = TrainConfig(shards="x")
    assert (cfg.lr, cfg.batch_size, cfg.epochs, cfg.milestones) == (1e-4, 8, 100, (30, 50, 80))
    assert lr_at(cfg, 0) == pytest.approx(1e-4) and lr_at(cfg, 29) == pytest.approx(1e-4)
    assert lr_at(cfg, 30) == pytest.approx(2e-5)
    assert lr_at(cfg, 50) == pytest.approx(4e-6)
    assert lr_at(cfg, 99) == pytest.approx(8e-7)


def test_lr_schedule_percent_of_the_runs_steps():
    cfg = TrainConfig(shards="x", lr=1e-3, milestones=(70, 90), milestone_unit="percent")
    lrs = [lr_at(cfg, 0, step, 10) for step in range(10)]
    assert lrs == pytest.approx([1e-3] * 7 + [2e-4] * 2 + [4e-5])
    # the same fractions of a longer run; the epoch is ignored
    assert lr_at(cfg, 99, 139, 200) == pytest.approx(1e-3)
    assert lr_at(cfg, 0, 140, 200) == pytest.approx(2e-4)
    with pytest.raises(ValueError, match="total_steps"):
        lr_at(cfg, 0, 3)
    with pytest.raises(ValueError, match="milestone_unit"):
        lr_at(TrainConfig(shards="x", milestone_unit="epochs"), 0)


def test_training_applies_the_percent_schedule_step_by_step(demo_shards, tmp_path):
    """Milestones at 70 / 90% of a 10-step run (4 batches per epoch): the lr drops within an
    epoch, at steps 8 and 10, not at the epoch starts (steps 1, 5, 9)."""
    cfg = _cfg(
        demo_shards, tmp_path / "run", max_steps=10, milestones=(70, 90), milestone_unit="percent"
    )
    train(cfg)
    rows = list(csv.DictReader(open(tmp_path / "run" / "log.csv")))
    assert [float(r["lr"]) for r in rows] == pytest.approx([2e-3] * 7 + [4e-4] * 2 + [8e-5])
    stored = TrainConfig.from_json((tmp_path / "run" / "config.json").read_text())
    assert (stored.milestones, stored.milestone_unit) == ((70, 90), "percent")


def test_charbonnier_formula():
    x, y = torch.zeros(1, 3, 4, 4), torch.full((1, 3, 4, 4), 0.1)
    assert float(charbonnier(x, y)) == pytest.approx(np.sqrt(0.01 + 5e-3**2), rel=1e-6)
    assert float(charbonnier(x, x)) == pytest.approx(5e-3, rel=1e-6)


def _by_hand_ssim(a, b):
    from skimage.metrics import structural_similarity

    return np.mean(
        [
            structural_similarity(
                x.transpose(1, 2, 0),
                y.transpose(1, 2, 0),
                channel_axis=-1,
                gaussian_weights=True,
                sigma=1.5,
                use_sample_covariance=False,
                data_range=1.0,
            )
            for x, y in zip(a, b, strict=True)
        ]
    )


def test_losses_against_formulas_on_tiny_tensors():
    """Each loss on a hand-made output against its formula computed here with numpy (and
    scikit-image's SSIM for PReNet's -SSIM)."""
    from types import SimpleNamespace

    g = torch.Generator().manual_seed(3)
    clean = torch.rand(2, 3, 16, 16, generator=g)
    deg = (clean + 0.15 * torch.rand(2, 3, 16, 16, generator=g)).clamp(0, 1)
    stages = [(clean + k * 0.05 * torch.randn(2, 3, 16, 16, generator=g)) for k in (3, 2, 1)]
    c, s = clean.double().numpy(), [x.double().numpy() for x in stages]
    out = SimpleNamespace(image=stages[-1], stage_outputs=stages)
    eps = 5e-3

    def charb(x):
        return np.mean(np.sqrt((x - c) ** 2 + eps**2))

    def value(name):
        return float(get_loss(name)(out, deg, clean)[0])

    assert value("charbonnier") == pytest.approx(charb(s[-1]), rel=1e-5)
    assert value("charbonnier_stages") == pytest.approx(np.mean([charb(x) for x in s]), rel=1e-5)
    assert value("mse") == pytest.approx(np.mean((s[-1] - c) ** 2), rel=1e-5)
    rescan = sum(np.mean((x - c) ** 2) for x in s)  # summed over the stages, not averaged
    assert value("rescan_mse") == pytest.approx(rescan, rel=1e-5)
    sk = _by_hand_ssim(np.clip(s[-1], 0, 1), c)
    clipped = SimpleNamespace(image=stages[-1].clamp(0, 1), stage_outputs=stages)
    assert float(get_loss("neg_ssim")(clipped, deg, clean)[0]) == pytest.approx(-sk, abs=1e-4)
    assert -1 < -sk < -0.2

    # DeRaindrop: L_ATT = sum_t 0.8^(T - t) MSE(A_t, M), M = max_c |deg - clean| > 30 / 255;
    # L_M = 0.6 MSE(S_1/4, T_1/4) + 0.8 MSE(S_1/2, T_1/2) + 1.0 MSE(O, T), T area-averaged
    maps = [torch.rand(2, 1, 16, 16, generator=g) for _ in range(4)]
    f1, f2 = torch.rand(2, 3, 4, 4, generator=g), torch.rand(2, 3, 8, 8, generator=g)
    dd = SimpleNamespace(image=stages[-1], attention_maps=maps, frame1=f1, frame2=f2)
    mask = (np.abs(deg.double().numpy() - c).max(1, keepdims=True) > 30 / 255).astype(float)
    assert 0.1 < mask.mean() < 0.9
    att = sum(
        0.8 ** (3 - t) * np.mean((a.double().numpy() - mask) ** 2) for t, a in enumerate(maps)
    )

    def area(x, k):
        n, ch, h, w = x.shape
        return x.reshape(n, ch, h // k, k, w // k, k).mean((3, 5))

    ms = 0.6 * np.mean((f1.double().numpy() - area(c, 4)) ** 2)
    ms += 0.8 * np.mean((f2.double().numpy() - area(c, 2)) ** 2)
    ms += np.mean((s[-1] - c) ** 2)
    total, parts = get_loss("deraindrop")(dd, deg, clean)
    assert parts["att"] == pytest.approx(att, rel=1e-5)
    assert parts["multiscale"] == pytest.approx(ms, rel=1e-5)
    assert float(total) == pytest.approx(att + ms, rel=1e-5)


def test_model_losses_run_and_backprop():
    torch.manual_seed(0)
    x = torch.rand(2, 3, 16, 16)
    y = torch.rand(2, 3, 16, 16)
    small = {
        "prenet": {"iterations": 2},
        "rescan": {"stages": 2},
        "deraindrop": {"iterations": 1},
    }
    for name, loss in (("prenet", "neg_ssim"), ("rescan", "rescan_mse"), ("deraindrop", None)):
        m = build(name, **small[name])
        out = m.forward_features(x)
        fn = loss_deraindrop if loss is None else get_loss(loss)
        value, parts = fn(out, x, y)
        value.backward()
        assert torch.isfinite(value) and parts
        stages = [o.detach().double().numpy() for o in out.stage_outputs]
        if name == "prenet":  # -SSIM of the final output (scikit-image)
            assert value.item() == pytest.approx(-_by_hand_ssim(stages[-1], y.numpy()), abs=1e-4)
        elif name == "rescan":  # MSE summed over the stage images
            want = sum(np.mean((s - y.double().numpy()) ** 2) for s in stages)
            assert value.item() == pytest.approx(want, rel=1e-5)
        assert any(p.grad is not None for p in m.parameters())


def test_training_lowers_loss_and_writes_run(demo_shards, tmp_path):
    summary = train(_cfg(demo_shards, tmp_path / "run", max_steps=16, val_samples=2))
    rows = list(csv.DictReader(open(tmp_path / "run" / "log.csv")))
    losses = [float(r["loss"]) for r in rows]
    assert len(losses) == 16 and summary["steps"] == 16
    assert np.mean(losses[-4:]) < 0.7 * np.mean(losses[:4])
    run = tmp_path / "run"
    for name in ("config.json", "log.json", "loss.png", "last.pt", "best.pt"):
        assert (run / name).is_file(), name
    cfg = json.loads((run / "config.json").read_text())
    assert cfg["resolved_loss"] == "charbonnier" and cfg["batches_per_epoch"] == 4
    log = json.loads((run / "log.json").read_text())
    assert len(log["epochs"]) == 4 and log["stopped"] == "max_steps"
    assert all(np.isfinite(e["val_psnr"]) and 0 < e["val_ssim"] <= 1 for e in log["epochs"])
    ck = torch.load(run / "last.pt", weights_only=True)  # tensors and primitives only
    assert ck["step"] == 16 and ck["epoch"] == 4 and json.loads(ck["config"])["model"] == "ours33"
    assert not list(run.glob(".*tmp*"))  # atomic writes leave no temporaries


def test_resume_equals_uninterrupted(demo_shards, tmp_path):
    full = _cfg(demo_shards, tmp_path / "full", max_steps=5)
    train(full)
    part = _cfg(demo_shards, tmp_path / "part", max_steps=2)
    train(part)  # "killed" at step 2, mid epoch 0 (4 batches per epoch)
    with pytest.raises(FileExistsError):
        train(part)
    resumed = _cfg(demo_shards, tmp_path / "part", max_steps=5, workers=2)
    summary = train(resumed, resume=True)
    assert summary["steps"] == 5
    a = load_checkpoint(tmp_path / "full" / "last.pt")
    b = load_checkpoint(tmp_path / "part" / "last.pt")
    assert a["model"].keys() == b["model"].keys()
    for k in a["model"]:
        assert torch.equal(a["model"][k], b["model"][k]), k
    sa, sb = a["optimizer"]["state"], b["optimizer"]["state"]
    for k in sa:
        assert torch.equal(sa[k]["exp_avg"], sb[k]["exp_avg"])
    la = [r["loss"] for r in csv.DictReader(open(tmp_path / "full" / "log.csv"))]
    lb = [r["loss"] for r in csv.DictReader(open(tmp_path / "part" / "log.csv"))]
    assert la == lb and len(la) == 5


def test_nan_loss_stops_with_message(demo_shards, tmp_path, monkeypatch):
    def nan_loss(out, deg, clean):
        return out.image.float().mean() * float("nan"), {}

    monkeypatch.setattr("enhance.objectives.get_loss", lambda name: nan_loss)
    with pytest.raises(NonFiniteLoss, match=r"loss became nan at step 1 .*--lr"):
        train(_cfg(demo_shards, tmp_path / "nan", max_steps=3))
    assert not (tmp_path / "nan" / "last.pt").exists()


def _scores(shards, run_dir) -> tuple[dict, dict]:
    from enhance.evaluate import evaluate_checkpoint

    doc = evaluate_checkpoint(shards, run_dir / "last.pt", progress=False, limit=8)
    res = doc["results"][0]
    return res["model"], res["identity"]


def test_trained_ours_enhances_its_input(demo_shards, tmp_path):
    """The default ours net (a correction per stage from a zero-initialised head) starts as the
    identity, so a short run at the paper's lr (1e-4) must end at or above the bad-weather input
    on the held-out test frames (PSNR and SSIM), BatchNorm in eval mode with moved statistics.
    Table 1 read strictly (Conv11 emits the image from PyTorch's default init) scores far below
    the input after the same steps: the fault the default fixes, and proof this can fail."""
    kw = dict(model_kwargs={**TINY, "stages": 2}, lr=1e-4, max_steps=24, crop=32)
    train(_cfg(demo_shards, tmp_path / "ours", **kw))
    model, identity = _scores(demo_shards, tmp_path / "ours")
    assert model["psnr"] > identity["psnr"] and model["ssim"] >= identity["ssim"], (model, identity)
    kw["model_kwargs"] = {**kw["model_kwargs"], "residual": False}
    train(_cfg(demo_shards, tmp_path / "strict", **kw))
    strict, _ = _scores(demo_shards, tmp_path / "strict")
    assert strict["psnr"] < identity["psnr"] - 3, (strict, identity)


def test_best_pt_scores_the_steps_after_the_last_epoch_end(shards, tmp_path):
    """A run (or --resume) that stops between epoch ends left best.pt at the last epoch end's
    step while last.pt went on: the summary and best.pt now name the same step, the run's end
    scored once like an epoch end (4 batches an epoch here; lr 1e-2 makes the loss fall)."""
    from tests.conftest import tiny_config

    cfg = tiny_config(shards, tmp_path / "run", lr=1e-2, max_steps=2)
    first = train_mod.train(cfg)
    best = torch.load(tmp_path / "run" / "best.pt", weights_only=True)
    assert first["best_step"] == best["step"] == 2 and first["epochs_done"] == 0
    cfg = tiny_config(shards, tmp_path / "run", lr=1e-2, max_steps=6)
    later = train_mod.train(cfg, resume=True)
    best = torch.load(tmp_path / "run" / "best.pt", weights_only=True)
    last = torch.load(tmp_path / "run" / "last.pt", weights_only=True)
    assert later["epochs_done"] == 1 and last["step"] == 6
    # epoch 0 (steps 1-4) ended at step 4; steps 5-6, of lower loss, were scored at the end
    assert later["best_step"] == best["step"] == 6, (later["best_step"], best["step"])
    assert later["best_by"] == "mean training loss"
    assert later["best_metric"] == pytest.approx(best["best_metric"])
