import json
import subprocess
import sys

import numpy as np
import pytest
from conftest import REPO_ROOT, make_pair

from ivf.calibration import Calibration
from ivf.cli import main
from ivf.geometry import read_ply
from ivf.io import read_kitti_disparity, read_pfm, write_image


@pytest.fixture
def pair_dir(tmp_path):
    left, right, gt = make_pair(h=64, w=128, disp=6)
    d = tmp_path / "pair"
    write_image(d / "left.png", left)
    write_image(d / "right.png", right)
    np.save(d / "disp.npy", gt)
    calib = Calibration(fx=100, fy=100, cx=63.5, cy=31.5, baseline=0.2, width=128, height=64)
    (d / "calib.json").write_text(json.dumps(calib.to_json()))
    return d


def _run(capsys, *argv):
    code = main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return code, out, err


def test_infer_writes_all_outputs(pair_dir, tmp_path, capsys):
    out_dir = tmp_path / "out"
    code, out, err = _run(capsys, "infer", "--left", pair_dir / "left.png", "--right", pair_dir / "right.png",
                          "--gt", pair_dir / "disp.npy", "--out", out_dir)
    assert code == 0, err
    disp = read_pfm(out_dir / "disparity.pfm")
    assert disp.shape == (64, 128)
    np.testing.assert_allclose(read_kitti_disparity(out_dir / "disparity_16bit.png"), disp, atol=1 / 512)
    assert (out_dir / "disparity.png").is_file() and (out_dir / "error.png").is_file()
    points, colors = read_ply(out_dir / "cloud.ply")
    assert len(points) > 0.9 * 64 * 128 and np.median(points[:, 2]) == pytest.approx(100 * 0.2 / 6, rel=0.05)
    metrics = json.loads((out_dir / "metrics.json").read_text())
    assert metrics["valid_px"] == 64 * 128 and metrics["epe"] < 1.0
    assert "EPE" in out and "inferred degradation: k=1, rgb" in out


def test_infer_writes_confidence_and_filters_the_cloud_by_it(pair_dir, tmp_path, capsys):
    from ivf.geometry import read_ply_vertices
    from ivf.io import read_image

    args = ["infer", "--left", pair_dir / "left.png", "--right", pair_dir / "right.png"]
    code, _, err = _run(capsys, *args, "--out", tmp_path / "all")
    assert code == 0, err
    conf = read_image(tmp_path / "all" / "confidence.png").astype(np.float32) / 255
    conf = conf[..., 0] if conf.ndim == 3 else conf  # H,W
    every = read_ply_vertices(tmp_path / "all" / "cloud.ply")
    assert "confidence" in every.dtype.names and len(every) == 64 * 128
    code, out, err = _run(capsys, *args, "--out", tmp_path / "kept", "--min-confidence", "0.5")
    assert code == 0, err
    kept = read_ply_vertices(tmp_path / "kept" / "cloud.ply")
    assert kept["confidence"].min() >= 0.5
    assert len(kept) == int((every["confidence"] >= 0.5).sum()) < len(every)
    assert abs(len(kept) - int((conf >= 0.5).sum())) <= 0.01 * conf.size  # the PNG is the same map, rounded
    assert "below confidence 0.5" in out


def test_infer_simulates_degradation(pair_dir, tmp_path, capsys):
    code, out, _ = _run(capsys, "infer", "--left", pair_dir / "left.png", "--right", pair_dir / "right.png",
                        "--factor", "2", "--color", "gray", "--out", tmp_path / "o")
    assert code == 0 and "right view: 64x32" in out and "simulated degradation: k=2, gray" in out


def test_infer_accepts_real_small_grey_right_view(pair_dir, tmp_path, capsys):
    from ivf.degradation import Degradation, degrade
    from ivf.io import read_image

    small = degrade(read_image(pair_dir / "right.png"), Degradation(factor=4, color="gray"))
    write_image(tmp_path / "small.png", small[..., 0])
    code, out, _ = _run(capsys, "infer", "--left", pair_dir / "left.png", "--right", tmp_path / "small.png",
                        "--calib", pair_dir / "calib.json", "--out", tmp_path / "o")
    assert code == 0 and "inferred degradation: k=4, gray" in out
    assert read_pfm(tmp_path / "o" / "disparity.pfm").shape == (64, 128)


def _bad(tmp_path, pair_dir, case):
    left, right, extra = pair_dir / "left.png", pair_dir / "right.png", []
    if case == "missing":
        left = tmp_path / "nope.png"
    elif case == "not an image":
        right = tmp_path / "text.png"
        right.write_text("hello")
    elif case == "empty":
        right = tmp_path / "empty.png"
        right.write_bytes(b"")
    elif case == "mismatched views":
        right = tmp_path / "narrow.png"
        write_image(right, np.zeros((32, 40, 3), np.uint8))
    elif case == "unknown model":
        extra = ["--model", "bm"]
    elif case == "degrading a small view":
        right = tmp_path / "half.png"
        write_image(right, np.zeros((32, 64, 3), np.uint8))
        extra = ["--factor", "2"]
    elif case == "bad factor":
        extra = ["--factor", "0.5"]
    elif case == "missing gt":
        extra = ["--gt", tmp_path / "gt.pfm"]
    return ["infer", "--left", left, "--right", right, "--out", tmp_path / "o", *extra]


@pytest.mark.parametrize("case, message", [
    ("missing", "not found"), ("not an image", "not an image"), ("empty", "empty"),
    ("mismatched views", "same field of view"), ("unknown model", "unknown model"),
    ("degrading a small view", "already"), ("bad factor", ">= 1"), ("missing gt", "not found")])
def test_bad_input_exits_2_with_one_line(tmp_path, pair_dir, capsys, case, message, monkeypatch):
    if case != "unknown model":  # the file inputs are checked before any model is built
        import ivf.commands.infer as infer

        def no_model(args):
            raise AssertionError("the model was loaded before the bad input was reported")

        monkeypatch.setattr(infer, "_load_model", no_model)
    code, out, err = _run(capsys, *_bad(tmp_path, pair_dir, case))
    assert code == 2
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and message in lines[0], err
    assert "Traceback" not in err


def test_bad_input_in_a_subprocess(tmp_path, pair_dir):
    argv = [str(a) for a in _bad(tmp_path, pair_dir, "missing")]
    proc = subprocess.run([sys.executable, "-m", "ivf.cli", *argv], cwd=REPO_ROOT, capture_output=True,
                          text=True, timeout=120)
    assert proc.returncode == 2
    assert proc.stderr.strip().splitlines() == [f"error: left image not found: {tmp_path / 'nope.png'}"]


def test_help_is_fast_and_imports_no_torch():
    code = ("import sys, contextlib, io; from ivf.cli import main\n"
            "with contextlib.redirect_stdout(io.StringIO()) as out: rc = main(['--help'])\n"
            "assert rc == 0 and 'infer' in out.getvalue(), out.getvalue()\n"
            "assert 'torch' not in sys.modules, 'ivf --help imported torch'\n")
    proc = subprocess.run([sys.executable, "-c", code], cwd=REPO_ROOT, capture_output=True, text=True,
                          timeout=60)
    assert proc.returncode == 0, proc.stderr


def test_no_command_prints_help(capsys):
    assert main([]) == 2
    assert "infer" in capsys.readouterr().err


def test_usage_error_returns_2(capsys):
    assert main(["infer", "--left", "x.png"]) == 2  # --right and --out missing (argparse)


def test_infer_warns_about_a_swapped_pair(pair_dir, tmp_path, capsys):
    code, out, err = _run(capsys, "infer", "--left", pair_dir / "right.png", "--right", pair_dir / "left.png",
                          "--model", "sgbm", "--out", tmp_path / "out")
    assert code == 0, err
    assert "warning: the views look swapped" in out
    code, out, _ = _run(capsys, "infer", "--left", pair_dir / "left.png", "--right", pair_dir / "right.png",
                        "--model", "sgbm", "--out", tmp_path / "out2")
    assert code == 0 and "warning" not in out


def test_infer_passes_set_to_sgbm(pair_dir, tmp_path, capsys):
    args = ("infer", "--left", pair_dir / "left.png", "--right", pair_dir / "right.png", "--model", "sgbm")
    code, _, err = _run(capsys, *args, "--out", tmp_path / "a", "--set", "num_disparities=32")
    assert code == 0, err
    code, _, err = _run(capsys, *args, "--out", tmp_path / "b", "--set", "num_disparities=30")
    assert code == 2 and "multiple of 16" in err
    code, _, err = _run(capsys, *args, "--out", tmp_path / "c", "--set", "fusion=4")
    assert code == 2 and "SGBMConfig has no such setting" in err
