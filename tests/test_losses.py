"""The training losses: the D^0 term's weight (--init-weight) scales that term only, and is validated."""
from __future__ import annotations

import pytest
import torch

from ivf.errors import UserError
from ivf.losses import init_loss, model_loss, sequence_loss, valid_mask
from ivf.prediction import Prediction
from ivf.training.config import TrainConfig


def _prediction() -> tuple[Prediction, torch.Tensor]:
    g = torch.Generator().manual_seed(0)
    gt = torch.rand(1, 1, 8, 12, generator=g) * 40
    seq = [gt + torch.randn(1, 1, 8, 12, generator=g) * s for s in (4.0, 2.0, 1.0)]
    pred = Prediction(disparity=seq[-1], disp_init=gt + 5.0, disp_cat_seq=seq, disp_cor_seq=[s + 1 for s in seq])
    return pred, gt


@pytest.mark.parametrize("name", ["ivf", "igev"])
def test_init_weight_scales_the_d0_term_and_nothing_else(name):
    pred, gt = _prediction()
    mask = valid_mask(gt, None)
    d0 = init_loss(pred.disp_init, gt, mask)
    assert float(d0) == pytest.approx(4.5)  # smooth-L1 of a 5 px error
    base, metrics = model_loss(name, pred, gt)
    weighted, metrics2 = model_loss(name, pred, gt, init_weight=2.0)
    assert float(weighted - base) == pytest.approx(float(d0), rel=1e-5)
    assert metrics2["epe"] == metrics["epe"]  # the metrics are of the final disparity, whatever the weights
    if name == "igev":
        assert float(base) == pytest.approx(float(d0 + sequence_loss(pred.disp_cat_seq, gt, mask)), rel=1e-5)


def test_mc_has_no_d0_term_to_weight():
    pred, gt = _prediction()
    assert float(model_loss("mc", pred, gt, init_weight=3.0)[0]) == pytest.approx(float(model_loss("mc", pred, gt)[0]))


@pytest.mark.parametrize("bad", [0.0, -1.0, float("nan"), float("inf")])
def test_a_bad_init_weight_is_refused_with_the_option_named(bad):
    with pytest.raises(UserError, match="--init-weight"):
        TrainConfig(model="ivf", data="synthetic", steps=10, out="RUNS/x", init_weight=bad)


def test_the_train_command_passes_init_weight_to_the_config():
    import argparse

    from ivf.commands.train import add_arguments, config_from_args

    parser = argparse.ArgumentParser()
    add_arguments(parser)
    args = parser.parse_args(["--model", "ivf", "--data", "synthetic", "--steps", "5", "--out", "RUNS/x",
                              "--init-weight", "2"])
    assert config_from_args(args).init_weight == 2.0
    assert TrainConfig.from_dict({k: v for k, v in config_from_args(args).to_dict().items()
                                  if k != "init_weight"}).init_weight == 1.0  # an older run's state: the papers'
