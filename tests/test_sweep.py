"""ivf.evaluation.sweep and `ivf sweep`: factor parsing, one streamed row per (model, factor), the CLI."""
from __future__ import annotations

import argparse
import inspect
import json

import cv2
import numpy as np
import pytest
import torch

from ivf.errors import UserError
from ivf.evaluation import sweep as sw
from ivf.metrics import compute_metrics
from ivf.prediction import Prediction

H, W = 32, 48


class ScaledRightModel(torch.nn.Module):
    """Stub: disparity = gt + (factor the right view was shrunk by), so the error grows with k."""

    def __init__(self, gt: np.ndarray):
        super().__init__()
        self.register_buffer("gt", torch.from_numpy(np.nan_to_num(gt, nan=0.0))[None, None])  # 1,1,H,W

    def forward(self, left, right, *, iters, trace=False, left_degraded=None):
        factor = left.shape[-1] / right.shape[-1]
        return Prediction(disparity=self.gt + factor)


def _pair():
    rng = np.random.default_rng(0)
    wide = cv2.GaussianBlur(rng.integers(0, 256, (H, W + 3, 3)).astype(np.uint8), (0, 0), 1.0)
    left, right = wide[:, :W].copy(), wide[:, 3:].copy()  # left x matches right x - 3
    gt = np.full((H, W), 3.0, np.float32)
    gt[0] = np.nan
    return left, right, gt


def test_parse_factors_lists_and_ranges():
    assert sw.parse_factors("1,2,4") == (1.0, 2.0, 4.0)
    factors = sw.parse_factors("1:8:0.5")
    assert len(factors) == 15 and factors[0] == 1.0 and factors[-1] == 8.0 and factors[1] == 1.5
    assert sw.parse_factors("2:3:0.3") == (2.0, 2.3, 2.6, 2.9)
    for bad in ("0.5,2", "1:8", "8:1:1", "1:8:0", "a,b", ""):
        with pytest.raises(UserError, match="factors"):
            sw.parse_factors(bad)


def test_sweep_streams_one_row_per_model_and_factor():
    left, right, gt = _pair()
    models = {"a": ScaledRightModel(gt), "b": ScaledRightModel(gt)}
    rows_iter = sw.sweep_pair(left, right, gt, models, [1.0, 2.0, 4.0], "gray", iters=2)
    assert inspect.isgenerator(rows_iter)
    rows = list(rows_iter)
    assert [(r["model"], r["factor"]) for r in rows] == [("a", 1.0), ("b", 1.0), ("a", 2.0), ("b", 2.0),
                                                         ("a", 4.0), ("b", 4.0)]
    assert all(tuple(r) == sw.SWEEP_KEYS for r in rows)
    epes = [r["epe"] for r in rows if r["model"] == "a"]
    assert epes == pytest.approx([1.0, 2.0, 4.0], abs=1e-5)  # the stub's error is the factor
    expected = compute_metrics(np.nan_to_num(gt, nan=0.0) + 4.0, gt)
    assert rows[-1]["d1"] == pytest.approx(expected["d1"]) and rows[-1]["d1"] == 100.0
    assert rows[-1]["valid_px"] == (H - 1) * W


def test_sweep_rejects_mismatched_inputs():
    left, right, gt = _pair()
    model = {"a": ScaledRightModel(gt)}
    with pytest.raises(UserError, match="same size"):
        list(sw.sweep_pair(left, right[:, :-8], gt, model, [2.0]))
    with pytest.raises(UserError, match="ground truth"):
        list(sw.sweep_pair(left, right, gt[:-1], model, [2.0]))
    with pytest.raises(UserError, match="colour"):
        list(sw.sweep_pair(left, right, gt, model, [2.0], color="sepia"))


def test_sweep_panels_lay_out_models_by_factor():
    rows = [{"model": m, "factor": f, "epe": f * s, "d1": None if f == 2 else 10.0}
            for f in (1.0, 2.0) for m, s in (("x", 1.0), ("y", 2.0))]
    factors, panels = sw.sweep_panels(rows)
    assert factors == [1.0, 2.0]
    assert panels[0] == ("EPE (px)", {"x": [1.0, 2.0], "y": [2.0, 4.0]})
    assert panels[1] == ("D1 (%)", {"x": [10.0, None], "y": [10.0, None]})


def test_cli_sweep_with_sgbm_writes_json_and_plot(tmp_path, capsys):
    from ivf.commands import sweep as cmd
    from ivf.io import write_image

    left, right, gt = _pair()
    write_image(tmp_path / "l.png", left)
    write_image(tmp_path / "r.png", right)
    np.save(tmp_path / "gt.npy", gt)
    parser = argparse.ArgumentParser()
    cmd.add_arguments(parser)
    args = parser.parse_args(["--left", str(tmp_path / "l.png"), "--right", str(tmp_path / "r.png"),
                              "--gt", str(tmp_path / "gt.npy"), "--models", "sgbm", "--factors", "1:2:0.5",
                              "--out", str(tmp_path / "out")])
    assert cmd.run(args) == 0
    doc = json.loads((tmp_path / "out" / "sweep.json").read_text())
    assert [r["factor"] for r in doc["rows"]] == [1.0, 1.5, 2.0]
    assert cv2.imread(str(tmp_path / "out" / "sweep.png")) is not None
    assert "k=1.5" in capsys.readouterr().out
