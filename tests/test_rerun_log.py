"""ivf.rerun_log: what a run writes to its .rrd, read back with rerun.chunk.RrdReader."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from ivf import rerun_log as rl
from ivf.errors import UserError
from ivf.prediction import CostCurve, IterationRecord

pytest.importorskip("rerun")
from rerun.chunk import RrdReader  # noqa: E402

H, W = 24, 32


def rows(path, entity: str, component: str) -> list[tuple[dict, object]]:
    """[(index values, component value)] of one entity's component across every chunk."""
    out = []
    for ch in RrdReader(str(path)).stream().filter(content=entity).to_chunks():
        if ch.entity_path != entity:
            continue
        rb = ch.to_record_batch()
        if component not in rb.schema.names:
            continue
        idx = [n for n in rb.schema.names if (rb.schema.field(n).metadata or {}).get(b"rerun:kind") == b"index"]
        vals = rb.column(component).to_pylist()
        cols = {n: rb.column(n).to_pylist() for n in idx}
        out += [({n: cols[n][i] for n in idx}, v) for i, v in enumerate(vals)]
    return out


def entities(path) -> set[str]:
    return {ch.entity_path for ch in RrdReader(str(path)).stream().to_chunks()}


def depth_array(path, entity: str, i: int = -1) -> np.ndarray:
    buf = rows(path, entity, "DepthImage:buffer")[i][1][0]
    fmt = rows(path, entity, "DepthImage:format")[i][1][0]
    return np.frombuffer(bytes(buf), np.float32).reshape(fmt["height"], fmt["width"])


def record(i: int, phase: int, k: int = 3) -> IterationRecord:
    g = torch.Generator().manual_seed(i)
    return IterationRecord(iteration=i, phase=phase, disp_cat=torch.rand(1, 1, H, W, generator=g) * 20,
                           disp_cor=torch.rand(1, 1, H, W, generator=g) * 20,
                           peaks=torch.rand(1, k, H // 4, W // 4, generator=g) * 20,
                           peak_weights=torch.full((1, k, H // 4, W // 4), 1 / k), radius=12 if i <= 3 else 4)


@pytest.fixture()
def run_rrd(tmp_path):
    """A run of one IVF-like model (3 phase-1 + 3 phase-2 iterations) and SGBM, every entity logged once."""
    path = tmp_path / "run.rrd"
    img = np.random.default_rng(0).integers(0, 255, (H, W, 3), dtype=np.uint8)
    final = np.random.default_rng(1).random((H, W), dtype=np.float32) * 30
    final[0, 0] = np.nan
    curve = CostCurve(np.arange(12, dtype=np.float32) * 4, np.full(12, 1 / 12, np.float32))
    points = np.random.default_rng(2).random((57, 3)).astype(np.float32)
    with rl.RunLog("run-test", path, ["sgbm", "ivf"], has_gt=True, iteration_max_side=64) as log:
        log.log_inputs(img, img[::2, ::2, :1], img, img)
        log.log_probe_pixel(5, 7)
        log.log_disparity("sgbm", final)
        log.log_disparity("ivf", final, error_px=np.abs(final - 3))
        for i in range(1, 7):
            log.log_iteration("ivf", record(i, 1 if i < 4 else 2), epe={"cat": 1.0 / i, "cor": 2.0 / i})
        log.log_probe("ivf", 5, 7, {"cor": {c: curve for c in rl.CASES}, "cat": {c: curve for c in rl.CASES}},
                      {"cor": {"asym": 0.25, "degraded": 0.125}, "cat": {"asym": 0.5, "degraded": 0.0625}})
        log.log_camera(40.0, 40.0, 16.0, 12.0, img)
        log.log_cloud("ivf", points, np.full((57, 3), 200, np.uint8))
        log.log_metrics("| model | EPE |\n|---|---|\n| ivf | 1.0 |")
    return path, final, points


def test_expected_entity_paths(run_rrd):
    path, _, _ = run_rrd
    ents = entities(path)
    for e in ["/inputs/left", "/inputs/right", "/inputs/right_up", "/inputs/left_degraded", "/inputs/left/probe",
              "/world/camera/sgbm/disparity", "/world/camera/ivf/disparity", "/world/camera/ivf/error",
              "/models/ivf/iterations/gru2_cat/phase1/disparity", "/models/ivf/iterations/gru2_cat/phase2/disparity",
              "/models/ivf/iterations/gru1_cor/phase1/disparity", "/models/ivf/iterations/gru1_cor/phase2/disparity",
              "/models/ivf/iterations/peaks/phase1/k0", "/models/ivf/iterations/peaks/phase2/k2",
              "/models/ivf/iterations/radius", "/models/ivf/iterations/epe/gru2_cat",
              "/models/ivf/probe/cor/ideal", "/models/ivf/probe/cor/asym", "/models/ivf/probe/cat/degraded",
              "/models/ivf/probe/dd", "/world/camera", "/world/camera/image", "/world/ivf/points", "/metrics"]:
        assert e in ents, e
    assert "/models/ivf/iterations/negative/gru1_cor" in ents  # negative estimates: counted, not hidden
    assert not [e for e in ents if e.startswith("/models/sgbm/iterations")]  # SGBM has no iteration series
    assert not [e for e in ents if "/gru1_cor/" in e and "/peaks" in e]  # peaks are not drawn over the disparity
    rd = RrdReader(str(path))
    assert [r.recording_id for r in rd.recordings()] == ["run-test"]
    assert len(rd.blueprints()) == 1  # the default layout travels with the file


def test_iteration_timeline_has_each_iteration_under_its_phase(run_rrd):
    path, _, _ = run_rrd
    p1 = [ix["iteration"] for ix, _ in rows(path, "/models/ivf/iterations/gru2_cat/phase1/disparity",
                                             "DepthImage:buffer")]
    p2 = [ix["iteration"] for ix, _ in rows(path, "/models/ivf/iterations/gru2_cat/phase2/disparity",
                                             "DepthImage:buffer")]
    assert sorted(p1) == [1, 2, 3] and sorted(p2) == [4, 5, 6]
    radius = {ix["iteration"]: v for ix, v in rows(path, "/models/ivf/iterations/radius", "Scalars:scalars")}
    assert radius == {i: [12.0 if i <= 3 else 4.0] for i in range(1, 7)}
    # final maps are static (no iteration index): the sticky time was reset
    assert all("iteration" not in ix for ix, _ in rows(path, "/world/camera/ivf/disparity", "DepthImage:buffer"))


def test_iteration_disparity_round_trips_bit_exact(run_rrd):
    path, _, _ = run_rrd
    got = depth_array(path, "/models/ivf/iterations/gru2_cat/phase2/disparity", i=0)
    idx = rows(path, "/models/ivf/iterations/gru2_cat/phase2/disparity", "DepthImage:buffer")[0][0]["iteration"]
    np.testing.assert_array_equal(got, record(idx, 2).disp_cat[0, 0].numpy())


def test_final_disparity_nan_becomes_no_data(run_rrd):
    path, final, _ = run_rrd
    got = depth_array(path, "/world/camera/ivf/disparity")
    assert got[0, 0] == 0.0  # NaN -> 0 = "no data" for a Rerun depth image
    np.testing.assert_array_equal(got[1:], final[1:])


def test_cost_bar_charts_use_real_disparities_and_dd_is_written(run_rrd):
    path, _, _ = run_rrd
    (_, abscissa), = rows(path, "/models/ivf/probe/cor/asym", "BarChart:abscissa")
    (_, values), = rows(path, "/models/ivf/probe/cor/asym", "BarChart:values")
    assert abscissa[0]["buffer"] == [4.0 * i for i in range(12)]
    assert np.isclose(sum(values[0]["buffer"]), 1.0)
    (_, text), = rows(path, "/models/ivf/probe/dd", "TextDocument:text")
    assert "0.2500" in text[0] and "0.0625" in text[0]


def test_point_cloud_and_pinhole(run_rrd):
    path, _, points = run_rrd
    (_, pos), = rows(path, "/world/ivf/points", "Points3D:positions")
    np.testing.assert_allclose(np.asarray(pos, np.float32), points)
    (_, k), = rows(path, "/world/camera", "Pinhole:image_from_camera")
    assert list(k[0]) == [40.0, 0.0, 0.0, 0.0, 40.0, 0.0, 16.0, 12.0, 1.0]  # column-major


def test_iteration_maps_are_downscaled_to_max_side(tmp_path):
    path = tmp_path / "small.rrd"
    with rl.RunLog("r", path, ["ivf"], iteration_max_side=16) as log:
        log.log_iteration("ivf", record(1, 1))
    got = depth_array(path, "/models/ivf/iterations/gru2_cat/phase1/disparity")
    assert max(got.shape) == 16 and got.shape == (12, 16)


def test_models_without_phases_get_a_single_phase_path(tmp_path):
    path = tmp_path / "igev.rrd"
    rec = IterationRecord(iteration=1, phase=0, disp_cat=torch.ones(1, 1, H, W))
    with rl.RunLog("r", path, ["igev"]) as log:
        log.log_iteration("igev", rec)
    assert "/models/igev/iterations/gru2_cat/single_phase/disparity" in entities(path)
    assert "/models/igev/iterations/epe/refiner" not in entities(path)  # no refiner: no series styled for one


def _view_origins(container):
    for child in getattr(container, "contents", None) or []:
        if hasattr(child, "origin"):
            yield str(child.origin)
        yield from _view_origins(child)


def test_refiner_steps_have_their_own_entity_and_view(tmp_path):
    path = tmp_path / "refined.rrd"
    step = IterationRecord(iteration=7, phase=0, disp_ref=torch.full((1, 1, H, W), 5.0))
    with rl.RunLog("r", path, ["ivf"], has_gt=True, refined=["ivf"]) as log:
        log.log_iteration("ivf", record(6, 2))
        log.log_iteration("ivf", step, epe={"ref": 0.25})
    got = rows(path, "/models/ivf/iterations/refiner/disparity", "DepthImage:buffer")
    assert [ix["iteration"] for ix, _ in got] == [7]
    assert np.allclose(depth_array(path, "/models/ivf/iterations/refiner/disparity"), 5.0)
    assert [ix["iteration"] for ix, _ in rows(path, "/models/ivf/iterations/phase", "Scalars:scalars")] == [6]
    assert [v[0] for _, v in rows(path, "/models/ivf/iterations/epe/refiner", "Scalars:scalars")] == [0.25]
    shown = set(_view_origins(rl.run_blueprint(["ivf", "mc+a"], refined=["ivf"]).root_container))
    assert "models/ivf/iterations/refiner" in shown and "models/mc_a/iterations/refiner" not in shown


def test_entity_names_are_sanitised():
    assert rl.model_entity("mc+a") == "mc_a"
    assert rl.iteration_path("mc+a", "cor", 0) == "models/mc_a/iterations/gru1_cor/single_phase/disparity"


def test_sweep_log_has_its_own_factor_timeline(tmp_path):
    path = tmp_path / "sweep.rrd"
    with rl.SweepLog("sweep-1", path, ["sgbm", "ivf"]) as log:
        log.log_point("sgbm", 1.0, 2.0, 10.0)
        log.log_point("sgbm", 2.5, 3.0, 20.0)
    pts = rows(path, "/sweep/epe/sgbm", "Scalars:scalars")
    assert sorted((ix[rl.SWEEP_TIMELINE], v[0]) for ix, v in pts) == [(100, 2.0), (250, 3.0)]
    assert all("iteration" not in ix for ix, _ in pts)


def test_check_viewer_url():
    assert rl.check_viewer_url("9876") == "rerun+http://127.0.0.1:9876/proxy"
    assert rl.check_viewer_url("rerun+http://10.0.0.2:9000/proxy").endswith(":9000/proxy")
    with pytest.raises(UserError, match="rerun\\+http"):
        rl.check_viewer_url("http://localhost:9876")


def test_bad_max_side_is_rejected(tmp_path):
    with pytest.raises(ValueError, match="iteration_max_side"):
        rl.RunLog("r", tmp_path / "x.rrd", ["ivf"], iteration_max_side=2)


@pytest.mark.parametrize("models", [[], ["sgbm"], ["sgbm", "ivf", "mc+a"]])
@pytest.mark.parametrize("has_gt", [False, True])
def test_blueprint_builds_for_any_model_set(models, has_gt):
    import rerun.blueprint as rrb

    assert isinstance(rl.run_blueprint(models, has_gt=has_gt), rrb.Blueprint)


def test_an_unreachable_viewer_never_blocks_the_run(tmp_path):
    import time

    port = rl.free_port()  # nothing listens there
    t = time.perf_counter()
    with rl.RunLog("r", tmp_path / "x.rrd", ["ivf"], viewer_url=f"rerun+http://127.0.0.1:{port}/proxy") as log:
        log.log_iteration("ivf", record(1, 1))
        log.flush()
        assert log.viewer_error and "no Rerun viewer" in log.viewer_error
    assert time.perf_counter() - t < 3.0
    assert "/models/ivf/iterations/gru2_cat/phase1/disparity" in entities(tmp_path / "x.rrd")


def test_viewer_hub_binds_localhost_and_stops(tmp_path):
    import socket

    hub = rl.start_viewer_hub("127.0.0.1", 0, 0)
    try:
        assert hub.web_url.startswith("http://127.0.0.1:") and rl.viewer_reachable(hub.grpc_url)
        with rl.RunLog("live", tmp_path / "live.rrd", ["ivf"], viewer_url=hub.grpc_url) as log:
            log.log_iteration("ivf", record(1, 1))
            log.flush()
            assert log.viewer_error is None
    finally:
        hub.close()
    with socket.socket() as s:
        assert s.connect_ex(("127.0.0.1", hub.grpc_port)) != 0


def test_confidence_is_logged_beside_the_disparity(tmp_path):
    path = tmp_path / "run.rrd"
    conf = np.linspace(0, 1, H * W, dtype=np.float32).reshape(H, W)
    with rl.RunLog("conf", path, ["ivf"]) as log:
        log.log_disparity("ivf", np.full((H, W), 5.0, np.float32))
        log.log_confidence("ivf", conf)
    assert "/world/camera/ivf/confidence" in entities(path)
    np.testing.assert_allclose(depth_array(path, "/world/camera/ivf/confidence"), conf, atol=1e-6)


def test_dropped_recordings_are_released(tmp_path):
    """The SDK keeps a dropped recording's two threads (batcher, stream) until told to clean up, and the
    in-memory stream its set_sinks(default_blueprint=...) makes for good (ivf.rerun_log.set_sinks_with_blueprint
    disconnects that one)."""
    import gc
    import os

    from ivf.rerun_log import RunLog, release_dropped_recordings

    def threads() -> int:
        return len(os.listdir("/proc/self/task"))

    if not os.path.isdir("/proc/self/task"):
        pytest.skip("needs Linux's /proc")
    release_dropped_recordings()
    before = threads()
    for i in range(3):
        log = RunLog(f"drop{i}", tmp_path / f"drop{i}.rrd", ["sgbm"])
        log.close()
        del log
    gc.collect()
    release_dropped_recordings()
    assert threads() - before <= 1  # 4 per recording without either fix, 2 with the release alone
