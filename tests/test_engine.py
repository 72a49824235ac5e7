"""The one training engine (enhance.engine.fit): a real SIGINT resumes exactly, hooks see and
stop the loop, task-driven training runs under DDP like plain training."""

from __future__ import annotations

import csv
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
from torch.optim.optimizer import register_optimizer_step_post_hook

from enhance.engine import Hook, load_checkpoint
from enhance.models import build
from enhance.tasks import build_task, save_task
from enhance.train import TaskOptions, TrainConfig, launch, train
from tests.conftest import TINY, TINY_ARGS, tiny_config

REPO = Path(__file__).resolve().parents[1]

pytestmark = pytest.mark.usefixtures("one_thread")


def _env() -> dict:
    env = dict(os.environ, OMP_NUM_THREADS="1", PYTHONPATH=str(REPO))
    env.pop("WORLD_SIZE", None)
    return env


def _rows(run: Path) -> list[dict]:
    path = run / "log.csv"
    return list(csv.DictReader(open(path))) if path.is_file() else []


def _assert_same_state(a: dict, b: dict) -> None:
    assert a["model"].keys() == b["model"].keys()
    for k in a["model"]:  # weights and BatchNorm running statistics / counters
        assert torch.equal(a["model"][k], b["model"][k]), k
    sa, sb = a["optimizer"]["state"], b["optimizer"]["state"]
    assert sa.keys() == sb.keys()
    for k in sa:
        for name in ("exp_avg", "exp_avg_sq", "step"):
            assert torch.equal(torch.as_tensor(sa[k][name]), torch.as_tensor(sb[k][name])), k


@pytest.mark.slow
@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_real_signal_saves_the_finished_step_and_resumes_exactly(shards, tmp_path, sig):
    """Ctrl-C, or the SIGTERM of a batch scheduler / ``kill``: the step in flight finishes,
    last.pt holds it, the exit status is 128 + the signal, and --resume continues exactly."""
    steps = 30
    args = [sys.executable, "-m", "enhance", "train", str(shards), "--model", "ours33"]
    args += [*TINY_ARGS, "--crop", "32", "--batch-size", "2", "--max-steps", str(steps)]
    args += ["--quiet", "--threads", "1"]
    part = tmp_path / "part"
    proc = subprocess.Popen(
        [*args, "--out", str(part)],
        env=_env(),
        cwd=REPO,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    deadline = time.monotonic() + 240
    while len(_rows(part)) < 3 and proc.poll() is None and time.monotonic() < deadline:
        time.sleep(0.05)
    assert proc.poll() is None, "the run ended before it could be interrupted"
    proc.send_signal(sig)
    out, _ = proc.communicate(timeout=240)
    assert proc.returncode == 128 + sig, out
    assert "finishing this step" in out, out
    assert "--resume" in out and "Traceback" not in out, out
    ck = load_checkpoint(part / "last.pt")
    done = int(ck["step"])
    assert 3 <= done < steps, done
    assert len(_rows(part)) == done  # the log holds exactly the saved steps

    res = subprocess.run(
        [*args, "--out", str(part), "--resume"], env=_env(), cwd=REPO, capture_output=True
    )
    assert res.returncode == 0, res.stdout[-2000:] + res.stderr[-2000:]
    full = tmp_path / "full"
    train(
        TrainConfig(
            shards=str(shards),
            model="ours33",
            model_kwargs=TINY,
            out=str(full),
            crop=32,
            batch_size=2,
            max_steps=steps,
            progress=False,
        )
    )
    a, b = load_checkpoint(full / "last.pt"), load_checkpoint(part / "last.pt")
    assert a["step"] == b["step"] == steps
    _assert_same_state(a, b)
    assert [r["loss"] for r in _rows(full)] == [r["loss"] for r in _rows(part)]


@pytest.mark.slow
def test_sigterm_to_the_ddp_launcher_stops_every_rank_at_a_saved_step(shards, tmp_path):
    """``kill`` / ``docker stop`` signal the launcher alone: it forwards SIGTERM to the ranks,
    which finish the same step and save it; none is left training on its own."""
    run = tmp_path / "ddp"
    args = [sys.executable, "-m", "enhance", "train", str(shards), "--model", "ours33"]
    args += [*TINY_ARGS, "--crop", "32", "--batch-size", "2", "--max-steps", "400"]
    args += ["--quiet", "--threads", "1", "--nproc", "2", "--out", str(run)]
    proc = subprocess.Popen(
        args, env=_env(), cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True
    )
    deadline = time.monotonic() + 240
    while len(_rows(run)) < 3 and proc.poll() is None and time.monotonic() < deadline:
        time.sleep(0.05)
    assert proc.poll() is None, "the run ended before it could be interrupted"
    proc.send_signal(signal.SIGTERM)
    out, _ = proc.communicate(timeout=240)
    assert proc.returncode == 128 + signal.SIGTERM, out
    assert out.count("finishing this step") == 2, out  # both ranks got it
    done = int(load_checkpoint(run / "last.pt")["step"])
    assert 3 <= done < 400 and len(_rows(run)) == done, (done, out)


def test_hooks_see_every_step_and_can_stop_the_run(shards, tmp_path):
    from enhance.data import PairDataset
    from enhance.engine import fit
    from enhance.objectives import RecoveryObjective

    seen, epochs = [], []

    class StopAtFour(Hook):
        def after_step(self, run, record):
            seen.append(record["step"])
            run.stop = record["step"] == 4

        def after_epoch(self, run, row):
            epochs.append(row["epoch"])

    cfg = TrainConfig(
        str(shards), model="ours33", model_kwargs=TINY, out=str(tmp_path / "r"), crop=32
    )
    cfg.batch_size, cfg.progress, cfg.epochs = 2, False, 5
    objective = RecoveryObjective(build("ours33", **TINY), "charbonnier")
    summary = fit(cfg, objective, PairDataset(cfg.shards, "train", crop=32), hooks=[StopAtFour()])
    assert seen == [1, 2, 3, 4] and summary["stopped"] == "hook" and summary["steps"] == 4
    assert load_checkpoint(tmp_path / "r" / "last.pt")["step"] == 4
    assert epochs == []  # 8 batches per epoch: none finished


@pytest.fixture(scope="module")
def depth_ckpt(tmp_path_factory):
    torch.manual_seed(0)
    path = tmp_path_factory.mktemp("task") / "depth.pt"
    save_task(build_task("depth"), path)
    return path


@pytest.mark.slow
def test_task_driven_ddp_matches_one_process(shards, depth_ckpt, tmp_path):
    def cfg(out):
        return TrainConfig(
            shards=str(shards),
            model="ours33",
            model_kwargs=TINY,
            out=str(out),
            batch_size=4,
            max_steps=2,
            lr=1e-3,
            progress=False,
            task=TaskOptions(task="depth", task_checkpoint=str(depth_ckpt)),
        )

    one = train(cfg(tmp_path / "one"))
    two = launch(cfg(tmp_path / "two"), nproc=2, threads=1)
    assert two["world_size"] == 2 and one["steps"] == two["steps"] == 2
    a = load_checkpoint(tmp_path / "one" / "last.pt")
    b = load_checkpoint(tmp_path / "two" / "last.pt")
    # the same global batches, BatchNorm over the global batch: the losses agree to float
    # rounding (measured 1e-7 relative; per-rank BatchNorm statistics would not)
    la = [float(r["loss"]) for r in _rows(tmp_path / "one")]
    lb = [float(r["loss"]) for r in _rows(tmp_path / "two")]
    assert la == pytest.approx(lb, rel=1e-5)
    # gradients averaged over the ranks: the weights moved the same way.  Adam turns rounding
    # of near-zero gradients into whole steps of size lr, so compare the summed difference with
    # the summed change from the initial weights (measured 0.025)
    torch.manual_seed(0)
    init = build("ours33", **TINY).state_dict()
    diff = change = 0.0
    for k, v in a["model"].items():
        if v.is_floating_point() and "running" not in k:
            diff += float((v - b["model"][k]).abs().sum())
            change += float((v - init[k]).abs().sum())
    assert change > 0 and diff / change < 0.1, diff / change
    assert a["fie"].keys() == b["fie"].keys()


def test_amp_auto_picks_bf16_only_where_native(monkeypatch):
    from enhance.cli.common import AMP_MODES as CLI_AMP_MODES
    from enhance.engine import AMP_MODES, autocast_dtype

    assert CLI_AMP_MODES == AMP_MODES  # the torch-free CLI keeps its own copy
    cpu = torch.device("cpu")
    for native in (False, True):
        monkeypatch.setattr(torch.cpu, "_is_avx512_bf16_supported", lambda n=native: n)
        monkeypatch.setattr(torch.cpu, "_is_amx_tile_supported", lambda: False)
        assert autocast_dtype("auto", cpu) == (torch.bfloat16 if native else None)
        assert autocast_dtype("none", cpu) is None
    monkeypatch.setattr(torch.cpu, "_is_avx512_bf16_supported", lambda: False)
    with pytest.warns(RuntimeWarning, match="emulated"):
        assert autocast_dtype("bf16", cpu) == torch.bfloat16


def test_damaged_logs_are_repaired_on_resume(shards, tmp_path):
    run = tmp_path / "run"
    cfg = tiny_config(shards, run, max_steps=3)
    train(cfg)
    rows = (run / "log.csv").read_text().splitlines()
    assert len(rows) == 4
    # a kill in the middle of a row, and a log.json cut short
    (run / "log.csv").write_text("\n".join(rows[:3]) + "\n" + rows[3][: len(rows[3]) // 2])
    (run / "log.json").write_text((run / "log.json").read_text()[:40])
    with pytest.warns(RuntimeWarning) as caught:
        summary = train(tiny_config(shards, run, max_steps=5), resume=True)
    text = " ".join(str(w.message) for w in caught)
    assert "log.csv: line 4 damaged" in text and "log.json: unreadable" in text
    assert summary["steps"] == 5
    steps = [int(r["step"]) for r in _rows(run)]
    assert steps == [1, 2, 4, 5]  # the damaged row 3 is gone, the rest kept and continued
    assert (run / "log.json").read_text().startswith("{")


def _noisy_objective():
    """The recovery objective with input noise drawn from torch's global RNG each step, so that
    a resume which does not restore the RNG trains on other noise (the plain objective draws
    nothing at random: its crops and flips are seeded per sample)."""
    from enhance.objectives import RecoveryObjective

    class Noisy(RecoveryObjective):
        plannable = False  # the memory probe's loads and passes would shift the counted points

        def training_loss(self, batch, runtime):
            degraded, clean = batch
            noisy = degraded + 0.05 * torch.randn_like(degraded)
            return super().training_loss((noisy, clean), runtime)

    torch.manual_seed(0)
    return Noisy(build("ours33", **TINY), "charbonnier")


class _SigintAt:
    """Sends a real SIGINT to this process at one point of the ``at``-th training step
    (``point``: 'load', 'forward', 'backward', 'optimizer_step', 'after_step') or in the first
    epoch-end validation ('validation')."""

    def __init__(self, point: str, at: int = 2):
        self.point, self.at, self.calls, self.sent = point, at, {}, False

    def fire(self, point: str) -> None:
        self.calls[point] = self.calls.get(point, 0) + 1
        count = {"load": 4 * self.at, "validation": 1}.get(point, self.at)  # 4 samples a batch
        if point == self.point and self.calls[point] == count and not self.sent:
            self.sent = True
            os.kill(os.getpid(), signal.SIGINT)


_POINTS = ["load", "forward", "backward", "optimizer_step", "after_step", "validation"]


def _sigint_run(shards, out, sigint: _SigintAt | None = None, resume: bool = False) -> dict:
    """fit() of the noisy objective for 6 steps (batch 4: 4 per epoch), validating at each epoch
    end; ``sigint`` hooks a SIGINT into the data loading, forward, backward, the optimizer's
    step, the after-step hook or the validation."""
    from enhance.data import PairDataset
    from enhance.engine import Validation, fit, prepare_run

    cfg = tiny_config(shards, out, max_steps=6, lr=1e-3)
    objective = _noisy_objective()
    data = PairDataset(cfg.shards, "train", crop=32, flip=True, seed=0)
    fire = sigint.fire if sigint is not None else (lambda point: None)

    class Fetch(torch.utils.data.Dataset):
        def __len__(self):
            return len(data)

        def __getitem__(self, key):
            fire("load")
            return data[key]

    class AfterStep(Hook):
        def after_step(self, run, record):
            fire("after_step")

    def validation(net, rt):
        fire("validation")
        return {"score": 0.0}

    convs = [m for m in objective.enhancer.modules() if isinstance(m, torch.nn.Conv2d)]
    convs[0].register_forward_pre_hook(lambda m, a: fire("forward"))  # the first layer's input
    convs[-1].register_full_backward_pre_hook(lambda m, g: fire("backward"))  # the first grad
    handle = register_optimizer_step_post_hook(lambda opt, a, k: fire("optimizer_step"))
    try:
        start = prepare_run(cfg, resume, objective.kind)
        if resume:  # the weights and the noise must come from the checkpoint, not from here
            torch.manual_seed(12345)
        return fit(
            start,
            objective,
            Fetch(),
            validate=Validation(validation, "score"),
            hooks=[AfterStep()],
        )
    finally:
        handle.remove()


@pytest.fixture
def no_plot(monkeypatch):
    """loss.png is not what these tests check (and costs ~0.3 s a run)."""
    from enhance.engine.logging import Logger

    monkeypatch.setattr(Logger, "plot", lambda self, *a, **k: None)


@pytest.fixture(scope="module")
def uninterrupted(shards, tmp_path_factory):
    """The 6-step noisy run without interruption: (its folder, the RNG state it ended with)."""
    run = tmp_path_factory.mktemp("uninterrupted") / "run"
    _sigint_run(shards, run)
    return run, torch.get_rng_state()


@pytest.mark.usefixtures("no_plot")
@pytest.mark.parametrize("point", _POINTS)
def test_sigint_at_any_point_of_a_step_resumes_exactly(shards, uninterrupted, tmp_path, point):
    """A real SIGINT (os.kill to this process) in the data loading, the forward or backward
    pass, right after optimizer.step(), in a hook or in the epoch-end validation: the step in
    flight finishes, last.pt holds that step, and the resumed run ends in the uninterrupted
    run's state: weights, BatchNorm statistics, Adam moments, position, losses and RNG."""
    full, rng_after = uninterrupted
    run = tmp_path / "run"
    sigint = _SigintAt(point)
    with pytest.raises(KeyboardInterrupt):
        _sigint_run(shards, run, sigint)
    assert sigint.sent
    ck = load_checkpoint(run / "last.pt")
    done = 5 if point == "validation" else 2  # validation at step 4, then step 5 finishes
    assert int(ck["step"]) == done and len(_rows(run)) == done
    assert (int(ck["epoch"]), int(ck["batch_in_epoch"])) == divmod(done, 4)
    summary = _sigint_run(shards, run, resume=True)
    assert summary["steps"] == 6 and summary["stopped"] == "max_steps"
    a, b = load_checkpoint(full / "last.pt"), load_checkpoint(run / "last.pt")
    _assert_same_state(a, b)
    assert (a["epoch"], a["batch_in_epoch"]) == (b["epoch"], b["batch_in_epoch"])
    assert [r["loss"] for r in _rows(full)] == [r["loss"] for r in _rows(run)]
    assert torch.equal(torch.get_rng_state(), rng_after)  # the RNG continued, not re-seeded


def test_grad_clip_bounds_the_gradient_norm_each_step(shards, tmp_path, no_plot):
    """--grad-clip c: the gradients the optimizer steps on have norm <= c (here c = 1e-3, well
    below the unclipped norm, which the same run without clipping shows)."""
    from enhance.data import PairDataset
    from enhance.engine import fit
    from enhance.objectives import RecoveryObjective

    norms: dict[str, list[float]] = {}

    class GradNorm(Hook):
        def __init__(self, key):
            self.key = key

        def after_step(self, run, record):  # the gradients are still there until the next step
            grads = [p.grad for p in run.objective.trainable_parameters() if p.grad is not None]
            norms.setdefault(self.key, []).append(
                float(
                    torch.linalg.vector_norm(
                        torch.stack([torch.linalg.vector_norm(g) for g in grads])
                    )
                )
            )

    for key, clip in (("clipped", 1e-3), ("plain", None)):
        cfg = tiny_config(shards, tmp_path / key, max_steps=2, grad_clip=clip)
        torch.manual_seed(0)
        objective = RecoveryObjective(build("ours33", **TINY), "charbonnier")
        data = PairDataset(cfg.shards, "train", crop=32, flip=True, seed=0)
        fit(cfg, objective, data, hooks=[GradNorm(key)])
    assert len(norms["clipped"]) == 2 and max(norms["clipped"]) <= 1e-3 * (1 + 1e-5)
    assert min(norms["plain"]) > 1e-2, norms


def test_max_time_stops_after_the_step_that_reaches_it_and_resumes(shards, tmp_path, no_plot):
    run = tmp_path / "run"
    summary = train(tiny_config(shards, run, max_steps=5, max_time=0.0))
    assert summary["stopped"] == "max_time" and summary["steps"] == 1
    assert int(load_checkpoint(run / "last.pt")["step"]) == 1
    summary = train(tiny_config(shards, run, max_steps=3, max_time=None), resume=True)
    assert summary["steps"] == 3 and summary["stopped"] == "max_steps"


def test_amp_bf16_runs_the_forward_in_bfloat16(shards, tmp_path, no_plot):
    """--amp bf16: the convolutions run in bfloat16 under autocast (float32 without), the
    weights and the logged loss stay float32 and finite."""
    import warnings

    from enhance.data import PairDataset
    from enhance.engine import fit
    from enhance.objectives import RecoveryObjective

    for amp, dtype in (("bf16", torch.bfloat16), ("none", torch.float32)):
        seen = set()
        cfg = tiny_config(shards, tmp_path / amp, max_steps=2, amp=amp)
        torch.manual_seed(0)
        objective = RecoveryObjective(build("ours33", **TINY), "charbonnier")
        conv = next(m for m in objective.enhancer.modules() if isinstance(m, torch.nn.Conv2d))
        conv.register_forward_hook(lambda m, a, out, seen=seen: seen.add(out.dtype))
        data = PairDataset(cfg.shards, "train", crop=32, flip=True, seed=0)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)  # "emulated" on CPUs without bf16
            summary = fit(cfg, objective, data)
        assert seen == {dtype}, (amp, seen)
        assert summary["steps"] == 2 and summary["final_loss"] == summary["final_loss"]
        ck = load_checkpoint(tmp_path / amp / "last.pt")
        assert all(v.dtype == torch.float32 for v in ck["model"].values() if v.is_floating_point())


def test_training_mode_is_restored_after_each_validation(shards, tmp_path, no_plot):
    """The epoch-end validation runs the net in eval mode; the steps after it train in training
    mode again (BatchNorm on batch statistics, running statistics updated).  6 steps of 4
    batches an epoch: steps 5 and 6 come after the first validation, and the end of the run
    scores them with a second one (best.pt is never older than a better last.pt)."""
    from enhance.data import PairDataset
    from enhance.engine import Validation, fit
    from enhance.objectives import RecoveryObjective

    modes: list[tuple[str, bool]] = []
    where = ["train"]
    cfg = tiny_config(shards, tmp_path / "run", max_steps=6)
    torch.manual_seed(0)
    objective = RecoveryObjective(build("ours33", **TINY), "charbonnier")
    bn = next(m for m in objective.enhancer.modules() if isinstance(m, torch.nn.BatchNorm2d))
    bn.register_forward_pre_hook(lambda m, a: modes.append((where[0], m.training)))

    def validation(net, rt):
        where[0] = "validation"
        net(torch.rand(1, 3, 32, 32))
        where[0] = "train"
        return {"score": 0.0}

    data = PairDataset(cfg.shards, "train", crop=32, flip=True, seed=0)
    summary = fit(cfg, objective, data, validate=Validation(validation, "score"))
    assert summary["steps"] == 6
    # the epoch end's validation and the end of the run's, both in eval mode
    assert [m for w, m in modes if w == "validation"] == [False, False]
    after = modes.index(("validation", False))
    trained_after = [m for w, m in modes[after:] if w == "train"]
    assert len(trained_after) >= 2 and all(trained_after), modes
    assert all(m for w, m in modes if w == "train")
