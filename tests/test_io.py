
import cv2
import numpy as np
import pytest

from ivf.calibration import Calibration
from ivf.data.warp_check import encoding_check, gt_wins
from ivf.errors import UserError
from ivf.io import (
    Scene,
    find_scenes,
    load_scene,
    read_disparity,
    read_image,
    read_kitti_disparity,
    read_pfm,
    save_scene,
    write_image,
    write_kitti_disparity,
    write_pfm,
)

# ------------------------------------------------------------------------------------------------ PFM


@pytest.mark.parametrize("shape", [(5, 7), (4, 6, 3)])
def test_pfm_round_trip_bit_exact(tmp_path, shape):
    a = np.random.default_rng(0).normal(size=shape).astype(np.float32)
    a.flat[3] = np.nan
    a.flat[5] = np.inf
    write_pfm(tmp_path / "a.pfm", a)
    b = read_pfm(tmp_path / "a.pfm")
    assert b.dtype == np.float32 and b.shape == shape
    assert a.tobytes() == b.tobytes()


def test_pfm_rows_are_stored_bottom_up(tmp_path):
    a = np.array([[1, 2], [3, 4]], np.float32)  # top row 1 2
    write_pfm(tmp_path / "a.pfm", a)
    raw = (tmp_path / "a.pfm").read_bytes()
    assert raw.startswith(b"Pf\n2 2\n-1\n")
    data = np.frombuffer(raw[len(b"Pf\n2 2\n-1\n"):], "<f4")
    assert data.tolist() == [3, 4, 1, 2]


def test_pfm_big_endian_is_read(tmp_path):
    body = np.array([[3, 4], [1, 2]], ">f4").tobytes()  # bottom row first
    (tmp_path / "b.pfm").write_bytes(b"Pf\n2 2\n1.0\n" + body)
    assert read_pfm(tmp_path / "b.pfm").tolist() == [[1, 2], [3, 4]]


def test_pfm_rejects_other_files(tmp_path):
    (tmp_path / "x.pfm").write_bytes(b"P6\n2 2\n255\n" + bytes(12))
    with pytest.raises(UserError, match="not a PFM"):
        read_pfm(tmp_path / "x.pfm")
    (tmp_path / "t.pfm").write_bytes(b"Pf\n4 4\n-1\n" + bytes(8))
    with pytest.raises(UserError, match="truncated"):
        read_pfm(tmp_path / "t.pfm")


# ---------------------------------------------------------------------------------------------- KITTI


def test_kitti_round_trip_bit_exact(tmp_path):
    rng = np.random.default_rng(1)
    d = (rng.integers(1, 192 * 256, size=(6, 9)) / 256.0).astype(np.float32)
    d[0, 0] = np.nan
    d[1, 1] = 0.0  # 0 is invalid in KITTI's encoding
    write_kitti_disparity(tmp_path / "d.png", d)
    raw = cv2.imread(str(tmp_path / "d.png"), cv2.IMREAD_ANYDEPTH)
    assert raw.dtype == np.uint16 and raw[0, 0] == 0 and raw[1, 1] == 0 and raw[2, 2] == round(d[2, 2] * 256)
    back = read_kitti_disparity(tmp_path / "d.png")
    expected = d.copy()
    expected[1, 1] = np.nan
    assert np.array_equal(back, expected, equal_nan=True)


def test_kitti_tiny_positive_disparity_stays_valid(tmp_path):
    write_kitti_disparity(tmp_path / "d.png", np.array([[0.001, 300.0]], np.float32))
    back = read_kitti_disparity(tmp_path / "d.png")
    assert back[0, 0] == pytest.approx(1 / 256) and back[0, 1] == pytest.approx(65535 / 256)


def test_read_disparity_by_extension(tmp_path):
    d = np.array([[1.5, np.nan], [np.inf, 4.0]], np.float32)
    np.save(tmp_path / "d.npy", d)
    write_pfm(tmp_path / "d.pfm", d)
    for name in ("d.npy", "d.pfm"):
        out = read_disparity(tmp_path / name)
        assert np.array_equal(out, np.array([[1.5, np.nan], [np.nan, 4.0]], np.float32), equal_nan=True)
    with pytest.raises(UserError, match="unknown disparity format"):
        (tmp_path / "d.txt").write_text("1")
        read_disparity(tmp_path / "d.txt")


# --------------------------------------------------------------------------------------------- images


def test_read_image_rgb_order_and_dtype(tmp_path):
    bgr = np.zeros((3, 4, 3), np.uint8)
    bgr[..., 0], bgr[..., 2] = 10, 200  # blue 10, red 200
    cv2.imwrite(str(tmp_path / "c.png"), bgr)
    img = read_image(tmp_path / "c.png")
    assert img.dtype == np.uint8 and img.shape == (3, 4, 3)
    assert img[0, 0].tolist() == [200, 0, 10]


def test_read_image_16bit_is_float_0_255(tmp_path):
    raw = np.array([[0, 65535, 257 * 100]], np.uint16)
    cv2.imwrite(str(tmp_path / "g16.png"), raw)
    img = read_image(tmp_path / "g16.png")
    assert img.dtype == np.float32 and img.shape == (1, 3, 3)
    np.testing.assert_allclose(img[0, :, 0], [0, 255, 100])


def test_read_image_rgba_and_gray(tmp_path):
    rgba = np.zeros((2, 2, 4), np.uint8)
    rgba[..., :3], rgba[..., 3] = (30, 20, 10), 7  # BGRA on disk
    cv2.imwrite(str(tmp_path / "a.png"), rgba)
    assert read_image(tmp_path / "a.png")[0, 0].tolist() == [10, 20, 30]
    cv2.imwrite(str(tmp_path / "g.png"), np.full((2, 3), 99, np.uint8))
    assert read_image(tmp_path / "g.png").shape == (2, 3, 3)
    assert read_image(tmp_path / "g.png", keep_gray=True).shape == (2, 3, 1)


def test_read_image_applies_exif_orientation(tmp_path):
    pil = pytest.importorskip("PIL.Image")
    arr = np.zeros((20, 40, 3), np.uint8)
    arr[:, :20] = 255  # left half white
    img = pil.fromarray(arr)
    exif = img.getexif()
    exif[0x0112] = 6  # "rotate 90° clockwise to display"
    img.save(tmp_path / "r.jpg", exif=exif, quality=95)
    out = read_image(tmp_path / "r.jpg")
    assert out.shape == (40, 20, 3)
    assert out[5, 10].mean() > 200 and out[35, 10].mean() < 50  # white half is now on top


def test_write_image_round_trip(tmp_path):
    img = np.random.default_rng(0).integers(0, 256, size=(5, 6, 3), dtype=np.uint8)
    write_image(tmp_path / "w.png", img)
    assert np.array_equal(read_image(tmp_path / "w.png"), img)


@pytest.mark.parametrize("case, message", [("missing", "not found"), ("empty", "empty"),
                                           ("text", "not an image"), ("dir", "directory")])
def test_read_image_bad_input(tmp_path, case, message):
    path = tmp_path / "x.png"
    if case == "empty":
        path.write_bytes(b"")
    elif case == "text":
        path.write_text("this is not a picture")
    elif case == "dir":
        path.mkdir()
    with pytest.raises(UserError, match=message) as info:
        read_image(path, name="left image")
    assert "left image" in str(info.value) and "\n" not in str(info.value)


# --------------------------------------------------------------------------------------------- scenes


def test_scene_save_load_round_trip(tmp_path):
    rng = np.random.default_rng(0)
    left = rng.integers(0, 256, size=(8, 10, 3), dtype=np.uint8)
    disp = rng.uniform(1, 5, size=(8, 10)).astype(np.float32)
    disp[0, 0] = np.nan
    calib = Calibration(fx=10, fy=10, cx=4.5, cy=3.5, baseline=0.1, width=10, height=8)
    save_scene(tmp_path / "s", Scene(name="s", left=left, right=left[:, ::-1].copy(), disp=disp, calib=calib))
    scene = load_scene(tmp_path / "s")
    assert np.array_equal(scene.left, left) and np.array_equal(scene.disp, disp, equal_nan=True)
    assert scene.calib == calib and scene.name == "s"
    assert find_scenes(tmp_path) == [tmp_path / "s"]


def test_load_scene_missing_folder(tmp_path):
    with pytest.raises(UserError, match="not found"):
        load_scene(tmp_path / "nope")


def test_bundled_samples_load(repo_root):
    dirs = find_scenes(repo_root / "assets" / "samples")
    assert len(dirs) >= 4
    for d in dirs:
        scene = load_scene(d)
        assert scene.calib is not None and scene.disp.shape == scene.left.shape[:2]
        assert (d / "LICENSE.md").is_file() and (d / "SOURCE.md").is_file()


def test_gt_photometric_warp(scene_dir):
    """The right view warped by the GT (x − d) reproduces the left better than wrongly encoded GT does.

    Catches sign, scale and row-flip errors in our reading of the scenes. The warped right view's mean/std
    are matched to the left's first (ETH3D's cameras differ in gain); each encoding is scored over its own
    valid, in-bounds pixels (KITTI's GT is sparse).
    """
    scene = load_scene(scene_dir)
    left, right = (cv2.cvtColor(v, cv2.COLOR_RGB2GRAY) for v in (scene.left, scene.right))
    assert np.isfinite(scene.disp).sum() > 1000
    mae = encoding_check(left, right, scene.disp, normalise=True)
    assert gt_wins(mae), mae


def test_writing_an_image_to_an_unknown_extension_is_a_clear_error(tmp_path):
    from ivf.io import write_image, write_kitti_disparity

    with pytest.raises(UserError, match="could not write .*x.foo.*use .png"):
        write_image(tmp_path / "x.foo", np.zeros((4, 4), np.uint8))
    with pytest.raises(UserError, match="could not write"):
        write_kitti_disparity(tmp_path / "d.foo", np.ones((4, 4), np.float32))


def test_read_occlusion_of_a_scene_folder(tmp_path):
    from ivf.io import read_occlusion

    assert read_occlusion(tmp_path) is None and read_occlusion(None) is None
    occ = np.zeros((4, 6), np.uint8)
    occ[1, 2:4] = 255
    cv2.imwrite(str(tmp_path / "occlusion.png"), occ)
    assert read_occlusion(tmp_path).tolist() == (occ > 0).tolist()
