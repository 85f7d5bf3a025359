"""Export a network to ONNX with its full forward (multi-peak cascade and GRU loop unrolled at fixed iterations)
and check it with onnxruntime.

The graph takes float32 images 0..255 at one fixed size H×W (the padding, volume sizes and lookups are
specialised to it; export again for another size):
  left B,3,H,W — the reference view;  right B,3,H,W — the right view already aligned to the left's size
  (a smaller or grey right view resized up bilinearly and grey tiled to 3 channels, as `ivf.degradation.align`
  does);  left_degraded B,3,H,W — I_L' (`ivf.degradation.match_quality`), only for ivf and mc+a, whose
  correlation branch reads it (the PyTorch model infers it itself; that inference is data-dependent Python).
Outputs: disparity B,1,H,W (left-view px) and confidence B,1,H,W in [0, 1].

Exact top-K ties (initial multi-peak choice where matches leave the image) are broken toward the lower level
in the exported graph and in the PyTorch reference it is checked against (ivf.models.branches.TIE_BREAK):
onnxruntime does not reproduce PyTorch's own tie order. Elsewhere the graph is the PyTorch model.
"""
from __future__ import annotations

import time
import warnings
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch import nn

from ivf.errors import UserError

EXPORT_TIE_BREAK = 1e-7


@contextmanager
def defined_ties():
    """Within: exact top-K ties go to the lower level (what the exported graph computes)."""
    from ivf.models import branches

    old, branches.TIE_BREAK = branches.TIE_BREAK, EXPORT_TIE_BREAK
    try:
        yield
    finally:
        branches.TIE_BREAK = old


class ExportWrapper(nn.Module):
    """The network as a plain (disparity, confidence) function of tensors, at fixed iterations."""

    def __init__(self, model: nn.Module, iters: int):
        super().__init__()
        self.model, self.iters = model, int(iters)

    def forward(self, left: torch.Tensor, right: torch.Tensor, left_degraded: torch.Tensor | None = None):
        pred = self.model(left, right, iters=self.iters, left_degraded=left_degraded)
        return pred.disparity, pred.confidence


def input_names(model: nn.Module) -> list[str]:
    return ["left", "right"] + (["left_degraded"] if getattr(model, "needs_left_degraded", False) else [])


@dataclass
class ExportReport:
    path: Path
    seconds: float
    max_disparity_diff_px: float | None = None
    max_confidence_diff: float | None = None


def export_onnx(model: nn.Module, out: str | Path, height: int, width: int, iters: int,
                opset: int = 18) -> ExportReport:
    """Write `model` (eval mode) as ONNX for H×W inputs. Raises UserError for a size the network cannot take
    or a model without an ONNX graph (SGBM)."""
    if getattr(model, "name", "") == "sgbm":
        raise UserError("sgbm is OpenCV code, not a network: there is no ONNX graph to export")
    scale = getattr(getattr(model, "config", None), "input_scale", 1)
    if scale != 1:
        raise UserError(f"the graph is exported at the size it runs at: leave input_scale at 1 (got {scale:g}) and "
                        f"give --height/--width of the resized pair instead (e.g. {round(height * scale)}x"
                        f"{round(width * scale)})")
    divisor = getattr(getattr(model, "config", None), "pad_divisor", 32)
    if height < divisor or width < divisor:
        raise UserError(f"--height/--width must be at least {divisor} px for this network, got {height}x{width}")
    model = model.eval()
    names = input_names(model)
    example = tuple(torch.rand(1, 3, height, width) * 255 for _ in names)
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    start = time.perf_counter()
    with warnings.catch_warnings(), torch.no_grad(), defined_ties():
        warnings.simplefilter("ignore")  # tracer warnings about Python ints: the size is fixed on purpose
        torch.onnx.export(ExportWrapper(model, iters), example, str(out), input_names=names,
                          output_names=["disparity", "confidence"], dynamo=True, opset_version=opset,
                          verbose=False, external_data=False)  # one self-contained file
    return ExportReport(out, time.perf_counter() - start)


def onnx_session(path: str | Path, threads: int | None = None):
    """An onnxruntime CPU session (onnxruntime is the optional `onnx` extra)."""
    try:
        import onnxruntime as ort
    except ImportError:
        raise UserError("onnxruntime is not installed: pip install -e .[onnx]") from None
    options = ort.SessionOptions()
    if threads:
        options.intra_op_num_threads = int(threads)
    return ort.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])


def compare_with_torch(model: nn.Module, path: str | Path, inputs: tuple[torch.Tensor, ...], iters: int
                       ) -> dict[str, float]:
    """The ONNX file against PyTorch on `inputs`: max and mean |disparity difference| (px), the share of pixels
    off by more than 0.1 px, and max |confidence difference|; both sides break exact top-K ties alike."""
    session = onnx_session(path)
    feeds = {i.name: x.numpy() for i, x in zip(session.get_inputs(), inputs)}
    disp, conf = session.run(None, feeds)
    with torch.no_grad(), defined_ties():
        ref_disp, ref_conf = ExportWrapper(model.eval(), iters)(*inputs)
    diff = np.abs(disp - ref_disp.numpy())
    return {"max_px": float(diff.max()), "mean_px": float(diff.mean()), "share_over_0.1px": float((diff > 0.1).mean()),
            "confidence_max": float(np.abs(conf - ref_conf.numpy()).max())}
