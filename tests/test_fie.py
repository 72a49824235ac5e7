"""FIE (fixed random projection) and the task-driven objective: gradients, freezing, training."""

from __future__ import annotations

import io
import math

import pytest
import torch

from enhance.engine import Hook, TrainConfig, fit
from enhance.fie import FIE, FeatureIdentityLoss
from enhance.losses import charbonnier
from enhance.models import build
from enhance.objectives import TaskDrivenObjective, feature_channels
from enhance.tasks import TaskShardDataset, build_task, collate
from enhance.tasks.evaluate import evaluate_task

pytestmark = pytest.mark.usefixtures("one_thread")


def test_fie_projection_fixed_across_steps_and_checkpoints():
    torch.manual_seed(0)
    fie = FIE(32, seed=5)
    x = torch.randn(2, 32, 16, 32)
    z = fie(x)
    assert z.shape == (2, 128)
    torch.testing.assert_close(z.norm(dim=1), torch.ones(2))
    (d,) = fie.projections()
    assert d == 8 * 2 * 4  # 3 stride-2 convs: 16 x 32 -> 2 x 4, 8 channels
    p0 = fie.projections()[d].clone()
    assert all(not n.startswith("proj_") for n, _ in fie.named_parameters())
    opt = torch.optim.Adam(fie.parameters(), lr=1e-2)
    target = torch.randn(2, 128)
    for _ in range(3):
        loss = ((fie(x) - target) ** 2).sum()
        opt.zero_grad()
        loss.backward()
        opt.step()
    assert torch.equal(fie.projections()[d], p0)  # not learned
    assert fie.convs[0].weight.grad is not None  # the CNN is
    # a second input size gets its own (lazily created) projection
    fie(torch.randn(1, 32, 32, 64))
    assert sorted(fie.projections()) == [d, 8 * 4 * 8]
    # saved in the state dict and identical after reloading into a fresh module
    buf = io.BytesIO()
    torch.save(fie.state_dict(), buf)
    buf.seek(0)
    sd = torch.load(buf, weights_only=True)
    assert f"proj_{d}" in sd
    fresh = FIE(32, seed=123)  # even a different seed: the checkpoint's matrices win
    fresh.load_state_dict(sd)
    assert torch.equal(fresh.projections()[d], p0)
    torch.testing.assert_close(fresh(x), fie(x))
    # seeded: the same matrix in a new module without any checkpoint
    assert torch.equal(FIE(32, seed=5).make_projection(d), p0)
    assert not torch.equal(FIE(32, seed=6).make_projection(d), p0)


def test_feature_identity_loss_two_branches():
    fi = FeatureIdentityLoss(32, 16)
    f_en = torch.randn(2, 32, 16, 32, requires_grad=True)
    f_ht = torch.randn(2, 16, 8, 8, requires_grad=True)
    loss = fi(f_en, f_ht)
    a, b = (e.detach().double() for e in fi.embed(f_en, f_ht))
    torch.testing.assert_close(a.norm(dim=1), torch.ones(2, dtype=torch.float64))  # hypersphere
    torch.testing.assert_close(b.norm(dim=1), torch.ones(2, dtype=torch.float64))
    # L_FI = |n(a) - n(b)|^2 = 2 - 2 cos(a, b), the batch mean
    expected = (2.0 - 2.0 * (a * b).sum(1)).mean()
    assert float(loss.detach()) == pytest.approx(float(expected), rel=1e-5)
    loss.backward()
    assert f_en.grad is not None and f_ht.grad is not None
    assert fi.fie_en.convs[0].weight.grad is not None and fi.fie_ht.convs[0].weight.grad is not None
    a, b = fi.embed(f_en, f_en[:, :16])
    assert a.shape == b.shape == (2, 128)


def test_gradients_reach_enhancer_and_fie_not_task(shards):
    torch.manual_seed(0)
    enh = build("ours33", stages=1)
    assert feature_channels(enh) == 32
    task = build_task("lane", hidden=32)
    obj = TaskDrivenObjective(enh, task)
    assert obj.alpha == 0.01  # the paper's lane alpha
    assert obj.beta == 0.01  # the documented default (the paper gives none)
    assert TaskDrivenObjective(enh, build_task("lane", hidden=32), use_fie=False).fie is None
    obj.train()
    assert enh.training and not task.network.training  # frozen net stays in eval mode
    ds = TaskShardDataset(shards, task, "train", limit=2)
    batch = collate([ds[0], ds[1]])
    terms = obj(batch)
    assert set(terms) >= {"total", "recovery", "task", "fi"}
    expected = terms["recovery"] + obj.alpha * terms["task"] + obj.beta * terms["fi"]
    torch.testing.assert_close(terms["total"], expected)
    torch.testing.assert_close(
        terms["recovery"], charbonnier(enh(batch["degraded"]), batch["clean"])
    )
    terms["total"].backward()
    assert all(p.grad is not None for p in enh.parameters())
    assert all(p.grad is not None for p in obj.fie.parameters())
    assert all(p.grad is None for p in task.network.parameters())
    ids = {id(p) for p in obj.trainable_parameters()}
    assert ids == {id(p) for p in enh.parameters()} | {id(p) for p in obj.fie.parameters()}
    assert not ids & {id(p) for p in task.network.parameters()}
    # the task-loss gradient alone reaches the enhancer through the frozen task net: its zero-
    # initialised output conv at once, the layers behind it once that conv is non-zero
    enh.zero_grad()
    obj(batch)["task"].backward()
    assert enh.stage.head.weight.grad.abs().sum() > 0
    torch.nn.init.normal_(enh.stage.head.weight, std=0.05)
    enh.zero_grad()
    obj(batch)["task"].backward()
    assert enh.stage.conv1[0].weight.grad.abs().sum() > 0


def test_task_driven_steps_bring_the_task_metric_toward_clean(shards, tmp_path):
    """The frozen (here untrained) task network's depth metrics on enhanced degraded images
    move toward its metrics on the clean images: an enhancer trained to recover the clean
    frame must close the gap (measured: by ~35 % in 3 steps at lr 1e-2, on every metric).  A
    metric that merely changes, or gets worse, fails."""
    torch.manual_seed(0)
    task = build_task("depth")
    enh = build("ours33", stages=1)
    test = TaskShardDataset(shards, task, "test", limit=2)
    clean = evaluate_task(task, test, input="clean")
    before = evaluate_task(task, test, enhancer=enh)
    task_state = {k: v.clone() for k, v in task.state_dict().items()}
    obj = TaskDrivenObjective(enh, task, beta=0.01)
    assert obj.alpha == 0.05
    train = TaskShardDataset(shards, task, "train", limit=4)
    cfg = TrainConfig(
        str(shards),
        model="ours33",
        model_kwargs={"stages": 1},
        out=str(tmp_path / "run"),
        batch_size=2,
        max_steps=3,
        lr=1e-2,
        progress=False,
    )
    fie_proj = {}

    class FirstProjections(Hook):  # the FIE's projections are drawn at its first forward
        def after_step(self, run, record):
            if record["step"] == 1:
                fie = run.objective.fie
                fie_proj.update({k: v.clone() for k, v in fie.state_dict().items() if "proj_" in k})

    # the engine's loop, as `enhance train --task`
    summary = fit(cfg, obj, train, collate_fn=collate, hooks=[FirstProjections()])
    assert fie_proj
    assert summary["steps"] == 3 and math.isfinite(summary["final_loss"])
    after = evaluate_task(task, test, enhancer=enh)
    for key in ("rmse", "abs_rel", "rmse_log"):
        gap_before, gap_after = abs(before[key] - clean[key]), abs(after[key] - clean[key])
        assert gap_after < 0.85 * gap_before, (key, gap_before, gap_after)
    for k, v in task.state_dict().items():  # the frozen task net did not move
        assert torch.equal(v, task_state[k]), k
    for k, v in obj.fie.state_dict().items():
        if "proj_" in k:
            assert torch.equal(v, fie_proj[k])


def _boxes(shards, root) -> dict:
    """VOC boxes (one car) for the first train frames of ``shards``, by source path."""
    from enhance.tasks import BoxLabelIndex
    from enhance.tasks.boxes import write_voc_xml

    plain = TaskShardDataset(shards, build_task("lane", hidden=32), "train")
    for i in plain.indices[:4]:
        src = plain.source(i)
        (root / src).parent.mkdir(parents=True, exist_ok=True)
        write_voc_xml(
            (root / src).with_suffix(".xml"), src, (64, 32), [("car", (10, 8, 40, 30), False)]
        )
    return {"boxes": BoxLabelIndex(root)}


@pytest.mark.parametrize("name", ["lane", "depth", "detection"])
def test_task_driven_micro_batches_give_the_whole_batch_step(shards, tmp_path, name):
    """The memory plan's micro-batches of a task-driven step: 3 frames as (2, 1), weighted by
    their share of the frames, give the whole batch's loss and gradients (PReNet: no
    BatchNorm, whose statistics are per micro-batch by design; FIE on), every label cut
    along the frames; the label-free probe computes through the task network too."""
    from enhance.engine.microbatch import accumulate
    from enhance.engine.runtime import Runtime

    torch.manual_seed(0)
    task = build_task(name, **({"fpn_channels": 32} if name == "detection" else {}))
    labels = _boxes(shards, tmp_path) if name == "detection" else {}
    ds = TaskShardDataset(shards, task, "train", limit=3, **labels)
    batch = collate([ds[i] for i in range(3)])
    results = []
    for size in (3, 2):
        torch.manual_seed(1)
        obj = TaskDrivenObjective(build("prenet", iterations=2), task, beta=0.1).train()
        chunks = obj.split_batch(batch, size)
        assert [obj.batch_len(c) for c in chunks] == ([3] if size == 3 else [2, 1])
        value, _ = accumulate(
            chunks,
            lambda b, o=obj: (o(b)["total"], {}),
            lambda loss: loss.backward(),
            obj.batch_len,
            obj,
        )
        results.append((value, [p.grad.clone() for p in obj.trainable_parameters()]))
    (whole, g_whole), (micro, g_micro) = results
    assert micro == pytest.approx(whole, rel=1e-5)
    for a, b in zip(g_whole, g_micro, strict=True):
        assert (a - b).abs().max() <= 1e-3 * a.abs().max().clamp_min(1e-12)
    probe = obj.probe_batch(batch, 32, 32)
    assert set(probe) == {"degraded", "clean"} and probe["degraded"].shape == (1, 3, 32, 32)
    obj.zero_grad()
    obj.probe_loss(probe, Runtime(torch.device("cpu"), None, False, 0)).backward()
    assert all(p.grad is not None for p in obj.enhancer.parameters())
    assert all(p.grad is None for p in task.network.parameters())  # frozen
