"""ivf.evaluation.distortion (the DD study), its plots and the `ivf analyze` command on a stub volume model."""
from __future__ import annotations

import argparse
import json
import math

import cv2
import numpy as np
import pytest
import torch
import torch.nn.functional as F

from ivf.degradation import align_tensor
from ivf.errors import UserError
from ivf.evaluation import distortion as dd
from ivf.evaluation import plots
from ivf.evaluation.evaluate import SceneRef
from ivf.io import Scene

H, W, LEVELS = 32, 48, 6


class VolumeStub(torch.nn.Module):
    """A model with IGEV-like `cost_volumes`: per-level -|L - shift(R)| at 1/4 resolution (logits)."""

    name = "stub"

    def cost_volumes(self, left, right, left_degraded=None, *, scale=None):
        right = align_tensor(right, left.shape[-2:])  # B,3,H,W
        lum_l = F.avg_pool2d(left.mean(1, keepdim=True), 4)  # B,1,H/4,W/4
        lum_r = F.avg_pool2d(right.mean(1, keepdim=True), 4)  # B,1,H/4,W/4
        levels = [-(lum_l - torch.roll(lum_r, d, dims=-1)).abs()[:, 0] / 8 for d in range(LEVELS)]
        cor = torch.stack(levels, 1)  # B,D,H/4,W/4
        return {"cor": cor, "cat": 0.5 * cor}


def _pair(seed=0):
    rng = np.random.default_rng(seed)
    left = cv2.GaussianBlur(rng.integers(0, 256, (H, W, 3)).astype(np.uint8), (0, 0), 1.5)
    right = np.roll(left, -2, axis=1)
    return left, right


def test_kl_matches_a_hand_computed_value():
    p_logits = torch.log(torch.tensor([0.5, 0.5])).view(1, 2, 1, 1)
    q_logits = torch.log(torch.tensor([0.9, 0.1])).view(1, 2, 1, 1)
    expected = 0.5 * math.log(0.5 / 0.9) + 0.5 * math.log(0.5 / 0.1)
    value = dd.distribution_distortion(p_logits, q_logits)
    assert value.shape == (1, 1, 1)
    assert value.item() == pytest.approx(expected, rel=1e-6)
    # not symmetric: KL(q‖p) differs
    assert dd.distribution_distortion(q_logits, p_logits).item() != pytest.approx(expected, rel=1e-3)


def test_kl_of_identical_and_shifted_logits_is_zero():
    x = torch.randn(2, 7, 3, 4)
    assert torch.all(dd.distribution_distortion(x, x) == 0)
    assert dd.distribution_distortion(x + 5.0, x).abs().max() < 1e-6  # softmax is shift-invariant


def test_kl_is_finite_and_non_negative_under_extreme_costs():
    g = torch.Generator().manual_seed(0)
    case = (torch.rand(2, 48, 5, 6, generator=g) * 2 - 1) * 1e4  # ±1e4
    ideal = (torch.rand(2, 48, 5, 6, generator=g) * 2 - 1) * 1e4
    out = dd.distribution_distortion(case, ideal)
    assert out.shape == (2, 5, 6)
    assert torch.isfinite(out).all() and (out >= 0).all()
    assert out.max() > 100  # peaked, disagreeing distributions: a large but finite distortion
    one_hot = torch.full((1, 4, 1, 1), -1e4)
    one_hot[0, 2] = 1e4
    assert dd.distribution_distortion(one_hot, one_hot).item() == 0.0
    masked = torch.tensor([0.0, -math.inf, 1.0, 2.0]).view(1, 4, 1, 1)  # -inf = probability 0
    assert math.isfinite(dd.distribution_distortion(masked, torch.zeros(1, 4, 1, 1)).item())


def test_kl_rejects_nan_and_mismatched_shapes():
    x = torch.zeros(1, 3, 2, 2)
    with pytest.raises(ValueError, match="NaN"):
        dd.distribution_distortion(x.clone().fill_(float("nan")), x)
    with pytest.raises(ValueError, match="shape"):
        dd.distribution_distortion(x, torch.zeros(1, 4, 2, 2))


def test_identity_case_gives_zero_distortion():
    left, right = _pair()
    maps = dd.distortion_maps(VolumeStub(), left, right, factor=1.0, color="rgb")
    assert set(maps.dd) == {"cor", "cat"}
    for volume in maps.dd:
        for case in dd.COMPARED:
            assert maps.dd[volume][case].shape == (H // 4, W // 4)
            assert np.all(maps.dd[volume][case] == 0)


def test_degraded_input_distorts_and_statistic_is_in_range():
    left, right = _pair(1)
    gt = np.full((H, W), 2.0, np.float32)
    gt[: H // 2] = np.nan  # top half unknown → those volume pixels are not counted
    maps = dd.distortion_maps(VolumeStub(), left, right, factor=4.0, color="gray", gt_px=gt)
    assert maps.valid.shape == (H // 4, W // 4) and maps.valid.sum() == (H // 8) * (W // 4)
    assert maps.dd["cor"]["asym"].max() > 0 and maps.dd["cor"]["degraded"].max() > 0
    row = dd.distortion_row("p", 4.0, "gray", "cor", maps)
    assert row["valid_px"] == int(maps.valid.sum())
    assert 0 <= row["lower_pct"] <= 100 and row["dd_asym_mean"] > 0


def test_lower_dd_percent_hand_case():
    asym = np.array([[1.0, 2.0], [3.0, 0.5]])
    degraded = np.array([[0.5, 2.0], [1.0, 1.0]])
    valid = np.array([[True, True], [True, False]])
    pct, lower, n_valid = dd.lower_dd_percent(asym, degraded, valid)
    assert (lower, n_valid) == (2, 3)  # tie at (0,1) is not "lower"; (1,1) is invalid
    assert pct == pytest.approx(200 / 3)
    assert dd.lower_dd_percent(asym, degraded, np.zeros((2, 2), bool)) == (None, 0, 0)


def test_summary_pools_pixels_over_scenes():
    rows = [{"scene": "a", "factor": 2.0, "color": "gray", "volume": "cor", "dd_asym_mean": 1.0,
             "dd_degraded_mean": 0.5, "lower_pct": 100.0, "lower_px": 10, "valid_px": 10},
            {"scene": "b", "factor": 2.0, "color": "gray", "volume": "cor", "dd_asym_mean": 3.0,
             "dd_degraded_mean": 4.0, "lower_pct": 0.0, "lower_px": 0, "valid_px": 30}]
    (entry,) = dd.summarize_distortion(rows)
    assert entry["lower_pct"] == pytest.approx(25.0)
    assert entry["dd_asym_mean"] == pytest.approx(2.5) and entry["scenes"] == 2 and entry["valid_px"] == 40


def test_model_without_volumes_is_a_user_error():
    left, right = _pair()
    with pytest.raises(UserError, match="cost volumes"):
        dd.distortion_maps(torch.nn.Identity(), left, right, factor=2.0)


def test_run_analysis_writes_a_map_per_scene_factor_volume(tmp_path):
    left, right = _pair(2)
    scene = Scene(name="toy", left=left, right=right, disp=np.full((H, W), 2.0, np.float32))
    rows = list(dd.run_analysis(VolumeStub(), [SceneRef("toy", lambda: scene)], [2.0, 4.0], "gray",
                                map_dir=tmp_path / "maps", progress=False))
    assert [(r["factor"], r["volume"]) for r in rows] == [(2.0, "cor"), (2.0, "cat"), (4.0, "cor"), (4.0, "cat")]
    files = sorted(p.name for p in (tmp_path / "maps").iterdir())
    assert files == ["toy_k2_gray_cat.png", "toy_k2_gray_cor.png", "toy_k4_gray_cat.png", "toy_k4_gray_cor.png"]
    image = cv2.imread(str(tmp_path / "maps" / files[0]))
    assert image is not None and image.shape[1] >= 3 * 320


@pytest.mark.parametrize("backend", ["opencv", "matplotlib"])
def test_line_plot_writes_a_png_with_either_backend(tmp_path, backend):
    if backend == "matplotlib" and not plots.have_matplotlib():
        pytest.skip("matplotlib is not installed")
    path = plots.line_plot(tmp_path / f"{backend}.png", [2, 4, 8],
                           [("% pixels", {"cor": [60.0, None, 80.0], "cat": [40.0, 45.0, 50.0]})],
                           xlabel="k", title="t", hline=50.0, backend=backend)
    image = cv2.imread(str(path))
    assert image is not None and image.shape[0] > 100 and image.std() > 0


def test_legend_goes_to_the_corner_with_fewest_points():
    area, size = (0, 0, 200, 100), (50, 30)
    assert plots.legend_corner(area, size, []) == (6, 6)  # nothing drawn: top-left
    top_left_busy = [(10.0, 10.0), (20.0, 15.0)]
    assert plots.legend_corner(area, size, top_left_busy) == (144, 6)  # top-right
    everywhere_but_bottom_right = top_left_busy + [(180.0, 10.0), (10.0, 90.0)]
    assert plots.legend_corner(area, size, everywhere_but_bottom_right) == (144, 64)


def test_dd_panel_marks_invalid_pixels_grey():
    asym = np.array([[1.0, 2.0], [0.0, 4.0]], np.float32)
    degraded = np.array([[0.5, 3.0], [0.0, 1.0]], np.float32)
    valid = np.array([[True, True], [True, False]])
    panel = plots.dd_panel(asym, degraded, valid, title="x", min_width=64)
    assert panel.ndim == 3 and panel.dtype == np.uint8
    assert panel.shape[1] == 3 * 64
    tile = panel[44:, 128:]  # the "(c) < (b)" tile under the two caption bars (22 px each)
    assert tuple(tile[0, 0]) == (60, 180, 60) and tuple(tile[0, 63]) == (60, 60, 200)  # lower / not lower
    assert tuple(tile[63, 63]) == (128, 128, 128)  # invalid


def test_cli_analyze_with_a_stub_model(tmp_path, monkeypatch, capsys):
    from ivf.commands import analyze as cmd
    from ivf.evaluation import evaluate as ev
    from ivf.io import save_scene

    left, right = _pair(3)
    save_scene(tmp_path / "data" / "toy", Scene(name="toy", left=left, right=right,
                                                 disp=np.full((H, W), 2.0, np.float32)))
    monkeypatch.setattr(ev, "build_models", lambda names, *a, **k: ({names[0]: VolumeStub()}, ["stub weights"]))
    parser = argparse.ArgumentParser()
    cmd.add_arguments(parser)
    args = parser.parse_args(["--data", str(tmp_path / "data"), "--out", str(tmp_path / "out"),
                              "--factors", "2,4", "--no-progress"])
    assert cmd.run(args) == 0
    doc = json.loads((tmp_path / "out" / "distortion.json").read_text())
    assert doc["factors"] == [2.0, 4.0] and len(doc["rows"]) == 4
    assert {(s["factor"], s["volume"]) for s in doc["summary"]} == {(2.0, "cor"), (2.0, "cat"), (4.0, "cor"),
                                                                     (4.0, "cat")}
    assert (tmp_path / "out" / "fig2d.png").is_file() and len(list((tmp_path / "out" / "maps").iterdir())) == 4
    assert "correlation" in capsys.readouterr().out


def test_unpadded_window_and_valid_mask_on_a_padded_grid():
    # 30×50 padded to 32×64 (divisor 32): pad (left 7, right 7, top 1, bottom 1); stride-4 volume 8×16
    pad, rows, cols = dd.unpadded_window((30, 50), (8, 16), divisor=32)
    assert pad == (7, 7, 1, 1)
    assert (rows.start, rows.stop, cols.start, cols.stop) == (0, 8, 1, 15)
    gt = np.full((30, 50), 5.0, np.float32)
    gt[:, 25:] = np.nan
    valid = dd.volume_valid_mask(gt, (8, 16), divisor=32)
    assert valid.shape == (8, 14)
    assert not valid[:, 0].any()  # cell column 1 of the grid is 3/4 padding
    assert valid[:, 1:7].all() and not valid[:, 7:].any()  # GT unknown on the right half
    assert dd.volume_valid_mask(np.full((32, 64), 300.0, np.float32), (8, 16), divisor=32).sum() == 0


@pytest.mark.slow
def test_real_igev_volumes_give_a_crop_over_the_image():
    import ivf.models

    torch.manual_seed(0)
    model = ivf.models.load("igev", size="small", random_weights=True)
    left, right = _pair(4)  # 32×48: padded to the model's divisor, cropped back here
    maps = dd.distortion_maps(model, left, right, factor=2.0, color="gray", gt_px=np.full((H, W), 2.0, np.float32))
    scale = model.volume_scale
    assert set(maps.dd) == {"cor", "cat"}
    assert maps.dd["cor"]["asym"].shape == maps.valid.shape
    assert abs(maps.valid.shape[0] - H / scale) <= 1 and abs(maps.valid.shape[1] - W / scale) <= 1
    for volume in maps.dd:
        for case in dd.COMPARED:
            assert np.isfinite(maps.dd[volume][case]).all() and (maps.dd[volume][case] >= 0).all()


class SelfDegradingStub(VolumeStub):
    """Like ivf / mc+a: the correlation volume is built from I_L' — inferred by the model (here: the left blurred)
    when the caller gives none — so a study that omits left_degraded measures case (c) twice."""

    def cost_volumes(self, left, right, left_degraded=None, *, scale=None):
        cor_left = left_degraded if left_degraded is not None else F.avg_pool2d(left, 5, 1, 2)
        return {"cor": super().cost_volumes(cor_left, right)["cor"], "cat": super().cost_volumes(left, right)["cat"]}


def test_case_b_feeds_the_plain_left_view_to_models_that_degrade_it_themselves():
    left, right = _pair()
    maps = dd.distortion_maps(SelfDegradingStub(), left, right, factor=4.0, color="gray")
    assert not np.allclose(maps.dd["cor"]["asym"], maps.dd["cor"]["degraded"])
    plain = dd.distortion_maps(VolumeStub(), left, right, factor=4.0, color="gray")
    np.testing.assert_allclose(maps.dd["cor"]["asym"], plain.dd["cor"]["asym"], atol=1e-6)  # (b) = I_L, not I_L'
