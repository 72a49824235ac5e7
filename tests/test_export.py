"""Export round trip: ONNX (onnxruntime) and TorchScript outputs match PyTorch; the check
cannot pass on the wrong file; a failing file is not left under the requested name;
``enhance.inference.fuse.deploy`` (BatchNorm folding) is exact."""

from __future__ import annotations

import copy
import json

import pytest
import torch
from torch import nn

import enhance.inference.export as ex
from enhance.engine.checkpoint import CKPT_FORMAT, atomic_torch_save
from enhance.inference.export import ATOL, check_onnx, compare, export_checkpoint, export_model
from enhance.inference.fuse import deploy
from enhance.models import build, pin_kwargs

pytestmark = pytest.mark.usefixtures("one_thread")

TINY = {"stages": 2, "n_layers": [4, 2], "growth": [8, 16], "head_scale": 1.0}


def _checkpoint(path, name="ours33", kwargs=TINY):

    torch.manual_seed(0)
    model = build(name, **kwargs)
    # non-trivial BatchNorm statistics, so eval-mode export is really checked
    model.train()
    with torch.no_grad():
        model(torch.rand(2, 3, 32, 32))
    _save(model, path, name, kwargs)
    return model.eval()


@pytest.mark.slow
def test_onnx_round_trip_dynamo(tmp_path):
    """The default (torch.export-based) exporter; a fixed shape keeps the export ~5 s on CPU
    (dynamic axes with it take ~20 s and were checked by hand on all five models)."""
    pytest.importorskip("onnxruntime")
    ck = tmp_path / "tiny.pt"
    _checkpoint(ck)
    res = export_checkpoint(ck, "onnx", tmp_path / "tiny.onnx", size=(64, 32), dynamic=False)
    assert res["ok"], res
    assert res["max_abs_diff"] <= ATOL and (tmp_path / "tiny.onnx").stat().st_size > 0


def test_onnx_dynamic_axes_legacy(tmp_path):
    pytest.importorskip("onnxruntime")
    ck = tmp_path / "tiny.pt"
    _checkpoint(ck)
    res = export_checkpoint(ck, "onnx", tmp_path / "tiny.onnx", size=(64, 32), exporter="legacy")
    assert res["ok"], res
    # dynamic axes: another batch and size than the export example
    import numpy as np
    import onnxruntime as ort

    model = _checkpoint(tmp_path / "again.pt")
    x = torch.rand(2, 3, 48, 80)
    sess = ort.InferenceSession(str(tmp_path / "tiny.onnx"), providers=["CPUExecutionProvider"])
    got = sess.run(["enhanced"], {"degraded": x.numpy()})[0]
    with torch.no_grad():
        ref = model(x).numpy()
    assert np.abs(got - ref).max() <= ATOL


def test_torchscript_round_trip(tmp_path):
    model = build("prenet", iterations=2).eval()
    res = export_model(model, tmp_path / "prenet.ts", "torchscript", size=(64, 32))
    assert res["ok"] and res["max_abs_diff"] <= ATOL
    loaded = torch.jit.load(str(tmp_path / "prenet.ts"))
    x = torch.rand(1, 3, 32, 64)
    with torch.no_grad():
        assert torch.allclose(loaded(x), model(x), atol=ATOL)


def _save(model, path, name="ours33", kwargs=TINY, step=0):
    atomic_torch_save(
        {
            "format": CKPT_FORMAT,
            "model_name": name,
            "model_kwargs": json.dumps(pin_kwargs(name, kwargs)),
            "config": "{}",
            "model": model.state_dict(),
            "step": step,
        },
        path,
    )


@pytest.fixture(scope="module")
def trained(one_thread, tmp_path_factory):
    """(tiny ours33 trained 20 Adam steps at lr 1e-2, eval mode; its checkpoint): BatchNorm
    running statistics far from the defaults (mean 0, var 1), unlike an untrained net's."""
    torch.manual_seed(0)
    model = build("ours33", **TINY)
    opt = torch.optim.Adam(model.parameters(), lr=1e-2)
    g = torch.Generator().manual_seed(1)
    model.train()
    for _ in range(20):
        x = torch.rand(4, 3, 32, 32, generator=g)
        loss = (model(x) - x.flip(-1) ** 2).abs().mean()  # any target: the weights must move
        opt.zero_grad()
        loss.backward()
        opt.step()
    model.eval()
    path = tmp_path_factory.mktemp("trained") / "trained.pt"
    _save(model, path, step=20)
    return model, path


def _perturbed(model, delta=0.05):
    """A deliberately different model: the output head's bias moved by ``delta``."""
    other = copy.deepcopy(model)
    with torch.no_grad():
        other.stage.head.bias += delta
    return other


def test_trained_model_is_far_from_bn_defaults(trained):
    model, _ = trained
    bns = [m for m in model.modules() if isinstance(m, nn.BatchNorm2d)]
    var = torch.cat([b.running_var for b in bns])
    mean = torch.cat([b.running_mean for b in bns])
    assert var.min() < 0.1 and var.max() > 5 and mean.abs().max() > 1
    # PyTorch's own float32 runs (contiguous, channels_last) agree with float64 to ATOL
    x = torch.rand(1, 3, 32, 64, generator=torch.Generator().manual_seed(2))
    with torch.no_grad():
        ref = copy.deepcopy(model).double()(x.double())
        pt = model(x)
        cl = copy.deepcopy(model).to(memory_format=torch.channels_last)(
            x.contiguous(memory_format=torch.channels_last)
        )
    assert (ref - x.double()).abs().max() > 0.1  # not the identity: the head has moved
    assert (pt.double() - ref).abs().max() <= ATOL
    assert (cl.double() - ref).abs().max() <= ATOL and (cl - pt).abs().max() <= ATOL


@pytest.mark.slow
@pytest.mark.parametrize("exporter,dynamic", [("dynamo", False), ("legacy", True)])
def test_trained_checkpoint_onnx_matches(trained, tmp_path, exporter, dynamic):
    """The issue: trained checkpoints mismatched under onnxruntime (untrained ones cannot show
    it: their BatchNorms do not normalise).  The tiny trained net is well conditioned, so the
    file matches PyTorch float32 and the float64 reference to ATOL."""
    pytest.importorskip("onnxruntime")
    _, ck = trained
    out = tmp_path / "trained.onnx"
    res = export_checkpoint(ck, "onnx", out, size=(64, 32), dynamic=dynamic, exporter=exporter)
    assert res["verdict"] == "OK" and res["ok"], res
    for key in ("max_abs_diff", "runtime_vs_fp64", "torch_vs_fp64"):
        assert res[key] <= ATOL, (key, res)
    assert res["torch_channels_last_vs_contiguous"] <= ATOL
    assert res["path"] == str(out) and out.stat().st_size > 0
    assert not ex.mismatch_path(out).exists()
    assert [p.name for p in tmp_path.iterdir()] == ["trained.onnx"]  # no temporary left


def test_trained_checkpoint_torchscript_matches(trained, tmp_path):
    """TorchScript traces what the module does when traced: a trace in training mode would
    bake in batch statistics (off by ~10 here, where the BatchNorm running statistics are far
    from the defaults); the eval-mode trace matches PyTorch to ATOL at another input size."""
    model, ck = trained
    out = tmp_path / "trained.ts"
    res = export_checkpoint(ck, "torchscript", out, size=(64, 32))
    assert res["verdict"] == "OK" and res["ok"] and res["max_abs_diff"] <= ATOL, res
    x = torch.rand(2, 3, 48, 40, generator=torch.Generator().manual_seed(3))
    with torch.no_grad():
        got, ref = torch.jit.load(str(out))(x), model(x)
    assert (got - ref).abs().max() <= ATOL


def test_check_onnx_flags_a_different_model(trained, tmp_path):
    """check_onnx must compare the file with the model it is given (a check comparing PyTorch
    with itself, or the file with itself, would pass here)."""
    pytest.importorskip("onnxruntime")
    model, _ = trained
    path = tmp_path / "other.onnx"
    ex.export_onnx(_perturbed(model), path, (64, 32), dynamic=False, exporter="legacy")
    res = check_onnx(model, path, (64, 32), dynamic=False)
    assert res["max_abs_diff"] > 0.04 and res["runtime_vs_fp64"] > 0.04, res
    assert res["torch_vs_fp64"] <= ATOL  # the model is fine; the file is not
    assert res["verdict"] == "MISMATCH" and not res["ok"]
    assert check_onnx(_perturbed(model), path, (64, 32), dynamic=False)["verdict"] == "OK"


def test_a_fixed_size_file_fails_the_dynamic_check(tmp_path):
    """check_onnx(dynamic=True) runs the file at a second size too: a file exported with a fixed
    shape passes its own size but is refused there (onnxruntime rejects the input)."""
    ort = pytest.importorskip("onnxruntime")
    torch.manual_seed(0)
    model = nn.Sequential(nn.Conv2d(3, 3, 3, padding=1)).eval()
    path = tmp_path / "fixed.onnx"
    ex.export_onnx(model, path, (32, 16), dynamic=False, exporter="legacy")
    assert check_onnx(model, path, (32, 16), dynamic=False)["ok"]
    with pytest.raises(ort.capi.onnxruntime_pybind11_state.InvalidArgument, match="dimensions"):
        check_onnx(model, path, (32, 16), dynamic=True)


def test_export_cli_mismatch_exits_nonzero_and_keeps_no_file(trained, tmp_path, monkeypatch):
    pytest.importorskip("onnxruntime")
    from click.testing import CliRunner

    from enhance.cli import main

    real = ex.export_onnx

    def wrong_export(model, path, size, **kw):  # an exporter bug: writes another model
        real(_perturbed(model), path, size, **kw)

    monkeypatch.setattr(ex, "export_onnx", wrong_export)
    _, ck = trained
    out = tmp_path / "model.onnx"
    args = ["export", "--checkpoint", str(ck), "--out", str(out), "--size", "64x32"]
    r = CliRunner().invoke(main, [*args, "--static", "--exporter", "legacy"])
    assert r.exit_code == 1, r.output
    assert "MISMATCH" in r.output and "not written" in r.output
    assert not out.exists()
    kept = tmp_path / "model.mismatch.onnx"
    assert kept.stat().st_size > 0
    assert sorted(p.name for p in tmp_path.iterdir()) == ["model.mismatch.onnx"]


class Rounding(nn.Module):
    """An ill-conditioned model on purpose: float32 rounds x + 4096 to a multiple of 2^-11 (error
    up to 2.4e-4), ``gain`` scales that; in float64 it is exactly ``gain * x``."""

    def __init__(self, gain: float):
        super().__init__()
        self.gain = gain

    def forward(self, x):
        return ((x + 4096.0) - 4096.0) * self.gain


def test_compare_verdicts():
    g = torch.Generator().manual_seed(0)
    xs = [torch.rand(1, 3, 32, 64, generator=g)]
    good = build("ours33", **TINY).eval()
    with torch.no_grad():
        res = compare(good, good, xs)
        assert res["verdict"] == "OK" and res["max_abs_diff"] == 0.0
        assert compare(good, lambda x: good(x) + 1e-3, xs)["verdict"] == "MISMATCH"
        nan = compare(good, lambda x: good(x) * float("nan"), xs)
        assert nan["verdict"] == "MISMATCH" and nan["max_abs_diff"] == float("inf")
        shape = compare(good, lambda x: good(x)[..., :1, :1], xs)  # would broadcast
        assert shape["verdict"] == "MISMATCH" and shape["runtime_vs_fp64"] == float("inf")
        # float32 rounding of the model itself: the runtime (here PyTorch) is as good as it gets
        for gain, verdict, ok in (
            (2.0, "OK-FP32-LIMITED", True),
            (100.0, "ILL-CONDITIONED", False),
        ):
            m = Rounding(gain)
            res = compare(m, m, xs)
            assert res["torch_vs_fp64"] > ATOL and res["verdict"] == verdict, res
            assert res["ok"] is ok


def test_export_ill_conditioned_fails_and_renames(tmp_path):
    out = tmp_path / "ill.ts"
    res = export_model(Rounding(100.0), out, "torchscript", size=(64, 32))
    assert res["verdict"] == "ILL-CONDITIONED" and not res["ok"]
    assert not out.exists() and res["path"] == str(tmp_path / "ill.mismatch.ts")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ill.mismatch.ts"]


def _bn_stats_moved(model):
    """Non-default BatchNorm statistics without training: two train-mode forwards."""
    model.train()
    with torch.no_grad():
        for b in model.modules():
            if isinstance(b, nn.BatchNorm2d):
                b.momentum = 0.9
                nn.init.uniform_(b.weight, 0.5, 2.0)
                nn.init.uniform_(b.bias, -0.5, 0.5)
        for _ in range(2):
            model(torch.rand(2, 3, 32, 32))
    return model.eval()


def test_fold_batchnorm_exact(trained):
    """enhance.inference.fuse.deploy of a trained checkpoint: exact in float64, to rounding in
    float32."""
    model, _ = trained
    n_bn = sum(isinstance(m, nn.BatchNorm2d) for m in model.modules())
    x = torch.rand(1, 3, 32, 64, generator=torch.Generator().manual_seed(3))
    m64 = copy.deepcopy(model).double()
    folded = deploy(m64)
    assert n_bn > 0 and not any(isinstance(m, nn.BatchNorm2d) for m in folded.modules())
    assert sum(isinstance(m, nn.BatchNorm2d) for m in m64.modules()) == n_bn  # input unchanged
    with torch.no_grad():
        ref = m64(x.double())
        assert (folded(x.double()) - ref).abs().max() <= 1e-9
        assert (deploy(model)(x).double() - ref).abs().max() <= 1e-5  # float32


@pytest.mark.parametrize(
    "name,kwargs",
    [
        ("ours71", {"stages": 1, "residual": False}),  # a zero head would hide the BNs
        ("ours33", {"stages": 1, "layer": "conv3x3", "transition": True, "residual": False}),
        ("prenet", {"iterations": 2}),
        ("rescan", {"stages": 2}),
        ("deraindrop", {"iterations": 2}),
    ],
)
def test_fold_batchnorm_all_models(name, kwargs):
    """Every registered model: folded == eval-mode original in float64 (models without
    BatchNorm come back unchanged)."""
    torch.manual_seed(0)
    model = _bn_stats_moved(build(name, **kwargs)).double()
    folded = deploy(model)
    assert not any(isinstance(m, nn.BatchNorm2d) for m in folded.modules())
    x = torch.rand(1, 3, 32, 32, dtype=torch.float64)
    with torch.no_grad():
        ref = model(x)
        assert (ref - x).abs().max() > 1e-2  # the output depends on the layers
        assert (folded(x) - ref).abs().max() <= 1e-9


# -- OpenVINO IR (the optional [openvino] extra; in the test extra, so CI runs these) ----------

OV_SKIP = "OpenVINO is the optional [openvino] extra: pip install 'weathergen-enhance[openvino]'"


def _openvino():
    return pytest.importorskip("openvino", reason=OV_SKIP)


def _run_ir(xml, x: torch.Tensor):
    compiled = ex.openvino_compiled(xml, threads=1)
    return compiled.create_infer_request().infer({0: x.numpy()})[0]


def test_openvino_round_trip_dynamic(trained, tmp_path):
    """enhance export --format openvino: the IR (converted from the dynamic-axes ONNX export)
    matches PyTorch float32 and float64 to ATOL on the check's two sizes, and on another batch
    and size run here; only NAME.xml + NAME.bin are left."""
    _openvino()
    import numpy as np

    model, ck = trained
    out = tmp_path / "trained.xml"
    res = export_checkpoint(ck, "openvino", out, size=(64, 32), exporter="legacy")
    assert res["verdict"] == "OK" and res["ok"], res
    for key in ("max_abs_diff", "runtime_vs_fp64", "torch_vs_fp64"):
        assert res[key] <= ATOL, (key, res)
    assert res["path"] == str(out)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["trained.bin", "trained.xml"]
    x = torch.rand(2, 3, 48, 80, generator=torch.Generator().manual_seed(4))
    got = _run_ir(out, x)
    with torch.no_grad():
        ref = model(x).numpy()
    assert got.shape == ref.shape and np.abs(got - ref).max() <= ATOL
    assert np.abs(ref - x.numpy()).max() > 0.1  # the model is not the identity
    # float32 weights in the .bin (save_model's default would store float16)
    n_params = sum(p.numel() for p in model.parameters())
    assert (tmp_path / "trained.bin").stat().st_size >= 4 * n_params * 0.9


def test_openvino_static_and_default_name(trained, tmp_path):
    """--static: a fixed-shape IR, checked on its one size; no --out: beside the checkpoint."""
    _openvino()
    _, ck = trained
    local = tmp_path / "ck.pt"
    local.write_bytes(ck.read_bytes())
    res = export_checkpoint(local, "openvino", size=(64, 32), dynamic=False, exporter="legacy")
    assert res["ok"] and res["path"] == str(tmp_path / "ck.xml"), res
    compiled = ex.openvino_compiled(tmp_path / "ck.xml", threads=1)
    assert list(compiled.inputs[0].partial_shape.to_shape()) == [1, 3, 32, 64]
    assert (tmp_path / "ck.bin").is_file()


def test_a_fixed_size_ir_fails_the_dynamic_openvino_check(tmp_path):
    """As for ONNX: check_openvino(dynamic=True) runs the IR at a second size, where a
    fixed-shape IR is refused by the CPU plugin."""
    _openvino()
    torch.manual_seed(0)
    model = nn.Sequential(nn.Conv2d(3, 3, 3, padding=1)).eval()
    path = tmp_path / "fixed.xml"
    ex.export_openvino(model, path, (32, 16), dynamic=False, exporter="legacy")
    assert ex.check_openvino(model, path, (32, 16), dynamic=False)["ok"]
    with pytest.raises(RuntimeError, match="input tensor size is not equal"):
        ex.check_openvino(model, path, (32, 16), dynamic=True)


def test_check_openvino_flags_a_different_model(trained, tmp_path):
    """check_openvino must compare the IR with the model it is given: an IR of a perturbed
    model fails against the model and passes against the perturbed one."""
    _openvino()
    model, _ = trained
    path = tmp_path / "other.xml"
    ex.export_openvino(_perturbed(model), path, (64, 32), dynamic=False, exporter="legacy")
    res = ex.check_openvino(model, path, (64, 32), dynamic=False)
    assert res["max_abs_diff"] > 0.04 and res["runtime_vs_fp64"] > 0.04, res
    assert res["torch_vs_fp64"] <= ATOL
    assert res["verdict"] == "MISMATCH" and not res["ok"]
    assert ex.check_openvino(_perturbed(model), path, (64, 32), dynamic=False)["verdict"] == "OK"


def test_export_cli_openvino_mismatch_keeps_both_files_aside(trained, tmp_path, monkeypatch):
    _openvino()
    from click.testing import CliRunner

    from enhance.cli import main

    real = ex.export_openvino

    def wrong_export(model, path, size, **kw):  # a conversion bug: writes another model
        real(_perturbed(model), path, size, **kw)

    monkeypatch.setattr(ex, "export_openvino", wrong_export)
    _, ck = trained
    out = tmp_path / "model.xml"
    args = ["export", "--checkpoint", str(ck), "--format", "openvino", "--out", str(out)]
    r = CliRunner().invoke(main, [*args, "--size", "64x32", "--static", "--exporter", "legacy"])
    assert r.exit_code == 1, r.output
    assert "OpenVINO vs PyTorch" in r.output and "MISMATCH" in r.output, r.output
    assert "not written" in r.output and not out.exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == [
        "model.mismatch.bin",
        "model.mismatch.xml",
    ]


def test_openvino_missing_is_one_line_naming_the_extra(trained, tmp_path, monkeypatch):
    """Without the openvino module: exit 1, one error line telling how to install the extra,
    nothing written (also where openvino is installed: the import is made to fail)."""
    import sys

    from click.testing import CliRunner

    from enhance.cli import main

    monkeypatch.setitem(sys.modules, "openvino", None)  # import openvino -> ImportError
    _, ck = trained
    out = tmp_path / "model.xml"
    r = CliRunner().invoke(
        main, ["export", "--checkpoint", str(ck), "--format", "openvino", "--out", str(out)]
    )
    assert r.exit_code == 1, r.output
    lines = r.output.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: --format openvino needs OpenVINO")
    assert "pip install 'weathergen-enhance[openvino]'" in lines[0]
    assert list(tmp_path.iterdir()) == []
