"""Dataset readers on tiny trees in each public layout, the synthetic dataset and the --data parser."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from ivf import io
from ivf.data.augment import AugmentConfig, Augmentor
from ivf.data.datasets import SceneDataset, SyntheticDataset, build_dataset, open_dataset
from ivf.data.public import ETH3DDataset, KITTIDataset, MiddleburyDataset, SceneFlowDataset
from ivf.data.synthetic import SyntheticConfig
from ivf.errors import UserError

H, W = 12, 16


def image(seed: int, h: int = H, w: int = W, channels: int = 3) -> np.ndarray:
    rng = np.random.default_rng(seed)
    shape = (h, w, channels) if channels > 1 else (h, w)
    return rng.integers(0, 256, size=shape, dtype=np.uint8)


def disparity(seed: int, h: int = H, w: int = W) -> np.ndarray:
    """Multiples of 1/256 in (1, 60): they survive PFM and KITTI PNG exactly."""
    rng = np.random.default_rng(seed)
    return (rng.integers(256, 60 * 256, size=(h, w)) / 256.0).astype(np.float32)


def check_sample(sample: dict, left: np.ndarray, right: np.ndarray, disp: np.ndarray, valid: np.ndarray):
    assert sample["left"].shape == (3, H, W) and sample["left"].dtype == torch.float32
    assert sample["right"].shape == (3, H, W)
    assert sample["disp"].shape == (1, H, W) and sample["valid"].shape == (1, H, W)
    assert sample["valid"].dtype == torch.bool
    l3 = left if left.ndim == 3 else np.repeat(left[..., None], 3, axis=2)
    np.testing.assert_array_equal(sample["left"].permute(1, 2, 0).numpy(), l3.astype(np.float32))
    np.testing.assert_array_equal(sample["right"].permute(1, 2, 0).numpy(), right.astype(np.float32))
    np.testing.assert_array_equal(sample["valid"][0].numpy(), valid)
    d = sample["disp"][0].numpy()
    np.testing.assert_array_equal(d[valid], disp[valid])


# ------------------------------------------------------------------------------------------- SceneFlow


def test_sceneflow_layouts_and_path_component_replacement(tmp_path: Path):
    # A root whose name holds "left" and the pass name: whole-path string replacement would break it.
    root = tmp_path / "left_frames_finalpass_copy"
    frames = {
        "things": ("flyingthings3d", ("TRAIN", "A", "0000"), "0006"),
        "things_test": ("flyingthings3d", ("TEST", "B", "0001"), "0007"),
        "monkaa": ("monkaa", ("a_rain_of_stones_x2",), "0000"),
        "driving": ("driving", ("15mm_focallength", "scene_forwards", "fast"), "0001"),
    }
    truth = {}
    for k, (ds, mid, stem) in enumerate(frames.values()):
        left, right, disp = image(3 * k), image(3 * k + 1), disparity(3 * k + 2)
        disp[0, 0] = np.inf  # unknown → NaN, invalid
        io.write_image(root / ds / "frames_finalpass" / Path(*mid) / "left" / f"{stem}.png", left)
        io.write_image(root / ds / "frames_finalpass" / Path(*mid) / "right" / f"{stem}.png", right)
        io.write_pfm(root / ds / "disparity" / Path(*mid) / "left" / f"{stem}.pfm", disp)
        truth[f"sceneflow/{ds}/{'/'.join(mid)}/{stem}"] = (left, right, disp)
    # a left frame without its disparity is skipped
    io.write_image(root / "monkaa" / "frames_finalpass" / "other" / "left" / "0000.png", image(99))
    ds = SceneFlowDataset(root)
    assert sorted(p.name for p in ds.pairs) == sorted(truth)
    for i, pair in enumerate(ds.pairs):
        left, right, disp = truth[pair.name]
        valid = np.isfinite(disp)
        sample = ds[i]
        assert sample["name"] == pair.name and torch.isnan(sample["disp"][0, 0, 0])
        check_sample(sample, left, right, disp, valid)
    assert [p.name for p in SceneFlowDataset(root, split="TRAIN").pairs] == \
        ["sceneflow/flyingthings3d/TRAIN/A/0000/0006"]
    assert [s for s in open_dataset("sceneflow", root).names] == ["sceneflow/flyingthings3d/TEST/B/0001/0007"]


# ----------------------------------------------------------------------------------------------- KITTI


@pytest.mark.parametrize("year,dirs", [(2012, ("colored_0", "colored_1", "disp_occ")),
                                       (2015, ("image_2", "image_3", "disp_occ_0"))])
def test_kitti(tmp_path: Path, year, dirs):
    base = tmp_path / "training"
    left, right, disp = image(1), image(2), disparity(3)
    disp[::3, ::2] = np.nan  # sparse: 0 in the PNG
    io.write_image(base / dirs[0] / "000000_10.png", left)
    io.write_image(base / dirs[1] / "000000_10.png", right)
    io.write_kitti_disparity(base / dirs[2] / "000000_10.png", disp)
    io.write_image(base / dirs[0] / "000000_11.png", left)  # the second frame of a sequence is not a pair
    for root in (tmp_path, base):  # the dataset folder or its training/ folder
        ds = KITTIDataset(root, year=year)
        assert len(ds) == 1 and ds.sparse
        sample = ds[0]
        assert sample["name"] == f"kitti{year}/000000_10"
        check_sample(sample, left, right, disp, np.isfinite(disp))
    with pytest.raises(UserError, match="no KITTI"):
        KITTIDataset(tmp_path, year=2015 if year == 2012 else 2012)


# ------------------------------------------------------------------------------------------ Middlebury


def test_middeval3_uses_nonoccluded_mask(tmp_path: Path):
    scene = tmp_path / "MiddEval3" / "trainingH" / "Adirondack"
    left, right, disp = image(4), image(5), disparity(6)
    disp[1, :4] = np.inf
    mask = np.full((H, W), 255, np.uint8)
    mask[5:8, 3:9] = 128  # occluded
    mask[0, :] = 0  # invalid
    io.write_image(scene / "im0.png", left)
    io.write_image(scene / "im1.png", right)
    io.write_pfm(scene / "disp0GT.pfm", disp)
    io.write_image(scene / "mask0nocc.png", mask)
    (scene / "calib.txt").write_text("cam0=[100 0 8; 0 100 6; 0 0 1]\ncam1=[100 0 9; 0 100 6; 0 0 1]\n"
                                     f"doffs=1\nbaseline=170\nwidth={W}\nheight={H}\nndisp=64\n")
    ds = MiddleburyDataset(tmp_path, resolution="H")
    assert len(ds) == 1 and ds.sparse
    check_sample(ds[0], left, right, disp, np.isfinite(disp) & (mask == 255))
    everything = MiddleburyDataset(tmp_path, resolution="H", nocc_only=False)[0]
    np.testing.assert_array_equal(everything["valid"][0].numpy(), np.isfinite(disp))
    with pytest.raises(UserError, match="no Middlebury"):
        MiddleburyDataset(tmp_path / "MiddEval3" / "trainingH" / "Adirondack", resolution="F")
    scene_eval = open_dataset("middlebury", tmp_path)[0]
    assert np.isnan(scene_eval.disp[mask != 255]).all()
    assert scene_eval.calib is not None and scene_eval.calib.baseline == 170 and scene_eval.calib.doffs == 1


def test_middlebury_2014_full_layout(tmp_path: Path):
    scene = tmp_path / "Piano-perfect"
    left, right, disp = image(7), image(8), disparity(9)
    disp[2:4, 2:4] = np.inf
    io.write_image(scene / "im0.png", left)
    io.write_image(scene / "im1.png", right)
    io.write_pfm(scene / "disp0.pfm", disp)
    (scene / "calib.txt").write_text("cam0=[100 0 8; 0 100 6; 0 0 1]\nbaseline=100\n")
    ds = MiddleburyDataset(tmp_path)
    assert [p.name for p in ds.pairs] == ["middlebury/Piano-perfect"]
    check_sample(ds[0], left, right, disp, np.isfinite(disp))


# ----------------------------------------------------------------------------------------------- ETH3D


def test_eth3d_grey_images(tmp_path: Path):
    left, right, disp = image(10, channels=1), image(11, channels=1), disparity(12)
    disp[3:5, :] = np.inf
    mask = np.full((H, W), 255, np.uint8)
    mask[:, :2] = 128
    io.write_image(tmp_path / "two_view_training" / "delivery_area_1l" / "im0.png", left)
    io.write_image(tmp_path / "two_view_training" / "delivery_area_1l" / "im1.png", right)
    io.write_pfm(tmp_path / "two_view_training_gt" / "delivery_area_1l" / "disp0GT.pfm", disp)
    io.write_image(tmp_path / "two_view_training_gt" / "delivery_area_1l" / "mask0nocc.png", mask)
    ds = ETH3DDataset(tmp_path)
    sample = ds[0]
    assert sample["name"] == "eth3d/delivery_area_1l"
    check_sample(sample, left, np.repeat(right[..., None], 3, axis=2), disp, np.isfinite(disp))
    nocc = ETH3DDataset(tmp_path, nocc_only=True)[0]
    np.testing.assert_array_equal(nocc["valid"][0].numpy(), np.isfinite(disp) & (mask == 255))


# ---------------------------------------------------------------------------------- shared scene layout


def test_shared_scene_layout(tmp_path: Path):
    left, right, disp = image(13), image(14), disparity(15)
    disp[0, :] = np.nan
    for name in ("b_scene", "a_scene"):
        io.save_scene(tmp_path / name, io.Scene(name=name, left=left, right=right, disp=disp))
    ds = SceneDataset(tmp_path)
    assert len(ds) == 2 and ds[0]["name"] == "scenes/a_scene"
    check_sample(ds[1], left, right, disp, np.isfinite(disp))
    assert len(SceneDataset(tmp_path / "a_scene")) == 1
    assert open_dataset("shared", tmp_path).names == ["scenes/a_scene", "scenes/b_scene"]


def test_max_disp_marks_large_disparity_invalid(tmp_path: Path):
    left, right = image(16), image(17)
    disp = np.full((H, W), 10.0, np.float32)
    disp[:, :3] = 250.0
    io.save_scene(tmp_path / "s", io.Scene(name="s", left=left, right=right, disp=disp))
    sample = SceneDataset(tmp_path)[0]
    assert not sample["valid"][0, :, :3].any() and sample["valid"][0, :, 3:].all()
    assert (sample["disp"][0, :, :3] == 250).all()  # kept, only marked invalid


# -------------------------------------------------------------------------------------------- synthetic


def test_synthetic_dataset_deterministic_and_epochs():
    cfg = SyntheticConfig(height=32, width=48, max_disp=24.0)
    ds = SyntheticDataset(cfg, length=5, first_seed=100)
    a, b = ds[2], ds[2]
    assert a["name"] == "synthetic/102" and torch.equal(a["left"], b["left"])
    assert a["valid"].all()  # dense GT
    ds.set_epoch(1)
    c = ds[2]
    assert c["name"] == "synthetic/107" and not torch.equal(a["left"], c["left"])
    with pytest.raises(IndexError):
        ds[5]


def test_augmented_dataset_sample_keys():
    cfg = SyntheticConfig(height=48, width=64, max_disp=32.0)
    aug = Augmentor(AugmentConfig(crop=(32, 48), max_disp=32.0))
    ds = SyntheticDataset(cfg, length=3, augment=aug, seed=1)
    s = ds[0]
    for key in ("left", "right", "left_degraded"):
        assert s[key].shape == (3, 32, 48) and s[key].dtype == torch.float32
    assert s["disp"].shape == s["valid"].shape == (1, 32, 48)
    assert 1.0 <= s["factor"] <= 8.0 and s["color"] in ("rgb", "gray")
    assert torch.equal(ds[0]["right"], s["right"])  # deterministic per (seed, epoch, index)
    batch = torch.utils.data.default_collate([ds[0], ds[1]])
    assert batch["left"].shape == (2, 3, 32, 48)


# ----------------------------------------------------------------------------------------- --data parser


def test_build_dataset_concatenation_and_weights(tmp_path: Path):
    left, right, disp = image(18), image(19), disparity(20)
    io.save_scene(tmp_path / "scenes" / "one", io.Scene(name="one", left=left, right=right, disp=disp))
    base = tmp_path / "k15" / "training"
    io.write_image(base / "image_2" / "000001_10.png", left)
    io.write_image(base / "image_3" / "000001_10.png", right)
    io.write_kitti_disparity(base / "disp_occ_0" / "000001_10.png", disp)
    ds = build_dataset(f"synthetic:7,scenes:{tmp_path / 'scenes'},kitti2015:{tmp_path / 'k15'}*3",
                       synthetic_config=SyntheticConfig(height=16, width=24, max_disp=12.0))
    assert isinstance(ds, torch.utils.data.ConcatDataset)
    assert len(ds) == 7 + 1 + 3
    assert ds[7]["name"] == "scenes/one" and ds[10]["name"] == "kitti2015/000001_10"
    single = build_dataset("synthetic:4")
    assert isinstance(single, SyntheticDataset) and len(single) == 4


def test_weighted_copies_are_distinct_augmentations(tmp_path: Path):
    """`name*N`: the N copies of a pair are N augmentation draws, not one sample N times."""
    io.save_scene(tmp_path / "scenes" / "one", io.Scene(name="one", left=image(21), right=image(22),
                                                        disp=disparity(23)))
    aug = Augmentor(AugmentConfig(crop=(32, 48), max_disp=32.0))
    ds = build_dataset(f"scenes:{tmp_path / 'scenes'}*3", augment=aug)
    assert len(ds) == 3
    a, b, c = ds[0], ds[1], ds[2]
    assert a["name"] == b["name"] == c["name"] == "scenes/one"
    assert not torch.equal(a["left"], b["left"]) and not torch.equal(b["left"], c["left"])
    assert torch.equal(ds[1]["left"], b["left"])  # each draw is still deterministic
    with pytest.raises(IndexError):
        ds[3]


def test_build_dataset_errors(tmp_path: Path):
    with pytest.raises(UserError, match="unknown dataset"):
        build_dataset("flyingchairs:/x")
    with pytest.raises(UserError, match="not found"):
        build_dataset(f"sceneflow:{tmp_path / 'missing'}")
    (tmp_path / "empty").mkdir()
    with pytest.raises(UserError, match="found no SceneFlow"):
        build_dataset(f"sceneflow:{tmp_path / 'empty'}")
    with pytest.raises(UserError, match="needs a root"):
        build_dataset("kitti2015")
    with pytest.raises(UserError, match="empty"):
        build_dataset(" , ")
    with pytest.raises(UserError, match="not a synthetic corpus"):
        build_dataset(f"corpus:{tmp_path / 'empty'}")


def test_build_dataset_refuses_the_evaluation_set(tmp_path: Path):
    root = tmp_path / "stereo"
    io.save_scene(root / "s", io.Scene(name="s", left=image(1), right=image(2), disp=disparity(3)))
    (root / "MANIFEST.md").write_text("# Real stereo evaluation set (shared/data/stereo)\n")
    with pytest.raises(UserError, match="evaluation only"):
        build_dataset(f"scenes:{root}")
    with pytest.raises(UserError, match="evaluation only"):
        build_dataset(f"scenes:{root / 's'}")
