"""tools/init_gap.py: D^0 from a traced concatenation volume, and the split of a gap between two models."""
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tools"))

from init_gap import gap_split, init_disparity  # noqa: E402

from ivf.prediction import Prediction  # noqa: E402


def test_init_disparity_is_the_volume_soft_argmin_in_full_res_px_cut_out_of_the_padding():
    logits = torch.full((1, 12, 3, 4), -30.0)  # B,D,h,w: a sharp peak per pixel
    logits[0, 5, :, :2] = 0.0  # level 5 on the left half
    logits[0, 2, :, 2:] = 0.0  # level 2 on the right half
    pred = Prediction(disparity=torch.zeros(1, 1, 12, 16), volumes={"cat": torch.log_softmax(logits, 1)},
                      volume_scale=4, volume_origin=(2, 1))
    d0 = init_disparity(pred, (10, 12))  # H,W of the image inside the 12x16 padded grid
    assert d0.shape == (10, 12)
    assert d0[:, :6] == pytest.approx(20.0, abs=1e-4)  # columns 2..7 of the grid: level 5 * 4 px
    assert d0[:, 6:] == pytest.approx(8.0, abs=1e-4)  # columns 8..13: level 2 * 4 px


def test_init_disparity_refuses_a_model_without_a_concatenation_volume():
    pred = Prediction(disparity=torch.zeros(1, 1, 8, 8), volumes={"cor": torch.zeros(1, 4, 2, 2)})
    with pytest.raises(ValueError, match="concatenation volume"):
        init_disparity(pred, (8, 8))


def test_gap_split_names_the_scenes_that_carry_the_gap():
    rows = [{"scene": f"s{i}", "k": 1.0, "a": {"init": 2.0, "final": 1.0}, "b": {"init": 2.0, "final": 1.0}}
            for i in range(8)]
    rows[3]["a"] = {"init": 12.0, "final": 11.0}  # one gross failure of `a`, born in its volume
    rows[5]["a"] = {"init": 2.0, "final": 0.5}  # `a` better here
    out = gap_split(rows, "a", "b", top=1)
    assert out["gap_final"] == pytest.approx((10.0 - 0.5) / 8) and out["gap_init"] == pytest.approx(10.0 / 8)
    assert out["worst"] == [{"scene": "s3", "k": 1.0, "gap": 10.0}]
    assert out["worst_share"] == pytest.approx(100 * 10.0 / 9.5) and out["a_better"] == 1
    assert np.isclose(out["final"]["b"], 1.0) and out["pairs"] == 8
