"""tools/precision_by_region.py: the interior / edge / occluded split of a ground-truth disparity map."""
from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tools"))

from precision_by_region import regions  # noqa: E402


def test_regions_split_a_step_into_edge_band_interior_and_occlusion():
    gt = np.full((20, 40), 10.0, np.float32)
    gt[:, 20:] = 20.0  # a 10 px step between columns 19 and 20
    gt[0, 0] = np.nan  # unknown: in no region
    occluded = np.zeros_like(gt, bool)
    occluded[:, 20:23] = True
    masks = regions(gt, occluded, band=2)
    assert not any(m[0, 0] for m in masks.values())
    edge_cols = np.flatnonzero(masks["edge"].any(0))
    # columns 19/20 carry the step; dilated by 2: 17..22, of which 20..22 are occluded
    assert edge_cols.tolist() == [17, 18, 19]
    assert masks["occluded"][:, 20:23].all() and not masks["edge"][:, 20:23].any()
    assert masks["interior"][:, :17].sum() == 20 * 17 - 1 and not masks["interior"][:, 17:23].any()
    assert masks["interior"][:, 23:].all()
    total = sum(m.astype(int) for m in masks.values())
    assert total.max() == 1 and total.sum() == np.isfinite(gt).sum()  # a partition of the valid pixels
