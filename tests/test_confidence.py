"""Per-pixel confidence (Prediction.confidence): range, resolution, and low where the pair is ambiguous."""
from __future__ import annotations

import functools

import numpy as np
import pytest
import torch

import ivf.models
from ivf.nn.confidence import joint_confidence, support_confidence, window_mass
from tests.conftest import make_pair


def _tensor(img: np.ndarray) -> torch.Tensor:
    return torch.from_numpy(img.astype(np.float32)).permute(2, 0, 1)[None]  # 1,3,H,W


def _ambiguous_pair():
    """A textured pair (background 8 px, a 16 px foreground block) with a flat grey square pasted into both
    views at the same place: inside it every disparity matches equally well (textureless)."""
    left, right, disp = make_pair(h=96, w=160, disp=8, fg_disp=16, seed=3)
    flat = (slice(10, 40), slice(100, 140))
    left, right = left.copy(), right.copy()
    left[flat], right[flat] = 128, 128
    return left, right, disp, flat


def test_window_mass_by_hand():
    prob = torch.tensor([0.1, 0.2, 0.4, 0.2, 0.1]).view(1, 5, 1, 1)
    assert window_mass(prob, torch.tensor(2.0).view(1, 1, 1, 1)).item() == pytest.approx(0.8)
    half = window_mass(prob, torch.tensor(2.5).view(1, 1, 1, 1)).item()
    assert half == pytest.approx(0.5 * 0.2 + 0.4 + 0.2 + 0.5 * 0.1)
    flat = torch.full((1, 5, 1, 1), 0.2)
    peaked = torch.tensor([0.0, 0.0, 1.0, 0.0, 0.0]).view(1, 5, 1, 1)
    d = torch.tensor(2.0).view(1, 1, 1, 1)
    assert window_mass(peaked, d) > window_mass(flat, d)
    conf = support_confidence(torch.randn(2, 6, 3, 4), torch.rand(2, 1, 24, 32) * 40, stride=8)
    assert conf.shape == (2, 1, 24, 32) and conf.min() >= 0 and conf.max() <= 1


def test_joint_confidence_is_low_when_either_volume_disagrees():
    d = torch.full((1, 1, 8, 8), 16.0)  # level 2 at stride 8
    sharp = torch.full((1, 5, 1, 1), -30.0)
    sharp[:, 2] = 30.0  # all mass at the estimate
    flat = torch.zeros(1, 5, 1, 1)
    both = joint_confidence(sharp, sharp, d, stride=8)
    one = joint_confidence(sharp, flat, d, stride=8)
    assert torch.allclose(both, torch.ones_like(both), atol=1e-4)
    expected = (support_confidence(sharp, d, 8) * support_confidence(flat, d, 8)).sqrt()
    assert torch.allclose(one, expected) and float(one.max()) < 0.8


# Known defect of the shipped 30,000-step networks (README "Confidence"): their support-based confidence is no
# lower inside the pasted textureless square than on the textured background (flat / textured means 0.40 / 0.37
# for ivf, 0.80 / 0.76 igev, 0.145 / 0.140 mc). The 20,000/10,000-step weights shipped before passed only narrowly
# (0.348 / 0.357, 0.707 / 0.716, 0.122 / 0.137); tools/confidence_textureless.py measures other squares. strict: a
# fix makes it pass.
TEXTURELESS_DEFECT = pytest.mark.xfail(strict=True, reason="the shipped networks' confidence misses textureless "
                                       "ambiguity on this pair (README 'Confidence')")


@functools.cache  # one forward per model for both tests below
def _confidence_on_ambiguous_pair(name):
    model = ivf.models.load(name, quiet=True)
    left, right, disp, flat = _ambiguous_pair()
    with torch.no_grad():
        pred = model(_tensor(left), _tensor(right))
    return pred, disp, flat


@pytest.mark.parametrize("name", ["sgbm", "igev", "mc", "ivf"])
def test_confidence_is_full_resolution_and_in_range(name):
    pred, _, _ = _confidence_on_ambiguous_pair(name)
    conf = pred.confidence
    assert conf is not None and conf.shape == pred.disparity.shape == (1, 1, 96, 160)
    assert float(conf.min()) >= 0.0 and float(conf.max()) <= 1.0


@pytest.mark.parametrize("name", ["sgbm", *(pytest.param(n, marks=TEXTURELESS_DEFECT) for n in ("igev", "mc", "ivf"))])
def test_confidence_is_low_where_the_pair_is_textureless(name):
    pred, disp, flat = _confidence_on_ambiguous_pair(name)
    c = pred.confidence[0, 0].numpy()
    textured = np.ones_like(c, bool)
    textured[flat] = False
    textured[:, :24] = False  # the left border, whose matches leave the right image
    textured[np.isnan(disp)] = False
    assert c[flat].mean() < c[textured].mean()


def test_sgbm_confidence_drops_in_occlusions():
    left, right, disp = make_pair(h=96, w=160, disp=8, fg_disp=24, seed=5)
    pred = ivf.models.load("sgbm")(_tensor(left), _tensor(right))
    c = pred.confidence[0, 0].numpy()
    occluded = np.isnan(disp)  # make_pair marks the background pixels the foreground hides in the right view
    occluded[:, :24] = False
    assert occluded.sum() > 50
    visible = ~np.isnan(disp)
    visible[:, :24] = False
    assert c[occluded].mean() < 0.5 * c[visible].mean()


def test_training_mode_has_no_confidence():
    model = ivf.models.load("igev", random_weights=True).train()
    left, right, _ = make_pair(h=64, w=96)
    assert model(_tensor(left), _tensor(right), iters=1).confidence is None
