"""``enhance train --online``: training on weather rendered on the fly from the shards' clean
frames + depth (enhance.data.OnlinePairDataset over weathergen.transforms.OnlineWeather)."""

from __future__ import annotations

import csv
import json

import numpy as np
import pytest
import torch
from click.testing import CliRunner

from enhance.cli import main as enhance_main
from enhance.data import OnlinePairDataset, PairDataset
from enhance.engine import load_checkpoint
from enhance.train import train
from tests.conftest import TINY_ARGS, tiny_config

pytestmark = pytest.mark.usefixtures("one_thread")


def _losses(run) -> list[str]:
    return [r["loss"] for r in csv.DictReader(open(run / "log.csv"))]


def test_online_pairs_are_fresh_each_epoch_and_fixed_per_key(demo_shards):
    ds = OnlinePairDataset(demo_shards, "train", crop=48, flip=True, seed=2)
    stored = PairDataset(demo_shards, "train", crop=48, flip=True, seed=2)
    assert len(ds) == len(stored) == 16
    a, b = ds[(1, 3)], ds[(1, 3)]
    assert a[0].shape == (3, 48, 48) and torch.equal(a[0], b[0]) and torch.equal(a[1], b[1])
    # the same crop / flips as the stored pairs get (same clean frame, same window)
    assert torch.equal(a[1], stored[(1, 3)][1])
    # but new weather, and new again in the next epoch
    assert not torch.equal(a[0], stored[(1, 3)][0])
    full = OnlinePairDataset(demo_shards, "train", seed=2)
    assert not torch.equal(full[(0, 3)][0], full[(1, 3)][0])
    assert torch.equal(full[(0, 3)][1], full[(1, 3)][1])


def test_online_training_runs_and_is_reproducible(demo_shards, tmp_path):
    cfg = dict(max_steps=6, online=True, crop=32, batch_size=4, lr=2e-3)
    one = train(tiny_config(demo_shards, tmp_path / "a", **cfg))
    two = train(tiny_config(demo_shards, tmp_path / "b", **cfg))
    assert one["steps"] == two["steps"] == 6
    la, lb = _losses(tmp_path / "a"), _losses(tmp_path / "b")
    assert la == lb and len(la) == 6 and all(np.isfinite(float(x)) for x in la)
    stored = json.loads((tmp_path / "a" / "config.json").read_text())
    assert stored["online"] is True and stored["train_samples"] == 16
    # the stored pairs are another run: the losses differ from the online run's
    plain = train(tiny_config(demo_shards, tmp_path / "c", **{**cfg, "online": False}))
    assert plain["steps"] == 6 and _losses(tmp_path / "c") != la


def test_online_resume_equals_uninterrupted(demo_shards, tmp_path):
    """Killed at step 2 of epoch 0 (4 batches per epoch), resumed to 6 (into epoch 1, new
    weather) with the pairs rendered in a DataLoader worker: the same losses and parameters as
    a run straight to 6 in the main process."""
    base = dict(online=True, crop=32, batch_size=4, lr=2e-3)
    train(tiny_config(demo_shards, tmp_path / "full", max_steps=6, **base))
    train(tiny_config(demo_shards, tmp_path / "part", max_steps=2, **base))
    resumed = tiny_config(demo_shards, tmp_path / "part", max_steps=6, workers=1, **base)
    summary = train(resumed, resume=True)  # rendered in a DataLoader worker now
    assert summary["steps"] == 6
    assert _losses(tmp_path / "full") == _losses(tmp_path / "part")
    a = load_checkpoint(tmp_path / "full" / "last.pt")["model"]
    b = load_checkpoint(tmp_path / "part" / "last.pt")["model"]
    for k in a:
        assert torch.equal(a[k], b[k]), k


def test_cli_online_flag(demo_shards, tmp_path):
    out = tmp_path / "run"
    args = ["train", str(demo_shards), "--model", "ours33", *TINY_ARGS, "--online"]
    args += ["--crop", "32", "--batch-size", "4", "--max-steps", "2", "--quiet"]
    res = CliRunner().invoke(enhance_main, [*args, "--out", str(out), "--threads", "1"])
    assert res.exit_code == 0, res.output
    assert json.loads((out / "config.json").read_text())["online"] is True
    # a resume that drops --online is the stored run (online); one of a plain run refuses it
    plain = tmp_path / "plain"
    args_plain = [a for a in args if a != "--online"]
    res = CliRunner().invoke(enhance_main, [*args_plain, "--out", str(plain), "--threads", "1"])
    assert res.exit_code == 0, res.output
    res = CliRunner().invoke(
        enhance_main, [*args, "--out", str(plain), "--resume", "--max-steps", "3"]
    )
    assert res.exit_code != 0 and "--online True (stored: False)" in res.output
    res = CliRunner().invoke(enhance_main, [*args, "--task", "lane", "--out", str(tmp_path / "t")])
    assert res.exit_code == 2 and "--online" in res.output
