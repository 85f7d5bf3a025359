"""The GT photometric check (ivf.data.warp_check): exact on a hand-built shift, bad input, gain, encodings."""
from __future__ import annotations

import numpy as np
import pytest

from ivf.data.warp_check import WRONG_ENCODINGS, encoding_check, gt_wins, warp_mae, warp_right, wrongly_encoded


def shifted_pair(d: int = 5, h: int = 24, w: int = 64, seed: int = 0, slope: int = 0):
    """A random-texture right view and the left view it gives at disparity d + slope·(y // 4) (whole px)."""
    rng = np.random.default_rng(seed)
    right = rng.uniform(0, 255, (h, w)).astype(np.float32)
    disp = np.repeat((d + slope * (np.arange(h) // 4)).astype(np.float32)[:, None], w, axis=1)  # H,W
    left = np.zeros((h, w), np.float32)  # columns x < d(y) have no match (kept black)
    for y in range(h):
        dy = int(disp[y, 0])
        left[y, dy:] = right[y, :w - dy]  # the left pixel x matches the right pixel x − d
    return left, right, disp


def test_the_true_shift_warps_exactly_and_the_border_is_outside():
    left, right, disp = shifted_pair()
    warped, inside = warp_right(right, disp)
    assert warped.shape == right.shape and inside.dtype == bool
    assert not inside[:, :5].any() and inside[:, 5:].all()  # x − d < 0 left of column d
    assert np.allclose(warped[inside], left[inside])
    assert warp_mae(left, right, disp) == pytest.approx(0.0, abs=1e-4)
    assert warp_mae(left, right, disp + 1) > 20  # random texture: one pixel off is far off


def test_nan_is_outside_and_an_empty_mask_gives_nan():
    left, right, disp = shifted_pair()
    disp[:, 40:] = np.nan
    _, inside = warp_right(right, disp)
    assert not inside[:, 40:].any()
    assert np.isnan(warp_mae(left, right, disp, np.zeros(disp.shape, bool)))


def test_normalise_removes_a_gain_and_offset_between_the_cameras():
    left, right, disp = shifted_pair()
    brighter = right * 0.6 + 30
    assert warp_mae(left, brighter, disp) > 10
    assert warp_mae(left, brighter, disp, normalise=True) < 0.5


def test_colour_views_use_the_channel_mean():
    left, right, disp = shifted_pair()
    left3, right3 = np.stack([left] * 3, axis=2), np.stack([right, right, right + 6], axis=2)
    assert warp_mae(left3, right3, disp) == pytest.approx(2.0, abs=0.05)  # |0 + 0 + 6| / 3 inside


def test_encoding_check_prefers_the_gt_and_names_every_wrong_encoding():
    left, right, disp = shifted_pair(d=4, w=96, slope=2)
    mae = encoding_check(left, right, disp)
    assert set(mae) == {"gt", *WRONG_ENCODINGS}
    assert gt_wins(mae) and mae["gt"] < 1e-3
    assert not gt_wins({**mae, "x1.1": 0.0})
    assert np.array_equal(wrongly_encoded(disp, "flipud"), np.flipud(disp))


def test_bad_input_is_refused_clearly():
    left, right, disp = shifted_pair()
    with pytest.raises(ValueError, match="does not match"):
        warp_right(right, disp[:, :10])
    with pytest.raises(ValueError, match="unknown encoding"):
        wrongly_encoded(disp, "x3")
