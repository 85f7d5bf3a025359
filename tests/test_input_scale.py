"""Test-time input scale (config `input_scale`, ivf.models.input_scale): answers at the pair's size and pixels."""
import numpy as np
import pytest
import torch
from conftest import make_pair, to_tensor
from test_models import pair, tiny

from ivf.errors import UserError
from ivf.models import load
from ivf.models.input_scale import (
    budget_scale,
    check_input_scale,
    check_scale_budget,
    coarse_disparity_px,
    run_at_scale,
    scaled_size,
)
from ivf.prediction import IterationRecord, Prediction


def test_run_at_scale_resizes_views_and_maps_every_output_back():
    seen = {}
    records = []

    def fake(left, right, *, left_degraded=None, on_iteration=None, iters=1):
        seen["left"], seen["right"] = tuple(left.shape), tuple(right.shape)
        seen["ld"] = None if left_degraded is None else tuple(left_degraded.shape)
        h, w = left.shape[-2:]
        disp = torch.full((1, 1, h, w), 5.0)  # 5 px of the resized pair
        on_iteration(IterationRecord(iteration=1, phase=1, disp_cat=disp, peaks=torch.full((1, 2, 3, 4), 8.0)))
        return Prediction(disparity=disp, disp_cat_seq=[disp], confidence=torch.full((1, 1, h, w), 0.5),
                          trace=[], volume_scale=8, volume_origin=(4, 2))

    left, right = torch.rand(1, 3, 64, 96) * 255, torch.rand(1, 3, 32, 48) * 255
    pred = run_at_scale(fake, 0.5, left, right, left_degraded=left.clone(), on_iteration=records.append)
    assert seen == {"left": (1, 3, 32, 48), "right": (1, 3, 16, 24), "ld": (1, 3, 32, 48)}
    assert pred.disparity.shape == (1, 1, 64, 96) and torch.allclose(pred.disparity, torch.tensor(10.0))
    assert torch.allclose(pred.disp_cat_seq[0], torch.tensor(10.0))
    assert pred.confidence.shape == (1, 1, 64, 96) and torch.allclose(pred.confidence, torch.tensor(0.5))
    assert pred.volume_scale == 16 and pred.volume_origin == (8, 4)
    assert records[0].disp_cat.shape == (1, 1, 64, 96) and torch.allclose(records[0].disp_cat, torch.tensor(10.0))
    assert torch.allclose(records[0].peaks, torch.tensor(16.0))


@pytest.mark.parametrize("bad", [0, -1, float("nan"), float("inf"), 4.5, "half"])
def test_bad_scales_are_refused_with_the_range(bad):
    with pytest.raises(UserError, match=r"input_scale must be a factor in \(0, 4\]"):
        check_input_scale(bad)


def test_a_scale_that_leaves_too_few_pixels_is_refused():
    assert scaled_size((64, 96), 0.5) == (32, 48)
    with pytest.raises(UserError, match="below 32 px"):
        scaled_size((48, 96), 0.5)


@pytest.mark.parametrize("scale", [0.5, 1.5])
def test_sgbm_at_another_scale_answers_in_the_pairs_pixels(scale):
    left, right, gt = make_pair(h=96, w=160, disp=8)
    plain = load("sgbm")(to_tensor(left), to_tensor(right)).disparity[0, 0].numpy()
    scaled = load("sgbm", settings=[f"input_scale={scale}"])(to_tensor(left), to_tensor(right)).disparity[0, 0].numpy()
    assert scaled.shape == plain.shape == gt.shape
    interior = (slice(12, -12), slice(24, -12))
    assert abs(float(np.median(scaled[interior])) - 8.0) < 0.5  # 8 px, not 8·s
    assert abs(float(np.median(plain[interior])) - 8.0) < 0.3


def test_a_network_at_another_scale_keeps_the_contract_and_probes_the_pairs_pixels():
    model = tiny("ivf", input_scale=0.5).eval()
    assert model.volume_scale == 16  # stride 8 of the half-size pair
    left, right, _ = pair(h=128, w=192)
    small_right = torch.nn.functional.interpolate(right, scale_factor=0.5, mode="bilinear")
    records = []
    with torch.no_grad():
        pred = model(left, small_right, iters=3, trace=True, on_iteration=records.append)
        vols = model.cost_volumes(left, small_right)
    assert pred.disparity.shape == (1, 1, 128, 192) and pred.confidence.shape == (1, 1, 128, 192)
    assert all(r.disp_cat.shape == (1, 1, 128, 192) for r in pred.trace) and len(records) == 3
    assert pred.volume_scale == 16
    curves = pred.cost_at(191, 127)  # the last pixel of the pair lands in the volume grid
    for c in curves.values():
        assert abs(c.probabilities.sum() - 1) < 1e-4 and c.disparities[1] == 16
    assert {k: v.shape[-2:] for k, v in vols.items()} == {k: v.shape[-2:] for k, v in pred.volumes.items()}


def test_the_scale_is_a_setting_and_one_is_the_plain_forward():
    torch.manual_seed(0)
    left, right, _ = pair()
    plain = tiny("igev").eval()
    same = tiny("igev", input_scale=1.0).eval()
    with torch.no_grad():
        assert torch.equal(plain(left, right, iters=2).disparity, same(left, right, iters=2).disparity)
    with pytest.raises(UserError, match="input_scale"):
        load("igev", size="small", random_weights=True, settings=["input_scale=0"])


def test_the_budget_keeps_a_scale_only_where_the_disparities_leave_room():
    assert budget_scale(1.25, 128.0, 100.0) == 1.25  # 125 <= 128
    assert budget_scale(1.25, 128.0, 103.0) == 1.0  # 128.75 > 128: the pair stays at its size
    assert budget_scale(1.25, 0.0, 500.0) == 1.25  # budget off
    assert budget_scale(1.0, 10.0, 500.0) == 1.0
    disp = torch.zeros(2, 1, 10, 10)
    disp[1, 0] = torch.arange(100, dtype=torch.float32).view(10, 10)  # item 1's 99th percentile: 98.01
    assert coarse_disparity_px(disp) == pytest.approx(98.01, abs=1e-3)  # a batch: its largest item
    with pytest.raises(UserError, match="scale_budget_px must be 0"):
        check_scale_budget(-1.0)
    with pytest.raises(UserError, match="scale_budget_px must be 0"):
        tiny("ivf", scale_budget_px=float("nan"))


@pytest.mark.parametrize("coarse_px, expected", [(40.0, 1.25), (60.0, 1.0)])
def test_a_network_with_a_budget_runs_a_coarse_pass_and_then_the_scale_it_allows(monkeypatch, coarse_px, expected):
    model = tiny("ivf", input_scale=1.25, scale_budget_px=64.0).eval()
    calls = []
    real = model._predict

    def spy(left, right, **kw):
        calls.append(tuple(left.shape[-2:]))
        if len(calls) == 1:  # the coarse pass: a pair whose disparities reach coarse_px (its own px: half)
            h, w = left.shape[-2:]
            return Prediction(disparity=torch.full((1, 1, h, w), coarse_px / 2))
        return real(left, right, **kw)

    monkeypatch.setattr(model, "_predict", spy)
    left, right, _ = pair(h=128, w=192)
    with torch.no_grad():
        pred = model(left, right, iters=2, trace=True)
    scaled = (160, 240) if expected == 1.25 else (128, 192)
    assert calls == [(64, 96), scaled]
    assert pred.input_scale == expected and pred.disparity.shape == (1, 1, 128, 192)
    assert pred.volume_scale == pytest.approx(8 / expected)
    calls.clear()
    with torch.no_grad():  # the probe's volumes: the run's grid when its scale is given, no coarse pass
        vols = model.cost_volumes(left, right, scale=pred.input_scale)
    assert calls == [] and {k: v.shape for k, v in vols.items()} == {k: v.shape for k, v in pred.volumes.items()}


def test_without_a_budget_no_coarse_pass_runs(monkeypatch):
    model = tiny("ivf", input_scale=1.25).eval()
    left, right, _ = pair(h=64, w=96)
    monkeypatch.setattr(model, "_predict", lambda *a, **k: pytest.fail("no pass may run"))
    assert model.run_scale(left, right) == 1.25


@pytest.mark.parametrize("factor, coarse", [(1.0, True), (2.0, True), (4.0, False)])
def test_the_budget_applies_only_up_to_its_largest_factor(monkeypatch, factor, coarse):
    """scale_max_factor K = 2: a right view K times narrower (an odd width, rounded) still gets the coarse pass and
    the scale; one 4 times narrower runs at its own size without a pass."""
    from ivf.degradation import low_res_size

    model = tiny("ivf", input_scale=1.25, scale_budget_px=64.0, scale_max_factor=2.0).eval()
    left, right, _ = pair(h=64, w=97)
    h, w = low_res_size((64, 97), factor)
    right = torch.nn.functional.interpolate(right, size=(h, w), mode="bilinear", align_corners=False)
    calls = []
    monkeypatch.setattr(model, "_predict", lambda l, r, **k: calls.append(1) or Prediction(
        disparity=torch.full((1, 1, *l.shape[-2:]), 2.0)))
    assert model.run_scale(left, right) == (1.25 if coarse else 1.0)
    assert calls == ([1] if coarse else [])
