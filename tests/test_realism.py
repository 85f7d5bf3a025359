"""Realism options of the generator (ivf.data.realism): off = the old pairs, each effect deterministic per seed,
the GT still explains the pair, and the disparity distribution follows its configuration."""
from __future__ import annotations

import hashlib
from dataclasses import replace

import numpy as np
import pytest

from ivf.data import realism
from ivf.data.realism import REAL, Realism
from ivf.data.synthetic import SyntheticConfig, generate
from ivf.data.warp_check import warp_mae
from ivf.errors import UserError

SMALL = SyntheticConfig(height=96, width=128, max_disp=64.0)
EFFECTS = {
    "textureless": Realism(textureless_prob=0.6), "repetitive": Realism(repetitive_prob=0.6),
    "depth": Realism(depth_sampling=1.0), "specular": Realism(specular=(2, 3)),
    "exposure": Realism(exposure_stops=0.5, white_balance=0.1), "vignetting": Realism(vignetting=0.5),
    "defocus": Realism(defocus=1.5), "motion": Realism(motion_blur_prob=1.0), "noise": Realism(shot_noise=4.0),
    "all": REAL,
}


def test_all_off_renders_the_pairs_of_before():
    # digest of generate(3, SMALL) computed with the generator as it was before the options existed
    # (commit 6668671, GENERATOR_VERSION 1): corpora written then stay valid
    p = generate(3, replace(SMALL, realism=Realism()))
    digest = hashlib.sha256(p.left.tobytes() + p.right.tobytes() + p.disp.tobytes() + p.occlusion.tobytes())
    assert digest.hexdigest()[:16] == "ed3d4313621e3ed1"


@pytest.mark.parametrize("name", sorted(EFFECTS))
def test_each_effect_is_deterministic_changes_the_pair_and_keeps_the_gt_check(name):
    cfg = replace(SMALL, realism=EFFECTS[name])
    a, b = generate(5, cfg), generate(5, cfg)
    for key in ("left", "right", "disp", "occlusion"):
        np.testing.assert_array_equal(getattr(a, key), getattr(b, key))
    plain = generate(5, SMALL)
    assert not (np.array_equal(a.left, plain.left) and np.array_equal(a.right, plain.right))
    wins = 0
    for seed in range(4):
        p = generate(seed, cfg)
        visible = ~p.occlusion
        gt = warp_mae(p.left, p.right, p.disp, visible, normalise=True)
        wrong = [warp_mae(p.left, p.right, d, visible, normalise=True)
                 for d in (p.disp * 0.9, p.disp * 1.1, p.disp + 2)]
        wins += gt < min(wrong)
    assert wins >= 3  # a pair may be near-textureless or tiny-disparity, where a wrong encoding ties


def test_textureless_and_repetitive_textures_are_what_they_say():
    rng = np.random.default_rng(0)
    flat = [realism.scene_texture(rng, 64, 64, Realism(textureless_prob=1.0)) for _ in range(5)]
    assert all(t.shape == (64, 64, 3) and t.std(axis=(0, 1)).max() < 3.0 for t in flat)
    rep = realism.scene_texture(np.random.default_rng(1), 64, 64, Realism(repetitive_prob=1.0))
    assert rep.std() > 10  # a pattern, not a flat patch
    assert realism.scene_texture(rng, 8, 8, Realism()) is None


@pytest.mark.parametrize("share", [0.0, 0.5, 1.0])
def test_centre_disparity_histogram_matches_its_configuration(share):
    rng = np.random.default_rng(0)
    lo, hi = 2.0, 128.0
    d = np.sort([realism.centre_disparity(rng, lo, hi, share) for _ in range(4000)])
    empirical = np.arange(1, len(d) + 1) / len(d)
    ks = np.abs(empirical - realism.centre_disparity_cdf(d, lo, hi, share)).max()
    assert ks < 0.03  # Kolmogorov-Smirnov distance; 1.36/sqrt(4000) = 0.022 at the 5 % level
    if share == 1.0:
        assert np.median(d) < 2 * hi * lo / (hi + lo) * 1.1  # the harmonic mean: most disparities are small


def test_depth_sampling_makes_generated_disparities_smaller():
    cfg = replace(SMALL, realism=Realism(depth_sampling=1.0))
    deep = np.median([np.median(generate(s, cfg).disp) for s in range(8)])
    flat = np.median([np.median(generate(s, SMALL).disp) for s in range(8)])
    assert deep < flat


def test_bad_realism_options():
    with pytest.raises(UserError, match="textureless_prob"):
        Realism(textureless_prob=1.5)
    with pytest.raises(UserError, match="<= 1"):
        Realism(textureless_prob=0.6, repetitive_prob=0.6)
    with pytest.raises(UserError, match="specular"):
        Realism(specular=(3, 1))
    with pytest.raises(UserError, match="defocus"):
        Realism(defocus=-1)


def test_a_corpus_from_before_the_options_still_resumes_and_a_real_one_is_told_apart(tmp_path):
    import json

    from ivf.data.corpus import MANIFEST, write_corpus

    cfg = SyntheticConfig(height=32, width=48, max_disp=16.0)
    write_corpus(tmp_path / "c", 2, cfg, shard_size=2, progress=False)
    manifest = json.loads((tmp_path / "c" / MANIFEST).read_text())
    del manifest["config"]["realism"]  # as written before the realism options existed
    (tmp_path / "c" / MANIFEST).write_text(json.dumps(manifest))
    write_corpus(tmp_path / "c", 2, cfg, shard_size=2, progress=False)  # accepted: all options were off then
    with pytest.raises(UserError, match="different config"):
        write_corpus(tmp_path / "c", 2, replace(cfg, realism=REAL), shard_size=2, progress=False)
