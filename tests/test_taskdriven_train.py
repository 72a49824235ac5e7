"""``enhance train --task``: the task-driven harness (checkpoints, FIE state, resume, frozen task
net) and the task commands attached to the main CLI."""

from __future__ import annotations

import hashlib
import json

import pytest
import torch
from click.testing import CliRunner

from enhance.cli import main
from enhance.engine.checkpoint import load_enhancer
from enhance.fie import FIE
from enhance.objectives import FIE_KEY, TaskDrivenObjective
from enhance.tasks import TaskShardDataset, build_task, load_task, save_task
from enhance.tasks.boxes import write_voc_xml
from enhance.tasks.detection import DetectionTask
from enhance.tasks.lane import LaneTask
from tests.conftest import TINY_ARGS as TINY

pytestmark = pytest.mark.usefixtures("one_thread")


@pytest.fixture(scope="module")
def depth_ckpt(tmp_path_factory):
    torch.manual_seed(0)
    path = tmp_path_factory.mktemp("task") / "depth.pt"
    save_task(build_task("depth"), path)
    return path


def _train(shards, depth_ckpt, out, steps, *extra):
    args = ["train", str(shards), "--model", "ours33", *TINY, "--out", str(out)]
    args += ["--task", "depth", "--task-checkpoint", str(depth_ckpt), "--batch-size", "2"]
    args += ["--max-steps", str(steps), "--lr", "1e-3", "--quiet", *extra]
    return CliRunner().invoke(main, args)


def _sha(path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def test_train_task_depth_checkpoint_eval_resume(shards, depth_ckpt, tmp_path, monkeypatch):
    import enhance.tasks.base as tbase

    loaded = []
    real_load = tbase.load_task

    def spy(*a, **k):
        task = real_load(*a, **k)
        loaded.append(task)
        return task

    monkeypatch.setattr(tbase, "load_task", spy)
    before = {k: v.clone() for k, v in load_task(depth_ckpt, "depth").state_dict().items()}
    sha = _sha(depth_ckpt)

    run = tmp_path / "run"
    res = _train(shards, depth_ckpt, run, 2)
    assert res.exit_code == 0, res.output
    assert "trained ours33: 2 steps" in res.output and "L_HT(depth)" in res.output
    for name in ("last.pt", "best.pt", "config.json", "log.csv", "log.json", "loss.png"):
        assert (run / name).is_file(), name
    conf = json.loads((run / "config.json").read_text())
    assert conf["task"]["task"] == "depth" and conf["task"]["resolved_alpha"] == 0.05
    assert conf["task"]["beta"] == 0.01 and conf["task"]["use_fie"] is True  # no --beta: 0.01
    assert "+ 0.01 L_FI" in res.output

    # the frozen task network did not move (weights and BatchNorm buffers), nor its file
    (task,) = loaded
    assert all(not p.requires_grad for p in task.network.parameters())
    for k, v in task.state_dict().items():
        assert torch.equal(v.cpu(), before[k]), k
    assert _sha(depth_ckpt) == sha

    # weights-only checkpoint, readable by load_enhancer and enhance eval
    ck = torch.load(run / "last.pt", map_location="cpu", weights_only=True)
    assert ck["step"] == 2 and json.loads(ck["config"])["task"]["task"] == "depth"
    enh, name = load_enhancer(run / "last.pt")
    assert name == "ours33"
    for k, v in enh.state_dict().items():
        assert torch.equal(v, ck["model"][k]), k
    ev = CliRunner().invoke(
        main,
        ["eval", str(shards), "--checkpoint", str(run / "best.pt"), "--out", str(tmp_path / "ev")]
        + ["--limit", "2", "--quiet"],
    )
    assert ev.exit_code == 0, ev.output
    assert "bad weather input" in ev.output

    # the FIE state: the fixed projections in the checkpoint are the seeded matrices a fresh
    # FIE draws in memory, and a fresh objective loading the state holds exactly them
    fie_sd = ck[FIE_KEY]
    proj = {k: v for k, v in fie_sd.items() if ".proj_" in k}
    assert sorted(k.split(".")[0] for k in proj) == ["fie_en", "fie_ht"]
    for k, v in proj.items():
        branch, buf = k.split(".")
        d = int(buf[len("proj_") :])
        seed = 0 if branch == "fie_en" else 1
        assert torch.equal(v, FIE(1, seed=seed).make_projection(d)), k
    obj = TaskDrivenObjective(enh, load_task(depth_ckpt, "depth"))
    obj.fie.load_state_dict(fie_sd)
    for k, v in obj.fie.state_dict().items():
        assert torch.equal(v, fie_sd[k]), k

    # resume continues from step 2 and matches an uninterrupted 3-step run exactly
    res = _train(shards, depth_ckpt, run, 3, "--resume")
    assert res.exit_code == 0, res.output
    assert "3 steps" in res.output
    ck3 = torch.load(run / "last.pt", map_location="cpu", weights_only=True)
    assert ck3["step"] == 3
    for k, v in proj.items():
        assert torch.equal(ck3[FIE_KEY][k], v), k  # fixed across steps and checkpoints
    straight = tmp_path / "straight"
    res = _train(shards, depth_ckpt, straight, 3)
    assert res.exit_code == 0, res.output
    ref = torch.load(straight / "last.pt", map_location="cpu", weights_only=True)
    for key in ("model", FIE_KEY):
        for k, v in ref[key].items():
            assert torch.equal(ck3[key][k], v), (key, k)
    # resuming without --task picks the stored task options up
    res = CliRunner().invoke(
        main,
        ["train", str(shards), "--model", "ours33", *TINY, "--out", str(run)]
        + ["--batch-size", "2", "--max-steps", "4", "--quiet", "--resume"],
    )
    assert res.exit_code == 0 and "4 steps" in res.output and "L_HT(depth)" in res.output, (
        res.output
    )


def _resume_without_task(shards, run, steps):
    """``enhance train --resume`` of ``run`` given none of the --task options."""
    args = ["train", str(shards), "--model", "ours33", *TINY, "--out", str(run), "--quiet"]
    return CliRunner().invoke(main, [*args, "--max-steps", str(steps), "--resume"])


def test_resume_without_task_reads_the_checkpoint_once_and_trains_the_stored_task(
    shards, depth_ckpt, tmp_path
):
    """The task lives in the run's stored configuration, so ``--resume`` alone continues a
    task-driven run, and the CLI never opens the checkpoint itself: with a damaged last.pt the
    fall-back to last.prev.pt is reported once (by the run), not once per reader."""
    run = tmp_path / "run"
    assert _train(shards, depth_ckpt, run, 2, "--save-every", "1").exit_code == 0
    (run / "last.pt").write_bytes(b"truncated")
    with pytest.warns(RuntimeWarning, match="previous checkpoint") as caught:
        res = _resume_without_task(shards, run, 3)
    assert res.exit_code == 0, res.output
    assert "3 steps" in res.output and "L_HT(depth)" in res.output, res.output
    falls_back = [w for w in caught if "previous checkpoint" in str(w.message)]
    assert len(falls_back) == 1, [str(w.message) for w in caught]
    conf = json.loads((run / "config.json").read_text())
    assert conf["task"]["task"] == "depth" and conf["resumed_from"] == "last.prev.pt"
    # a typed --task other than the stored one is refused, naming both
    res = _train(shards, depth_ckpt, run, 4, "--resume", "--task", "lane")
    assert res.exit_code == 1 and "--task 'lane' (stored: 'depth')" in res.output, res.output


def test_a_checkpoint_with_the_old_task_config_key_resumes(shards, depth_ckpt, tmp_path):
    """Checkpoints written before TrainConfig.task kept the task under ``task_config`` (and
    none in their stored configuration): they resume as the task-driven runs they are."""
    from enhance.engine.checkpoint import checkpoint_digest, save_checkpoint

    run = tmp_path / "run"
    assert _train(shards, depth_ckpt, run, 2).exit_code == 0
    for name in ("last.pt", "last.prev.pt"):
        if not (run / name).is_file():
            continue
        ck = torch.load(run / name, map_location="cpu", weights_only=True)
        config = json.loads(ck["config"])
        ck["task_config"] = json.dumps(config.pop("task"), sort_keys=True)
        del ck["objective"]  # older still: only task_config said task-driven
        ck["config"] = json.dumps(config, sort_keys=True)
        ck["sha256"] = checkpoint_digest(ck)
        save_checkpoint(ck, run / name, keep_previous=False)
    res = _resume_without_task(shards, run, 3)
    assert res.exit_code == 0, res.output
    assert "3 steps" in res.output and "L_HT(depth)" in res.output, res.output
    ck = torch.load(run / "last.pt", map_location="cpu", weights_only=True)
    assert json.loads(ck["config"])["task"]["task"] == "depth" and FIE_KEY in ck


def test_lane_no_fie_and_usage_errors(shards, tmp_path):
    torch.manual_seed(0)
    lane = tmp_path / "lane.pt"
    save_task(build_task("lane", hidden=32), lane)
    run = tmp_path / "lane_run"
    args = ["train", str(shards), "--model", "ours33", *TINY, "--out", str(run), "--quiet"]
    args += ["--task", "lane", "--task-checkpoint", str(lane), "--no-fie", "--batch-size", "2"]
    res = CliRunner().invoke(main, [*args, "--max-steps", "1", "--alpha", "0.5"])
    assert res.exit_code == 0, res.output
    assert "no FIE" in res.output and "0.5 L_HT(lane)" in res.output
    ck = torch.load(run / "last.pt", map_location="cpu", weights_only=True)
    assert FIE_KEY not in ck and json.loads(ck["config"])["task"]["use_fie"] is False
    load_enhancer(run / "last.pt")
    # --task needs a task checkpoint; the task options need --task
    res = CliRunner().invoke(main, ["train", str(shards), "--task", "depth", "--out", "x"])
    assert res.exit_code == 2 and "--task-checkpoint" in res.output
    res = CliRunner().invoke(main, ["train", str(shards), "--no-fie", "--out", "x"])
    assert res.exit_code == 2 and "need --task" in res.output
    # lane windows keep the full width: --crop 24 trains on 24 x 64 windows of the 64 x 32
    # frames; a crop taller than the frames is refused before the first step
    seen = []
    real = LaneTask.loss

    def spy(self, outputs, batch):
        seen.append((tuple(batch["clean"].shape[-2:]), batch["lanes"].shape[-1]))
        return real(self, outputs, batch)

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(LaneTask, "loss", spy)
        res = CliRunner().invoke(
            main, [*args, "--out", str(tmp_path / "c24"), "--crop", "24", "--max-steps", "1"]
        )
    assert res.exit_code == 0 and "1 steps" in res.output, res.output
    assert set(seen) == {((24, 64), 56)}  # every one of the head's 56 rows still there
    res = CliRunner().invoke(
        main, [*args, "--out", str(tmp_path / "c40"), "--crop", "40", "--max-steps", "1"]
    )
    assert res.exit_code == 1 and "larger than the 32x64 frames" in res.output, res.output
    assert not (tmp_path / "c40" / "last.pt").exists()


def test_task_driven_training_on_crops_validates_on_full_frames(
    shards, depth_ckpt, tmp_path, monkeypatch
):
    import enhance.taskdriven as td

    trained, validated = [], []
    real_loss, real_eval = TaskDrivenObjective.training_loss, td.evaluate_task

    def loss_spy(self, batch, runtime):
        trained.append(tuple(batch["clean"].shape[-2:]) + tuple(batch["depth_gt"].shape[-2:]))
        return real_loss(self, batch, runtime)

    def eval_spy(task, data, **kw):
        validated.append(tuple(data[0]["clean"].shape[-2:]))
        return real_eval(task, data, **kw)

    monkeypatch.setattr(TaskDrivenObjective, "training_loss", loss_spy)
    monkeypatch.setattr(td, "evaluate_task", eval_spy)
    # 8 steps of 2 = the 16 train pairs: one epoch, then its validation
    res = _train(shards, depth_ckpt, tmp_path / "run", 8, "--crop", "32", "--val-samples", "2")
    assert res.exit_code == 0, res.output
    assert "trained ours33: 8 steps" in res.output
    assert set(trained) == {(32, 32, 32, 32)}  # images and depth maps cut together
    assert validated == [(32, 64)]  # the full frames
    conf = json.loads((tmp_path / "run" / "config.json").read_text())
    assert conf["crop"] == 32


def test_task_commands_on_main_cli(tmp_path):
    ys = list(range(10, 60, 10))
    gt = [
        {"raw_file": "a.jpg", "lanes": [[100] * 5, [300] * 5], "h_samples": ys},
        {"raw_file": "b.jpg", "lanes": [[100] * 5, [300] * 5], "h_samples": ys},
    ]
    pred = [
        {"raw_file": "a.jpg", "lanes": [[100] * 5, [300] * 5], "run_time": 10},
        {"raw_file": "b.jpg", "lanes": [[100] * 5], "run_time": 10},
    ]
    (tmp_path / "gt.json").write_text("".join(json.dumps(r) + "\n" for r in gt))
    (tmp_path / "pred.json").write_text("".join(json.dumps(r) + "\n" for r in pred))
    res = CliRunner().invoke(
        main, ["lane-eval", str(tmp_path / "pred.json"), str(tmp_path / "gt.json")]
    )
    assert res.exit_code == 0, res.output
    assert res.stdout.split() == ["Accuracy", "0.750000", "FP", "0.000000", "FN", "0.250000"]
    for cmd in ("pretrain-task", "eval-task", "lane-eval"):
        assert cmd in main.commands


def test_detection_trains_on_crops_with_its_boxes(shards, tmp_path, monkeypatch):
    torch.manual_seed(0)
    det = tmp_path / "det.pt"
    save_task(build_task("detection", fpn_channels=32), det)
    boxes = tmp_path / "boxes"
    plain = TaskShardDataset(shards, build_task("depth"), "train")
    for i in plain.indices:
        src = plain.source(i)
        (boxes / src).parent.mkdir(parents=True, exist_ok=True)
        write_voc_xml(
            (boxes / src).with_suffix(".xml"), src, (64, 32), [("car", (10, 8, 40, 30), False)]
        )
    seen = []
    real = DetectionTask.loss

    def spy(self, outputs, batch):
        seen.extend(t["boxes"].reshape(-1, 4) for t in batch["boxes"])
        return real(self, outputs, batch)

    monkeypatch.setattr(DetectionTask, "loss", spy)
    res = CliRunner().invoke(
        main,
        ["train", str(shards), "--model", "ours33", *TINY, "--out", str(tmp_path / "run")]
        + ["--task", "detection", "--task-checkpoint", str(det), "--boxes", str(boxes)]
        + ["--crop", "24", "--batch-size", "2", "--max-steps", "2", "--quiet"],
    )
    assert res.exit_code == 0 and "2 steps" in res.output, res.output
    # the 30 x 22 px box never fits a 24 x 24 window: each one trained on is clipped into it
    kept = torch.cat(seen)
    assert len(seen) == 4 and len(kept) > 0
    assert torch.all((kept >= 0) & (kept <= 24))
    assert torch.all(kept[:, 2:] - kept[:, :2] >= 1)
