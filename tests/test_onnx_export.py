"""`ivf export`: the ONNX graph runs in onnxruntime and matches PyTorch (ivf.deploy.onnx)."""
from __future__ import annotations

import pytest
import torch

import ivf.models
from ivf.errors import UserError

pytest.importorskip("onnxruntime")
pytest.importorskip("onnxscript")

TINY = dict(hidden=(16,), context_widths=(8, 8, 16), head_hidden=16, motion_ch=16, motion_mid=8, mask_hidden=16)


@pytest.mark.slow
@pytest.mark.parametrize("name,settings", [("igev", ()), ("ivf", ()), ("igev", ("refine.stride=4",))])
def test_exported_graph_matches_pytorch_on_a_tiny_input(tmp_path, name, settings):
    from ivf.deploy.onnx import compare_with_torch, export_onnx, input_names

    torch.manual_seed(0)
    extra = dict(message_ch=8) if name == "ivf" else {}
    model = ivf.models.load(name, random_weights=True, settings=settings, **TINY, **extra)
    if model.refiner is not None:  # its residual conv starts at zero: give it weights, so the graph has to match
        torch.nn.init.normal_(model.refiner.delta.weight, std=0.05)
    report = export_onnx(model, tmp_path / f"{name}.onnx", 64, 96, iters=2)
    assert report.path.is_file() and not list(tmp_path.glob("*.data"))  # one self-contained file
    g = torch.Generator().manual_seed(1)
    wide = torch.nn.functional.avg_pool2d(torch.rand(1, 3, 64, 100, generator=g) * 255, 3, 1, 1)
    views = (wide[..., 4:].contiguous(), wide[..., :96].contiguous(), wide[..., 4:].contiguous())
    diff = compare_with_torch(model, report.path, views[:len(input_names(model))], iters=2)
    assert diff["mean_px"] < 1e-3 and diff["share_over_0.1px"] < 0.01 and diff["confidence_max"] < 1e-3


def test_export_refuses_sgbm_and_too_small_sizes(tmp_path):
    from ivf.deploy.onnx import export_onnx

    with pytest.raises(UserError, match="not a network"):
        export_onnx(ivf.models.load("sgbm"), tmp_path / "s.onnx", 64, 96, iters=1)
    with pytest.raises(UserError, match="at least"):
        export_onnx(ivf.models.load("igev", random_weights=True), tmp_path / "i.onnx", 16, 96, iters=1)
    with pytest.raises(UserError, match="leave input_scale at 1"):
        export_onnx(ivf.models.load("igev", size="small", random_weights=True, settings=["input_scale=0.5"]),
                    tmp_path / "h.onnx", 64, 96, iters=1)
