"""All Rerun logging of the project: viewer servers, one recording per run, the entity tree, the blueprint.

This is the only module that imports `rerun` (DESIGN §8, STYLE). Callers hand it numpy arrays, the
`IterationRecord`s of a `Prediction` trace and `CostCurve`s; it never computes science itself.

Entity tree of a run (one global `iteration` sequence timeline; everything else is static):

    inputs/left, inputs/right (as given), inputs/right_up (I_R↑), inputs/left_degraded (I_L')
    inputs/left/probe                                   Points2D: the probed pixel
    world/camera/<m>/disparity, .../error, .../confidence   DepthImage (disparity px, |d - gt| px, [0, 1])
                                                        under the left camera's pinhole (gt: the GT map)
    models/<m>/iterations/<branch>/phase<p>/disparity   DepthImage per iteration (branch gru2_cat / gru1_cor)
    models/<m>/iterations/peaks/phase<p>/k<j>           DepthImage of the j-th multi-peak centre (px, 1/s)
    models/<m>/iterations/radius, .../phase             Scalars per iteration
    models/<m>/iterations/negative/<branch>             Scalars: % of pixels estimated below 0 px (drawn as
                                                        "no data" in the maps: shown, not clamped)
    models/<m>/iterations/epe/<branch>                  Scalars per iteration (when GT exists)
    models/<m>/probe/<volume>/<case>                    BarChart over real disparity values
                                                        (cor|cat; ideal|asym|degraded)
    models/<m>/probe/dd                                 TextDocument: KL(case ‖ ideal) per volume
    world/camera (+ /image)                             Pinhole of the left camera with the left image
                                                        (the 3D view leaves the per-pixel maps out)
    world/<m>/points, world/gt/points                   Points3D coloured by the left image
    metrics                                             TextDocument (markdown table)

A severity sweep is its own recording (`SweepLog`) on a `factor_x100` timeline, so the run's views keep the
single `iteration` timeline (two sequence timelines in one recording hide each other's views in 0.41).
"""
from __future__ import annotations

import atexit
import os
import shutil
import signal
import socket
import subprocess
import time
import urllib.parse
from dataclasses import dataclass
from pathlib import Path
from typing import Mapping, Sequence

import cv2
import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from ivf.errors import UserError
from ivf.evaluation.distortion import CASES
from ivf.prediction import CostCurve, IterationRecord

APPLICATION_ID = "ivf-astereo"
TIMELINE = "iteration"
SWEEP_TIMELINE = "factor_x100"
BRANCHES = {"cat": "gru2_cat", "cor": "gru1_cor"}  # IterationRecord field suffix -> entity name
VOLUMES = ("cor", "cat")
CASE_COLORS = {"ideal": (46, 160, 67), "asym": (220, 50, 47), "degraded": (38, 139, 210)}
MODEL_COLORS = [(230, 159, 0), (86, 180, 233), (0, 158, 115), (204, 121, 167), (213, 94, 0), (240, 228, 66)]


def model_entity(model: str) -> str:
    """Entity-path-safe model name ("mc+a" -> "mc_a")."""
    return "".join(c if c.isalnum() or c in "_-" else "_" for c in model)


def phase_entity(phase: int) -> str:
    """Entity segment for a phase: phase1 / phase2 for IVF, single_phase for models without phases."""
    return f"phase{phase}" if phase > 0 else "single_phase"


def map_path(model: str, kind: str) -> str:
    """Where a model's full-resolution map lives: under the left camera's pinhole, like Rerun's depth examples,
    so its 2D view shares the camera's image space with the 3D scene (kind: disparity / error / confidence;
    model "gt" for the ground truth)."""
    return f"world/camera/{model_entity(model)}/{kind}"


def iteration_path(model: str, branch: str, phase: int) -> str:
    """Path of one branch's per-iteration disparity, e.g. models/ivf/iterations/gru2_cat/phase1/disparity."""
    return f"models/{model_entity(model)}/iterations/{BRANCHES[branch]}/{phase_entity(phase)}/disparity"


def _np(x) -> np.ndarray:
    """Tensor or array -> numpy (no torch import here: tensors are detached CPU tensors in a trace)."""
    if hasattr(x, "detach"):
        x = x.detach().cpu().float().numpy()
    return np.asarray(x)


def _map2d(x) -> np.ndarray:
    """B,1,H,W / 1,H,W / H,W -> H,W float32 (first batch element)."""
    a = _np(x).astype(np.float32)
    while a.ndim > 2:
        a = a[0]
    return a


def _depth(a: np.ndarray) -> np.ndarray:
    """Rerun depth images treat 0 as "no data": NaN/inf -> 0."""
    return np.where(np.isfinite(a), a, 0.0).astype(np.float32)


def _shrink(a: np.ndarray, max_side: int) -> np.ndarray:
    """Area-downscale a map so its longer side is at most max_side (values are not rescaled)."""
    h, w = a.shape[:2]
    s = max(h, w) / max_side
    if s <= 1:
        return a
    return cv2.resize(a, (max(1, round(w / s)), max(1, round(h / s))), interpolation=cv2.INTER_AREA)


def _rgb(img: np.ndarray) -> np.ndarray:
    """H,W / H,W,1 / H,W,3 any dtype 0..255 -> H,W,3 uint8."""
    a = np.asarray(img)
    if a.ndim == 2:
        a = a[..., None]
    if a.shape[-1] == 1:
        a = np.repeat(a, 3, axis=-1)
    return np.clip(a[..., :3], 0, 255).astype(np.uint8)


# ----------------------------------------------------------------------------------------------- blueprint
def run_blueprint(models: Sequence[str], *, has_gt: bool = False) -> rrb.Blueprint:
    """Default layout of a run: inputs | per-model outputs (| GT) over iterations | cost probe | 3D + metrics.

    Iteration and probe tabs are made for the iterative networks only (SGBM has neither)."""
    ms = [model_entity(m) for m in models]
    nets = [m for m in ms if m != "sgbm"]
    inputs = rrb.Tabs(
        rrb.Spatial2DView(origin="inputs/left", name="left (click target)"),
        rrb.Spatial2DView(origin="inputs/right", name="right as given"),
        rrb.Spatial2DView(origin="inputs/right_up", name="I_R↑"),
        rrb.Spatial2DView(origin="inputs/left_degraded", name="I_L'"),
        name="inputs",
    )
    maps = [rrb.Spatial2DView(origin=map_path(m, "disparity"), name=f"{m} disparity") for m in ms]
    maps += [rrb.Spatial2DView(origin=map_path(m, "confidence"), name=f"{m} confidence") for m in ms]
    if has_gt:
        maps += [rrb.Spatial2DView(origin=map_path(m, "error"), name=f"{m} error (0–5 px)") for m in ms]
        maps.append(rrb.Spatial2DView(origin=map_path("gt", "disparity"), name="GT disparity"))
    outputs = rrb.Grid(*maps, grid_columns=max(1, len(ms)) + (1 if has_gt else 0), name="disparities")
    # the maps are pixel-space images under the pinhole: the 3D view shows the clouds and the camera, not them
    hidden = [f"- world/camera/*/{kind}" for kind in ("disparity", "error", "confidence")]
    world = rrb.Spatial3DView(origin="world", name="point clouds (left camera)", contents=["+ world/**", *hidden])
    metrics = rrb.TextDocumentView(origin="metrics", name="metrics")
    bottom = []
    if nets:
        per_model_iters = []
        for m in nets:
            views = [rrb.Spatial2DView(origin=f"models/{m}/iterations/{b}", name=f"{m} {b}") for b in BRANCHES.values()]
            views.append(rrb.TimeSeriesView(origin=f"models/{m}/iterations", name=f"{m} radius / phase / EPE",
                                            contents=["$origin/radius", "$origin/phase", "$origin/epe/**",
                                                      "$origin/negative/**"]))
            if m != "igev":  # the multi-peak centres of GRU1 / MC (1/s resolution), apart from the disparity
                views.append(rrb.Spatial2DView(origin=f"models/{m}/iterations/peaks", name=f"{m} GRU1 peaks"))
            per_model_iters.append(rrb.Horizontal(*views, name=m))
        probes = [rrb.Vertical(
            rrb.BarChartView(origin=f"models/{m}/probe/cor", name=f"{m} C_cor at probe"),
            rrb.BarChartView(origin=f"models/{m}/probe/cat", name=f"{m} C_cat at probe"),
            rrb.TextDocumentView(origin=f"models/{m}/probe/dd", name=f"{m} DD (KL)"),
            row_shares=[2, 2, 1], name=m) for m in nets]
        bottom = [rrb.Tabs(*per_model_iters, name="iterations"), rrb.Tabs(*probes, name="cost probe")]
    shares = [2, 1, 1] if bottom else [1]
    return rrb.Blueprint(
        rrb.Vertical(
            rrb.Horizontal(inputs, outputs, column_shares=[1, 2]),
            rrb.Horizontal(*bottom, rrb.Vertical(world, metrics, row_shares=[3, 1]), column_shares=shares),
            row_shares=[1, 1],
        ),
        rrb.TimePanel(timeline=TIMELINE, state="collapsed"),
        collapse_panels=True,
    )


def sweep_blueprint() -> rrb.Blueprint:
    """Layout of a severity sweep: EPE and D1 against the factor."""
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.TimeSeriesView(origin="sweep/epe", name="EPE vs factor (x100)"),
            rrb.TimeSeriesView(origin="sweep/d1", name="D1 % vs factor (x100)"),
        ),
        rrb.TimePanel(timeline=SWEEP_TIMELINE, state="collapsed"),
        collapse_panels=True,
    )


# ----------------------------------------------------------------------------------------------- recordings
def viewer_reachable(url: str, timeout_s: float = 0.5) -> bool:
    """True when something listens at a rerun+http://HOST:PORT/proxy URL (a quick TCP connect)."""
    parsed = urllib.parse.urlparse(url)
    try:
        with socket.create_connection((parsed.hostname or "127.0.0.1", parsed.port or 9876), timeout=timeout_s):
            return True
    except OSError:
        return False


def release_dropped_recordings() -> None:
    """Free the recordings Python has let go of. The SDK keeps every RecordingStream created from Python (and
    its batcher thread and buffers) after it is dropped, until told to clean up (rr.init does so; see
    rerun-io/rerun#2116): a server that makes a recording per request grows by a few MB per recording
    otherwise. Safe at any time: recordings still referenced are left alone."""
    import rerun_bindings

    rerun_bindings.flush_and_cleanup_orphaned_recordings()


def set_sinks_with_blueprint(rec, sinks: list, blueprint) -> None:
    """`rec.set_sinks(*sinks, default_blueprint=blueprint)` without the SDK's leak: its helper logs the blueprint
    into an in-memory blueprint stream that it never disconnects, so every recording leaves two threads behind
    for good (rerun-sdk 0.41; `release_dropped_recordings` cannot free them). Here that stream is made the same
    way and disconnected once the sinks hold the blueprint. Falls back to the public call if these SDK
    internals change."""
    stream = None
    try:
        import rerun_bindings

        stream = rr.RecordingStream._from_native(rerun_bindings.new_blueprint(
            application_id=APPLICATION_ID, make_default=False, make_thread_default=False, default_enabled=True))
        stream.set_time("blueprint", sequence=0)
        blueprint.to_blueprint()._log_to_stream(stream)
        storage = stream.memory_recording().storage
    except (AttributeError, TypeError, ImportError):
        if stream is not None:
            stream.disconnect()
        rec.set_sinks(*sinks, default_blueprint=blueprint)
        return
    try:
        rerun_bindings.set_sinks(list(sinks), default_blueprint=storage, recording=rec.to_native())
    finally:
        stream.disconnect()


def _sinks(rrd_path: Path, viewer_url: str | None) -> list:
    sinks = [rr.FileSink(str(rrd_path))]
    if viewer_url:
        sinks.append(rr.GrpcSink(viewer_url))
    return sinks


class _Stream:
    """A recording tee'd to a file and maybe a live viewer; a viewer that is gone never blocks the run
    (an unreachable viewer is left out at the start; one that dies later is reported once, then skipped)."""

    def _open(self, run_id: str, rrd_path: Path, viewer_url: str | None, blueprint) -> None:
        self.viewer_error: str | None = None
        if viewer_url and not viewer_reachable(viewer_url):
            self.viewer_error = f"no Rerun viewer at {viewer_url}: this run goes to its .rrd file only"
            viewer_url = None
        self.rec = rr.RecordingStream(APPLICATION_ID, recording_id=run_id)
        set_sinks_with_blueprint(self.rec, _sinks(rrd_path, viewer_url), blueprint)
        self._closed = False

    def flush(self) -> None:
        """Push everything logged so far to the sinks (call after each streamed step)."""
        if self.viewer_error is not None or self._closed:
            return  # the file sink writes its batches anyway and is flushed on close
        try:
            self.rec.flush(timeout_sec=5.0)
        except RuntimeError as exc:  # the gRPC sink lost its viewer
            self.viewer_error = f"the Rerun viewer stopped answering ({exc}); the rest goes to the .rrd only"

    def close(self) -> None:
        """Flush and close every sink (writes the .rrd footer)."""
        if self._closed:
            return
        self._closed = True
        try:
            if self.viewer_error is None:
                self.rec.flush(timeout_sec=5.0)
        except RuntimeError as exc:
            self.viewer_error = str(exc)
        try:
            self.rec.disconnect()
        except RuntimeError as exc:
            self.viewer_error = self.viewer_error or str(exc)


class RunLog(_Stream):
    """One run's recording: tee'd to an .rrd file and (optionally) to a live viewer at `viewer_url`.

    Use as a context manager or call `close()`; the .rrd is complete (footer written) after close.
    """

    def __init__(self, run_id: str, rrd_path: str | Path, models: Sequence[str], *,
                 viewer_url: str | None = None, has_gt: bool = False, iteration_max_side: int = 320,
                 disp_range: tuple[float, float] | None = None) -> None:
        if iteration_max_side < 8:
            raise ValueError(f"iteration_max_side must be >= 8, got {iteration_max_side}")
        self.run_id = run_id
        self.rrd_path = Path(rrd_path)
        self.rrd_path.parent.mkdir(parents=True, exist_ok=True)
        self.iteration_max_side = iteration_max_side
        self.disp_range = disp_range
        self._open(run_id, self.rrd_path, viewer_url, run_blueprint(models, has_gt=has_gt))
        self.rec.log("world", rr.ViewCoordinates.RDF, static=True)
        for m in models:
            self._series_style(m)

    # -- context manager
    def __enter__(self) -> "RunLog":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # -- helpers
    def _static(self, path: str, arch) -> None:
        self.rec.log(path, arch, static=True)

    def _disp_image(self, disp: np.ndarray, colormap: str = "turbo", rng=None) -> rr.DepthImage:
        rng = rng if rng is not None else self.disp_range
        kw = {"depth_range": [float(rng[0]), float(rng[1])]} if rng is not None else {}
        return rr.DepthImage(_depth(disp), meter=1.0, colormap=colormap, **kw)

    def _series_style(self, model: str) -> None:
        if model == "sgbm":  # no iterations: no radius / phase / EPE series in its recording
            return
        base = f"models/{model_entity(model)}/iterations"
        self._static(f"{base}/radius", rr.SeriesLines(names="radius (levels)", colors=[(120, 120, 120)]))
        self._static(f"{base}/phase", rr.SeriesLines(names="phase", colors=[(200, 200, 200)]))
        for i, (_, b) in enumerate(BRANCHES.items()):
            self._static(f"{base}/epe/{b}", rr.SeriesLines(names=f"EPE {b}", colors=[MODEL_COLORS[i]]))
            self._static(f"{base}/negative/{b}", rr.SeriesLines(names=f"% pixels < 0 px ({b}; shown as no data)",
                                                                colors=[MODEL_COLORS[i + 2]]))

    # -- inputs
    def log_inputs(self, left: np.ndarray, right: np.ndarray, right_up: np.ndarray | None = None,
                   left_degraded: np.ndarray | None = None) -> None:
        """left / right_up / left_degraded: H,W,3 0..255; right: h_r,w_r(,3) as given (may be smaller/grey)."""
        self._static("inputs/left", rr.Image(_rgb(left)))
        self._static("inputs/right", rr.Image(_rgb(right)))
        if right_up is not None:
            self._static("inputs/right_up", rr.Image(_rgb(right_up)))
        if left_degraded is not None:
            self._static("inputs/left_degraded", rr.Image(_rgb(left_degraded)))

    def log_gt(self, gt_disp: np.ndarray) -> None:
        """Ground-truth disparity H,W px (NaN = unknown)."""
        self._static(map_path("gt", "disparity"), self._disp_image(_map2d(gt_disp)))

    def log_probe_pixel(self, x: int, y: int) -> None:
        """Mark the probed pixel on the left image."""
        self._static("inputs/left/probe", rr.Points2D([[x + 0.5, y + 0.5]], radii=[4.0], colors=[(255, 0, 255)],
                                                        labels=[f"probe ({x}, {y})"]))

    # -- per-model results
    def log_disparity(self, model: str, disp_px, *, error_px=None) -> None:
        """A model's current disparity (H,W px) and optional error map |d - gt| (H,W px, NaN = no GT).

        Called first with an early estimate (SGBM result, initial disparity) and again with the final one.
        """
        self._static(map_path(model, "disparity"), self._disp_image(_map2d(disp_px)))
        if error_px is not None:
            # the same scale as ivf.geometry.colorize_error (turbo, 0..5 px) so the page and the viewer agree
            self._static(map_path(model, "error"), self._disp_image(_map2d(error_px), "turbo", rng=(0.0, 5.0)))

    def log_confidence(self, model: str, confidence) -> None:
        """A model's per-pixel confidence (H,W in [0, 1]; Prediction.confidence) beside its disparity."""
        self._static(map_path(model, "confidence"), self._disp_image(_map2d(confidence), "viridis", rng=(0.0, 1.0)))

    def log_iteration(self, model: str, record: IterationRecord, *, epe: Mapping[str, float] | None = None) -> None:
        """One refinement iteration on the `iteration` timeline: D_cat^i, D_cor^i, peaks, radius, phase.

        Maps are logged at most `iteration_max_side` px on the long side (values stay full-res pixels).
        epe: optional {"cat": float, "cor": float} EPE of each branch's disparity against GT.
        """
        m = model_entity(model)
        self.rec.set_time(TIMELINE, sequence=int(record.iteration))
        for branch in BRANCHES:
            disp = getattr(record, f"disp_{branch}")
            if disp is not None:  # negative estimates show as "no data"; their share is a series of its own
                full = _map2d(disp)
                small = _shrink(full, self.iteration_max_side)
                self.rec.log(iteration_path(model, branch, record.phase), self._disp_image(small))
                self.rec.log(f"models/{m}/iterations/negative/{BRANCHES[branch]}",
                             rr.Scalars(float(100.0 * np.mean(full < 0))))
        if record.peaks is not None:  # their own entity: under the disparity's they would be drawn over it
            peaks = _np(record.peaks)[0]  # K,h/s,w/s
            base = f"models/{m}/iterations/peaks/{phase_entity(record.phase)}"
            for j in range(peaks.shape[0]):
                self.rec.log(f"{base}/k{j}", self._disp_image(_shrink(peaks[j].astype(np.float32),
                                                                        self.iteration_max_side)))
        if record.radius is not None:
            self.rec.log(f"models/{m}/iterations/radius", rr.Scalars(float(record.radius)))
        self.rec.log(f"models/{m}/iterations/phase", rr.Scalars(float(record.phase)))
        for branch, value in (epe or {}).items():
            if value is not None and np.isfinite(value):
                self.rec.log(f"models/{m}/iterations/epe/{BRANCHES[branch]}", rr.Scalars(float(value)))
        self.rec.reset_time()  # the time set above is sticky: keep later static-ish logs off the timeline

    def log_probe(self, model: str, x: int, y: int, curves: Mapping[str, Mapping[str, CostCurve]],
                  dd: Mapping[str, Mapping[str, float]] | None = None) -> None:
        """Cost distributions at pixel (x, y) as bar charts over real disparity values.

        curves: {volume ("cor"|"cat"): {case ("ideal"|"asym"|"degraded"): CostCurve}}
        dd: {volume: {case: KL(case ‖ ideal) in nats}} shown in a small markdown table.
        """
        m = model_entity(model)
        for vol, by_case in curves.items():
            for case, curve in by_case.items():
                self._static(f"models/{m}/probe/{vol}/{case}", rr.BarChart(
                    np.asarray(curve.probabilities, np.float32),
                    abscissa=np.asarray(curve.disparities, np.float32),
                    color=CASE_COLORS.get(case, (128, 128, 128))))
        lines = [f"**{model}** cost at pixel ({x}, {y}); DD = KL(case ‖ ideal), nats", "",
                 "| volume | " + " | ".join(CASES[1:]) + " |", "|---|" + "---|" * (len(CASES) - 1)]
        for vol in curves:
            vals = [(dd or {}).get(vol, {}).get(c) for c in CASES[1:]]
            lines.append(f"| {vol} | " + " | ".join("—" if v is None else f"{v:.4f}" for v in vals) + " |")
        self._static(f"models/{m}/probe/dd", rr.TextDocument("\n".join(lines), media_type=rr.MediaType.MARKDOWN))

    # -- 3D
    def log_camera(self, fx: float, fy: float, cx: float, cy: float, image: np.ndarray) -> None:
        """Left camera as a Pinhole at the world origin (camera frame = world frame, RDF) with its image."""
        h, w = image.shape[:2]
        self._static("world/camera", rr.Transform3D(translation=[0.0, 0.0, 0.0]))
        self._static("world/camera", rr.Pinhole(focal_length=[fx, fy], principal_point=[cx, cy], width=w,
                                                height=h, camera_xyz=rr.ViewCoordinates.RDF,
                                                image_plane_distance=0.3))
        self._static("world/camera/image", rr.Image(_rgb(image)))

    def log_cloud(self, name: str, points: np.ndarray, colors: np.ndarray | None = None,
                  radius: float | None = None, offset_x: float = 0.0) -> None:
        """Point cloud N,3 (left camera frame, metres), colours N,3 uint8; offset_x shifts it sideways (the GT
        cloud is shown beside the model's)."""
        pts = np.asarray(points, np.float32).reshape(-1, 3)
        if offset_x:
            self._static(f"world/{model_entity(name)}", rr.Transform3D(translation=[float(offset_x), 0.0, 0.0]))
        kw = {}
        if colors is not None:  # RGBA: rerun packs N,4 uint8 ~100x faster than N,3
            rgb = np.clip(np.asarray(colors).reshape(-1, 3), 0, 255).astype(np.uint8)
            kw["colors"] = np.concatenate([rgb, np.full((len(rgb), 1), 255, np.uint8)], axis=1)
        if radius is not None:
            kw["radii"] = float(radius)
        self._static(f"world/{model_entity(name)}/points", rr.Points3D(pts, **kw))

    # -- tables
    def log_metrics(self, markdown: str) -> None:
        """The run's metrics table (markdown)."""
        self._static("metrics", rr.TextDocument(markdown, media_type=rr.MediaType.MARKDOWN))

    def log_text(self, path: str, markdown: str) -> None:
        """Any other note (warnings, model labels) under `notes/<path>`."""
        self._static(f"notes/{path}", rr.TextDocument(markdown, media_type=rr.MediaType.MARKDOWN))


class SweepLog(_Stream):
    """A severity sweep as its own recording: EPE and D1 per model against the factor (timeline factor_x100)."""

    def __init__(self, run_id: str, rrd_path: str | Path, models: Sequence[str], *,
                 viewer_url: str | None = None) -> None:
        self.rrd_path = Path(rrd_path)
        self.rrd_path.parent.mkdir(parents=True, exist_ok=True)
        self._open(run_id, self.rrd_path, viewer_url, sweep_blueprint())
        for i, mdl in enumerate(models):
            c = [MODEL_COLORS[i % len(MODEL_COLORS)]]
            self.rec.log(f"sweep/epe/{model_entity(mdl)}", rr.SeriesLines(names=mdl, colors=c), static=True)
            self.rec.log(f"sweep/d1/{model_entity(mdl)}", rr.SeriesLines(names=mdl, colors=c), static=True)

    def log_point(self, model: str, factor: float, epe: float, d1: float | None = None) -> None:
        """One (factor, EPE, D1 %) point of a model's curve."""
        self.rec.set_time(SWEEP_TIMELINE, sequence=int(round(factor * 100)))
        self.rec.log(f"sweep/epe/{model_entity(model)}", rr.Scalars(float(epe)))
        if d1 is not None:
            self.rec.log(f"sweep/d1/{model_entity(model)}", rr.Scalars(float(d1)))
        self.rec.reset_time()
        self.flush()

    def __enter__(self) -> "SweepLog":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


# ----------------------------------------------------------------------------------------------- live viewers
def free_port(host: str = "127.0.0.1") -> int:
    """A port that was free a moment ago (bind to 0 and release it)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        return s.getsockname()[1]


def _wait_listening(host: str, port: int, timeout_s: float) -> bool:
    t_end = time.monotonic() + timeout_s
    probe_host = "127.0.0.1" if host in ("0.0.0.0", "") else host
    while time.monotonic() < t_end:
        try:
            with socket.create_connection((probe_host, port), timeout=0.3):
                return True
        except OSError:
            time.sleep(0.1)
    return False


def _rerun_cli() -> str | None:
    try:
        import rerun_cli  # the wheel ships the native binary next to this package

        exe = Path(rerun_cli.__file__).parent / "rerun"
        if exe.is_file() and os.access(exe, os.X_OK):
            return str(exe)
    except ImportError:
        pass
    return shutil.which("rerun")


@dataclass
class ViewerHub:
    """A live Rerun web viewer: a gRPC proxy that runs log to, plus the web viewer page that shows them.

    backend "cli" runs the native `rerun --serve-web --bind HOST` (both sockets on HOST; killed with its process
    group on close). backend "sdk" uses GrpcServerSink(bind_ip=HOST) + rr.serve_web_viewer, whose HTTP server
    binds all interfaces in rerun 0.41 (it serves only the viewer's static files; the data stays on HOST).
    """

    host: str
    grpc_port: int
    web_port: int
    backend: str
    _proc: subprocess.Popen | None = None
    _hub: object | None = None

    @property
    def grpc_url(self) -> str:
        """URL that run recordings log to (rerun+http://HOST:PORT/proxy)."""
        return f"rerun+http://{_public(self.host)}:{self.grpc_port}/proxy"

    @property
    def web_url(self) -> str:
        """The page a browser opens (it connects itself to grpc_url)."""
        return f"http://{_public(self.host)}:{self.web_port}/?url={urllib.parse.quote(self.grpc_url, safe='')}"

    def close(self) -> None:
        """Stop the servers this hub started."""
        if self._proc is not None and self._proc.poll() is None:
            try:
                os.killpg(self._proc.pid, signal.SIGTERM)
                self._proc.wait(5)
            except (ProcessLookupError, subprocess.TimeoutExpired):
                try:
                    os.killpg(self._proc.pid, signal.SIGKILL)
                except ProcessLookupError:
                    pass
        self._proc = None
        if self._hub is not None:
            self._hub.disconnect()
            self._hub = None


def _public(host: str) -> str:
    return socket.gethostname() if host in ("0.0.0.0", "") else host


def start_viewer_hub(host: str = "127.0.0.1", grpc_port: int = 9876, web_port: int = 9090, *,
                     backend: str = "cli", memory_limit: str = "1GiB", timeout_s: float = 15.0) -> ViewerHub:
    """Start a live web viewer on `host` (ports 0 = pick free ones). Raises RuntimeError if it does not come up."""
    if backend not in ("cli", "sdk"):
        raise ValueError(f"backend must be 'cli' or 'sdk', got {backend!r}")
    grpc_port = grpc_port or free_port(host if host != "0.0.0.0" else "127.0.0.1")
    web_port = web_port or free_port(host if host != "0.0.0.0" else "127.0.0.1")
    exe = _rerun_cli() if backend == "cli" else None
    if exe is not None:
        cmd = [exe, "--serve-web", "--bind", host, "--port", str(grpc_port), "--web-viewer-port", str(web_port),
               "--server-memory-limit", memory_limit]
        proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
        hub = ViewerHub(host, grpc_port, web_port, "cli", _proc=proc)
    else:
        rec = rr.RecordingStream(APPLICATION_ID, recording_id="hub", send_properties=False)
        sink = rr.GrpcServerSink(bind_ip=host, port=grpc_port, server_memory_limit=memory_limit)
        rec.set_sinks(sink)
        rr.serve_web_viewer(web_port=web_port, open_browser=False, connect_to=sink.uri)
        hub = ViewerHub(host, grpc_port, web_port, "sdk", _hub=rec)
    if not (_wait_listening(host, grpc_port, timeout_s) and _wait_listening(host, web_port, timeout_s)):
        hub.close()
        raise RuntimeError(f"the Rerun viewer did not start on {host}:{grpc_port}/{web_port}; "
                           "choose other ports with --rerun-port / --rerun-web-port")
    atexit.register(hub.close)  # never leave the viewer process behind
    return hub


def spawn_native_viewer(port: int = 9876) -> str:
    """Spawn the native Rerun viewer (needs a display) and return the URL runs log to."""
    rr.spawn(port=port, connect=False)
    return f"rerun+http://127.0.0.1:{port}/proxy"


def check_viewer_url(url: str) -> str:
    """Validate a --connect URL (rerun+http://HOST:PORT/proxy or a bare port)."""
    if url.isdigit():
        return f"rerun+http://127.0.0.1:{url}/proxy"
    parsed = urllib.parse.urlparse(url)
    if parsed.scheme not in ("rerun", "rerun+http", "rerun+https") or not parsed.path.endswith("/proxy"):
        raise UserError(f"--connect expects rerun+http://HOST:PORT/proxy (or a port), got {url!r}")
    return url
