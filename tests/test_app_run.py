"""The app's pipeline called directly on a tiny pair (app.run, app.loading, app.probe, app.sweep, app.sinks):
the streamed run, its .rrd, the cache and its bounds, the probe, the sweep and every bad input of issue 6 §5.
Networks are replaced by a tiny fake that follows the model contract."""
from __future__ import annotations

import json
from dataclasses import fields

import cv2
import numpy as np
import pytest
import torch
import torch.nn.functional as F

from app import loading
from app import run as app_run
from app.events import Request, parse_input_scale, parse_probe
from app.probe import probe_run
from app.samples import discover
from app.session import Pair, RunSettings, Session
from app.sweep import sweep_stream
from ivf.calibration import Calibration
from ivf.degradation import Degradation
from ivf.diagnostics import pair_warnings, vertical_offset
from ivf.errors import UserError
from ivf.geometry import colorize_error, make_cloud
from ivf.io import write_image
from ivf.prediction import IterationRecord, Prediction

pytest.importorskip("rerun")
from rerun.chunk import RrdReader  # noqa: E402

H, W, D_TRUE = 64, 96, 4.0


class FakeNet(torch.nn.Module):
    """Contract-shaped stand-in for a network: converging disparities, two phases, peaks, cost volumes whose
    distributions get flatter when the right view is degraded (so DD > 0)."""

    def __init__(self, name: str = "ivf", phase2_start: int = 3, **_):
        super().__init__()
        self.name, self.phase2_start = name, phase2_start
        self.weight = torch.nn.Parameter(torch.zeros(1))
        self.calls = 0

    def forward(self, left, right, *, iters, trace=False, left_degraded=None, on_iteration=None):
        self.calls += 1
        b, _, h, w = left.shape
        records = []
        for i in range(1, iters + 1):
            d = torch.full((b, 1, h, w), D_TRUE * (1 - 0.5 ** i))
            rec = IterationRecord(i, 1 if i < self.phase2_start else 2, d, d + 0.1,
                                  torch.full((b, 3, h // 4, w // 4), D_TRUE), torch.full((b, 3, h // 4, w // 4), 1 / 3),
                                  12 if i < 4 else 4)
            if on_iteration is not None:
                on_iteration(rec)
            records.append(rec)
        vols = self.cost_volumes(left, right)
        return Prediction(disparity=d, trace=records if trace else None,
                          volumes={k: F.log_softmax(v, 1) for k, v in vols.items()} if trace else None)

    def cost_volumes(self, left, right, left_degraded=None, *, scale=None):
        b, _, h, w = left.shape
        levels = torch.arange(12, dtype=torch.float32).view(1, 12, 1, 1) * 4
        sharp = 1.0 if right.shape[-1] == w else 0.3
        logits = (-sharp * (levels - D_TRUE) ** 2 / 4).expand(b, 12, h // 4, w // 4).clone()
        return {"cor": logits, "cat": 0.8 * logits}


def factory(name, checkpoint=None, device="cpu", size="small", precision="fp32", **overrides):
    if name == "sgbm":
        from ivf.models.sgbm import build_sgbm

        return build_sgbm()
    if checkpoint is not None and "bad" in str(checkpoint):
        raise RuntimeError("Error(s) in loading state_dict: Missing key(s) in state_dict: \"cnet.conv1.weight\"")
    return FakeNet(name, **overrides)


def texture(h: int, w: int, seed: int = 0) -> np.ndarray:
    tex = cv2.GaussianBlur(np.random.default_rng(seed).uniform(0, 255, (h, w, 3)).astype(np.float32), (0, 0), 1.5)
    return np.clip((tex - tex.mean()) * 4 + 128, 0, 255).astype(np.uint8)


def tiny_pair(calib: bool = True) -> Pair:
    """Right view = left shifted so x_right = x_left - 4 (d = 4 px everywhere)."""
    tex = texture(H, W + 16)
    left, right = tex[:, 8:8 + W].copy(), tex[:, 12:12 + W].copy()
    cal = Calibration(fx=50.0, fy=50.0, cx=47.5, cy=31.5, baseline=0.1, width=W, height=H) if calib else None
    return Pair("tiny", left, right, np.full((H, W), D_TRUE, np.float32), cal)


@pytest.fixture()
def session(tmp_path, monkeypatch):
    monkeypatch.setattr(app_run, "STREAM_EVERY_S", 0.0)  # stream every iteration
    return Session(tmp_path / "runs", model_factory=factory)


def settings(**kw) -> RunSettings:
    """RunSettings with the degradation's fields given flat (factor=, color=, blur_sigma=, ...), as on the page."""
    spec_fields = {f.name for f in fields(Degradation)}
    base = dict(models=("sgbm", "ivf"), iters=6, phase2_start=3, probe=(40, 20))
    spec = dict(factor=2.0, color="gray")
    for k, v in kw.items():
        (spec if k in spec_fields else base)[k] = v
    return RunSettings(degradation=Degradation(**spec), **base)


def entity_rows(path, entity, component):
    out = []
    for ch in RrdReader(str(path)).stream().filter(content=entity).to_chunks():
        if ch.entity_path != entity:
            continue
        rb = ch.to_record_batch()
        if component in rb.schema.names:
            idx = [n for n in rb.schema.names if (rb.schema.field(n).metadata or {}).get(b"rerun:kind") == b"index"]
            for i, v in enumerate(rb.column(component).to_pylist()):
                out.append(({n: rb.column(n)[i].as_py() for n in idx}, v))
    return out


# ------------------------------------------------------------------------------------------------ the run
def test_run_streams_in_order_and_writes_the_rrd(session):
    pair = tiny_pair()
    updates = list(app_run.run_stream(session, pair, settings()))
    stages = [(u.stage, u.model) for u in updates]
    assert stages[0] == ("inputs", None) and updates[-1].done and stages[-1] == ("done", None)
    sgbm_done = stages.index(("model_done", "sgbm"))
    iters = [u.iteration for u in updates if u.stage == "iteration" and u.model == "ivf"]
    assert iters == [1, 2, 3, 4, 5, 6] and sgbm_done < stages.index(("iteration", "ivf"))
    assert [r["model"] for r in updates[-1].metrics] == ["sgbm", "ivf"]

    rrd = RrdReader(str(session.run(updates[-1].run_id).rrd_path))
    ents = {ch.entity_path for ch in rrd.stream().to_chunks()}
    for e in ["/inputs/left", "/inputs/right", "/inputs/right_up", "/inputs/left_degraded",
              "/world/camera/sgbm/disparity", "/world/camera/ivf/disparity", "/world/camera/ivf/error", "/world/camera",
              "/world/ivf/points", "/world/gt/points", "/metrics"] + [
                  f"/models/ivf/probe/{v}/{c}" for v in ("cor", "cat") for c in ("ideal", "asym", "degraded")]:
        assert e in ents, e
    path = session.run(updates[-1].run_id).rrd_path
    p1 = sorted(ix["iteration"] for ix, _ in entity_rows(path, "/models/ivf/iterations/gru2_cat/phase1/disparity",
                                                           "DepthImage:buffer"))
    p2 = sorted(ix["iteration"] for ix, _ in entity_rows(path, "/models/ivf/iterations/gru1_cor/phase2/disparity",
                                                           "DepthImage:buffer"))
    assert p1 == [1, 2] and p2 == [3, 4, 5, 6]  # `iters` steps, split at phase2_start
    (_, positions), = entity_rows(path, "/world/ivf/points", "Points3D:positions")
    pts = np.asarray(positions, np.float32)
    assert len(pts) == H * W and np.isfinite(pts).all()  # d = 3.94 px > 0 everywhere: every pixel is a point
    np.testing.assert_allclose(pts[:, 2], 50 * 0.1 / (D_TRUE * (1 - 0.5 ** 6)), rtol=1e-5)


def test_downloads_are_written(session):
    from ivf.io import read_kitti_disparity, read_pfm

    final = list(app_run.run_stream(session, tiny_pair(), settings()))[-1]
    names = {p.rsplit("/", 1)[-1] for p in final.files}
    assert {"ivf_disparity.pfm", "ivf_disparity_16bit.png", "ivf_cloud.ply", "sgbm_cloud.ply"} <= names
    pfm = read_pfm(next(p for p in final.files if p.endswith("ivf_disparity.pfm")))
    np.testing.assert_allclose(pfm, D_TRUE * (1 - 0.5 ** 6))
    png = read_kitti_disparity(next(p for p in final.files if p.endswith("ivf_disparity_16bit.png")))
    np.testing.assert_allclose(png, D_TRUE * (1 - 0.5 ** 6), atol=1 / 256)
    assert any(p.endswith(".rrd") for p in final.files)


def test_results_are_cached_per_pair_degradation_model_iters(session):
    pair = tiny_pair()
    list(app_run.run_stream(session, pair, settings()))
    calls = session.forward_calls
    # a new run (the probe's case volumes off) whose two models are both in the cache
    again = list(app_run.run_stream(session, pair, settings(probe_cases=False)))
    assert session.forward_calls == calls  # nothing ran again
    assert [r["cached"] for r in again[-1].metrics] == ["yes", "yes"]
    assert not [u for u in again if u.stage == "iteration"]  # the page shows the cached result at once
    path = session.run(again[-1].run_id).rrd_path  # while the recording still gets every iteration
    steps = sorted(ix["iteration"] for ph in ("phase1", "phase2")
                   for ix, _ in entity_rows(path, f"/models/ivf/iterations/gru2_cat/{ph}/disparity",
                                            "DepthImage:buffer"))
    assert steps == [1, 2, 3, 4, 5, 6]
    list(app_run.run_stream(session, pair, settings(iters=5)))
    assert session.forward_calls == calls + 1  # ivf at 5 iterations is new; SGBM is not iterative
    list(app_run.run_stream(session, pair, settings(factor=3.0)))
    assert session.forward_calls == calls + 3  # a new degradation: both again


def test_the_input_scale_reaches_every_model_and_keys_the_cache(tmp_path, monkeypatch):
    monkeypatch.setattr(app_run, "STREAM_EVERY_S", 0.0)
    built = []

    def scaled_factory(name, checkpoint=None, device="cpu", size="small", precision="fp32", **overrides):
        built.append((name, overrides.get("input_scale"), overrides.get("scale_budget_px")))
        if name == "sgbm":
            from ivf.models.sgbm import build_sgbm

            return build_sgbm(**overrides)
        return FakeNet(name, **overrides)

    session = Session(tmp_path / "runs", model_factory=scaled_factory)
    pair = tiny_pair()
    plain = list(app_run.run_stream(session, pair, settings(factor=1.0, color="rgb")))[-1]
    calls = session.forward_calls
    scaled = list(app_run.run_stream(session, pair, settings(factor=1.0, color="rgb", input_scale=1.5)))[-1]
    assert session.forward_calls == calls + 2  # both models anew: the scale is part of the cache key
    # a chosen scale is exactly that (the networks' disparity budget off); none chosen: each model's own
    assert ("sgbm", 1.5, None) in built and ("ivf", 1.5, 0.0) in built and ("sgbm", None, None) in built
    assert ("ivf", None, None) in built
    sgbm = [r for r in scaled.metrics if r["model"] == "sgbm"][0]
    assert sgbm["EPE"] < 1.0  # the 4 px shift, answered in the pair's pixels (not 6 px of the resized one)
    assert [r["model"] for r in plain.metrics] == [r["model"] for r in scaled.metrics]


def test_the_same_run_again_is_shown_again_at_once(session):
    session.viser = RecordingViser()
    pair = tiny_pair()
    first = list(app_run.run_stream(session, pair, settings()))[-1]
    calls, runs = session.forward_calls, len(session._runs)
    updates = list(app_run.run_stream(session, pair, settings(models=("ivf", "sgbm"))))  # same set, other order
    assert len(updates) == 1 and updates[0].done and "shown again" in updates[0].status
    again = updates[0]
    assert session.forward_calls == calls and len(session._runs) == runs  # no model ran, no new run
    assert again.run_id == first.run_id and again.files == first.files and again.gallery == first.gallery
    assert [r["cached"] for r in again.metrics] == ["yes", "yes"]
    assert [r["EPE"] for r in again.metrics] == [r["EPE"] for r in first.metrics]
    assert session.viser.shown_again == [first.run_id]
    list(app_run.run_stream(session, pair, settings(), page_id="p2"))  # another page runs it: viser is told
    assert session.viser.shown_again == [first.run_id] * 2 and session.viser.pages == [None, None, "p2"]
    moved = list(app_run.run_stream(session, pair, settings(probe=(10, 30))))[-1]  # another probe pixel only
    assert moved.run_id == first.run_id and (moved.probe.x, moved.probe.y) == (10, 30)
    assert (first.probe.x, first.probe.y) == (40, 20)
    for f in first.files:  # a run whose files are gone is run anew
        if f.endswith(".pfm"):
            import os

            os.unlink(f)
    anew = list(app_run.run_stream(session, pair, settings()))[-1]
    assert anew.run_id != first.run_id and all(os.path.isfile(f) for f in anew.files)
    session.set_checkpoint("ivf", None)  # other weights: never answered from an earlier run
    assert list(app_run.run_stream(session, pair, settings()))[-1].run_id != anew.run_id


def test_probe_answers_from_the_cache_without_running(session):
    final = list(app_run.run_stream(session, tiny_pair(), settings()))[-1]
    calls = session.forward_calls
    p = probe_run(session, final.run_id, 70, 50)
    assert session.forward_calls == calls
    assert (p.x, p.y) == (70, 50)
    dd = p.dd["ivf"]
    assert dd["cor"]["asym"] > 0 and dd["cat"]["degraded"] > 0  # flatter costs for the small right view
    series = {(r["model"], r["volume"], r["case"]) for r in p.rows}
    assert {("ivf", "cor", "ideal"), ("ivf", "cor", "asym"), ("ivf", "cat", "degraded")} <= series
    ideal = [r for r in p.rows if (r["model"], r["volume"], r["case"]) == ("ivf", "cor", "ideal")]
    probs = [r["probability"] for r in ideal]
    assert np.isclose(sum(probs), 1.0, atol=1e-5)
    disps = [r["disparity"] for r in ideal]
    assert disps[int(np.argmax(probs))] == D_TRUE  # real disparity values on the x axis
    probe_rrd = session.run(final.run_id).out_dir / "probe_70_50.rrd"
    assert probe_rrd.is_file()
    with pytest.raises(UserError, match="outside"):
        probe_run(session, final.run_id, W + 5, 0)
    with pytest.raises(UserError, match="press Run"):
        probe_run(session, "no-such-run", 1, 1)


def test_sgbm_only_run_has_no_iterations(session):
    final = list(app_run.run_stream(session, tiny_pair(), settings(models=("sgbm",))))[-1]
    assert final.metrics[0]["EPE"] < 1.0  # SGBM solves a pure shift
    assert 0.0 <= final.metrics[0]["median"] <= final.metrics[0]["EPE"] + 1e-6  # most pixels exact, a few off
    assert "no network" in final.probe.markdown


def test_without_calibration_an_assumed_camera_is_announced(session):
    final = list(app_run.run_stream(session, tiny_pair(calib=False), settings(models=("sgbm",))))[-1]
    assert any("assumed camera" in w for w in final.warnings)


def test_real_asymmetric_input_is_used_as_given(session):
    from ivf.degradation import degrade

    pair = tiny_pair()
    small = degrade(pair.right, Degradation(factor=2, color="gray"))
    asym = Pair("asym", pair.left, small, pair.gt, pair.calib)
    prep = app_run.prepare(asym, settings(factor=5.0, color="rgb"))
    assert not prep.simulated and prep.spec.factor == 2 and prep.spec.color == "gray"
    assert prep.right_original is None and prep.right_up.shape == pair.left.shape
    final = list(app_run.run_stream(session, asym, settings()))[-1]
    assert any("already asymmetric" in w for w in final.warnings)
    assert "ideal" not in session.run(final.run_id).results["ivf"].case_volumes


def test_sweep_streams_rows_and_needs_gt(session):
    ups = list(sweep_stream(session, tiny_pair(), settings(), factors=(1, 2)))
    final = ups[-1]
    assert final.done and len(final.rows) == 4 and len(ups) == 6  # start + one per row + done
    assert [(r["model"], r["k"]) for r in final.rows] == [("sgbm", 1.0), ("ivf", 1.0), ("sgbm", 2.0), ("ivf", 2.0)]
    ents = {ch.entity_path for ch in RrdReader(final.rrd).stream().to_chunks()}
    assert {"/sweep/epe/sgbm", "/sweep/epe/ivf", "/sweep/d1/sgbm"} <= ents
    no_gt = tiny_pair()
    no_gt.gt = None
    with pytest.raises(UserError, match="ground truth"):
        list(sweep_stream(session, no_gt, settings(), (1,)))


# ------------------------------------------------------------------------------------------------ checks
def test_clean_pair_has_no_warnings():
    pair = tiny_pair()
    assert pair_warnings(pair.left, pair.right) == []


def test_swapped_pair_is_flagged():
    pair = tiny_pair()
    warnings = pair_warnings(pair.right, pair.left)
    assert any("swapped" in w for w in warnings)


def test_unrectified_pair_is_flagged():
    tex = texture(160, 240, seed=3)
    left, right = tex[10:138, 10:202], tex[16:144, 6:198]  # d = 4 px; right content 6 px higher
    assert vertical_offset(left, right) == pytest.approx(-6, abs=1)
    assert vertical_offset(right, left) == pytest.approx(6, abs=1)
    assert any("unrectified" in w for w in pair_warnings(left, right))
    assert abs(vertical_offset(tex[10:138, 10:202], tex[10:138, 6:198])) < 1


# ------------------------------------------------------------------------------------------------ bad input
@pytest.fixture()
def files(tmp_path):
    pair = tiny_pair()
    d = tmp_path / "up"
    d.mkdir()
    write_image(d / "left.png", pair.left)
    write_image(d / "right.png", pair.right)
    np.save(d / "gt.npy", pair.gt)
    (d / "calib.json").write_text(json.dumps({"fx": 50, "fy": 50, "cx": 47.5, "cy": 31.5, "baseline": 0.1,
                                              "doffs": 0, "resolution": [W, H]}))
    return d


def test_upload_pair_loads(files):
    pair = loading.load_upload_pair(files / "left.png", files / "right.png", files / "gt.npy", files / "calib.json")
    assert pair.left.shape == (H, W, 3) and pair.gt.shape == (H, W) and pair.calib.fx == 50


def test_non_image_upload(files):
    (files / "notes.png").write_text("this is not an image")
    with pytest.raises(UserError, match="not an image") as info:
        loading.load_upload_pair(files / "notes.png", files / "right.png")
    assert "notes.png" in str(info.value) and str(files) not in str(info.value)  # no server-side folder named


def test_empty_upload(files):
    (files / "empty.png").write_bytes(b"")
    with pytest.raises(UserError, match="empty"):
        loading.load_upload_pair(files / "left.png", files / "empty.png")


def test_tiny_image(files):
    write_image(files / "dot.png", np.zeros((4, 4, 3), np.uint8))
    with pytest.raises(UserError, match="at least 16x16"):
        loading.load_upload_pair(files / "dot.png", files / "dot.png")


def test_upload_size_limit(files):
    with pytest.raises(UserError, match="limit"):
        loading.load_upload_pair(files / "left.png", files / "right.png", max_upload_bytes=100)


def test_missing_right_image(files):
    with pytest.raises(UserError, match="no right image"):
        loading.load_upload_pair(files / "left.png", None)


def test_aspect_ratio_mismatch(files):
    write_image(files / "wide.png", texture(40, 96))
    with pytest.raises(UserError, match="same field of view"):
        loading.load_upload_pair(files / "left.png", files / "wide.png")


def test_gt_of_the_wrong_size(files):
    np.save(files / "gt_small.npy", np.ones((H // 2, W // 2), np.float32))
    with pytest.raises(UserError, match="ground truth is 48x32"):
        loading.load_upload_pair(files / "left.png", files / "right.png", files / "gt_small.npy")


def test_corrupt_gt(files):
    (files / "bad.npy").write_bytes(b"\x93NUMPY garbage")
    with pytest.raises(UserError, match="ground truth|not a readable"):
        loading.load_upload_pair(files / "left.png", files / "right.png", files / "bad.npy")


@pytest.mark.parametrize("text, match", [("{not json", "not valid JSON"), ('{"fx": 50}', "lacks fx"),
                                         ("width=5\n", "not a Middlebury calib.txt")])
def test_malformed_calibration(files, text, match):
    (files / "calib_bad.json").write_text(text)
    with pytest.raises(UserError, match=match):
        loading.load_upload_pair(files / "left.png", files / "right.png", calib=files / "calib_bad.json")


def test_huge_image_is_downscaled_with_a_notice(files):
    pair = loading.load_upload_pair(files / "left.png", files / "right.png", files / "gt.npy", files / "calib.json",
                                     max_pixels=H * W // 4)
    assert pair.left.shape[:2] == (H // 2, W // 2) and pair.right.shape[:2] == (H // 2, W // 2)
    np.testing.assert_allclose(pair.gt, D_TRUE / 2)  # disparities shrink with the image
    assert pair.calib.fx == pytest.approx(25.0) and pair.calib.width == W // 2
    assert any("downscaled" in n for n in pair.notices)


def test_checkpoint_that_does_not_fit(session, tmp_path):
    bad = tmp_path / "bad_ckpt.pt"
    bad.write_bytes(b"x")
    session.set_checkpoint("ivf", bad)
    with pytest.raises(UserError, match="does not fit 'ivf'.*cnet.conv1.weight"):
        list(app_run.run_stream(session, tiny_pair(), settings()))
    session.set_checkpoint("ivf", None)  # the next request works again
    assert list(app_run.run_stream(session, tiny_pair(), settings()))[-1].done


def test_bad_settings():
    with pytest.raises(UserError, match="iterations"):
        RunSettings(iters=0)
    with pytest.raises(UserError, match="unknown model"):
        RunSettings(models=("raft9",))
    with pytest.raises(UserError, match="at least one model"):
        RunSettings(models=())
    with pytest.raises(UserError, match="factor"):
        settings(factor=0.5)
    with pytest.raises(UserError, match="JPEG"):
        settings(jpeg_quality=101)
    with pytest.raises(UserError, match="Degradation"):
        RunSettings(degradation="k=2")
    with pytest.raises(UserError, match="x, y"):
        parse_probe("12")
    assert parse_input_scale("own") is None and parse_input_scale(None) is None and parse_input_scale("1.25") == 1.25
    assert Request().settings().input_scale is None  # the page's default: each model's own
    with pytest.raises(UserError, match="input scale 'big'"):
        parse_input_scale("big")


# ------------------------------------------------------------------------------------------------ samples
def test_samples_are_discovered_and_load(tmp_path):
    pair = tiny_pair()
    scene = tmp_path / "samples" / "tiny_scene"
    scene.mkdir(parents=True)
    write_image(scene / "left.png", pair.left)
    write_image(scene / "right.png", pair.right)
    np.save(scene / "disp.npy", pair.gt)
    (scene / "SOURCE.md").write_text("# tiny\n\n- Dataset: Synthetic test\n- Licence / terms: CC0\n- Citation: none\n")
    (tmp_path / "samples" / "not_a_scene").mkdir()
    found = discover(tmp_path / "samples")
    assert [s.name for s in found] == ["tiny_scene"]
    assert found[0].licence == "CC0" and found[0].has_gt and not found[0].has_calib
    loaded = loading.load_sample_pair(found[0])
    assert loaded.gt.shape == (H, W) and loaded.licence == "CC0"


# ------------------------------------------------------------------------------------------------ real networks
@pytest.mark.slow
def test_real_networks_stream_through_the_app(tmp_path):
    """The shipped model code (random weights when no checkpoint is shipped) through the same handler."""
    pytest.importorskip("ivf.models.networks")
    session = Session(tmp_path / "runs")
    pair = tiny_pair()
    st = settings(models=("sgbm", "ivf", "igev"), iters=3, phase2_start=2, probe=(50, 30))
    final = list(app_run.run_stream(session, pair, st))[-1]
    path = session.run(final.run_id).rrd_path
    ents = {ch.entity_path for ch in RrdReader(str(path)).stream().to_chunks()}
    assert {"/models/ivf/iterations/gru2_cat/phase1/disparity", "/models/ivf/iterations/gru2_cat/phase2/disparity",
            "/models/ivf/iterations/gru1_cor/phase2/disparity", "/world/camera/igev/disparity",
            "/models/ivf/probe/cor/ideal", "/models/ivf/probe/cat/degraded", "/models/igev/probe/cat/asym"} <= ents
    steps = sorted(ix["iteration"] for v in ("phase1", "phase2")
                   for ix, _ in entity_rows(path, f"/models/ivf/iterations/gru2_cat/{v}/disparity",
                                            "DepthImage:buffer"))
    assert steps == [1, 2, 3]
    probe = probe_run(session, final.run_id, 10, 60)
    for vol in ("cor", "cat"):
        for case in ("asym", "degraded"):
            assert np.isfinite(probe.dd["ivf"][vol][case]) and probe.dd["ivf"][vol][case] >= 0
    assert all(np.isfinite(r["probability"]) for r in probe.rows)


def test_a_grey_camera_pair_is_symmetric(session):
    pair = tiny_pair()
    grey = lambda img: np.repeat(cv2.cvtColor(img, cv2.COLOR_RGB2GRAY)[..., None], 3, axis=2)  # noqa: E731
    gpair = Pair("grey", grey(pair.left), grey(pair.right), pair.gt, pair.calib)
    assert not gpair.is_asymmetric  # both cameras grey (ETH3D): the simulator still applies
    prep = app_run.prepare(gpair, settings(factor=2.0))
    assert prep.simulated and prep.right_given.shape[:2] == (H // 2, W // 2)
    assert len(list(sweep_stream(session, gpair, settings(models=("sgbm",)), factors=(1,)))) == 3


def test_probe_outside_the_image_is_refused_before_running(session):
    with pytest.raises(UserError, match="outside the 96x64"):
        list(app_run.run_stream(session, tiny_pair(), settings(probe=(500, 5))))
    assert session.forward_calls == 0


def test_cloud_drops_sub_pixel_disparities_and_keeps_error_colours_aligned():
    calib = Calibration(fx=50.0, fy=50.0, cx=1.5, cy=0.5, baseline=0.1, width=4, height=2)
    disp = np.array([[4.0, 0.5, np.nan, 2.0], [8.0, 4.0, 4.0, 0.0]], np.float32)
    err = np.array([[0.0, 9.0, 9.0, 5.0], [0.0, 0.0, 0.0, 9.0]], np.float32)
    cloud = make_cloud(disp, np.zeros((2, 4, 3), np.uint8), calib, error_px=err, confidence=np.full((2, 4), 0.5))
    assert len(cloud.points) == 5 and len(cloud.error_colors) == 5  # 0.5 px (10 m), NaN and 0 are gone
    assert len(cloud.confidence) == 5
    np.testing.assert_allclose(np.sort(cloud.points[:, 2]), np.sort(50 * 0.1 / np.array([4, 2, 8, 4, 4])))
    np.testing.assert_array_equal(cloud.error_colors[1], colorize_error(err)[0, 3])  # the 2 px pixel, error 5 px


# ------------------------------------------------------------------------------------------------ one way, bounded
class RecordingViser:
    """Stands in for app.viser_view.ViserView: keeps what set_scene was given."""

    def __init__(self):
        self.scenes = []
        self.shown_again = []
        self.pages = []

    def set_scene(self, layers, camera, *, select=None, label=None, page=None):
        self.scenes.append((layers, camera, select))
        self.pages.append(page)

    def show_again(self, label, page=None):
        self.shown_again.append(label)
        self.pages.append(page)


def _rrd_depth(path, entity):
    (_, buf), = entity_rows(path, entity, "DepthImage:buffer")
    (_, fmt), = entity_rows(path, entity, "DepthImage:format")
    fmt = fmt[0] if isinstance(fmt, list) else fmt
    return np.frombuffer(bytes(np.asarray(buf[0] if isinstance(buf[0], list) else buf, np.uint8)),
                         np.float32).reshape(fmt["height"], fmt["width"])


def test_identical_runs_publish_identical_disparities_everywhere(session):
    from ivf.io import read_pfm

    session.viser = RecordingViser()
    # the second run differs only in the probe's case volumes: both models come from the cache and are published
    # again (an identical run would be shown again as it is)
    finals = [list(app_run.run_stream(session, tiny_pair(), settings(probe_cases=c)))[-1] for c in (True, False)]
    assert [r["cached"] for r in finals[1].metrics] == ["yes", "yes"]
    pfms = [read_pfm(next(p for p in f.files if p.endswith("ivf_disparity.pfm"))) for f in finals]
    np.testing.assert_array_equal(pfms[0], pfms[1])
    for f, pfm in zip(finals, pfms):  # Rerun got the very same array as the file
        rrd = session.run(f.run_id).rrd_path
        np.testing.assert_array_equal(_rrd_depth(rrd, "/world/camera/ivf/disparity"), pfm)
    layers = [scene[0]["ivf"] for scene in session.viser.scenes]  # and viser the cloud of that array
    expected = make_cloud(pfms[0], tiny_pair().left, tiny_pair().calib)
    for lay in layers:
        np.testing.assert_array_equal(lay.points, expected.points)
    assert "gt" in session.viser.scenes[0][0] and session.viser.scenes[0][2] == "ivf"


def test_gallery_images_are_written_once_under_new_names(session):
    updates = list(app_run.run_stream(session, tiny_pair(), settings()))
    seen: dict[str, float] = {}
    for u in updates:
        for path, _ in u.gallery:
            mtime = __import__("os").stat(path).st_mtime_ns
            assert seen.setdefault(path, mtime) == mtime  # a file the page links to is never rewritten
    assert len(seen) > len(updates[-1].gallery)  # the iteration previews each had their own file
    assert not any(u.gallery_changed for u in updates[-2:-1] if u.stage == "cases")


def test_pfm_marks_invalid_pixels_inf(session):
    from ivf.io import read_pfm

    class Holes(FakeNet):
        def forward(self, left, right, **kw):
            pred = super().forward(left, right, **kw)
            pred.disparity = pred.disparity.clone()
            pred.disparity[..., :4, :] = 0.0  # an invalid band
            return pred

    session.model_factory = lambda name, **kw: factory(name, **kw) if name == "sgbm" else Holes(name)
    final = list(app_run.run_stream(session, tiny_pair(), settings(models=("ivf",))))[-1]
    pfm = read_pfm(next(p for p in final.files if p.endswith("ivf_disparity.pfm")))
    assert np.isinf(pfm[:4]).all() and np.isfinite(pfm[4:]).all()


def test_confidence_goes_to_page_files_and_cloud(session):
    class Confident(FakeNet):
        def forward(self, left, right, **kw):
            pred = super().forward(left, right, **kw)
            pred.confidence = torch.linspace(0, 1, left.shape[-1]).expand(1, 1, *left.shape[-2:]).clone()
            return pred

    from ivf.geometry import read_ply_vertices

    session.model_factory = lambda name, **kw: factory(name, **kw) if name == "sgbm" else Confident(name)
    final = list(app_run.run_stream(session, tiny_pair(), settings(models=("ivf",))))[-1]
    assert any("confidence" in caption for _, caption in final.gallery)
    ply = next(p for p in final.files if p.endswith("ivf_cloud.ply"))
    vertices = read_ply_vertices(ply)
    assert "confidence" in vertices.dtype.names and vertices["confidence"].min() == 0.0
    assert any(p.endswith("ivf_confidence.png") for p in final.files)


def test_result_cache_is_bounded_by_bytes():
    from app.cache import ResultCache
    from app.session import ModelResult

    cache = ResultCache(max_entries=100, max_bytes=3 * 400 * 400 * 4)
    for i in range(5):
        cache.put(("k", i), ModelResult("ivf", np.zeros((400, 400), np.float32)))
    assert len(cache) == 3 and cache.nbytes <= cache.max_bytes
    assert cache.get(("k", 0)) is None and cache.get(("k", 4)) is not None


def test_old_runs_and_their_files_are_forgotten(tmp_path):
    session = Session(tmp_path / "runs", model_factory=factory, keep_runs=2)
    ids = [list(app_run.run_stream(session, tiny_pair(), settings(models=("sgbm",), factor=k)))[-1].run_id
           for k in (2.0, 3.0, 4.0)]
    assert not (tmp_path / "runs" / ids[0]).exists() and (tmp_path / "runs" / ids[2]).is_dir()
    with pytest.raises(UserError, match="press Run"):
        session.run(ids[0])


def test_a_waiting_run_is_told_its_place(session):
    with session.heavy():  # another run holds the server
        waiting_run = app_run.run_stream(session, tiny_pair(), settings(models=("sgbm",)))
        first = next(waiting_run)
        assert first.stage == "queued" and "1 run(s) ahead" in first.status
    assert list(waiting_run)[-1].done  # once the lock is free it runs


def test_sweep_uses_the_runs_inputs_so_both_agree(session):
    st = settings(blur_sigma=1.0, factor=2.0)
    run_epe = {r["model"]: r["EPE"] for r in list(app_run.run_stream(session, tiny_pair(), st))[-1].metrics}
    calls = session.forward_calls
    rows = list(sweep_stream(session, tiny_pair(), st, (2.0,)))[-1].rows
    assert {r["model"]: r["EPE"] for r in rows} == run_epe  # same k, same blur: the same numbers
    assert session.forward_calls == calls  # and from the same cache
    list(sweep_stream(session, tiny_pair(), settings(factor=2.0), (2.0,)))
    assert session.forward_calls == calls + 2  # without the blur it is another input


def test_flat_distributions_are_called_flat():
    from ivf.prediction import CostCurve
    from ivf.probe import is_flat, mode_text

    d = np.arange(48, dtype=np.float32) * 4
    flat = CostCurve(d, np.full(48, 1 / 48, np.float32) + np.linspace(-0.004, 0.004, 48, dtype=np.float32))
    peak = CostCurve(d, np.exp(-0.5 * ((d - 40) / 4) ** 2).astype(np.float32))
    peak.probabilities /= peak.probabilities.sum()
    assert is_flat(flat) and "flat" in mode_text(flat)
    assert not is_flat(peak) and mode_text(peak).startswith("40 px")


def test_rgba_upload_says_its_alpha_was_dropped(files):
    rgba = np.dstack([tiny_pair().left, np.full((H, W), 128, np.uint8)])
    cv2.imwrite(str(files / "left_rgba.png"), cv2.cvtColor(rgba, cv2.COLOR_RGBA2BGRA))
    pair = loading.load_upload_pair(files / "left_rgba.png", files / "right.png")
    assert pair.left.shape == (H, W, 3) and any("alpha channel" in n for n in pair.notices)


def test_probe_marker_is_drawn_on_the_left_image():
    from app.events import marked

    img = marked(np.zeros((40, 60, 3), np.uint8), 30, 20)
    assert tuple(img[20, 30]) == (255, 0, 255) and img[0, 0].sum() == 0


def test_the_embedded_viewer_shows_this_pages_own_run(session):
    from app.events import Events
    from app.page import Page

    session.rerun_page = "http://127.0.0.1:9090/?url=rerun%2Bhttp%3A%2F%2F127.0.0.1%3A9876%2Fproxy"
    session.page_url = "http://127.0.0.1:7860/"
    ev = Events(session, [], Page(**{f: None for f in Page.__dataclass_fields__}))
    assert "proxy" in ev.viewer(None)  # no run yet: the live stream
    final = list(app_run.run_stream(session, tiny_pair(), settings(models=("sgbm",))))[-1]
    html = ev.viewer(final.run_id)
    assert "gradio_api%2Ffile%3D" in html and final.run_id in html and "proxy" not in html


def test_page_images_are_files_named_by_content_and_never_rewritten(tmp_path):
    from app.events import image_file

    img = texture(20, 30)
    first = image_file(tmp_path, img)
    mtime = __import__("os").stat(first).st_mtime_ns
    assert image_file(tmp_path, img) == first and __import__("os").stat(first).st_mtime_ns == mtime
    assert image_file(tmp_path, img[::-1].copy()) != first
    for i in range(5):
        image_file(tmp_path, texture(20, 30, seed=i + 1), keep=3)
    assert len(list(tmp_path.glob("*.png"))) == 3  # bounded


def test_a_failing_background_sink_fails_the_run_and_the_next_run_works(session, monkeypatch):
    from app import sinks

    def full(self, p):
        raise OSError("No space left on device")

    monkeypatch.setattr(sinks.FileSink, "publish", full)
    with pytest.raises(OSError, match="No space"):
        list(app_run.run_stream(session, tiny_pair(), settings()))
    monkeypatch.undo()
    monkeypatch.setattr(app_run, "STREAM_EVERY_S", 0.0)
    final = list(app_run.run_stream(session, tiny_pair(), settings()))[-1]  # the lock was released
    assert final.done and any(f.endswith("ivf_disparity.pfm") for f in final.files)


def test_a_pushed_run_goes_on_while_the_page_is_slow_and_skips_only_superseded_updates(session):
    import time

    direct = list(app_run.run_stream(session, tiny_pair(), settings(factor=3.0)))
    pulled = []
    for u in app_run.pushed_run(app_run.run_stream(session, tiny_pair(), settings())):
        pulled.append(u)
        time.sleep(0.2)  # a page that takes its time to fetch each update
    assert pulled[-1].done and pulled[-1].metrics and len(pulled) < len(direct)
    assert [u.model for u in pulled if u.stage == "model_done"] == ["sgbm", "ivf"]  # never skipped
    assert all(u.gallery_changed for u in pulled if u.stage == "model_done")
    with pytest.raises(UserError, match="outside"):  # errors of the run reach the page
        list(app_run.pushed_run(app_run.run_stream(session, tiny_pair(), settings(probe=(W + 5, 0)))))


def test_closing_a_pushed_run_stops_it_and_frees_the_server(session):
    stream = app_run.pushed_run(app_run.run_stream(session, tiny_pair(), settings(iters=20)))
    next(stream)
    stream.close()  # the page went away
    with session.heavy(timeout_s=10):  # the producer stopped and released the lock
        pass


def test_kept_runs_hold_no_trace_and_the_cache_counts_shared_buffers_once(session):
    from app.cache import nbytes

    final = list(app_run.run_stream(session, tiny_pair(), settings()))[-1]
    kept = session.run(final.run_id).results["ivf"]
    assert kept.records == [] and kept.prediction.trace is None  # the trace lives in the cache only
    assert kept.prediction.volumes and kept.case_volumes  # what pixel clicks need is kept
    cached = session.cache.get(session.cache_key(tiny_pair(), settings().degradation, "ivf", settings()))
    assert cached.records and cached.prediction.trace and cached.case_volumes
    trace = nbytes(cached.records)  # the records and the Prediction's trace hold the same tensors
    assert trace > 0 and nbytes(cached.prediction.trace) == trace
    assert nbytes(kept) < cached.nbytes <= trace + nbytes(kept)  # the trace counted once, not twice
    a = np.zeros((100, 100), np.float32)
    assert nbytes([a, a, a[:10]]) == a.nbytes and nbytes([torch.zeros(10), torch.zeros(10)]) == 80


def test_run_again_on_the_page_that_shows_that_run_sends_only_what_differs(session, monkeypatch):
    from app.events import Events
    from app.page import Page

    ev = Events(session, [], Page(**{f: None for f in Page.__dataclass_fields__}))
    monkeypatch.setattr(ev, "pair", lambda r: tiny_pair())
    values = dict(models=["sgbm", "ivf"], factor=2.0, color="gray", iters=6, phase2=3, probe_text="40, 20")
    run = list(ev.run(values))
    first = run[-1]
    assert any("outputs" in u for u in run) and "probe_plot" in first and first["run_id"]
    again = list(ev.run({**values, "run_id": first["run_id"]}))
    assert len(again) == 1 and set(again[0]) == {"status"} and "shown again" in again[0]["status"]
    elsewhere = list(ev.run(values))[-1]  # a page showing no run (or another) gets the whole run
    assert elsewhere["run_id"] == first["run_id"] and "outputs" in elsewhere and "files" in elsewhere
    moved = list(ev.run({**values, "run_id": first["run_id"], "probe_text": "10, 30"}))[-1]
    assert "probe_md" in moved and "(10, 30)" in moved["probe_md"] and "outputs" not in moved


def test_the_page_that_ran_it_reaches_viser_and_each_page_gets_its_own_id(session):
    from dataclasses import fields

    from app.events import Events
    from app.page import Page

    session.viser = RecordingViser()
    list(app_run.run_stream(session, tiny_pair(), settings(), page_id="abc"))
    assert session.viser.pages == ["abc"]
    ev = Events(session, [], Page(**{f.name: None for f in fields(Page)}))
    a, b = ev.load("http://127.0.0.1:8080/"), ev.load("http://127.0.0.1:8080/")
    assert a["page_id"] != b["page_id"]
    assert f"ws://127.0.0.1:8080/page/{a['page_id']}" in a["viser_html"] and a["page_id"] in a["viser_links"]
    assert ev.load(None).keys() == {"page_id"}


def test_kept_runs_hold_their_cost_volumes_on_disk_and_answer_clicks_alike(session):
    import torch

    from app.cache import mapped
    from app.probe import probe_run

    for dtype in (torch.float32, torch.bfloat16):
        t = torch.randn(1, 5, 3, 4).to(dtype)
        back = mapped(t, session.out_dir / f"t_{dtype}.npy")
        assert back.dtype == dtype and back.shape == t.shape and torch.equal(back, t)
    final = list(app_run.run_stream(session, tiny_pair(), settings(probe=(40, 20))))[-1]  # cases on
    state = session.run(final.run_id)
    files = sorted(p.name for p in (state.out_dir / "volumes").iterdir())
    assert "ivf_cat.npy" in files and "ivf_cor.npy" in files and any("_asym_" in f for f in files), files
    kept = state.results["ivf"]
    cached = session.cache.get(next(k for k in session.cache._items if k[2] == "ivf"))
    for k, v in kept.prediction.volumes.items():  # the same values, no longer the cached tensors' memory
        assert torch.equal(v, cached.prediction.volumes[k])
        assert v.untyped_storage().data_ptr() != cached.prediction.volumes[k].untyped_storage().data_ptr()
    again = probe_run(session, final.run_id, 40, 20)  # a click after the run reads the mapped volumes
    assert again.rows == final.probe.rows and again.markdown == final.probe.markdown


def test_the_probe_case_volumes_run_on_the_one_forward_thread(session, monkeypatch):
    import threading

    import ivf.probe

    names, real = [], ivf.probe.case_volumes

    def spy(*args, **kwargs):
        names.append(threading.current_thread().name)
        return real(*args, **kwargs)

    monkeypatch.setattr(ivf.probe, "case_volumes", spy)
    list(app_run.run_stream(session, tiny_pair(), settings()))
    assert names and all(n.startswith("ivf-forward") for n in names), names


def test_a_network_with_a_refiner_shows_its_steps_after_the_gru_iterations(tmp_path):
    """A checkpoint whose config has a sub-pixel refiner: the session says so without building it, and the
    run's recording has the refiner's steps on the iterations after the GRUs', with their EPE."""
    from ivf.models import load
    from ivf.models.checkpoint import save_checkpoint

    torch.manual_seed(0)
    net = load("igev", random_weights=True, settings=["refine.stride=4"])
    torch.nn.init.normal_(net.refiner.delta.weight, std=0.1)
    save_checkpoint(tmp_path / "refined.pt", net)
    session = Session(tmp_path / "runs")
    assert not session.has_refiner("sgbm")
    session.set_checkpoint("igev", tmp_path / "refined.pt")
    assert session.has_refiner("igev")
    (tmp_path / "broken.pt").write_bytes(b"not a checkpoint")
    session.set_checkpoint("mc", tmp_path / "broken.pt")
    assert not session.has_refiner("mc")  # the run itself reports the bad file
    final = list(app_run.run_stream(session, tiny_pair(), settings(models=("igev",), iters=3)))[-1]
    path = session.run(final.run_id).rrd_path
    steps = sorted(ix["iteration"] for ix, _ in entity_rows(path, "/models/igev/iterations/refiner/disparity",
                                                            "DepthImage:buffer"))
    assert steps == [4, 5]  # refine.steps = 2 after 3 GRU iterations
    epe = entity_rows(path, "/models/igev/iterations/epe/refiner", "Scalars:scalars")
    assert len(epe) == 2 and all(np.isfinite(v[0]) for _, v in epe)
