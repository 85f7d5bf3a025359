"""Public stereo benchmarks as datasets: SceneFlow, KITTI 2012 / 2015, Middlebury, ETH3D (sample format: see
ivf.data.stereo_dataset). Roots may be the dataset folder or its parent where noted:

  SceneFlow   <root>/**/frames_finalpass/**/left/*.png, right/ and disparity/ (PFM) siblings; FlyingThings3D
              (TRAIN|TEST/A|B|C/nnnn), Monkaa (<scene>) and Driving (<focal>/<dir>/<speed>) all match.
  KITTI 2012  <root>[/training]/colored_0|colored_1/*_10.png + disp_occ/*_10.png
  KITTI 2015  <root>[/training]/image_2|image_3/*_10.png + disp_occ_0/*_10.png
  Middlebury  MiddEval3 <root>[/MiddEval3]/training{F,H,Q}/<scene>/im0.png, im1.png, disp0GT.pfm, mask0nocc.png;
              full 2014 <root>/<scene>/im0.png, im1.png, disp0.pfm (calib.txt)
  ETH3D       <root>/two_view_training/<scene>/im0.png, im1.png + two_view_training_gt/<scene>/disp0GT.pfm,
              mask0nocc.png
"""
from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ivf import io
from ivf.data.augment import Augmentor
from ivf.data.stereo_dataset import MAX_DISP, StereoDataset, check_root
from ivf.errors import UserError


@dataclass(frozen=True)
class PairFiles:
    """Files of one pair. disp_format: "pfm" | "kitti" | "npy"; mask: an occlusion mask PNG (255 = valid);
    calib: a Middlebury-style calib.txt (used by `open_dataset` for evaluation)."""

    name: str
    left: Path
    right: Path
    disp: Path | None
    disp_format: str = "pfm"
    mask: Path | None = None
    calib: Path | None = None


class PairListDataset(StereoDataset):
    """A dataset defined by a list of PairFiles."""

    def __init__(self, pairs: list[PairFiles], augment: Augmentor | None = None, seed: int = 0,
                 max_disp: float = MAX_DISP, sparse: bool = False):
        super().__init__(augment, seed, max_disp)
        self.pairs = list(pairs)
        self.sparse = sparse

    def __len__(self) -> int:
        return len(self.pairs)

    def load(self, index: int) -> dict:
        p = self.pairs[index]
        left = io.read_image(p.left, name="left image")
        right = io.read_image(p.right, name="right image")
        if p.disp is None:
            disp = np.full(left.shape[:2], np.nan, np.float32)
        else:
            disp = _read_disp(p.disp, p.disp_format)
        if disp.shape != left.shape[:2]:
            raise UserError(f"{p.name}: disparity {p.disp} is {disp.shape[1]}x{disp.shape[0]} but the left "
                            f"image is {left.shape[1]}x{left.shape[0]}")
        valid = None
        if p.mask is not None:
            mask = io.read_image(p.mask, keep_gray=True, name="occlusion mask")[..., 0]
            valid = mask >= 255
        return {"left": left, "right": right, "disp": disp, "valid": valid, "name": p.name}


def _read_disp(path: Path, fmt: str) -> np.ndarray:
    if fmt == "pfm":
        d = io.read_pfm(path)
        d = d[..., 0] if d.ndim == 3 else d  # 3-channel PFMs (SceneFlow) carry disparity in channel 0
        d = np.array(d, np.float32)
        d[~np.isfinite(d)] = np.nan
        return d
    if fmt == "kitti":
        return io.read_kitti_disparity(path)
    return io.read_disparity(path)


def nonempty_pairs(pairs: list[PairFiles], root: Path, what: str, layout: str) -> list[PairFiles]:
    """`pairs`, or a UserError saying which layout was expected under `root` when there are none."""
    if not pairs:
        raise UserError(f"found no {what} pairs with ground truth under {root}; expected {layout}")
    return pairs


# ----------------------------------------------------------------------------------------- SceneFlow


def sceneflow_pairs(root: str | Path, pass_name: str = "frames_finalpass", split: str | None = None) -> list[PairFiles]:
    """All SceneFlow left frames under root with their right frame and disparity PFM.

    Paths are derived component-wise: the `pass_name` component → "disparity" and the parent folder
    "left" → "right" (the official code replaces the substrings in the whole path, which breaks on roots
    whose names contain "left" or the pass name). split: keep paths with this component (e.g. "TRAIN").
    """
    r = check_root(root, "SceneFlow")
    pairs = []
    for dirpath, dirnames, filenames in os.walk(r):
        dirnames.sort()
        d = Path(dirpath)
        if d.name != "left":
            continue
        rel = d.relative_to(r).parts
        if pass_name not in rel or (split is not None and split not in rel):
            continue
        i = len(rel) - 1 - rel[::-1].index(pass_name)  # the innermost pass component
        right_dir = r.joinpath(*rel[:-1], "right")
        disp_dir = r.joinpath(*rel[:i], "disparity", *rel[i + 1:])
        for f in sorted(filenames):
            if not f.endswith(".png"):
                continue
            right, disp = right_dir / f, disp_dir / (f[:-4] + ".pfm")
            if right.is_file() and disp.is_file():
                name = "sceneflow/" + "/".join(rel[:i] + rel[i + 1:-1] + (f[:-4],))
                pairs.append(PairFiles(name, d / f, right, disp, "pfm"))
    return pairs


class SceneFlowDataset(PairListDataset):
    """FlyingThings3D / Driving / Monkaa (any mix) in their released layouts. Dense GT."""

    def __init__(self, root: str | Path, pass_name: str = "frames_finalpass", split: str | None = None,
                 augment: Augmentor | None = None, seed: int = 0, max_disp: float = MAX_DISP):
        r = check_root(root, "SceneFlow")
        pairs = nonempty_pairs(sceneflow_pairs(r, pass_name, split), r, "SceneFlow",
                          f"<root>/.../{pass_name}/.../left/*.png with right/ and disparity/ (.pfm) siblings")
        super().__init__(pairs, augment, seed, max_disp, sparse=False)


# --------------------------------------------------------------------------------------------- KITTI

_KITTI_DIRS = {2012: ("colored_0", "colored_1", "disp_occ"), 2015: ("image_2", "image_3", "disp_occ_0")}


def kitti_pairs(root: str | Path, year: int) -> list[PairFiles]:
    """KITTI stereo 2012/2015 training pairs (frame _10) with disp_occ GT (uint16 / 256, 0 = invalid)."""
    if year not in _KITTI_DIRS:
        raise UserError(f"KITTI year must be 2012 or 2015, got {year}")
    r = check_root(root, f"KITTI {year}")
    base = r / "training" if (r / "training").is_dir() else r
    left_dir, right_dir, disp_dir = (base / n for n in _KITTI_DIRS[year])
    if not left_dir.is_dir():
        return []
    pairs = []
    for f in sorted(left_dir.glob("*_10.png")):
        right, disp = right_dir / f.name, disp_dir / f.name
        if right.is_file() and disp.is_file():
            pairs.append(PairFiles(f"kitti{year}/{f.stem}", f, right, disp, "kitti"))
    return pairs


class KITTIDataset(PairListDataset):
    """KITTI 2012 (colored_0/1, disp_occ) or 2015 (image_2/3, disp_occ_0). Sparse GT."""

    def __init__(self, root: str | Path, year: int = 2015, augment: Augmentor | None = None, seed: int = 0,
                 max_disp: float = MAX_DISP):
        r = check_root(root, f"KITTI {year}")
        left, right, disp = _KITTI_DIRS.get(year, ("?", "?", "?"))
        pairs = nonempty_pairs(kitti_pairs(r, year), r, f"KITTI {year}",
                          f"<root>[/training]/{left}|{right}|{disp}/*_10.png")
        super().__init__(pairs, augment, seed, max_disp, sparse=True)


# ---------------------------------------------------------------------------------------- Middlebury


def middlebury_pairs(root: str | Path, resolution: str = "H", nocc_only: bool = True) -> list[PairFiles]:
    """Middlebury 2014 pairs: MiddEval3 training{F,H,Q} (disp0GT.pfm, mask0nocc.png) or the full 2014
    layout (<scene>/disp0.pfm). nocc_only: valid only where mask0nocc == 255 (IGEV's choice)."""
    if resolution not in ("F", "H", "Q"):
        raise UserError(f"Middlebury resolution must be F, H or Q, got {resolution!r}")
    r = check_root(root, "Middlebury")
    candidates = [r / f"training{resolution}", r / "MiddEval3" / f"training{resolution}", r]
    base = next(c for c in candidates if c.is_dir())
    pairs = []
    for scene in sorted(p for p in base.iterdir() if p.is_dir()):
        im0, im1 = scene / "im0.png", scene / "im1.png"
        if not (im0.is_file() and im1.is_file()):
            continue
        calib = scene / "calib.txt" if (scene / "calib.txt").is_file() else None
        if (scene / "disp0GT.pfm").is_file():
            mask = scene / "mask0nocc.png" if nocc_only and (scene / "mask0nocc.png").is_file() else None
            pairs.append(PairFiles(f"middlebury/{scene.name}", im0, im1, scene / "disp0GT.pfm", "pfm", mask, calib))
        elif (scene / "disp0.pfm").is_file():
            pairs.append(PairFiles(f"middlebury/{scene.name}", im0, im1, scene / "disp0.pfm", "pfm", None, calib))
    return pairs


class MiddleburyDataset(PairListDataset):
    """Middlebury 2014 (MiddEval3 training{F,H,Q} or the full layout). Treated as sparse GT, as IGEV does."""

    def __init__(self, root: str | Path, resolution: str = "H", nocc_only: bool = True,
                 augment: Augmentor | None = None, seed: int = 0, max_disp: float = MAX_DISP):
        r = check_root(root, "Middlebury")
        pairs = nonempty_pairs(middlebury_pairs(r, resolution, nocc_only), r, "Middlebury",
                          f"<root>/training{resolution}/<scene>/im0.png, im1.png, disp0GT.pfm "
                          f"or <root>/<scene>/im0.png, im1.png, disp0.pfm")
        super().__init__(pairs, augment, seed, max_disp, sparse=True)


# --------------------------------------------------------------------------------------------- ETH3D


def eth3d_pairs(root: str | Path, nocc_only: bool = False) -> list[PairFiles]:
    """ETH3D two-view training pairs: two_view_training/<scene>/im0|im1.png + two_view_training_gt/<scene>/."""
    r = check_root(root, "ETH3D")
    img_root, gt_root = r / "two_view_training", r / "two_view_training_gt"
    if not img_root.is_dir():
        return []
    pairs = []
    for scene in sorted(p for p in img_root.iterdir() if p.is_dir()):
        im0, im1 = scene / "im0.png", scene / "im1.png"
        gt = gt_root / scene.name / "disp0GT.pfm"
        if im0.is_file() and im1.is_file() and gt.is_file():
            mask = gt_root / scene.name / "mask0nocc.png"
            mask = mask if nocc_only and mask.is_file() else None
            calib = scene / "calib.txt" if (scene / "calib.txt").is_file() else None
            pairs.append(PairFiles(f"eth3d/{scene.name}", im0, im1, gt, "pfm", mask, calib))
    return pairs


class ETH3DDataset(PairListDataset):
    """ETH3D two-view (grey images tiled to 3 channels). Sparse GT."""

    def __init__(self, root: str | Path, nocc_only: bool = False, augment: Augmentor | None = None,
                 seed: int = 0, max_disp: float = MAX_DISP):
        r = check_root(root, "ETH3D")
        pairs = nonempty_pairs(eth3d_pairs(r, nocc_only), r, "ETH3D",
                          "<root>/two_view_training/<scene>/im0.png, im1.png and "
                          "<root>/two_view_training_gt/<scene>/disp0GT.pfm")
        super().__init__(pairs, augment, seed, max_disp, sparse=True)

