"""Export round trip: ONNX (onnxruntime) and TorchScript outputs match PyTorch."""

from __future__ import annotations

import pytest
import torch

from enhance.export import ATOL, export_checkpoint, export_model
from enhance.models import build
from enhance.train import CKPT_FORMAT, atomic_torch_save

TINY = {"stages": 2, "n_layers": [4, 2], "growth": [8, 16]}


def _checkpoint(path, name="ours33", kwargs=TINY):
    import json

    torch.manual_seed(0)
    model = build(name, **kwargs)
    # non-trivial BatchNorm statistics, so eval-mode export is really checked
    model.train()
    with torch.no_grad():
        model(torch.rand(2, 3, 32, 32))
    atomic_torch_save(
        {
            "format": CKPT_FORMAT,
            "model_name": name,
            "model_kwargs": json.dumps(kwargs),
            "config": "{}",
            "model": model.state_dict(),
            "step": 0,
        },
        path,
    )
    return model.eval()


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
