"""tools/interior_error.py: the bias / slope / drift / noise split and the grid-locking histogram."""
from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tools"))

from interior_error import BINS, frac_histogram, scene_stats  # noqa: E402


def test_scene_stats_separate_a_surface_offset_from_pixel_noise():
    rng = np.random.default_rng(0)
    gt = np.tile(np.linspace(10, 50, 64, dtype=np.float32), (48, 1))  # a slanted plane
    mask = np.ones_like(gt, bool)
    offset = np.where(np.arange(64) < 32, 0.5, -0.5).astype(np.float32)[None]  # two halves shifted apart
    noise = rng.choice([-0.1, 0.1], size=gt.shape).astype(np.float32)
    st = scene_stats(gt + offset + noise, gt, mask, window=5)
    assert abs(st["slope"] - 1) < 0.05
    # the shift is shared by each half's surface; the ±0.1 px alternation is pixel noise
    assert 0.4 < st["drift"] < 0.6 and 0.05 < st["noise"] < 0.15
    compressed = scene_stats(30 + 0.8 * (gt - 30), gt, mask, window=5)
    assert abs(compressed["slope"] - 0.8) < 1e-3 and abs(compressed["bias"]) < 0.5


def test_frac_histogram_flags_predictions_drawn_to_the_grid():
    gt = np.linspace(0, 64, 100_000, endpoint=False)
    assert np.allclose(frac_histogram(gt, 8), 1 / BINS, atol=1e-3)  # uniform: no locking
    locked = 8 * np.round(gt / 8) + 0.3 * (gt - 8 * np.round(gt / 8))  # pulled 70 % of the way to a multiple of 8
    h = frac_histogram(locked, 8)
    assert np.isclose(h.sum(), 1) and h[0] + h[-1] > 0.5 and h[3] + h[4] == 0
