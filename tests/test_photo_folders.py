"""Photographs from folders as synthetic textures: fixed order, duplicates dropped, shrunk, clear errors,
deterministic pairs that keep the GT warp check, and the corpus manifest that records them."""
from __future__ import annotations

import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

from ivf.data import textures
from ivf.data.corpus import main as corpus_main
from ivf.data.corpus import write_corpus
from ivf.data.synthetic import SyntheticConfig, generate
from ivf.data.warp_check import warp_mae
from ivf.errors import UserError


def smooth_photo(seed: int, h: int, w: int) -> np.ndarray:
    """An h×w×3 uint8 image of smooth random structure (a stand-in photograph)."""
    noise = np.random.default_rng(seed).uniform(0, 255, size=(h // 8 + 2, w // 8 + 2, 3)).astype(np.float32)
    return np.clip(cv2.resize(noise, (w, h), interpolation=cv2.INTER_CUBIC), 0, 255).astype(np.uint8)


@pytest.fixture()
def photo_dir(tmp_path: Path) -> Path:
    d = tmp_path / "photos"
    (d / "z").mkdir(parents=True)
    a = smooth_photo(0, 200, 300)
    cv2.imwrite(str(d / "a.png"), a)
    shutil.copy(d / "a.png", d / "z" / "dup.png")  # byte-identical: dropped
    cv2.imwrite(str(d / "r.png"), cv2.resize(a, (150, 100), interpolation=cv2.INTER_AREA))  # resized copy: dropped
    cv2.imwrite(str(d / "d.png"), smooth_photo(1, 180, 240))
    cv2.imwrite(str(d / "big.png"), smooth_photo(2, 1500, 3000))  # shrunk to PHOTO_LONG_SIDE
    cv2.imwrite(str(d / "tiny.png"), smooth_photo(3, 20, 20))  # under MIN_PHOTO_SIDE: skipped
    (d / "notes.txt").write_text("not an image")
    return d


def test_folder_photos_order_duplicates_and_size(photo_dir: Path):
    photos = textures.folder_photos((str(photo_dir),))
    assert [p.name for p, _, _ in photos] == ["a.png", "big.png", "d.png"]  # sorted, copies and tiny gone
    big = photos[1][2]
    assert max(big.shape[:2]) == textures.PHOTO_LONG_SIDE and big.shape[2] == 3 and big.dtype == np.uint8
    records = textures.photo_records((str(photo_dir),))
    assert [r["name"] for r in records] == ["a.png", "big.png", "d.png"]
    assert records[1]["size"] == [1024, 512] and all(len(r["sha1"]) == 40 for r in records)


def test_bad_photo_folders_are_clear_errors(tmp_path: Path):
    with pytest.raises(UserError, match="does not exist"):
        textures.folder_photos((str(tmp_path / "missing"),))
    (tmp_path / "empty").mkdir()
    with pytest.raises(UserError, match="holds no images"):
        textures.folder_photos((str(tmp_path / "empty"),))
    with pytest.raises(UserError, match="photo_dirs"):
        SyntheticConfig(photo_dirs=str(tmp_path))  # a bare string, not a tuple of folders


def test_pairs_with_folder_photos_are_deterministic_and_pass_the_warp_check(photo_dir: Path):
    cfg = SyntheticConfig(height=96, width=128, max_disp=64.0, natural_texture_prob=1.0,
                          photo_dirs=(str(photo_dir),))
    plain = SyntheticConfig(height=96, width=128, max_disp=64.0, natural_texture_prob=1.0)
    for seed in (0, 1):
        a, b = generate(seed, cfg), generate(seed, cfg)
        for key in ("left", "right", "disp", "occlusion"):
            np.testing.assert_array_equal(getattr(a, key), getattr(b, key))
        visible = ~a.occlusion
        gt = warp_mae(a.left, a.right, a.disp, visible)
        for wrong in (a.disp * 0.9, a.disp * 1.1, a.disp + 2):
            assert gt < warp_mae(a.left, a.right, wrong, visible)
    # the folder photos are drawn: some pair of the seeds differs from the bundled-only generator's
    assert any(not np.array_equal(generate(s, cfg).left, generate(s, plain).left) for s in range(4))


def test_corpus_manifest_records_the_photos_and_refuses_other_ones(photo_dir: Path, tmp_path: Path):
    cfg = SyntheticConfig(height=32, width=48, max_disp=16.0, photo_dirs=(str(photo_dir),))
    out = tmp_path / "corpus"
    write_corpus(out, 2, cfg, shard_size=2, progress=False)
    manifest = json.loads((out / "manifest.json").read_text())
    assert [r["name"] for r in manifest["photos"]] == ["a.png", "big.png", "d.png"]
    cv2.imwrite(str(photo_dir / "d.png"), smooth_photo(9, 180, 240))  # the same folder, another photograph
    textures.folder_photos.cache_clear()
    with pytest.raises(UserError, match="photos"):
        write_corpus(out, 2, cfg, shard_size=2, progress=False)


def test_corpus_cli_photos_flag(photo_dir: Path, tmp_path: Path):
    out = tmp_path / "c"
    assert corpus_main(["--out", str(out), "--count", "1", "--height", "32", "--width", "48",
                        "--max-disp", "16", "--photos", str(photo_dir)]) == 0
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["config"]["photo_dirs"] == [str(photo_dir)] and len(manifest["photos"]) == 3
    assert corpus_main(["--out", str(tmp_path / "e"), "--count", "1", "--photos", str(tmp_path / "nope")]) == 2
