"""The memory plan of a training step (enhance.engine.memplan) and micro-batched steps
(enhance.engine.microbatch): what the planner picks, the error of --no-auto-fit, and that an
accumulated / checkpointed step computes the unconstrained step's loss, gradients and BatchNorm
running statistics (to 1e-5 relative; with BatchNorm exactly so only where every micro-batch has
the whole batch's statistics: micro-batches normalise by their own)."""

import json

import pytest
import torch

from enhance.engine import memplan
from enhance.engine.memplan import LinearPeak, MemoryPlan, StepDoesNotFit, choose_plan
from enhance.engine.microbatch import accumulate, split_batch
from enhance.losses import get_loss
from enhance.models import build
from enhance.objectives import RecoveryObjective
from enhance.train import TrainConfig, train
from tests.conftest import TINY, tiny_config

pytestmark = pytest.mark.usefixtures("one_thread")

GIB = 2**30
PEAKS = {  # bytes per sample px
    False: LinearPeak(0.0, 1000.0),
    True: LinearPeak(0.0, 250.0),
    "layer": LinearPeak(0.0, 150.0),
}


def _choose(budget_gib: float, checkpoint: bool | str | None = False, keep=None) -> MemoryPlan:
    """The plan for 8 samples of 1 Mpx with PEAKS (8 GB whole, 2 GB checkpointed per block,
    1.2 GB per layer)."""
    budget = (budget_gib * GIB, "test")
    return choose_plan(PEAKS.__getitem__, 8, 2**20, 0.0, budget, checkpoint, keep)


def test_choose_plan_prefers_the_step_as_configured_then_checkpointing_then_micro_batches():
    assert (_choose(10).micro_batches, _choose(10).checkpoint) == (1, False)
    assert (_choose(4).micro_batches, _choose(4).checkpoint) == (1, True)
    plan = _choose(1.2)  # checkpointed: 0.29 GB a sample with the margin, 4 fit
    assert (plan.micro_batch, plan.micro_batches, plan.checkpoint) == (4, 2, True)
    no_ckpt = _choose(4, checkpoint=None)  # a model without checkpointing: micro-batches only
    assert (no_ckpt.micro_batch, no_ckpt.micro_batches, no_ckpt.checkpoint) == (3, 3, False)
    layer = _choose(1.6)  # per block 2.3 GB, per layer 1.45 GB: the whole batch, exact
    assert (layer.micro_batches, layer.level, layer.per_layer) == (1, "layer", True)
    assert "per block and per layer" in layer.line("8 x 1024x1024")
    assert _choose(1.6, checkpoint=True).level == "layer"  # from per block, finer still
    alone = _choose(0.2)  # per block one sample is 0.29 GB, per layer 0.17 GB
    assert (alone.micro_batch, alone.micro_batches, alone.level) == (1, 8, "layer")
    with pytest.raises(StepDoesNotFit, match="even alone"):
        _choose(0.1)


def test_a_resume_keeps_the_micro_batches_it_trained_with_where_they_fit():
    """The same computation as before the resume (BatchNorm groups included), not the fastest."""
    kept = _choose(10, keep=4)
    assert (kept.micro_batch, kept.checkpoint) == (4, False)
    assert (_choose(1.2, keep=4).micro_batch, _choose(1.2, keep=4).checkpoint) == (4, True)
    assert _choose(0.6, keep=4).micro_batch == 2  # no longer fits: planned again


def _sums(model: torch.nn.Module, chunks: list, loss_fn):
    """(loss, gradients, buffers) of one step over ``chunks`` (accumulated when several)."""
    for p in model.parameters():
        p.grad = None

    def forward(batch):
        x, y = batch
        return loss_fn(model.forward_features(x), x, y)

    value, _ = accumulate(chunks, forward, lambda loss: loss.backward(), lambda b: len(b[0]), model)
    grads = [p.grad.clone() for p in model.parameters()]
    return value, grads, [b.clone() for b in model.buffers()]


def _assert_same(a, b, tol: float = 1e-5):
    (la, ga, ba), (lb, gb, bb) = a, b
    assert abs(la - lb) <= tol * abs(la)
    for x, y in zip(ga + ba, gb + bb, strict=True):
        scale = x.float().abs().max().clamp_min(1e-12)
        assert (x.float() - y.float()).abs().max() <= tol * scale


def _step_results(name: str, kw: dict, batch, micro: int, whole_kw: dict | None = None):
    """The step on the whole batch (model built with ``whole_kw`` or ``kw``) and in
    micro-batches of ``micro`` (model built with ``kw``), from the same initial weights."""
    out = []
    for args, size in ((whole_kw or kw, len(batch[0])), (kw, micro)):
        torch.manual_seed(0)
        model = build(name, **args).train()
        if hasattr(model, "stage"):
            torch.nn.init.normal_(model.stage.head.weight, std=0.05)  # a non-zero gradient
        loss_fn = get_loss("charbonnier")
        out.append(_sums(model, split_batch(batch, size), loss_fn))
    return out


def test_micro_batches_give_the_whole_batch_gradient_without_batchnorm():
    """PReNet (no BatchNorm): 3 unequal micro-batches (2, 2, 1) = the batch of 5."""
    torch.manual_seed(1)
    batch = (torch.rand(5, 3, 16, 16), torch.rand(5, 3, 16, 16))
    whole, micro = _step_results("prenet", {"iterations": 2}, batch, 2)
    _assert_same(whole, micro)


def test_checkpointed_micro_batches_give_the_whole_batch_step_with_batchnorm():
    """ours33 with BatchNorm, checkpointed in 2 micro-batches against the plain unsplit step:
    the batch is (a, b, a, b), so each micro-batch (a, b) has the whole batch's statistics and
    the step must match in loss, gradients and running statistics (these combine the
    micro-batches' counts: averaging their running values would be off by ~1 / (2 x 16^2))."""
    torch.manual_seed(1)
    half = (torch.rand(2, 3, 16, 16), torch.rand(2, 3, 16, 16))
    batch = tuple(torch.cat([t, t]) for t in half)
    whole, micro = _step_results(
        "ours33",
        {**TINY, "grad_checkpoint": True},
        batch,
        2,
        whole_kw={**TINY, "grad_checkpoint": False},
    )
    _assert_same(whole, micro)


@pytest.mark.parametrize("level", [True, "layer"])
def test_checkpointing_per_block_or_layer_gives_the_plain_step(level):
    """ours33 checkpointed per block, or per block and per harmonic layer (nested), on the
    whole batch: the plain step's loss, gradients and BatchNorm running statistics (each
    recomputation runs its BatchNorms with momentum 0, so they are updated once)."""
    torch.manual_seed(2)
    batch = (torch.rand(3, 3, 16, 16), torch.rand(3, 3, 16, 16))
    whole, ckpt = _step_results(
        "ours33",
        {**TINY, "grad_checkpoint": level},
        batch,
        3,
        whole_kw={**TINY, "grad_checkpoint": False},
    )
    _assert_same(whole, ckpt)


def test_checkpointing_per_layer_recomputes_the_layers():
    """The per-layer form really recomputes each layer inside the block's recomputation: the
    backward starts every harmonic layer once more than per block does (counted as each
    layer's forward starts: a recomputation stops once it has what backward needs)."""
    net = build("ours33", **TINY).train()
    calls = []
    for block in net.stage.blocks:
        for layer in block.layers:
            layer.register_forward_pre_hook(lambda *a: calls.append(1))
    x = torch.rand(1, 3, 16, 16)
    counts = {}
    for level in (True, "layer"):
        net.grad_checkpoint = level
        calls.clear()
        net(x).mean().backward()
        counts[level] = len(calls)
    n_layers = sum(len(b.layers) for b in net.stage.blocks) * net.stages
    assert counts[True] == 2 * n_layers  # forward + the block's recomputation
    assert counts["layer"] == 3 * n_layers  # + each layer's own recomputation
    with pytest.raises(ValueError, match="grad_checkpoint must be"):
        net.grad_checkpoint = "stage"


def _fixed_plan(monkeypatch, micro_batch: int):
    """Make every run's plan ``micro_batch`` samples a micro-batch, without a probe."""

    def plan(objective, batch, runtime, budget_gb, auto_fit, share=1, keep=None):
        n = objective.batch_len(batch)
        return MemoryPlan(n, min(micro_batch, n), False, 1.0, 2.0, "test")

    monkeypatch.setattr("enhance.engine.loop.plan_training_step", plan)


def _params(run_dir) -> list[torch.Tensor]:
    return list(torch.load(run_dir / "last.pt", weights_only=True)["model"].values())


def test_resumed_run_replans_and_continues_the_same_training(shards, tmp_path, monkeypatch):
    """Step 1 whole, step 2 resumed in micro-batches of 1 = two whole steps (PReNet: no
    BatchNorm, so to float rounding); config.json records each invocation's plan."""
    kw = dict(model="prenet", model_kwargs={"iterations": 2}, crop=16, batch_size=3)
    ref = train(tiny_config(shards, tmp_path / "ref", max_steps=2, **kw))
    first = train(tiny_config(shards, tmp_path / "run", max_steps=1, **kw))
    _fixed_plan(monkeypatch, 1)
    sizes = []
    loss = RecoveryObjective.training_loss

    def recorded(self, batch, runtime):
        sizes.append(len(batch[0]))
        return loss(self, batch, runtime)

    monkeypatch.setattr(RecoveryObjective, "training_loss", recorded)
    resumed = train(tiny_config(shards, tmp_path / "run", max_steps=2, **kw), resume=True)
    assert (first["steps"], resumed["steps"], ref["steps"]) == (1, 2, 2)
    assert sizes == [1, 1, 1]  # the resumed step ran in the plan's micro-batches
    for a, b in zip(_params(tmp_path / "ref"), _params(tmp_path / "run"), strict=True):
        assert (a - b).abs().max() <= 1e-5 * a.abs().max().clamp_min(1e-12)
    plan = json.loads((tmp_path / "run" / "config.json").read_text())["memory_plan"]
    assert (plan["micro_batch"], plan["micro_batches"]) == (1, 3)
    # what the next resume keeps where it fits; a whole-batch plan stores none
    assert torch.load(tmp_path / "run" / "last.pt", weights_only=True)["micro_batch"] == 1
    assert "micro_batch" not in torch.load(tmp_path / "ref" / "last.pt", weights_only=True)


def test_no_auto_fit_names_the_estimate_and_the_options_that_fit(shards, tmp_path, monkeypatch):
    """A step over --memory-budget with auto fit off is an error before any step."""
    monkeypatch.setattr(memplan, "probe_peak", lambda *a: LinearPeak(0.0, 2**20))  # 1 MiB a px
    monkeypatch.setattr(memplan, "rss_bytes", lambda: 0)
    cfg = tiny_config(shards, tmp_path / "r", memory_budget=3.0, auto_fit=False)  # 4 x 32^2 px
    with pytest.raises(StepDoesNotFit) as err:
        train(cfg)
    text = str(err.value)
    for part in ("~4.6 GiB", "budget of 3.0 GiB", "--batch-size 2", "--crop 16", "--memory-budget"):
        assert part in text
    assert not (tmp_path / "r" / "last.pt").exists()
    auto = train(tiny_config(shards, tmp_path / "auto", memory_budget=3.0, max_steps=1))
    plan = json.loads((tmp_path / "auto" / "config.json").read_text())["memory_plan"]
    assert (auto["steps"], plan["micro_batch"], plan["micro_batches"]) == (1, 2, 2)


def test_memory_options_may_change_on_resume():
    from enhance.engine.config import RESUME_OVERRIDES

    assert {"memory_budget", "auto_fit"} <= set(RESUME_OVERRIDES)
    assert TrainConfig(shards="s").auto_fit


def test_the_ours_nets_train_checkpointed_by_default():
    """The low-memory form is the default; grad_checkpoint=False is the stored (fast) one."""
    assert build("ours33", **TINY).grad_checkpoint
    assert build("ours71").grad_checkpoint
    assert not build("ours33", **TINY, grad_checkpoint=False).grad_checkpoint


def test_pretrain_task_plans_its_step_against_the_memory(shards, tmp_path, monkeypatch, capsys):
    """pretrain-task's run (enhance.taskpretrain) plans its step before the first one as every
    engine run does: within the memory it prints the plan's line naming the task network and
    trains the whole batch; a --batch-size over the split's frames is planned on the frames
    there are; over the memory (a budget where one frame fits, not two) it trains in
    micro-batches of one frame; where not even one frame fits it stops before any step with the
    need and the budget, leaving no checkpoint."""
    from enhance.taskpretrain import pretrain_config

    def run(name: str, batch_size: int) -> dict:
        out = str(tmp_path / name)
        kw = {"task_kwargs": {"hidden": 32}, "limit": 4, "progress": False}
        return train(pretrain_config(str(shards), "lane", out, 1, batch_size, **kw))

    assert run("fits", 2)["steps"] == 1
    line = capsys.readouterr().out.strip()
    assert line.startswith("memory plan: one step of 2 x 64x32 (lane task network, fp32 on cpu)")
    assert line.endswith("the whole batch at once")
    run("over", 8)  # the 4 frames there are
    assert capsys.readouterr().out.startswith(
        "memory plan: one step of 4 x 64x32 (lane task network"
    )
    per_sample = 64 * 32 * 500_000  # bytes: a probe reading 500 kB a pixel, 1 GB a frame
    monkeypatch.setattr(memplan, "probe_peak", lambda *a: LinearPeak(0.0, 500_000.0))
    room = memplan.rss_bytes() + memplan.MARGIN * 1.5 * per_sample  # one frame fits, not two
    monkeypatch.setattr(memplan, "memory_budget", lambda device, gb, share=1: (room, "test"))
    assert run("micro", 2)["steps"] == 1
    plan = json.loads((tmp_path / "micro" / "config.json").read_text())["memory_plan"]
    assert plan["micro_batch"] == 1, plan
    room = memplan.rss_bytes() + memplan.MARGIN * 0.5 * per_sample  # not even one frame
    monkeypatch.setattr(memplan, "memory_budget", lambda device, gb, share=1: (room, "test"))
    with pytest.raises(StepDoesNotFit) as err:
        run("none", 2)
    assert "(test)" in str(err.value)
    assert not (tmp_path / "none" / "last.pt").exists()


def test_probing_puts_the_module_back_as_it_was():
    """memplan.probing: the probe runs in training mode; afterwards the module's weights and
    BatchNorm statistics, its mode and torch's RNG are those from before (a training run whose
    plan drew random numbers or moved the statistics would differ from one without a plan)."""
    torch.manual_seed(5)
    net = torch.nn.Sequential(torch.nn.Conv2d(3, 4, 3), torch.nn.BatchNorm2d(4)).eval()
    before = {k: v.clone() for k, v in net.state_dict().items()}
    state = torch.get_rng_state()
    with memplan.probing(net, torch.device("cpu")):
        assert net.training
        net(torch.rand(2, 3, 8, 8)).sum().backward()
        with torch.no_grad():
            net[0].weight.add_(1.0)
    assert not net.training
    after = net.state_dict()
    assert all(torch.equal(before[k], after[k]) for k in before)
    assert torch.equal(torch.get_rng_state(), state)


def test_base_bytes_are_what_the_process_holds_plus_gradients_and_adam_moments(monkeypatch):
    """The step's base: the process's resident set now plus, per trainable parameter byte, its
    gradient and Adam's two moments (3 x); frozen parameters add nothing."""
    monkeypatch.setattr(memplan, "rss_bytes", lambda: 1_000_000)
    net = torch.nn.Sequential(torch.nn.Linear(10, 20), torch.nn.Linear(20, 5))
    net[1].weight.requires_grad_(False)
    trainable = (10 * 20 + 20 + 5) * 4  # float32 bytes; the frozen 20 x 5 weight left out
    assert memplan._base_bytes(net, torch.device("cpu")) == 1_000_000 + 3 * trainable


def test_the_progress_bar_counts_the_micro_batches_of_a_step(shards, tmp_path, monkeypatch, capsys):
    """A step in micro-batches can take minutes (ours71, full frames on a CPU: ~4 min a
    frame): the bar says which micro-batch of the step is running."""
    _fixed_plan(monkeypatch, 1)
    kw = dict(model="prenet", model_kwargs={"iterations": 1}, crop=16, batch_size=3)
    train(tiny_config(shards, tmp_path / "run", max_steps=1, progress=True, **kw))
    err = capsys.readouterr().err
    assert all(f"micro-batch {i}/3 of this step" in err for i in (1, 2, 3))
