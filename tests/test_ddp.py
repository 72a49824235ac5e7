"""DDP training on 2 CPU processes (gloo, loopback) and checkpoints that survive a kill.

* torchrun / ``enhance train --nproc 2`` at global batch 4 (2 per rank) give the single-process
  losses within float tolerance (BatchNorm over the global batch: ``GlobalBatchNorm``, the gloo
  counterpart of nn.SyncBatchNorm), and a run resumes across world sizes 2 -> 1 -> 2.
* A run killed in the middle of a checkpoint write, a truncated or bit-flipped last.pt, and a
  last.pt lost between the two renames all resume from the previous good checkpoint.
"""

from __future__ import annotations

import csv
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from enhance.data import EpochSampler
from enhance.engine import free_port, load_checkpoint, load_resume_checkpoint, previous_path
from enhance.models import build
from enhance.train import train
from tests.conftest import TINY, TINY_ARGS, tiny_config

REPO = Path(__file__).resolve().parents[1]
# Float tolerances of the 2-rank DDP run against the single-process one (4 steps, global batch
# 4, GlobalBatchNorm): the same sums in another order.  Measured on this machine (AVX-512,
# torch 2.13): loss 1.3e-7 relative, parameters 1.7e-4 of the update, BatchNorm running
# statistics 9e-5 of their scale.  The bounds leave ~10x for other CPUs' rounding (an earlier
# build measured 3e-6 on the loss) and stay ~10x below what a real fault gives: a backward
# pass without the all-reduce moved the loss by 1.9e-4.
LOSS_RTOL = 2e-5
PARAM_RTOL = 2e-3
BN_RTOL = 1e-3


pytestmark = pytest.mark.usefixtures("one_thread")


def _losses(run: Path) -> list[float]:
    return [float(r["loss"]) for r in csv.DictReader(open(run / "log.csv"))]


def _env() -> dict:
    env = dict(os.environ, OMP_NUM_THREADS="1", PYTHONPATH=str(REPO))
    env.pop("WORLD_SIZE", None)
    return env


def _run(cmd: list[str]) -> subprocess.CompletedProcess:
    res = subprocess.run(cmd, capture_output=True, text=True, env=_env(), cwd=REPO, timeout=300)
    assert res.returncode == 0, res.stdout[-3000:] + res.stderr[-3000:]
    return res


def _train_args(shards, out) -> list[str]:
    return ["train", str(shards), "--model", "ours33", *TINY_ARGS, "--out", str(out)]


def test_sampler_slices_the_single_process_batches():
    from enhance.data import epoch_order

    n, b, world = 18, 4, 2
    order = list(epoch_order(n, 7, 3))
    ranks = [list(EpochSampler(n, 7, 3, b, start_batch=1, rank=r, world=world)) for r in range(2)]
    for k in range(n // b - 1):
        glued = ranks[0][2 * k : 2 * k + 2] + ranks[1][2 * k : 2 * k + 2]
        assert [i for _, i in glued] == order[(k + 1) * b : (k + 2) * b]
    assert len(ranks[0]) == len(EpochSampler(n, 7, 3, b, start_batch=1, rank=0, world=world))
    with pytest.raises(ValueError, match="multiple"):
        EpochSampler(n, 7, 3, 5, rank=0, world=world)
    with pytest.raises(ValueError, match="fewer than one global batch"):
        EpochSampler(3, 7, 3, 4, rank=0, world=world)


def _global_bn_rank(rank: int, port: int, parts: list, conn) -> None:
    """One of two gloo ranks: GlobalBatchNorm (via convert_sync_batchnorm) in training mode on
    this rank's slice; sends back the output, the input / weight / bias gradients and the
    running statistics."""
    import torch.distributed as dist

    from enhance.engine.ddp import DistContext, GlobalBatchNorm, convert_sync_batchnorm

    torch.set_num_threads(1)
    dist.init_process_group("gloo", init_method=f"tcp://127.0.0.1:{port}", rank=rank, world_size=2)
    try:
        x, dy, weight, bias = (t.clone() for t in parts[rank])
        bn = torch.nn.BatchNorm2d(x.shape[1], momentum=0.3)
        with torch.no_grad():
            bn.weight.copy_(weight)
            bn.bias.copy_(bias)
        ctx = DistContext(rank=rank, world=2, bn_group=dist.new_group([0, 1]))
        bn = convert_sync_batchnorm(bn, ctx, torch.device("cpu")).train()
        assert isinstance(bn, GlobalBatchNorm)
        x.requires_grad_(True)
        y = bn(x)
        y.backward(dy)
        out = [y, x.grad, bn.weight.grad, bn.bias.grad, bn.running_mean, bn.running_var]
        conn.send([t.detach().numpy().copy() for t in out])  # numpy: no shared-memory handles
    finally:
        dist.destroy_process_group()
        conn.close()


def test_global_batchnorm_equals_batchnorm_over_the_whole_batch():
    """GlobalBatchNorm on two gloo ranks holding 3 and 5 samples of a batch of 8 against one
    nn.BatchNorm2d holding all 8: outputs, input gradients, running statistics and the ranks'
    summed weight / bias gradients agree with float64 to 1e-6 of their scale (float32 rounding,
    measured <= 1.1e-7; the statistics are summed in float64).  Per-rank statistics, a missing
    all-reduce or a backward without the global-mean terms are off by ~1e-1."""
    import multiprocessing as mp

    from enhance.engine import free_port

    g = torch.Generator().manual_seed(0)
    c = 4
    x = torch.randn(8, c, 5, 6, generator=g) * torch.tensor([0.5, 1.0, 2.0, 4.0]).view(1, c, 1, 1)
    x += torch.tensor([-1.0, 0.0, 2.0, 5.0]).view(1, c, 1, 1)
    dy = torch.randn(8, c, 5, 6, generator=g)
    weight, bias = torch.rand(c, generator=g) + 0.5, torch.randn(c, generator=g)
    ref = torch.nn.BatchNorm2d(c, momentum=0.3).double().train()  # the float64 truth
    with torch.no_grad():
        ref.weight.copy_(weight)
        ref.bias.copy_(bias)
    xr = x.double().requires_grad_(True)
    y = ref(xr)
    y.backward(dy.double())
    split = [slice(0, 3), slice(3, 8)]
    parts = [(x[s], dy[s], weight, bias) for s in split]
    fork = mp.get_context("fork")  # no re-import of torch: ~0.5 s for both ranks
    port = free_port()
    pipes = [fork.Pipe(duplex=False) for _ in range(2)]
    procs = [
        fork.Process(target=_global_bn_rank, args=(r, port, parts, pipes[r][1])) for r in range(2)
    ]
    for p in procs:
        p.start()
    try:
        got = [pipes[r][0].recv() if pipes[r][0].poll(60) else None for r in range(2)]
    finally:
        for p in procs:
            p.join(30)
            if p.is_alive():
                p.kill()
    assert all(p.exitcode == 0 for p in procs) and None not in got, [p.exitcode for p in procs]
    (y0, gx0, gw0, gb0, rm0, rv0), (y1, gx1, gw1, gb1, rm1, rv1) = (
        [torch.from_numpy(a).double() for a in rank] for rank in got
    )
    for name, a, b in (
        ("output", torch.cat([y0, y1]), y),
        ("input gradient", torch.cat([gx0, gx1]), xr.grad),
        ("weight gradient", gw0 + gw1, ref.weight.grad),  # DDP then averages them
        ("bias gradient", gb0 + gb1, ref.bias.grad),
        ("running mean", rm0, ref.running_mean),
        ("running var", rv0, ref.running_var),
        ("running mean rank 1", rm1, ref.running_mean),
        ("running var rank 1", rv1, ref.running_var),
    ):
        b = b.detach()
        err = float((a - b).abs().max()) / max(1.0, float(b.abs().max()))
        print(f"{name}: {err:.1e}")
        assert err <= 1e-6, (name, err)


@pytest.mark.slow
def test_ddp_two_processes_match_single_and_resume_across_world_sizes(shards, tmp_path):
    single = tmp_path / "single"
    train(tiny_config(shards, single, max_steps=4))
    ref = _losses(single)

    # 1. torchrun, 2 ranks on loopback: steps 1-2
    ddp = tmp_path / "ddp"
    port = free_port()
    launcher = [sys.executable, "-m", "torch.distributed.run", "--nnodes", "1"]
    launcher += ["--nproc-per-node", "2", "--master-addr", "127.0.0.1"]
    launcher += ["--master-port", str(port), "-m", "enhance"]
    args = _train_args(shards, ddp) + ["--crop", "32", "--batch-size", "4", "--quiet"]
    res = _run(launcher + args + ["--max-steps", "2", "--threads", "1"])
    assert res.stdout.count("trained ours33: 2 steps") == 1  # rank 0 reports, rank 1 does not
    conf = json.loads((ddp / "config.json").read_text())
    assert (conf["world_size"], conf["per_rank_batch"], conf["backend"]) == (2, 2, "gloo")
    got = _losses(ddp)
    assert len(got) == 2  # one log, rank 0's
    assert got == pytest.approx(ref[:2], rel=LOSS_RTOL)
    ck = load_checkpoint(ddp / "last.pt")
    assert ck["world_size"] == 2 and ck["step"] == 2 and ck["batch_in_epoch"] == 2
    assert not any(k.startswith(("module.", "net.")) for k in ck["model"])  # the plain model

    # 2. the 2-rank checkpoint resumed in 1 process: step 3
    s = train(tiny_config(shards, ddp, max_steps=3), resume=True)
    assert s["steps"] == 3 and s["world_size"] == 1
    assert json.loads((ddp / "config.json").read_text())["world_size"] == 1

    # 3. and again in 2 processes, through `enhance train --nproc 2`: step 4
    res = _run(
        [sys.executable, "-m", "enhance", *args, "--max-steps", "4", "--resume"] + ["--nproc", "2"]
    )
    assert "trained ours33: 4 steps" in res.stdout
    got = _losses(ddp)
    assert len(got) == 4
    assert got == pytest.approx(ref, rel=LOSS_RTOL)
    print(
        f"DDP vs single-process loss, max relative difference: "
        f"{max(abs(a - b) / abs(b) for a, b in zip(got, ref, strict=True)):.2e}"
    )

    # the parameters: the runs' difference is small next to what 4 steps moved them (Adam's
    # first steps move a weight by ~lr whatever its gradient, so weights whose gradient is at
    # the rounding level may go either way: PARAM_RTOL)
    torch.manual_seed(0)
    init = dict(build("ours33", **TINY).named_parameters())  # the weights, not the BN buffers
    a = load_checkpoint(single / "last.pt")["model"]
    b = load_checkpoint(ddp / "last.pt")["model"]
    moved = sum(float((a[k] - init[k].detach()).norm() ** 2) for k in init) ** 0.5
    diff = sum(float((a[k] - b[k]).norm() ** 2) for k in init) ** 0.5
    # and the BatchNorm running statistics (over the global batch under DDP), relative to each
    # buffer's scale
    bn = max(
        float((a[k] - b[k]).abs().max()) / max(float(a[k].abs().max()), 1e-3)
        for k in a
        if k not in init and a[k].is_floating_point()
    )
    print(f"DDP vs single-process parameters: |diff| / |update| = {diff / moved:.2e}")
    print(f"DDP vs single-process BatchNorm running statistics: max relative {bn:.2e}")
    assert bn < BN_RTOL, bn
    assert diff < PARAM_RTOL * moved, (diff, moved)


KILL_SCRIPT = """
import io, json, os, sys
import torch
torch.set_num_threads(1)
from enhance.train import TrainConfig, train
real, calls = torch.save, [0]
def dying_save(obj, f, *a, **k):
    calls[0] += 1
    if calls[0] == int(sys.argv[2]):
        buf = io.BytesIO()
        real(obj, buf)
        f.write(buf.getvalue()[: len(buf.getvalue()) // 2])
        f.flush()
        os._exit(137)  # killed in the middle of the write
    return real(obj, f, *a, **k)
torch.save = dying_save
train(TrainConfig(**json.loads(sys.argv[1])))
"""


@pytest.mark.slow
def test_killed_during_checkpoint_write_resumes_from_previous(shards, tmp_path):
    ref = tmp_path / "ref"
    train(tiny_config(shards, ref, max_steps=4))
    run = tmp_path / "run"
    cfg = tiny_config(shards, run, max_steps=4, save_every=1)
    doc = json.loads(cfg.to_json())
    # saves: step 1, step 2, then killed while writing step 3's
    res = subprocess.run(
        [sys.executable, "-c", KILL_SCRIPT, json.dumps(doc), "3"],
        env=_env(),
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert res.returncode == 137, res.stderr[-2000:]
    temps = list(run.glob(".last.pt.tmp-*"))
    assert temps and temps[0].stat().st_size > 0  # the half-written file is left behind
    assert load_checkpoint(run / "last.pt")["step"] == 2
    s = train(tiny_config(shards, run, max_steps=4), resume=True)
    assert s["steps"] == 4 and s["resumed_from"].endswith("last.pt")
    assert not list(run.glob(".*tmp*"))
    assert _losses(run) == _losses(ref)
    a, b = load_checkpoint(ref / "last.pt"), load_checkpoint(run / "last.pt")
    for k in a["model"]:
        assert torch.equal(a["model"][k], b["model"][k]), k


@pytest.fixture(scope="module")
def two_saves(shards, tmp_path_factory):
    """A run of 6 steps: last.pt at step 6, last.prev.pt at step 4 (the epoch end)."""
    run = tmp_path_factory.mktemp("two_saves") / "run"
    train(tiny_config(shards, run, max_steps=6))
    assert load_checkpoint(run / "last.pt")["step"] == 6
    assert load_checkpoint(previous_path(run / "last.pt"))["step"] == 4
    ref = tmp_path_factory.mktemp("ref8") / "run"
    train(tiny_config(shards, ref, max_steps=8))
    return run, ref


@pytest.mark.parametrize("damage", ["truncate", "bitflip", "missing"])
def test_bad_last_checkpoint_falls_back_to_previous(shards, two_saves, tmp_path, damage):
    src, ref = two_saves
    run = tmp_path / "run"
    shutil.copytree(src, run)
    last = run / "last.pt"
    data = bytearray(last.read_bytes())
    if damage == "truncate":  # a torn write on a file system that does not honour fsync
        last.write_bytes(bytes(data[: len(data) // 3]))
    elif damage == "bitflip":  # silent corruption inside a tensor: only the checksum sees it
        ck = torch.load(last, weights_only=True)
        w = next(v for v in ck["model"].values() if v.dim() == 1 and v.numel() >= 8)
        at = bytes(data).find(w.view(torch.uint8).numpy().tobytes()[:32])
        assert at > 0
        data[at + 5] ^= 0x10
        last.write_bytes(bytes(data))
        with pytest.raises(ValueError, match="checksum"):
            load_checkpoint(last)
    else:  # killed between "last -> last.prev" and "tmp -> last"
        last.unlink()
    with pytest.warns(RuntimeWarning, match="previous checkpoint"):
        ck, path = load_resume_checkpoint(run)
    assert path.name == "last.prev.pt" and ck["step"] == 4
    with pytest.warns(RuntimeWarning):
        s = train(tiny_config(shards, run, max_steps=8), resume=True)
    assert s["steps"] == 8 and s["resumed_from"].endswith("last.prev.pt")
    assert (run / "last.pt.corrupt").exists() == (damage != "missing")
    assert _losses(run) == _losses(ref)  # steps 5-8 redone exactly as the uninterrupted run did
    assert load_checkpoint(run / "last.pt")["step"] == 8


def test_no_good_checkpoint_is_an_error(shards, two_saves, tmp_path):
    src, _ = two_saves
    run = tmp_path / "run"
    shutil.copytree(src, run)
    for p in (run / "last.pt", run / "last.prev.pt"):
        p.write_bytes(b"not a checkpoint")
    with pytest.raises(FileNotFoundError, match="no good checkpoint"):
        load_resume_checkpoint(run)
    (run / "last.pt").unlink()
    with pytest.raises(FileExistsError):  # a previous copy alone still marks a run
        train(tiny_config(shards, run, max_steps=2))
