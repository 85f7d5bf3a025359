"""Shared fixtures: the repository root, the shared real-scene set, tiny synthetic stereo pairs.

The real scenes live in ../shared/data/stereo next to the repository (override with IVF_STEREO_DATA);
tests that need them are skipped when the folder is absent. A test that takes a `scene_dir` argument is
run once per shared scene.
"""
from __future__ import annotations

import os
from pathlib import Path

import cv2
import numpy as np
import pytest

REPO_ROOT = Path(__file__).resolve().parents[1]
SAMPLES_DIR = REPO_ROOT / "assets" / "samples"


def stereo_root() -> Path:
    """The shared evaluation scenes (evaluation only: never train or tune on them)."""
    return Path(os.environ.get("IVF_STEREO_DATA", REPO_ROOT.parent / "shared" / "data" / "stereo"))


def shared_scene_dirs() -> list[Path]:
    root = stereo_root()
    if not root.is_dir():
        return []
    return sorted(p for p in root.iterdir() if (p / "left.png").is_file() and (p / "disp.npy").is_file())


def pytest_generate_tests(metafunc):
    if "scene_dir" in metafunc.fixturenames:
        dirs = shared_scene_dirs()
        if dirs:
            metafunc.parametrize("scene_dir", dirs, ids=[d.name for d in dirs])
        else:
            metafunc.parametrize("scene_dir", [pytest.param(None, marks=pytest.mark.skip(
                reason=f"no shared scenes at {stereo_root()}"))])


@pytest.fixture(scope="session")
def repo_root() -> Path:
    return REPO_ROOT


@pytest.fixture(scope="session")
def shared_scenes() -> list[Path]:
    dirs = shared_scene_dirs()
    if not dirs:
        pytest.skip(f"no shared scenes at {stereo_root()}")
    return dirs


def make_pair(h: int = 48, w: int = 96, disp: float = 6, fg_disp: float | None = None, seed: int = 0):
    """A textured rectified pair with known disparity (x_right = x_left − d).

    Background at `disp` px; with fg_disp, a central rectangle at that disparity in front of it.
    Returns (left H×W×3 uint8, right H×W×3 uint8, disp H×W float32 in px; NaN where the GT is unknown —
    occluded background pixels next to the foreground).
    """
    rng = np.random.default_rng(seed)
    margin = int(np.ceil(max(disp, fg_disp or 0))) + 2

    def texture(width):
        t = rng.uniform(0, 255, size=(h, width, 3)).astype(np.float32)
        return cv2.GaussianBlur(t, (0, 0), 1.0)

    bg = texture(w + margin)
    xs = np.arange(w, dtype=np.float32)
    # right[y, x'] = world[y, x' + d]: shift by sampling the texture at x' + d
    def shifted(tex, d):
        map_x = np.tile(xs + d, (h, 1)).astype(np.float32)
        map_y = np.tile(np.arange(h, dtype=np.float32)[:, None], (1, w))
        return cv2.remap(tex, map_x, map_y, cv2.INTER_LINEAR)

    # Background: left[x] = bg[x + margin], right[x'] = bg[x' + margin + disp]: right[x − d] = left[x].
    left = shifted(bg, float(margin))
    right = shifted(bg, float(margin + disp))
    gt = np.full((h, w), float(disp), np.float32)
    if fg_disp is not None:
        fg = texture(w + margin)
        y0, y1, x0, x1 = h // 4, 3 * h // 4, w // 3, 2 * w // 3
        fl = shifted(fg, float(margin))
        fr = shifted(fg, float(margin + fg_disp))
        left[y0:y1, x0:x1] = fl[y0:y1, x0:x1]
        shift = int(round(fg_disp))
        right[y0:y1, x0 - shift:x1 - shift] = fr[y0:y1, x0 - shift:x1 - shift]
        gt[y0:y1, x0:x1] = fg_disp
        # background pixels just left of the rectangle are hidden in the right view
        occ = int(np.ceil(fg_disp - disp))
        gt[y0:y1, max(0, x0 - occ):x0] = np.nan
    to_u8 = lambda a: np.clip(np.rint(a), 0, 255).astype(np.uint8)  # noqa: E731
    return to_u8(left), to_u8(right), gt


@pytest.fixture
def tiny_pair():
    """(left, right, disp): 48×96 textured pair, constant disparity 6 px."""
    return make_pair()


def to_tensor(img):
    """H×W×3 numpy → 1,3,H,W float32 tensor in 0..255."""
    import torch

    return torch.from_numpy(np.ascontiguousarray(img, dtype=np.float32)).permute(2, 0, 1)[None]
