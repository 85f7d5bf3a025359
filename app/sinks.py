"""Where a Run's results go. `Publisher.finish` computes a model's error map, confidence and metrics row once
(`Published`); `Publisher.publish` hands that same object to every sink — the page's at once, the others (with
the point cloud, made once for them) in order on one background thread, so the next model starts while the
recording, the files and the 3D scene are written; `Publisher.close` waits for them:

    PageSink    gallery PNGs (each written once, under a fresh name), metrics rows, files, warnings
    RerunSink   the run's recording (.rrd, and the live viewer when there is one)
    ViserSink   the 3D scene (set once, when the run's last model is published)
    FileSink    downloads: disparity PFM (inf = invalid) and 16-bit PNG, confidence PNG, PLY with confidence
"""
from __future__ import annotations

import time
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field, replace
from typing import Any, Sequence

import numpy as np

from app.session import ModelResult, RunState

# the Rerun / viser / file sinks of every run, in submission order (one thread: see app.run's _FORWARD)
_BACKGROUND = ThreadPoolExecutor(max_workers=1, thread_name_prefix="ivf-publish")


@dataclass
class RunUpdate:
    """One streamed step of a run (what the page shows). gallery: [(png path, caption)]; metrics: rows;
    gallery_changed: False when the gallery is the one sent before (the page skips re-sending it)."""

    status: str
    run_id: str
    gallery: list[tuple[str, str]] = field(default_factory=list)
    gallery_changed: bool = True
    metrics: list[dict] = field(default_factory=list)
    files: list[str] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)
    probe: Any = None
    stage: str = ""
    model: str | None = None
    iteration: int | None = None
    done: bool = False
    elapsed_s: float = 0.0
    again: bool = False  # an earlier run with the same pair and settings, shown again (app.run._shown_again)


@dataclass
class Published:
    """One model's finished result as every sink sees it. error: H,W |d - gt| px or None; confidence: H,W in
    [0, 1] or None; row: the metrics table row; cloud: ivf.geometry.Cloud (made on the background thread, for
    the sinks that need it; None on the page's copy)."""

    model: str
    result: ModelResult
    cached: bool
    error: np.ndarray | None
    confidence: np.ndarray | None
    row: dict
    cloud: Any = None


def metrics_row(model: str, res: ModelResult, gt, iters: int, cached: bool) -> dict:
    from ivf.metrics import compute_metrics

    row = {"model": model, "weights": res.label, "iters": "—" if model == "sgbm" else iters,
           "EPE": None, "median": None, "D1 %": None, "bad-3 %": None, "seconds": round(res.seconds, 3),
           "cached": "yes" if cached else "no"}
    if gt is not None:
        m = compute_metrics(res.disparity, gt)
        if m["valid_px"]:
            row.update({"EPE": round(m["epe"], 3), "median": round(m["median"], 3), "D1 %": round(m["d1"], 2),
                        "bad-3 %": round(m["bad3"], 2)})
    return row


METRIC_COLUMNS = ("model", "weights", "iters", "EPE", "median", "D1 %", "bad-3 %", "seconds", "cached")


def metrics_markdown(rows: list[dict]) -> str:
    """The metrics table as markdown (for Rerun)."""
    if not rows:
        return "no results"
    fmt = lambda v: "—" if v is None else str(v)  # noqa: E731
    lines = ["| " + " | ".join(METRIC_COLUMNS) + " |", "|" + "---|" * len(METRIC_COLUMNS)]
    lines += ["| " + " | ".join(fmt(r.get(k)) for k in METRIC_COLUMNS) + " |" for r in rows]
    return "\n".join(lines)


def _write_png(path, img: np.ndarray) -> str:
    from ivf.files import atomic_path
    from ivf.io import write_image

    with atomic_path(path) as tmp:
        write_image(tmp, img)
    return str(path)


class PageSink:
    """What the page shows: gallery entries (PNG files written once each), metrics rows, files, warnings."""

    def __init__(self, state: RunState, prep) -> None:
        self.state, self.prep = state, prep
        self.gallery: dict[str, tuple[str, str]] = {}
        self.rows: list[dict] = []
        self.files: list[str] = []
        self.warnings: list[str] = list(prep.warnings)
        self._changed = True
        self._n = 0

    def _image(self, key: str, img: np.ndarray, caption: str) -> None:
        from ivf.files import fresh_path

        self._n += 1
        path = fresh_path(self.state.out_dir / "page", f"{self._n:04d}_{key.replace('+', '_')}", ".png")
        path.parent.mkdir(parents=True, exist_ok=True)
        self.gallery[key] = (_write_png(path, img), caption)
        self._changed = True

    def preview(self, model: str, record) -> None:
        """An iteration's disparity in the model's gallery slot."""
        from ivf.geometry import colorize_disparity
        from ivf.images import disparity_array

        disp = next((d for d in (record.disp_ref, record.disp_cat, record.disp_cor) if d is not None), None)
        if disp is not None:
            lo, hi = self.prep.disp_range
            self._image(model, colorize_disparity(disparity_array(disp), vmin=lo, vmax=hi),
                        f"{model} · " + ("refiner step" if record.is_refiner else f"iteration {record.iteration}"))

    def publish(self, p: Published) -> None:
        from ivf.geometry import colorize_confidence, colorize_disparity, colorize_error

        lo, hi = self.prep.disp_range
        epe = f" · EPE {p.row['EPE']}" if p.row["EPE"] is not None else ""
        self._image(p.model, colorize_disparity(p.result.disparity, vmin=lo, vmax=hi), f"{p.model}{epe}")
        if p.confidence is not None:
            lo, hi = _spread(p.confidence)
            self._image(f"{p.model}_conf", colorize_confidence(p.confidence, lo, hi),
                        f"{p.model} confidence {lo:.2f}–{hi:.2f}")
        if p.error is not None:
            self._image(f"{p.model}_err", colorize_error(p.error), f"{p.model} error (0–5 px)")
        self.rows.append(p.row)

    def update(self, status: str, t0: float, **kw) -> RunUpdate:
        changed, self._changed = self._changed, False
        return RunUpdate(status=status, run_id=self.state.run_id, gallery=list(self.gallery.values()),
                         gallery_changed=changed, metrics=list(self.rows), files=list(self.files),
                         warnings=list(self.warnings), elapsed_s=time.perf_counter() - t0, **kw)


def _spread(conf: np.ndarray) -> tuple[float, float]:
    """The 1st and 99th percentiles of a confidence map: each model's confidence has its own scale (ivf's spreads
    between 0 and 1, mc's near 0.1), so the page stretches it between these and says them in the caption."""
    c = np.asarray(conf, np.float32)
    c = c[np.isfinite(c)]
    if c.size == 0:
        return 0.0, 1.0
    lo, hi = (float(v) for v in np.percentile(c, [1, 99]))
    return (lo, hi) if hi - lo > 1e-3 else (max(0.0, lo - 0.05), min(1.0, hi + 0.05))


class RerunSink:
    """The run's recording; opened with the inputs, GT and camera logged; `log` is the ivf.rerun_log.RunLog."""

    def __init__(self, state: RunState, prep, viewer_url: str | None, probe_xy: tuple[int, int],
                 refined: Sequence[str] = ()) -> None:
        from ivf import rerun_log

        pair = state.pair
        self.log = rerun_log.RunLog(state.run_id, state.rrd_path, state.settings.ordered_models(),
                                    viewer_url=viewer_url, has_gt=pair.gt is not None, disp_range=prep.disp_range,
                                    refined=refined)
        self.warnings = [self.log.viewer_error] if self.log.viewer_error else []
        self.log.log_inputs(pair.left, prep.right_given, prep.right_up, prep.left_degraded)
        self.log.log_probe_pixel(*probe_xy)
        if pair.gt is not None:
            self.log.log_gt(pair.gt)
        c = prep.calib
        self.log.log_camera(c.fx, c.fy, c.cx, c.cy, pair.left)
        if prep.warnings:
            self.log.log_text("warnings", "\n".join(f"- {w}" for w in prep.warnings))
        self.log.flush()

    def __enter__(self) -> "RerunSink":
        return self

    def __exit__(self, *exc) -> None:
        self.log.close()

    def iteration(self, model: str, record, epe: dict, *, flush: bool = True) -> None:
        self.log.log_iteration(model, record, epe=epe)
        if flush:  # live iterations reach the viewer as they happen; a replay is flushed with its result
            self.log.flush()

    def publish(self, p: Published, rows: list[dict]) -> None:
        """One model's maps and cloud, and the metrics table so far (`rows`: the page's, this model's included)."""
        self.log.log_disparity(p.model, p.result.disparity, error_px=p.error)
        if p.confidence is not None:
            self.log.log_confidence(p.model, p.confidence)
        self.log.log_cloud(p.model, p.cloud.points, p.cloud.colors)
        self.log.log_metrics(metrics_markdown(rows))
        if not p.cached:  # a cached result is flushed when the recording closes (a blocking flush costs ~10 ms)
            self.log.flush()

    def gt_cloud(self, cloud) -> None:
        width = float(np.ptp(np.percentile(cloud.points[:, 0], [5, 95]))) if len(cloud.points) > 1 else 1.0
        self.log.log_cloud("gt", cloud.points, cloud.colors, offset_x=1.15 * width)


class ViserSink:
    """Collects the run's clouds and sets the viser scene once, when the run is complete."""

    def __init__(self, view, state: RunState, prep, page_id: str | None = None) -> None:
        self.view, self.state, self.prep, self.page_id = view, state, prep, page_id  # page_id: the page that ran it
        self.layers: dict = {}

    def publish(self, p: Published) -> None:
        if self.view is not None:
            from app.viser_view import CloudLayer

            self.layers[p.model] = CloudLayer.from_cloud(p.cloud)

    def gt_cloud(self, cloud) -> None:
        if self.view is not None:
            from app.viser_view import CloudLayer

            self.layers["gt"] = CloudLayer.from_cloud(cloud)

    def close(self) -> None:
        if self.view is None or not self.layers:
            return
        from app.viser_view import CameraSpec

        c = self.prep.calib
        networks = [n for n in self.layers if n not in ("sgbm", "gt")]
        self.view.set_scene(self.layers, CameraSpec(c.fx, c.fy, c.cx, c.cy, self.state.pair.left),
                            select=networks[-1] if networks else None, label=self.state.run_id, page=self.page_id)


class FileSink:
    """The downloads of each model, written once under new names in the run's folder."""

    def __init__(self, state: RunState) -> None:
        self.state = state
        self.files: list[str] = []

    def publish(self, p: Published) -> None:
        if p.cached and self._link(p):
            return
        from ivf.files import atomic_path
        from ivf.geometry import write_ply
        from ivf.io import write_kitti_disparity, write_pfm

        stem = self.state.out_dir / p.model.replace("+", "_")
        disp = np.where(np.isfinite(p.result.disparity) & (p.result.disparity > 0), p.result.disparity, np.inf)
        writers = [(f"{stem}_disparity.pfm", lambda t: write_pfm(t, disp.astype(np.float32))),
                   (f"{stem}_disparity_16bit.png", lambda t: write_kitti_disparity(t, p.result.disparity))]
        scalars = {"confidence": p.cloud.confidence} if p.cloud.confidence is not None else None
        writers.append((f"{stem}_cloud.ply", lambda t: write_ply(t, p.cloud.points, p.cloud.colors, scalars=scalars)))
        if p.confidence is not None:
            writers.append((f"{stem}_confidence.png", lambda t: _write_confidence(t, p.confidence)))
        for path, write in writers:
            with atomic_path(path) as tmp:
                write(tmp)
            self.files.append(path)
        p.result.files = [path for path, _ in writers]

    def _link(self, p: Published) -> bool:
        """A cached result's files, hard-linked from the run that wrote them (False when that run is gone)."""
        import os
        from pathlib import Path

        old = [Path(f) for f in p.result.files]
        if not old or not all(f.is_file() for f in old):
            return False
        linked = []
        try:
            for f in old:
                linked.append(self.state.out_dir / f.name)
                os.link(f, linked[-1])  # the same bytes, written once: nothing a page links to is rewritten
        except OSError:  # another file system: write them again
            return False
        self.files += [str(f) for f in linked]
        return True


def _write_confidence(path, conf: np.ndarray) -> None:
    from ivf.io import write_image

    write_image(path, np.clip(np.rint(np.nan_to_num(conf, nan=0.0) * 255), 0, 255).astype(np.uint8))


class Publisher:
    """Computes each model's `Published` once and hands it to every sink: the page's at once, the rest in order
    on the background thread (their errors re-raise in `close` / `drain`)."""

    def __init__(self, state: RunState, prep, page: PageSink, rerun: RerunSink, viser: ViserSink,
                 files: FileSink) -> None:
        self.state, self.prep = state, prep
        self.page, self.rerun, self.viser, self.files = page, rerun, viser, files
        self._pending: list[Future] = []

    def _later(self, fn, *args, **kw) -> None:
        self._pending.append(_BACKGROUND.submit(fn, *args, **kw))

    def finish(self, result: ModelResult, cached: bool) -> Published:
        from ivf.images import disparity_array
        from ivf.metrics import error_map

        gt = self.state.pair.gt
        err = error_map(result.disparity, gt) if gt is not None else None
        conf_t = getattr(result.prediction, "confidence", None)
        conf = disparity_array(conf_t) if conf_t is not None else None
        row = metrics_row(result.model, result, gt, self.state.settings.iters, cached)
        return Published(result.model, result, cached, err, conf, row)

    def iteration(self, model: str, record, epe: dict | None = None, *, collect: list | None = None,
                  live: bool = True) -> None:
        """An iteration into the recording (live: flushed to the viewer at once), with its branch EPEs: `epe`, or
        computed off the page's path when None (and appended to `collect` when given)."""
        def work() -> None:
            found = epe if epe is not None else _branch_epe(record, self.state.pair.gt)
            if collect is not None:
                collect.append(found)
            self.rerun.iteration(model, record, found, flush=live)

        self._later(work)

    def publish(self, p: Published) -> None:
        self.page.publish(p)
        self._later(self._publish_rest, p, list(self.page.rows))

    def _publish_rest(self, p: Published, rows: list[dict]) -> None:
        from ivf.geometry import make_cloud

        p = replace(p, cloud=make_cloud(p.result.disparity, self.state.pair.left, self.prep.calib,
                                        error_px=p.error, confidence=p.confidence))
        for sink in (self.viser, self.files):
            sink.publish(p)
        self.rerun.publish(p, rows)

    def drain(self, *, quiet: bool = False) -> None:
        """Wait for the background sinks; the first error among them re-raises here (unless quiet)."""
        pending, self._pending = self._pending, []
        errors = [exc for f in pending if (exc := f.exception()) is not None]
        self.page.files = list(self.files.files)
        if errors and not quiet:
            raise errors[0]

    def close(self) -> None:
        """After the last model: the GT cloud beside the models' (Rerun, viser), then the viser scene."""
        self.drain()
        from ivf.geometry import make_cloud

        gt = self.state.pair.gt
        if gt is not None:
            cloud = make_cloud(gt, self.state.pair.left, self.prep.calib)
            self.rerun.gt_cloud(cloud)
            self.viser.gt_cloud(cloud)
        self.viser.close()


def _branch_epe(rec, gt) -> dict[str, float]:
    """EPE of an iteration's branches (GRU2 cat, GRU1 cor, or the refiner's ref) against GT ({} without GT)."""
    from ivf.images import disparity_array
    from ivf.metrics import epe

    if gt is None:
        return {}
    maps = {b: getattr(rec, f"disp_{b}") for b in ("cat", "cor", "ref")}
    return {b: epe(disparity_array(d), gt) for b, d in maps.items() if d is not None}
