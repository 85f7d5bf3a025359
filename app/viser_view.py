"""viser 3D view of the runs' point clouds: a run picker (each browser follows the latest run, or the one
it picks: its own), model / GT toggle, colour by image, error or confidence, a minimum-confidence filter
(drops the flying points at depth edges), point size, depth clip, open3d voxel downsampling and statistical
outlier removal (open3d imported only when those are used), the left camera's frustum, PLY export of what is
shown (downloaded by the browser that asked).

With `per_client=True` (the app) every browser gets its own controls and scene (`ViserPanel` on its
`client.gui` / `client.scene`), so one user's choices never move another's view; without it (tests, scripts)
one panel lives on the server's shared GUI (`view.panel`).

Each Gradio page embeds the view at `page_url(viser_url, page_id)`: the viser client then opens its websocket
at /page/<page_id>, which tells this server which page a browser panel belongs to. Such a panel lists and
follows that page's runs only; a panel opened without a page id (the plain viser URL) sees every run.

`ViserView` is driven by its own GUI (in the browser) and by the app (`set_scene`); every GUI callback is a plain
method, so tests set `handle.value` from Python and read the scene state back.
"""
from __future__ import annotations

import math
import threading
from collections import OrderedDict
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ivf.errors import UserError
from ivf.geometry import FilterSettings, colorize_confidence, confident, filter_cloud, write_ply

__all__ = ["CameraSpec", "CloudLayer", "FilterSettings", "ViserPanel", "ViserView", "filter_cloud"]

NONE = "(none)"
LATEST = "latest run"
PAGE_PATH = "/page/"

# Default of the minimum-confidence slider, chosen on the 48 held-out synthetic scenes by a rule fixed first
# (tools/confidence_threshold.py: the largest threshold that keeps >= 90 % of the pixels within 1 px): for the
# shipped 30,000-step ivf_small at k = 1 and 4 grey, with the confidence definition of 2026-12-24 (C_cat support
# times the left view's texture support), 0.65 keeps 90.8 % of them and drops 31.5 % of those off by more than
# 3 px (the flying points at depth edges among them); 0.70 would keep 88.9 %. The scale is the model's own
# (ivf.nn.confidence), so the slider moves in steps of 0.01.
DEFAULT_MIN_CONFIDENCE = 0.65


def page_url(viser_url: str, page_id: str) -> str:
    """The viser page whose websocket says it belongs to the Gradio page `page_id` (viser's `?websocket=`)."""
    base = viser_url.rstrip("/")
    ws = base.replace("https://", "wss://", 1).replace("http://", "ws://", 1)
    return f"{base}/?websocket={ws}{PAGE_PATH}{page_id}"


def page_of_path(path: str | None) -> str | None:
    """The page id in a websocket request path '/page/<id>' (None for any other path)."""
    path = (path or "").partition("?")[0]
    if not path.startswith(PAGE_PATH):
        return None
    page = path[len(PAGE_PATH):].strip("/")
    return page if page and page.isalnum() else None


@dataclass(frozen=True)
class CloudLayer:
    """A point cloud in the left camera frame (x right, y down, z forward), units of the calibration (m).

    points: N,3 float32; colors: {"image": N,3 uint8, "error": N,3 uint8, "confidence": N,3 uint8 (optional)};
    confidence: N float32 in [0, 1] or None (then the confidence filter keeps every point).
    """

    points: np.ndarray
    colors: dict[str, np.ndarray]
    confidence: np.ndarray | None = None

    def __post_init__(self) -> None:
        p = np.asarray(self.points)
        if p.ndim != 2 or p.shape[1] != 3:
            raise ValueError(f"points must be N,3, got {p.shape}")
        for k, c in self.colors.items():
            if np.asarray(c).shape != p.shape:
                raise ValueError(f"colors[{k!r}] must be {p.shape}, got {np.asarray(c).shape}")
        if self.confidence is not None and np.asarray(self.confidence).shape != (p.shape[0],):
            raise ValueError(f"confidence must have {p.shape[0]} values, got {np.asarray(self.confidence).shape}")

    @classmethod
    def from_cloud(cls, cloud) -> "CloudLayer":
        """An ivf.geometry.Cloud (image, error and confidence colours from the same points)."""
        colors = {"image": cloud.colors}
        if cloud.error_colors is not None:
            colors["error"] = cloud.error_colors
        if cloud.confidence is not None:
            colors["confidence"] = colorize_confidence(cloud.confidence)
        return cls(cloud.points, colors, cloud.confidence)

    def above(self, min_confidence: float) -> "CloudLayer":
        """The points whose confidence is at least min_confidence (all when the layer has none)."""
        if self.confidence is None or min_confidence <= 0:
            return self
        keep = confident(self.confidence, min_confidence)
        return CloudLayer(self.points[keep], {k: c[keep] for k, c in self.colors.items()}, self.confidence[keep])


@dataclass(frozen=True)
class CameraSpec:
    """Left camera intrinsics (px) and image (H,W,3 uint8) for the frustum."""

    fx: float
    fy: float
    cx: float
    cy: float
    image: np.ndarray = field(repr=False)

    @property
    def fov_y(self) -> float:
        """Vertical field of view in radians."""
        return 2.0 * math.atan2(self.image.shape[0] / 2.0, self.fy)

    @property
    def aspect(self) -> float:
        return self.image.shape[1] / self.image.shape[0]


def default_point_size(layer: CloudLayer, fx: float) -> float:
    """About 1.5 pixel footprints at the median depth, in the cloud's units."""
    z = layer.points[:, 2]
    z = z[np.isfinite(z)]
    return float(1.5 * np.median(z) / max(fx, 1e-6)) if len(z) else 0.01


@dataclass
class RunScene:
    """The clouds of one run: layers (name -> CloudLayer; "gt" = ground truth), camera, preferred model."""

    label: str
    layers: dict[str, CloudLayer]
    camera: CameraSpec | None
    select: str | None = None
    pages: set[str] = field(default_factory=set)  # the Gradio pages that ran (or re-ran) it


class ViserPanel:
    """One set of controls and clouds: on the server's shared GUI or on one browser's own.

    GUI handles (public for tests): run, source, show_gt, color_by, min_confidence, point_size, depth_range,
    voxel_size, remove_outliers, export_button, status; `shown`: scene node -> points shown.
    """

    def __init__(self, view: "ViserView", gui, scene, camera, client=None, page: str | None = None) -> None:
        self.view, self.gui, self.scene, self.camera_api, self.client = view, gui, scene, camera, client
        self.page = page  # the Gradio page this browser panel belongs to (None: every run)
        self._scene: RunScene | None = None  # the run shown
        self._lock = threading.RLock()
        self.layers: dict[str, CloudLayer] = {}
        self.camera: CameraSpec | None = None
        self.shown: dict[str, int] = {}
        self._handles: dict[str, object] = {}
        self.last_export: Path | None = None
        gui.add_markdown("**IVF-AStereo point clouds** — left camera frame")
        self.run = gui.add_dropdown("run", [LATEST, *view.labels(page)], initial_value=LATEST)
        self.source = gui.add_dropdown("model cloud", [NONE], initial_value=NONE)
        self.show_gt = gui.add_checkbox("show GT cloud", True)
        self.color_by = gui.add_dropdown("colour by", ["image", "error", "confidence"], initial_value="image")
        self.min_confidence = gui.add_slider("min confidence (0 = all points)", 0.0, 1.0, 0.01,
                                             DEFAULT_MIN_CONFIDENCE)
        self.point_size = gui.add_slider("point size", 0.0005, 0.05, 0.0005, 0.005)
        self.depth_range = gui.add_multi_slider("depth range", 0.0, 10.0, 0.01, (0.0, 10.0))
        self.voxel_size = gui.add_number("voxel size (0 = off)", 0.0, min=0.0, step=0.001)
        self.remove_outliers = gui.add_checkbox("remove outliers (statistical)", False)
        self.export_button = gui.add_button("export shown cloud as PLY")
        self.status = gui.add_markdown("no run yet")
        self.run.on_update(lambda _event: self.show_run())
        for h in (self.source, self.show_gt, self.color_by, self.min_confidence, self.point_size, self.depth_range,
                  self.voxel_size, self.remove_outliers):
            h.on_update(lambda _event: self.refresh())
        self.export_button.on_click(lambda event: self.export(getattr(event, "client", None) or self.client))
        self.show_run()

    # -- which run
    def runs_changed(self) -> None:
        """A run was added or forgotten: update the picker; a panel following the latest run shows it."""
        options = [LATEST, *self.view.labels(self.page)]
        keep = self.run.value if self.run.value in options else LATEST
        self.run.options = options
        self.run.value = keep
        if keep == LATEST and self.view.scene_of(LATEST, self.page) is not self._scene:  # not for others' runs
            self.show_run()

    def show_run(self) -> None:
        scene = self.view.scene_of(self.run.value, self.page)
        self._scene = scene
        if scene is not None:
            self.set_scene(scene.layers, scene.camera, select=scene.select)
        elif self.page is not None:
            self.status.content = "no run from this page yet: press Run on the explore tab"

    def set_scene(self, layers: dict[str, CloudLayer], camera: CameraSpec | None, *, select: str | None = None) -> None:
        """Show these clouds (name -> layer; "gt" is the ground truth) and the camera frustum."""
        with self._lock:
            self.layers, self.camera = dict(layers), camera
            models = [n for n in self.layers if n != "gt"]
            self.source.options = models or [NONE]
            self.source.value = select if select in models else (models[0] if models else NONE)
            any_layer = next(iter(self.layers.values()), None)
            if any_layer is not None and len(any_layer.points):
                z = np.concatenate([lay.points[:, 2] for lay in self.layers.values()])
                z = z[np.isfinite(z)]
                z_max = max(float(np.percentile(z, 99.5)) * 1.05 if len(z) else 10.0, 1e-3)
                self.depth_range.max = z_max
                self.depth_range.step = z_max / 1000
                self.depth_range.value = (0.0, z_max)
                size = default_point_size(any_layer, camera.fx if camera else 1000.0)
                self.point_size.max = max(size * 10, 1e-4)
                self.point_size.step = self.point_size.max / 200
                self.point_size.value = size
            self._set_camera()
        self.refresh()

    def _set_camera(self) -> None:
        if self.camera is None:
            return
        c = self.camera
        z = [np.median(lay.points[:, 2]) for lay in self.layers.values() if len(lay.points)]
        scale = float(np.median(z)) * 0.15 if z else 0.3
        self.scene.add_camera_frustum("/left_camera", fov=c.fov_y, aspect=c.aspect, scale=scale, image=c.image,
                                      format="jpeg", color=(255, 0, 255))
        self.scene.set_up_direction("-y")  # OpenCV camera frame: y points down
        z_mid = float(np.median(z)) if z else 1.0
        pts = [lay.points for lay in self.layers.values() if len(lay.points)]
        mid = np.median(np.concatenate(pts), axis=0) if pts else np.array([0.0, 0.0, z_mid])  # x, y, z
        # above and behind the left camera, looking at the cloud's median point: from straight behind it the
        # frustum's opaque image plane would hide the cloud
        position, target = (0.0, float(mid[1]) - 0.5 * z_mid, -0.3 * z_mid), tuple(float(v) for v in mid)
        initial = self.view.server.initial_camera  # where a browser's camera starts (set before it connects)
        initial.position, initial.look_at, initial.up = position, target, (0.0, -1.0, 0.0)
        if self.camera_api is not initial:  # a connected browser's own camera
            self.camera_api.up_direction = (0.0, -1.0, 0.0)
            self.camera_api.look_at = target
            self.camera_api.position = position

    # -- what is shown
    def settings(self) -> FilterSettings:
        lo, hi = self.depth_range.value
        return FilterSettings(depth_min=float(lo), depth_max=float(max(hi, lo + 1e-6)),
                              voxel_size=float(self.voxel_size.value), remove_outliers=bool(self.remove_outliers.value))

    def visible_clouds(self) -> dict[str, tuple[np.ndarray, np.ndarray]]:
        """Scene node -> (points, colors) that the current controls select, after filtering."""
        out = {}
        s = self.settings()
        mode = self.color_by.value
        if self.source.value in self.layers:
            lay = self.layers[self.source.value].above(float(self.min_confidence.value))
            out["/clouds/model"] = filter_cloud(lay.points, lay.colors.get(mode, lay.colors["image"]), s)
        if self.show_gt.value and "gt" in self.layers:
            lay = self.layers["gt"]
            out["/clouds/gt"] = filter_cloud(lay.points, lay.colors.get(mode, lay.colors["image"]), s)
        return out

    def refresh(self) -> None:
        """Redraw the clouds from the current control values."""
        with self._lock:
            try:
                clouds = self.visible_clouds()
            except UserError as exc:
                self.status.content = f"⚠ {exc}"
                return
            for node in ("/clouds/model", "/clouds/gt"):
                if node not in clouds and node in self._handles:
                    self._handles.pop(node).remove()
                    self.shown.pop(node, None)
            for node, (pts, cols) in clouds.items():
                # GT sits beside the model cloud so both stay visible (shifted along x by the scene width)
                offset = (0.0, 0.0, 0.0)
                if node == "/clouds/gt" and "/clouds/model" in clouds and len(pts):
                    span = float(np.ptp(pts[:, 0])) if len(pts) > 1 else 1.0
                    offset = (span * 1.1, 0.0, 0.0)
                self._handles[node] = self.scene.add_point_cloud(
                    node, pts, cols, point_size=float(self.point_size.value), precision="float32", position=offset)
                self.shown[node] = len(pts)
            self.status.content = " · ".join(f"{n.split('/')[-1]}: {k:,} points" for n, k in self.shown.items()) \
                or "nothing shown"

    def export(self, client=None) -> Path | None:
        """Write the shown model cloud (else the GT cloud) as PLY into the view's export_dir and, when a browser
        asked (`client`), send it to that browser as a download; returns the path."""
        try:
            clouds = self.visible_clouds()
        except UserError as exc:
            self.status.content = f"⚠ {exc}"
            return None
        node = "/clouds/model" if "/clouds/model" in clouds else ("/clouds/gt" if "/clouds/gt" in clouds else None)
        if node is None:
            self.status.content = "nothing to export"
            return None
        name = self.source.value if node == "/clouds/model" else "gt"
        try:
            path = write_ply(self.view.export_dir / f"cloud_{name.replace('+', '_')}.ply", *clouds[node])
        except (UserError, OSError) as exc:
            self.status.content = f"⚠ {exc}"
            return None
        self.last_export = path
        if client is not None:
            client.send_file_download(path.name, path.read_bytes())
            self.status.content = f"downloaded {path.name} ({len(clouds[node][0]):,} points)"
        else:
            self.status.content = f"wrote {path}"
        return path


class ViserView:
    """A viser server holding the clouds of the last `keep_runs` runs, shown by one or more `ViserPanel`s."""

    def __init__(self, host: str = "127.0.0.1", port: int = 8080, export_dir: str | Path = ".", *,
                 per_client: bool = False, keep_runs: int = 8) -> None:
        import viser

        self.server = viser.ViserServer(host=host, port=port, verbose=False)
        self.export_dir = Path(export_dir)
        self.keep_runs = keep_runs
        self.runs: OrderedDict[str, RunScene] = OrderedDict()
        self._lock = threading.RLock()
        self.panels: dict[int, ViserPanel] = {}
        self.panel: ViserPanel | None = None
        if per_client:
            self.server.on_client_connect(self._connect)
            self.server.on_client_disconnect(lambda client: self.panels.pop(client.client_id, None))
        else:
            self.panel = ViserPanel(self, self.server.gui, self.server.scene, self.server.initial_camera)

    def _connect(self, client) -> None:
        self.panels[client.client_id] = ViserPanel(self, client.gui, client.scene, client.camera, client,
                                                   page=self._page_of(client))

    def _page_of(self, client) -> str | None:
        """The page id of the websocket path this browser connected on (see `page_url`). viser has no public
        accessor for the request, so this reads its websocket server's connection table; None if that changes."""
        try:
            connection = self.server._websock_server._live_connections[client.client_id]
            return page_of_path(connection.request.path)
        except (AttributeError, KeyError, TypeError):
            return None

    @property
    def port(self) -> int:
        return self.server.get_port()

    @property
    def url(self) -> str:
        host = self.server.get_host()
        return f"http://{'127.0.0.1' if host in ('0.0.0.0', '') else host}:{self.port}/"

    def stop(self) -> None:
        self.server.stop()

    def _runs_of(self, page: str | None) -> list[RunScene]:
        """The kept runs, oldest first: all of them, or those page `page` ran."""
        with self._lock:
            return [r for r in self.runs.values() if page is None or page in r.pages]

    def labels(self, page: str | None = None) -> list[str]:
        return [r.label for r in self._runs_of(page)]

    def scene_of(self, label: str | None, page: str | None = None) -> RunScene | None:
        """The run named `label` (LATEST = the newest; of page `page`'s runs when it is given), or None."""
        if label == LATEST or label is None:
            own = self._runs_of(page)
            return own[-1] if own else None
        with self._lock:
            return self.runs.get(label)

    def show_again(self, label: str, page: str | None = None) -> None:
        """Make a kept run the latest again (a page re-ran its settings; it becomes one of that page's runs):
        panels following the latest show it."""
        with self._lock:
            if label not in self.runs:
                return
            self.runs.move_to_end(label)
            if page:
                self.runs[label].pages.add(page)
        self._runs_changed()

    def _runs_changed(self) -> None:
        with self._lock:
            panels = list(self.panels.values()) + ([self.panel] if self.panel is not None else [])
        for panel in panels:
            panel.runs_changed()

    def set_scene(self, layers: dict[str, CloudLayer], camera: CameraSpec | None, *, select: str | None = None,
                  label: str | None = None, page: str | None = None) -> None:
        """Add a run's clouds (name -> layer; "gt" is the ground truth) under `label` (default: a counter), run
        from Gradio page `page` (None: from a script); every panel that follows the latest run (of that page,
        for a page's panel) shows it, the others keep their pick."""
        with self._lock:
            label = label or f"run {len(self.runs) + 1}"
            self.runs[label] = RunScene(label, dict(layers), camera, select, {page} if page else set())
            self.runs.move_to_end(label)
            while len(self.runs) > self.keep_runs:
                self.runs.popitem(last=False)
        self._runs_changed()
