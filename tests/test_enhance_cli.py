"""CLI smoke: enhance train / eval / cost / export, and python -m enhance."""

from __future__ import annotations

import json
import subprocess
import sys

import torch
from click.testing import CliRunner

from enhance.cli import main
from tests.conftest import TINY_ARGS as TINY


def test_train_eval_export(demo_shards, tmp_path):
    r = CliRunner()
    run = tmp_path / "run"
    args = ["train", str(demo_shards), "--model", "ours33", *TINY, "--out", str(run)]
    args += ["--crop", "48", "--batch-size", "4", "--max-steps", "3", "--lr", "1e-3", "--quiet"]
    res = r.invoke(main, args)
    assert res.exit_code == 0, res.output
    assert "trained ours33: 3 steps" in res.output
    # which checkpoint holds which step, as the files say
    best = torch.load(run / "best.pt", weights_only=True)["step"]
    assert f"last.pt step 3, best.pt step {best} (mean training loss " in res.output, res.output
    res = r.invoke(main, args)  # same folder again without --resume: a runtime failure
    assert res.exit_code == 1 and res.stderr.startswith("error: ") and "--resume" in res.output
    assert "Traceback" not in res.output
    res = r.invoke(main, [*args[:-3], "--max-steps", "4", "--quiet", "--resume"])
    assert res.exit_code == 0 and "4 steps" in res.output, res.output

    ev = run / "eval-test"  # the default: beside the checkpoint
    res = r.invoke(
        main,
        ["eval", str(demo_shards), "--checkpoint", str(run / "best.pt")]
        + ["--limit", "3", "--save-images", "2", "--quiet"],
    )
    assert res.exit_code == 0, res.output
    assert "bad weather input" in res.output
    assert f"wrote eval.json and eval.md to {ev.resolve()}" in res.output
    doc = json.loads((ev / "eval.json").read_text())
    assert doc["results"][0]["images"] == 3 and doc["model"] == "ours33"
    assert (ev / "eval.md").is_file() and len(list((ev / "images").glob("*.png"))) == 2
    other = tmp_path / "eval"
    res = r.invoke(
        main,
        ["eval", str(demo_shards), "--checkpoint", str(run / "best.pt"), "--out", str(other)]
        + ["--limit", "1", "--split", "train", "--quiet"],
    )
    assert res.exit_code == 0 and f"to {other}" in res.output, res.output
    assert json.loads((other / "eval.json").read_text())["results"][0]["split"] == "train"

    res = r.invoke(
        main,
        ["export", "--checkpoint", str(run / "last.pt"), "--format", "torchscript"]
        + ["--out", str(tmp_path / "m.ts"), "--size", "64x32"],
    )
    assert res.exit_code == 0 and "OK" in res.output, res.output


def test_nan_exit_code(demo_shards, tmp_path):
    res = CliRunner().invoke(
        main,
        ["train", str(demo_shards), "--model", "ours33", *TINY, "--out", str(tmp_path / "r")]
        + ["--crop", "32", "--batch-size", "4", "--max-steps", "6", "--lr", "1e30", "--quiet"],
    )
    assert res.exit_code == 1, res.output  # NonFiniteLoss is a runtime failure
    assert "error: training loss became" in res.stderr and "Traceback" not in res.output


def test_cost():
    r = CliRunner()
    res = r.invoke(main, ["cost", "--model", "prenet", "--format", "json"])
    assert res.exit_code == 0, res.output
    rows = json.loads(res.output)
    assert rows[0]["params"] == 168_963 and round(rows[0]["gmacs"], 2) == 531.51
    res = r.invoke(main, ["cost", "--all"])
    assert res.exit_code == 0 and "| ours71 |" in res.output and "| deraindrop |" in res.output
    res = r.invoke(main, ["cost", "--model", "nope"])
    assert res.exit_code == 2 and "'nope' is not one of" in res.output
    res = r.invoke(main, ["cost", "--model", "prenet", "--size", "64by32"])
    assert res.exit_code == 2 and "WIDTHxHEIGHT" in res.output


def test_python_m_enhance():
    out = subprocess.run(
        [sys.executable, "-m", "enhance", "--help"], capture_output=True, text=True, check=True
    )
    for cmd in ("train", "eval", "cost", "export"):
        assert cmd in out.stdout


def test_train_milestones_in_percent_of_the_steps(demo_shards, tmp_path):
    """``--milestones 50%`` drops the lr at half of the run's --max-steps (4 of 4 batches per
    epoch: within epoch 0); mixed units, or a percent outside (0, 100), exit 2 naming the
    option; a resume may not change the unit."""
    r = CliRunner()
    run = tmp_path / "run"
    args = ["train", str(demo_shards), "--model", "ours33", *TINY, "--out", str(run)]
    args += ["--crop", "32", "--batch-size", "4", "--max-steps", "4", "--lr", "1e-3", "--quiet"]
    res = r.invoke(main, [*args, "--milestones", "50%", "--lr-gamma", "0.5"])
    assert res.exit_code == 0, res.output
    lrs = [float(line.split(",")[4]) for line in (run / "log.csv").read_text().splitlines()[1:]]
    assert lrs == [1e-3, 1e-3, 5e-4, 5e-4], lrs
    res = r.invoke(main, [*args[:-3], "--max-steps", "5", "--milestones", "2", "--resume"])
    assert res.exit_code == 1 and "--milestones '2' (stored: '50%')" in res.output
    for bad in ("30,50%", "0%", "100%", "x%"):
        res = r.invoke(main, [*args, "--out", str(tmp_path / bad), "--milestones", bad])
        assert res.exit_code == 2 and "--milestones" in res.output, (bad, res.output)
