"""The real validation pair scikit-image ships (ivf.data.realval): loads offline, GT checked, written in the
shared layout that `ivf eval` reads, not one of the evaluation scenes, clear errors when the files are gone."""
from __future__ import annotations

import numpy as np
import pytest

from ivf import io
from ivf.data import realval
from ivf.data.datasets import open_dataset
from ivf.errors import UserError
from ivf.geometry import disparity_to_depth

pytest.importorskip("skimage")


def test_the_pair_loads_with_its_gt_and_calibration():
    scene = realval.motorcycle()
    assert scene.left.shape == scene.right.shape == (500, 741, 3) and scene.left.dtype == np.uint8
    valid = np.isfinite(scene.disp)
    assert scene.disp.dtype == np.float32 and 0.85 < valid.mean() < 0.99
    assert 5 < np.nanmin(scene.disp) and np.nanmax(scene.disp) < 64
    # Middlebury's Motorcycle stands about 1.5–3 m from the rig (Z = f·B / (d + doffs))
    depth_m = disparity_to_depth(scene.disp, scene.calib)
    assert 1.0 < float(np.nanmedian(depth_m)) < 4.0


def test_write_gives_a_checked_scene_folder_that_eval_reads(tmp_path):
    out = realval.write(tmp_path)
    assert out == tmp_path / realval.SCENE_NAME
    text = (out / "SOURCE.md").read_text()
    assert text.count("GT beats all: True") == 2 and "Licence" in text
    scene = io.load_scene(out)
    assert scene.calib is not None and scene.calib.doffs == pytest.approx(31.086)
    assert scene.meta["cx_right"] == pytest.approx(311.193 + 31.086)
    ds = open_dataset("shared", tmp_path)
    assert len(ds) == 1


def test_it_is_not_an_evaluation_scene(shared_scenes):
    names = {p.name for p in shared_scenes}
    assert realval.SCENE_NAME not in names and not any("motorcycle" in n.lower() for n in names)


def test_missing_files_are_a_clear_error(monkeypatch, tmp_path):
    import skimage.data

    monkeypatch.setattr(skimage.data, "data_dir", str(tmp_path))
    with pytest.raises(UserError, match="lacks motorcycle_left.png.*reinstall scikit-image"):
        realval.motorcycle()
    assert realval.main([str(tmp_path / "out")]) == 2
