"""Augmentation: shapes, the asymmetric degradation, disparity scaling, sparse GT, determinism."""
from __future__ import annotations

import cv2
import numpy as np
import pytest

from ivf.data.augment import AugmentConfig, Augmentor, sample_degradation, source_size
from ivf.data.render import Layer, Surface, render
from ivf.data.synthetic import SyntheticConfig, generate
from ivf.data.warp_check import warp_mae
from ivf.degradation import Degradation, align, degrade, match_quality
from ivf.errors import UserError

SCENE = SyntheticConfig(height=80, width=112, max_disp=40.0, photometric=False)
CROP = (48, 64)
# every random part off: what remains is the crop (and the degradation when asked)
PLAIN = dict(crop=CROP, photometric=False, eraser_prob=0.0, spatial=False, yjitter=0, degrade=False)


def raw(seed: int = 0, cfg: SyntheticConfig = SCENE) -> dict:
    p = generate(seed, cfg)
    return {"left": p.left, "right": p.right, "disp": p.disp, "valid": None, "name": f"s{seed}",
            "occlusion": p.occlusion}


def test_output_shapes_and_types():
    out = Augmentor(AugmentConfig(crop=CROP, max_disp=40.0))(raw(), np.random.default_rng(0))
    for key in ("left", "right", "left_degraded"):
        assert out[key].shape == CROP + (3,) and out[key].dtype == np.float32
        assert out[key].min() >= 0 and out[key].max() <= 255
    assert out["disp"].shape == out["valid"].shape == CROP
    assert out["disp"].dtype == np.float32 and out["valid"].dtype == bool
    assert 1.0 <= out["factor"] <= 8.0 and out["color"] in ("rgb", "gray") and out["name"] == "s0"


def test_grey_right_view_and_left_degraded():
    cfg = AugmentConfig(crop=CROP, gray_prob=1.0, factors=(2.0,), asymmetric_prob=0.0)
    out = Augmentor(cfg)(raw(1), np.random.default_rng(1))
    assert out["color"] == "gray" and out["factor"] == 2.0
    for key in ("right", "left_degraded"):
        img = out[key]
        assert np.array_equal(img[..., 0], img[..., 1]) and np.array_equal(img[..., 1], img[..., 2])
    left = out["left"]
    assert np.abs(left[..., 0] - left[..., 1]).max() > 10  # the full-quality left view keeps its colour


def test_factor_is_applied_exactly_as_the_degradation_module_does():
    sample = raw(2)
    cfg = AugmentConfig(**{**PLAIN, "degrade": True, "factors": (4.0,), "gray_prob": 0.0})
    out = Augmentor(cfg)(sample, np.random.default_rng(3))
    assert out["factor"] == 4.0 and out["color"] == "rgb"
    # same crop with degradation off gives the clean views; rebuild the degraded ones from them
    clean = Augmentor(AugmentConfig(**PLAIN))(sample, np.random.default_rng(3))
    spec = Degradation(factor=4.0)
    np.testing.assert_array_equal(out["left"], clean["left"])
    small = degrade(clean["right"].astype(np.uint8), spec)
    assert small.shape == (12, 16, 3)
    np.testing.assert_allclose(out["right"], align(small.astype(np.float32), CROP), atol=1e-4)
    np.testing.assert_allclose(out["left_degraded"], match_quality(clean["left"], spec), atol=1e-4)
    # the aligned low-resolution view has lost detail
    detail = lambda img: np.abs(cv2.Laplacian(img.mean(axis=2), cv2.CV_32F)).mean()  # noqa: E731
    assert detail(out["right"]) < 0.5 * detail(clean["right"])
    np.testing.assert_array_equal(out["disp"], clean["disp"])


def test_no_degradation_when_off():
    out = Augmentor(AugmentConfig(**PLAIN))(raw(3), np.random.default_rng(0))
    assert out["factor"] == 1.0 and out["color"] == "rgb"
    np.testing.assert_array_equal(out["left_degraded"], out["left"])


@pytest.mark.parametrize("log2_scale,stretch", [(0.3, 0.0), (-0.15, 0.0), (0.2, 0.2)])
def test_disparity_follows_the_spatial_scale_warp_check(log2_scale, stretch):
    """With photometric parts off, the augmented GT still explains the augmented pair."""
    cfg = AugmentConfig(crop=CROP, photometric=False, eraser_prob=0.0, yjitter=0, degrade=False,
                        min_scale=log2_scale, max_scale=log2_scale, stretch_prob=1.0 if stretch else 0.0,
                        max_stretch=stretch, max_disp=1000.0)
    for seed in range(3):
        sample = raw(seed)
        out = Augmentor(cfg)(sample, np.random.default_rng(seed))
        mask = out["valid"]
        assert mask.mean() > 0.95
        gt = warp_mae(out["left"], out["right"], out["disp"], mask)
        for wrong in (out["disp"] * 0.9, out["disp"] * 1.1, out["disp"] + 2):
            assert gt < warp_mae(out["left"], out["right"], wrong, mask)
        # without stretch the disparity range scales by exactly the image scale
        if not stretch:
            s = 2.0 ** log2_scale
            s = max(s, (CROP[0] + 8) / SCENE.height, (CROP[1] + 8) / SCENE.width)
            assert out["disp"].max() <= sample["disp"].max() * s * 1.02 + 0.1


def test_two_layer_disparities_scale_exactly():
    h, w, d0, d1 = 60, 90, 4.0, 10.0
    tex = np.random.default_rng(0).uniform(0, 255, (h, w + 40, 3)).astype(np.float32)
    layers = [Layer(Surface(c=d0), 0, 0, np.ones((h, w + 40), bool), tex),
              Layer(Surface(c=d1), 30, 20, np.ones((20, 30), bool), tex[20:40, 30:60].copy())]
    pair = render(layers, h, w)
    sample = {"left": pair.left, "right": pair.right, "disp": pair.disp, "name": "two"}
    cfg = AugmentConfig(crop=(40, 64), photometric=False, eraser_prob=0.0, yjitter=0, degrade=False,
                        min_scale=0.25, max_scale=0.25, stretch_prob=0.0)
    out = Augmentor(cfg)(sample, np.random.default_rng(0))
    sx = round(w * 2 ** 0.25) / w
    values, counts = np.unique(np.round(out["disp"], 3), return_counts=True)
    top2 = {round(float(v), 3) for v in values[np.argsort(counts)[-2:]]}
    assert top2 == {round(d0 * sx, 3), round(d1 * sx, 3)}


def test_sparse_gt_is_splatted_not_interpolated():
    rng = np.random.default_rng(4)
    h, w = 70, 100
    disp = np.full((h, w), np.nan, np.float32)
    pick = rng.random((h, w)) < 0.2
    disp[pick] = rng.choice([10.0, 30.0], size=int(pick.sum()))
    sample = {"left": rng.integers(0, 255, (h, w, 3), dtype=np.uint8),
              "right": rng.integers(0, 255, (h, w, 3), dtype=np.uint8), "disp": disp, "sparse": True}
    cfg = AugmentConfig(crop=CROP, sparse_spatial_prob=1.0, min_scale=0.3, max_scale=0.3, degrade=False)
    out = Augmentor(cfg)(sample, np.random.default_rng(0))
    sx = round(w * 2 ** 0.3) / w
    vals = out["disp"][out["valid"]]
    assert 0.08 < out["valid"].mean() < 0.25  # still sparse, not filled in
    np.testing.assert_allclose(np.unique(vals), [10.0 * sx, 30.0 * sx], rtol=1e-5)
    assert np.isnan(out["disp"][~out["valid"]]).all()


def test_disparity_beyond_max_is_kept_but_invalid():
    h, w = 70, 90
    disp = np.full((h, w), 20.0, np.float32)
    disp[:, : w // 2] = 180.0
    sample = {"left": np.zeros((h, w, 3), np.uint8), "right": np.zeros((h, w, 3), np.uint8), "disp": disp}
    cfg = AugmentConfig(crop=CROP, photometric=False, eraser_prob=0.0, degrade=False, min_scale=0.3,
                        max_scale=0.3, stretch_prob=0.0, max_disp=192.0)
    out = Augmentor(cfg)(sample, np.random.default_rng(0))
    big = out["disp"] > 192
    assert big.any() and not out["valid"][big].any()
    assert np.isfinite(out["disp"][big]).all()
    assert out["valid"][out["disp"] < 190].all()


def test_deterministic_given_generator():
    aug = Augmentor(AugmentConfig(crop=CROP, blur_prob=0.5, noise_prob=0.5, jpeg_prob=0.5))
    a = aug(raw(5), np.random.default_rng(7))
    b = aug(raw(5), np.random.default_rng(7))
    c = aug(raw(5), np.random.default_rng(8))
    for key in ("left", "right", "left_degraded", "disp"):
        np.testing.assert_array_equal(a[key], b[key])
    assert not np.array_equal(a["right"], c["right"])


def _locate(full: np.ndarray, crop: np.ndarray) -> tuple[int, int]:
    """(y, x) where `crop` sits exactly inside `full`."""
    res = cv2.matchTemplate(full.astype(np.float32), crop.astype(np.float32), cv2.TM_SQDIFF)
    _, _, (x, y), _ = cv2.minMaxLoc(res)
    h, w = crop.shape[:2]
    np.testing.assert_array_equal(full[y:y + h, x:x + w].astype(np.float32), crop)
    return y, x


def test_yjitter_shifts_right_rows_by_at_most_two():
    sample = raw(6)
    cfg = AugmentConfig(crop=CROP, photometric=False, eraser_prob=0.0, degrade=False, spatial=False, yjitter=2)
    shifts = []
    for seed in range(16):
        out = Augmentor(cfg)(sample, np.random.default_rng(seed))
        yl, xl = _locate(sample["left"], out["left"])
        yr, xr = _locate(sample["right"], out["right"])
        assert xl == xr and abs(yr - yl) <= 2
        shifts.append(yr - yl)
    assert len(set(shifts)) > 2  # the draw varies
    off = AugmentConfig(crop=CROP, photometric=False, eraser_prob=0.0, degrade=False, spatial=False, yjitter=0)
    out = Augmentor(off)(sample, np.random.default_rng(0))
    assert _locate(sample["left"], out["left"]) == _locate(sample["right"], out["right"])


def test_degradation_sampling_distribution():
    cfg = AugmentConfig(gray_prob=0.5, factor_range=(1.0, 8.0))
    rng = np.random.default_rng(0)
    specs = [sample_degradation(cfg, rng) for _ in range(400)]
    factors = np.array([s.factor for s in specs])
    assert factors.min() >= 1.0 and factors.max() <= 8.0 and factors.std() > 1.5
    grey = np.mean([s.color == "gray" for s in specs])
    assert 0.4 < grey < 0.6
    listed = AugmentConfig(factors=(2.0, 4.0), colors=(("bayer", 1.0),))
    s = {(d.factor, d.color) for d in (sample_degradation(listed, rng) for _ in range(50))}
    assert s == {(2.0, "bayer"), (4.0, "bayer")}


def test_source_size_allows_the_whole_scale_range():
    cfg = AugmentConfig()
    h, w = source_size(cfg)
    assert (h, w) == (235, 304)
    rng = np.random.default_rng(0)
    sample = {"left": np.zeros((h, w, 3), np.uint8), "right": np.zeros((h, w, 3), np.uint8),
              "disp": np.full((h, w), 10.0, np.float32)}
    small = AugmentConfig(min_scale=-0.2, max_scale=-0.2, stretch_prob=0.0, degrade=False)
    out = Augmentor(small)(sample, rng)
    assert out["left"].shape == (192, 256, 3)
    np.testing.assert_allclose(out["disp"], 10.0 * round(w * 2 ** -0.2) / w, rtol=1e-5)  # scaled down, not clamped


def test_bad_config_and_sample():
    with pytest.raises(UserError):
        AugmentConfig(factor_range=(0.5, 2.0))
    with pytest.raises(UserError):
        AugmentConfig(gray_prob=2.0)
    with pytest.raises(UserError):
        AugmentConfig(colors=(("sepia", 1.0),))
    with pytest.raises(UserError):
        AugmentConfig(crop=(8, 8))
    with pytest.raises(UserError, match="missing"):
        Augmentor()({"left": np.zeros((4, 4, 3))}, np.random.default_rng(0))
    with pytest.raises(UserError, match="same-size"):
        Augmentor()({"left": np.zeros((40, 40, 3)), "right": np.zeros((40, 40, 3)), "disp": np.zeros((20, 40))},
                    np.random.default_rng(0))
