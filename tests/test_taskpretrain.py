"""``enhance pretrain-task`` as a run of the training engine (``enhance.taskpretrain``): exact
resume, the run folder, and its task.pt where ``--task-checkpoint`` takes one."""

from __future__ import annotations

import json

import pytest
import torch
from click.testing import CliRunner

from enhance.cli import main
from enhance.taskpretrain import pretrain_config
from enhance.tasks import load_task
from enhance.train import train

pytestmark = pytest.mark.usefixtures("one_thread")

LANE = ["--task", "lane", "--task-kwargs", '{"hidden": 32}']


def _pretrain(shards, out, *extra):
    args = ["pretrain-task", str(shards), *LANE, "--out", str(out), "--steps", "5"]
    return CliRunner().invoke(main, [*args, "--batch-size", "2", "--eval-limit", "1", *extra])


def test_pretrain_task_resumes_to_the_weights_of_an_uninterrupted_run(shards, tmp_path):
    """5 steps over 2 epochs (4 clean frames, batch 2), cosine schedule: stopped after its
    first step and continued with --resume, the run ends with the very weights, BatchNorm
    statistics and step losses of the run that was never stopped."""
    straight = tmp_path / "straight"
    res = _pretrain(shards, straight)
    assert res.exit_code == 0, res.output
    assert "step     0  loss" in res.output and "step     4  loss" in res.output
    assert f"wrote {straight / 'task.pt'}" in res.output
    for name in ("last.pt", "best.pt", "config.json", "log.csv", "loss.png", "metrics.json"):
        assert (straight / name).is_file(), name
    log = json.loads((straight / "log.json").read_text())
    assert log["n_clean_frames"] == 4 and log["steps"] == 5 and len(log["log"]) == 2
    # a task-driven --resume of the pre-training run is refused before any step
    args = ["train", str(shards), "--out", str(straight), "--resume", *LANE]
    res = CliRunner().invoke(main, [*args, "--task-checkpoint", str(straight / "task.pt")])
    assert res.exit_code == 1, res.output
    assert "--task 'lane' (stored: 'lane (pretrain-task)')" in res.output, res.output

    cut = tmp_path / "cut"
    cfg = pretrain_config(
        str(shards), "lane", str(cut), 5, 2, task_kwargs={"hidden": 32}, progress=False
    )
    cfg.max_time = 1e-9  # stops after the step that reaches it: the first
    first = train(cfg)
    assert first["steps"] == 1 and first["stopped"] == "max_time"
    res = _pretrain(shards, cut, "--quiet", "--resume")
    assert res.exit_code == 0, res.output
    assert "  loss " not in res.output  # --quiet: no step lines
    a, b = (load_task(d / "task.pt") for d in (straight, cut))
    assert a.kwargs == b.kwargs and a.kwargs["hidden"] == 32
    for k, v in a.state_dict().items():
        assert torch.equal(v, b.state_dict()[k]), k
    rows = [json.loads((d / "log.json").read_text())["log"] for d in (straight, cut)]
    assert [r["loss"] for r in rows[0]] == [r["loss"] for r in rows[1]]
    conf = json.loads((cut / "config.json").read_text())
    assert conf["objective"] == "task-pretrain" and conf["resumed_from"] == "last.pt"
    # the run folder holds a run: a second start without --resume is refused
    res = _pretrain(shards, cut)
    assert res.exit_code == 1 and "--resume" in res.output, res.output


@pytest.mark.slow
def test_pretrain_task_under_ddp_computes_the_single_process_steps(shards, tmp_path):
    """--nproc 2: each process takes half of every global batch, BatchNorm over the whole
    batch: the first step's loss is the single process's up to float rounding, and the last
    (step 5) close to it (Adam turns the rounding of near-zero gradients into steps of lr:
    measured 5e-4 relative)."""
    losses = []
    for n in ("1", "2"):
        out = tmp_path / f"x{n}"
        res = _pretrain(shards, out, "--quiet", "--nproc", n, "--threads", "1")
        assert res.exit_code == 0, res.output
        assert json.loads((out / "config.json").read_text())["world_size"] == int(n)
        load_task(out / "task.pt", "lane")
        losses.append([r["loss"] for r in json.loads((out / "log.json").read_text())["log"]])
    assert losses[0][0] == pytest.approx(losses[1][0], rel=1e-5)
    assert losses[0][-1] == pytest.approx(losses[1][-1], rel=1e-2)
