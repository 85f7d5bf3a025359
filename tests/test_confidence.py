"""Per-pixel confidence (Prediction.confidence): range, resolution, and low where the pair is ambiguous."""
from __future__ import annotations

import functools

import numpy as np
import pytest
import torch

import ivf.models
from ivf.nn.confidence import box_mean, support_confidence, texture, window_mass, with_texture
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


def test_texture_support_by_hand():
    img = torch.full((2, 3, 40, 64), 128.0)
    img[:, :, :, 32:] = torch.tensor([0.0, 255.0]).repeat(16)  # right half: one-pixel stripes, std 127.5
    t = texture(img, window=9, sigma=2.0)
    assert t.shape == (2, 1, 40, 64) and float(t.min()) >= 0 and float(t.max()) <= 1
    assert float(t[..., :27].max()) == 0.0  # flat, farther than the half window from the stripes
    assert float(t[..., 37:].min()) == 1.0
    noise = 128 + torch.randn(1, 1, 64, 64, generator=torch.Generator().manual_seed(0)).expand(-1, 3, -1, -1)
    low = texture(noise, window=17, sigma=2.0)[..., 8:-8, 8:-8]  # std 1 grey level: half of sigma
    assert 0.4 < float(low.mean()) < 0.6


def test_box_mean_is_the_two_dimensional_pool():
    x = torch.rand(2, 3, 21, 30, generator=torch.Generator().manual_seed(1))
    ref = torch.nn.functional.avg_pool2d(x, 9, stride=1, padding=4, count_include_pad=False)
    assert torch.allclose(box_mean(x, 9), ref, atol=1e-6)


def test_texture_scales_a_support_where_the_left_view_is_flat():
    support = torch.full((1, 1, 40, 64), 0.9)
    img = torch.full((1, 3, 40, 64), 128.0)
    img[:, :, :, 32:] = torch.tensor([0.0, 255.0]).repeat(16)
    conf = with_texture(support, img)
    assert float(conf[..., :20].max()) == 0.0 and float(conf[..., 44:].min()) == pytest.approx(0.9)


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


@pytest.mark.parametrize("name", ["sgbm", "igev", "mc", "ivf"])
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
