"""Synthetic scene generator: exact occlusion on a hand-built scene, warp check, determinism, ranges."""
from __future__ import annotations

import cv2
import numpy as np
import pytest

from ivf.data import textures
from ivf.data.render import Layer, Surface, render
from ivf.data.synthetic import SyntheticConfig, generate, sample_scene
from ivf.data.warp_check import warp_mae
from ivf.errors import UserError

SMALL = SyntheticConfig(height=96, width=128, max_disp=64.0)


def flat_layer(d: float, x0: int, y0: int, h: int, w: int, colour) -> Layer:
    tex = np.empty((h, w, 3), np.float32)
    tex[:] = colour
    return Layer(Surface(c=d), x0, y0, np.ones((h, w), bool), tex)


def test_two_layer_occlusion_is_exact():
    h, w, d0, d1 = 20, 64, 5, 12
    a, b, r0, r1 = 30, 44, 6, 14  # front rectangle: columns [a, b), rows [r0, r1) of the left view
    canvas = w + 64 + 2
    layers = [flat_layer(d0, 0, 0, h, canvas, (50, 60, 70)), flat_layer(d1, a, r0, r1 - r0, b - a, (200, 10, 100))]
    pair = render(layers, h, w)

    expected_disp = np.full((h, w), d0, np.float32)
    expected_disp[r0:r1, a:b] = d1
    np.testing.assert_array_equal(pair.disp, expected_disp)

    expected_occ = np.zeros((h, w), bool)
    expected_occ[:, :d0] = True  # background matched left of the right image's first column
    expected_occ[r0:r1, a - (d1 - d0):a] = True  # the band the rectangle hides in the right view
    np.testing.assert_array_equal(pair.occlusion, expected_occ)

    # the right view shows the rectangle shifted left by d1, the background elsewhere
    front = np.zeros((h, w), bool)
    front[r0:r1, a - d1:b - d1] = True
    assert (pair.right[front] == (200, 10, 100)).all()
    assert (pair.right[~front] == (50, 60, 70)).all()


def test_occlusion_with_front_object_at_image_edge_only_in_right_view():
    # An object beyond the left image's right edge still occludes left pixels (the canvas covers it).
    h, w, d0, d1 = 8, 40, 2, 10
    canvas = w + 16 + 2
    layers = [flat_layer(d0, 0, 0, h, canvas, (0, 0, 0)), flat_layer(d1, w + 2, 0, h, 4, (255, 255, 255))]
    pair = render(layers, h, w)
    # right view: the object at columns [w + 2 − 10, w + 6 − 10) = [32, 36)
    assert (pair.right[:, 32:36] == 255).all() and (pair.right[:, :32] == 0).all()
    expected = np.zeros((h, w), bool)
    expected[:, :d0] = True
    expected[:, 32 + d0:36 + d0] = True  # background pixels whose match lands on the object
    np.testing.assert_array_equal(pair.occlusion, expected)
    assert (pair.left == 0).all()


def test_render_rejects_uncovered_pixels():
    with pytest.raises(ValueError, match="background"):
        render([flat_layer(3, 0, 0, 4, 4, (1, 2, 3))], 8, 8)


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_gt_passes_photometric_warp_check(seed):
    pair = generate(seed, SMALL)
    visible = ~pair.occlusion
    assert visible.mean() > 0.4
    gt = warp_mae(pair.left, pair.right, pair.disp, visible)
    for wrong in (pair.disp * 0.9, pair.disp * 1.1, pair.disp + 2):
        assert gt < warp_mae(pair.left, pair.right, wrong, visible)


def test_geometry_is_consistent_without_photometric_differences():
    cfg = SyntheticConfig(height=96, width=128, max_disp=64.0, photometric=False)
    for seed in range(4):
        p = generate(seed, cfg)
        visible = ~p.occlusion
        # errors come only from bilinear resampling and 1-px layer edges
        assert warp_mae(p.left, p.right, p.disp, visible) < 3.0
        h, w = p.disp.shape
        map_x = (np.arange(w, dtype=np.float32)[None, :] - p.disp).astype(np.float32)
        map_y = np.repeat(np.arange(h, dtype=np.float32)[:, None], w, axis=1)
        err = np.abs(cv2.remap(p.right.astype(np.float32), map_x, map_y, cv2.INTER_LINEAR) - p.left).mean(axis=2)
        assert np.median(err[visible]) < 1.0
    # occluded in-frame pixels do not match: their error is far larger
    p = generate(7, cfg)
    inside = (np.arange(cfg.width)[None, :] - p.disp) >= 0
    occluded = p.occlusion & inside
    assert occluded.sum() > 50
    assert warp_mae(p.left, p.right, p.disp, occluded) > 3 * warp_mae(p.left, p.right, p.disp, ~p.occlusion)


def test_deterministic_per_seed_and_seeds_differ():
    a, b, c = generate(11, SMALL), generate(11, SMALL), generate(12, SMALL)
    for key in ("left", "right", "disp", "occlusion"):
        np.testing.assert_array_equal(getattr(a, key), getattr(b, key))
    assert not np.array_equal(a.left, c.left)
    assert not np.array_equal(a.disp, c.disp)


def test_output_types_and_disparity_range():
    cfg = SyntheticConfig(height=64, width=96, max_disp=48.0)
    tops = []
    for seed in range(12):
        p = generate(seed, cfg)
        assert p.left.shape == p.right.shape == (64, 96, 3) and p.left.dtype == p.right.dtype == np.uint8
        assert p.disp.shape == (64, 96) and p.disp.dtype == np.float32
        assert p.occlusion.shape == (64, 96) and p.occlusion.dtype == bool
        assert np.isfinite(p.disp).all()
        assert p.disp.min() >= cfg.min_disp - 1e-3 and p.disp.max() <= cfg.max_disp + 1e-3
        tops.append(p.disp.max())
    # both small-range and large-range scenes occur
    assert min(tops) < 0.3 * cfg.max_disp and max(tops) > 0.6 * cfg.max_disp


def test_object_kinds_follow_config():
    rng = np.random.default_rng(0)
    layers, meta = sample_scene(rng, SyntheticConfig(height=64, width=96, thin_prob=1.0, num_objects=(5, 5)))
    assert layers[0].kind == "background" and {layer.kind for layer in layers[1:]} == {"thin"}
    # thin structures are a few pixels wide: most mask rows hold few pixels per line
    assert all(layer.mask.mean() < 0.5 for layer in layers[1:])
    layers, _ = sample_scene(np.random.default_rng(1), SyntheticConfig(height=64, width=96, thin_prob=0.0,
                                                                       curved_prob=1.0, num_objects=(4, 4)))
    assert {layer.kind for layer in layers[1:]} == {"curved"}
    assert all(not layer.surface.is_plane for layer in layers[1:])


def test_curved_surface_inverse_warp():
    s = Surface(c=20.0, gx=0.1, gy=-0.05, qxx=1e-3, qxy=5e-4, qyy=-8e-4, xc=50.0, yc=30.0)
    xs, ys = np.meshgrid(np.arange(0, 100, 7, dtype=np.float32), np.arange(0, 60, 5, dtype=np.float32))
    xr = xs - s.at(xs, ys)
    np.testing.assert_allclose(s.left_x(xr, ys), xs, atol=1e-3)


def test_bad_config_and_seed():
    with pytest.raises(UserError):
        SyntheticConfig(max_disp=0.1, min_disp=0.5)
    with pytest.raises(UserError):
        SyntheticConfig(num_objects=(5, 2))
    with pytest.raises(UserError):
        SyntheticConfig(thin_prob=1.5)
    with pytest.raises(UserError):
        SyntheticConfig(max_slope=1.0)
    with pytest.raises(UserError):
        generate(-1, SMALL)


def test_natural_textures_are_bundled_photographs():
    names = textures.natural_image_names()
    assert len(names) >= 8
    assert not any("motorcycle" in n for n in names)  # a real stereo pair: never a texture
    photos = textures.natural_images()
    assert len(photos) == len(names) and all(p.ndim == 3 and p.shape[2] == 3 for p in photos)


@pytest.mark.parametrize("kind", textures.PROCEDURAL_KINDS)
def test_procedural_textures(kind):
    tex = textures.procedural(np.random.default_rng(3), kind, 40, 50)
    assert tex.shape == (40, 50, 3)
    assert np.isfinite(tex).all() and tex.std() > 1.0


def test_sample_texture_range():
    rng = np.random.default_rng(5)
    for _ in range(10):
        tex = textures.sample_texture(rng, 33, 47)
        assert tex.shape == (33, 47, 3) and tex.dtype == np.float32
        assert tex.min() >= 0.0 and tex.max() <= 255.0
