"""One recording per run (`RunLog`) or severity sweep (`SweepLog`): tee'd to an .rrd file and a live viewer."""
from __future__ import annotations

from pathlib import Path
from typing import Mapping, Sequence

import cv2
import numpy as np
import rerun as rr

from ivf.evaluation.distortion import CASES
from ivf.prediction import CostCurve, IterationRecord
from ivf.rerun_log.layout import (
    APPLICATION_ID,
    BRANCHES,
    CASE_COLORS,
    MODEL_COLORS,
    SWEEP_TIMELINE,
    TIMELINE,
    iteration_path,
    map_path,
    model_entity,
    phase_entity,
    run_blueprint,
    sweep_blueprint,
)
from ivf.rerun_log.viewer import viewer_reachable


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
                 disp_range: tuple[float, float] | None = None, refined: Sequence[str] = ()) -> None:
        if iteration_max_side < 8:
            raise ValueError(f"iteration_max_side must be >= 8, got {iteration_max_side}")
        self.run_id = run_id
        self.rrd_path = Path(rrd_path)
        self.rrd_path.parent.mkdir(parents=True, exist_ok=True)
        self.iteration_max_side = iteration_max_side
        self.disp_range = disp_range
        self._open(run_id, self.rrd_path, viewer_url, run_blueprint(models, has_gt=has_gt, refined=refined))
        self.rec.log("world", rr.ViewCoordinates.RDF, static=True)
        for m in models:
            self._series_style(m, refined=m in refined)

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

    def _series_style(self, model: str, *, refined: bool = False) -> None:
        if model == "sgbm":  # no iterations: no radius / phase / EPE series in its recording
            return
        base = f"models/{model_entity(model)}/iterations"
        self._static(f"{base}/radius", rr.SeriesLines(names="radius (levels)", colors=[(120, 120, 120)]))
        self._static(f"{base}/phase", rr.SeriesLines(names="phase", colors=[(200, 200, 200)]))
        n = len(BRANCHES)  # EPE series take the first n colours, the negative shares the next n: none shared
        for i, (key, b) in enumerate(BRANCHES.items()):
            if key == "ref" and not refined:  # no refiner: no series of its steps
                continue
            self._static(f"{base}/epe/{b}", rr.SeriesLines(names=f"EPE {b}", colors=[MODEL_COLORS[i]]))
            self._static(f"{base}/negative/{b}", rr.SeriesLines(names=f"% pixels < 0 px ({b}; shown as no data)",
                                                                colors=[MODEL_COLORS[i + n]]))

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
        """One refinement iteration on the `iteration` timeline: D_cat^i, D_cor^i, peaks, radius, phase — or one
        step of the sub-pixel refiner (its disparity, under models/<m>/iterations/refiner; no phase or radius).

        Maps are logged at most `iteration_max_side` px on the long side (values stay full-res pixels).
        epe: optional {"cat": float, "cor": float, "ref": float} EPE of each branch's disparity against GT.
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
        if not record.is_refiner:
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


