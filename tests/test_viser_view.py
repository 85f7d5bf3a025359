"""app.viser_view: controls set from Python change the scene; filtering and PLY export."""
from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("viser")
from app.viser_view import CameraSpec, CloudLayer, FilterSettings, ViserView, filter_cloud  # noqa: E402


def _open3d_ok() -> bool:
    try:
        import open3d  # noqa: F401
    except (ImportError, OSError):
        return False
    return True


needs_open3d = pytest.mark.skipif(not _open3d_ok(), reason="open3d is not importable here")


def layer(n: int, z0: float, seed: int) -> CloudLayer:
    rng = np.random.default_rng(seed)
    pts = rng.random((n, 3)).astype(np.float32)
    pts[:, 2] = z0 + np.linspace(0, 2, n, dtype=np.float32)  # depths spread evenly over [z0, z0 + 2]
    image = rng.integers(0, 255, (n, 3), dtype=np.uint8)
    error = np.zeros((n, 3), np.uint8)
    error[:, 0] = 255  # all red: easy to tell apart from the image colours
    return CloudLayer(pts, {"image": image, "error": error})


@pytest.fixture()
def view(tmp_path):
    v = ViserView(host="127.0.0.1", port=0, export_dir=tmp_path)
    cam = CameraSpec(fx=100.0, fy=100.0, cx=31.5, cy=23.5, image=np.zeros((48, 64, 3), np.uint8))
    v.set_scene({"ivf": layer(400, 1.0, 0), "sgbm": layer(300, 1.0, 1), "gt": layer(200, 1.0, 2)}, cam,
                select="ivf")
    yield v
    v.stop()


def test_scene_shows_model_and_gt_with_frustum(view):
    assert list(view.panel.source.options) == ["ivf", "sgbm"]
    assert view.panel.shown == {"/clouds/model": 400, "/clouds/gt": 200}
    assert list(view.panel.run.options) == ["latest run", "run 1"]
    lo, hi = view.panel.depth_range.value
    assert lo == 0.0 and hi >= 3.0  # covers every point
    assert view.panel.point_size.value > 0
    assert view.port > 0 and view.url.startswith("http://127.0.0.1:")


def test_controls_change_the_scene(view):
    view.panel.source.value = "sgbm"
    assert view.panel.shown["/clouds/model"] == 300
    view.panel.show_gt.value = False
    assert "/clouds/gt" not in view.panel.shown
    view.panel.depth_range.value = (0.0, 2.0)  # keeps the first half of the evenly spread depths
    assert 140 <= view.panel.shown["/clouds/model"] <= 160
    view.panel.color_by.value = "error"
    _, cols = view.panel.visible_clouds()["/clouds/model"]
    assert (cols[:, 0] == 255).all() and (cols[:, 1:] == 0).all()
    view.panel.point_size.value = 0.02
    assert view.panel._handles["/clouds/model"].point_size == pytest.approx(0.02)


def test_filter_depth_clip_is_exact():
    pts = np.array([[0, 0, 0.5], [0, 0, 1.5], [0, 0, 2.5], [0, 0, np.nan]], np.float32)
    cols = np.arange(12, dtype=np.uint8).reshape(4, 3)
    p, c = filter_cloud(pts, cols, FilterSettings(depth_min=1.0, depth_max=3.0))
    np.testing.assert_array_equal(p[:, 2], [1.5, 2.5])
    np.testing.assert_array_equal(c, cols[1:3])


def test_filter_settings_are_validated():
    with pytest.raises(ValueError, match="depth_max"):
        FilterSettings(depth_min=2.0, depth_max=1.0)
    with pytest.raises(ValueError, match="voxel"):
        FilterSettings(voxel_size=-1.0)


@needs_open3d
def test_voxel_and_outlier_controls_reduce_the_cloud(view):
    view.panel.voxel_size.value = 0.5
    n_voxel = view.panel.shown["/clouds/model"]
    assert 0 < n_voxel < 400
    pts = np.concatenate([np.random.default_rng(0).normal(0, 0.01, (200, 3)), [[50.0, 50.0, 50.0]]]).astype(np.float32)
    p, _ = filter_cloud(pts, np.zeros((201, 3), np.uint8), FilterSettings(remove_outliers=True, nb_neighbors=10))
    assert len(p) < 201 and np.abs(p).max() < 1.0  # the far point is gone


@needs_open3d
def test_export_button_writes_the_shown_cloud(view, tmp_path):
    from ivf.geometry import read_ply

    view.panel.depth_range.value = (0.0, 2.0)
    view.panel.export_button.value = view.panel.export_button.value  # fires on_click like a browser click
    assert view.panel.last_export is not None and view.panel.last_export.parent == tmp_path
    pts, cols = read_ply(view.panel.last_export)
    assert len(pts) == view.panel.shown["/clouds/model"] and cols is not None


def test_layers_are_validated():
    with pytest.raises(ValueError, match="N,3"):
        CloudLayer(np.zeros((5, 2), np.float32), {"image": np.zeros((5, 2), np.uint8)})
    with pytest.raises(ValueError, match="colors"):
        CloudLayer(np.zeros((5, 3), np.float32), {"image": np.zeros((4, 3), np.uint8)})


def test_confidence_filter_drops_exactly_the_points_below_it():
    from app.viser_view import CloudLayer
    from ivf.geometry import Cloud

    pts = np.random.default_rng(0).uniform(0.5, 2.0, (100, 3)).astype(np.float32)
    conf = np.linspace(0, 1, 100, dtype=np.float32)
    cloud = Cloud(pts, np.zeros((100, 3), np.uint8), np.ones((10, 10), bool), None, conf)
    layer = CloudLayer.from_cloud(cloud)
    assert set(layer.colors) == {"image", "confidence"}
    kept = layer.above(0.5)
    assert len(kept.points) == int((conf >= 0.5).sum()) and kept.confidence.min() >= 0.5
    assert len(layer.above(0.0).points) == 100
    from ivf.geometry import confident

    assert int(confident(cloud.confidence, 0.5).sum()) == len(kept.points)


def test_a_panel_keeps_its_own_run_while_new_runs_arrive(view):
    cam = view.runs["run 1"].camera
    view.panel.run.value = "run 1"  # this browser picks its run
    view.set_scene({"igev": layer(50, 1.0, 3)}, cam, label="run-b")
    assert list(view.panel.run.options) == ["latest run", "run 1", "run-b"]
    assert view.panel.source.value == "ivf" and view.panel.shown["/clouds/model"] == 400  # still its own
    view.panel.run.value = "latest run"
    assert view.panel.source.value == "igev" and view.panel.shown["/clouds/model"] == 50
    for i in range(10):  # only the last keep_runs are kept
        view.set_scene({"ivf": layer(10, 1.0, i)}, cam, label=f"r{i}")
    assert len(view.runs) == view.keep_runs and "run 1" not in view.panel.run.options


def test_min_confidence_slider_filters_the_shown_cloud(view):
    from ivf.geometry import Cloud

    conf = np.linspace(0, 1, 400, dtype=np.float32)
    pts = layer(400, 1.0, 0).points
    lay = CloudLayer.from_cloud(Cloud(pts, np.zeros((400, 3), np.uint8), np.ones((20, 20), bool), None, conf))
    view.set_scene({"ivf": lay}, view.runs["run 1"].camera, label="with-confidence")
    view.panel.min_confidence.value = 0.0
    assert view.panel.shown["/clouds/model"] == 400
    view.panel.min_confidence.value = 0.5
    assert view.panel.shown["/clouds/model"] == int((conf >= 0.5).sum())


def test_page_url_carries_the_page_id_to_the_websocket_path():
    from urllib.parse import parse_qs, urlparse

    from app.viser_view import page_of_path, page_url

    url = page_url("http://127.0.0.1:8080/", "ab12")
    ws = parse_qs(urlparse(url).query)["websocket"][0]
    assert url.startswith("http://127.0.0.1:8080/?") and ws == "ws://127.0.0.1:8080/page/ab12"
    assert page_of_path(urlparse(ws).path) == "ab12"
    assert page_of_path("/") is None and page_of_path("/page/") is None and page_of_path("/page/../x") is None
    assert page_of_path(None) is None


def test_a_pages_panel_lists_and_follows_only_that_pages_runs(view):
    from app.viser_view import ViserPanel

    cam = view.runs["run 1"].camera  # "run 1" came from no page (a script)
    mine = ViserPanel(view, view.server.gui, view.server.scene, view.server.initial_camera, page="a")
    view.panels[101] = mine
    assert list(mine.run.options) == ["latest run"] and mine.shown == {}
    assert "no run from this page yet" in mine.status.content
    view.set_scene({"igev": layer(50, 1.0, 3)}, cam, label="b1", page="b")  # another page's run
    assert list(mine.run.options) == ["latest run"] and mine.shown == {}
    view.set_scene({"ivf": layer(70, 1.0, 4)}, cam, label="a1", page="a")
    assert list(mine.run.options) == ["latest run", "a1"] and mine.shown["/clouds/model"] == 70
    view.set_scene({"igev": layer(60, 1.0, 5)}, cam, label="b2", page="b")
    assert mine.shown["/clouds/model"] == 70  # still its own latest
    assert view.panel.shown["/clouds/model"] == 60  # the panel without a page follows every run
    view.show_again("b2", page="a")  # page "a" re-ran b2's settings: b2 becomes one of its runs
    assert list(mine.run.options) == ["latest run", "a1", "b2"] and mine.shown["/clouds/model"] == 60


def test_the_page_id_is_read_from_a_real_websocket_connection(tmp_path):
    """viser fires on_client_connect only after the browser's first camera message; the page id comes from the
    connection's request path, read through viser internals (`ViserView._page_of`): checked on a real socket."""
    import time
    from types import SimpleNamespace

    import viser
    from websockets.sync.client import connect

    view = ViserView(host="127.0.0.1", port=0, export_dir=tmp_path, per_client=True)
    protocol = [f"viser-v{viser.__version__}"]
    try:
        for path, page in (("/page/ab12", "ab12"), ("/", None)):
            with connect(f"ws://127.0.0.1:{view.port}{path}", subprotocols=protocol):
                live = view.server._websock_server._live_connections
                deadline = time.monotonic() + 10
                while not live and time.monotonic() < deadline:
                    time.sleep(0.05)
                assert len(live) == 1
                assert view._page_of(SimpleNamespace(client_id=next(iter(live)))) == page
            while live and time.monotonic() < deadline:
                time.sleep(0.05)
    finally:
        view.stop()
