"""What each page event does. Handlers take one `Request` (built from the page's `{component: value}` dict by
field name, never from positional values) and return or stream the values of their outputs."""
from __future__ import annotations

from dataclasses import dataclass, fields
from typing import Any, Iterator

import numpy as np

from app import loading
from app.page import OWN_SCALE, SOURCE_UPLOAD, Page, viser_embed
from app.probe import ProbeResult, probe_figure, probe_run
from app.run import pushed, pushed_run, run_stream
from app.samples import Sample, by_name, default_sample
from app.session import Pair, RunSettings, Session
from app.sinks import METRIC_COLUMNS
from ivf.degradation import Degradation
from ivf.errors import UserError


@dataclass
class Request:
    """The page's input values (defaults = an untouched page with the default sample)."""

    source: str = "bundled pair"
    sample_name: str | None = None
    left_f: Any = None
    right_f: Any = None
    gt_f: Any = None
    calib_f: Any = None
    factor: float = 4.0
    color: str = "gray"
    blur: float = 0.0
    noise: float = 0.0
    jpeg: int = 0
    models: tuple = ("sgbm", "ivf")
    iters: int = 8
    phase2: int | None = 4
    input_scale: object = OWN_SCALE
    probe_text: str = ""
    cases: bool = True
    sweep_factors: str = "1:8:1"
    run_id: str | None = None
    page_id: str | None = None

    @classmethod
    def from_values(cls, values: dict) -> "Request":
        """From {page field name: value}; names the request lacks are ignored, missing ones keep defaults."""
        known = {f.name for f in fields(cls)}
        return cls(**{k: v for k, v in values.items() if k in known})

    def settings(self, *, probe: bool = True) -> RunSettings:
        spec = Degradation(factor=float(self.factor), color=self.color, blur_sigma=float(self.blur or 0),
                           noise_sigma=float(self.noise or 0), jpeg_quality=int(self.jpeg) if self.jpeg else None)
        return RunSettings(models=tuple(self.models or ()), degradation=spec, iters=int(self.iters),
                           phase2_start=int(self.phase2) if self.phase2 else None,
                           input_scale=parse_input_scale(self.input_scale),
                           probe=parse_probe(self.probe_text) if probe else None, probe_cases=bool(self.cases))


def table(rows: list[dict], columns) -> Any:
    """Rows -> a pandas DataFrame with exactly these columns (a table with headers even when empty)."""
    import pandas as pd

    return pd.DataFrame([{c: r.get(c) for c in columns} for r in rows], columns=list(columns))


def file_path(f) -> str | None:
    """gr.File value (path string, dict or FileData) -> path or None."""
    if isinstance(f, (list, tuple)):
        f = f[0] if f else None
    if f is None:
        return None
    if isinstance(f, dict):
        return f.get("path") or f.get("name")
    return getattr(f, "path", None) or getattr(f, "name", None) or str(f)


def parse_input_scale(value: Any) -> float | None:
    """The page's input-scale choice -> None (each model's own) or the factor."""
    if value in (None, "", OWN_SCALE):
        return None
    try:
        return float(value)
    except (TypeError, ValueError):
        raise UserError(f"input scale {value!r}: choose {OWN_SCALE!r} or a factor such as 1.25") from None


def parse_probe(value: Any) -> tuple[int, int] | None:
    """'x, y' / (x, y) / None -> (x, y) or None."""
    if value in (None, "", ()):
        return None
    parts = [p for p in value.replace(";", ",").split(",") if p.strip()] if isinstance(value, str) else list(value)
    if len(parts) != 2:
        raise UserError(f"probe pixel {value!r}: give it as x, y")
    try:
        return int(round(float(parts[0]))), int(round(float(parts[1])))
    except ValueError:
        raise UserError(f"probe pixel {value!r}: give it as two numbers x, y") from None


def marked(image: np.ndarray, x: int, y: int) -> np.ndarray:
    """The left image with a magenta cross at the probed pixel."""
    import cv2

    out = np.ascontiguousarray(image).copy()
    size = max(9, min(out.shape[:2]) // 25)
    cv2.drawMarker(out, (int(x), int(y)), (255, 0, 255), cv2.MARKER_CROSS, size, max(1, size // 6))
    return out


def image_file(folder, img: np.ndarray, keep: int = 64) -> str:
    """An image for the page as a PNG named by its content, written once (atomically) and never rewritten:
    Gradio re-encodes numpy outputs into one cache path per content and rewrites it on every send, which
    truncates the file for a client still downloading it; a file path it copies once. Keeps `keep` files."""
    import hashlib
    from pathlib import Path

    from ivf.files import atomic_path
    from ivf.io import write_image

    folder = Path(folder)
    a = np.ascontiguousarray(img)
    path = folder / f"{hashlib.sha1(a.tobytes() + str(a.shape).encode()).hexdigest()[:20]}.png"
    if not path.exists():
        with atomic_path(path) as tmp:
            write_image(tmp, a)
        for old in sorted(folder.glob("*.png"), key=lambda f: f.stat().st_mtime)[:-keep]:
            old.unlink(missing_ok=True)
    return str(path)


class Events:
    """The handlers of one page, bound to the process's Session and bundled samples."""

    def __init__(self, session: Session, samples: list[Sample], page: Page) -> None:
        self.session, self.samples, self.page = session, samples, page
        self.first = default_sample(samples)

    def request(self, values: dict) -> Request:
        return Request.from_values(values)

    def pair(self, r: Request) -> Pair:
        s = self.session
        if r.source == SOURCE_UPLOAD or not self.samples:
            if not file_path(r.left_f) or not file_path(r.right_f):
                raise UserError("upload a left and a right image (or choose a bundled pair)")
            return loading.load_upload_pair(file_path(r.left_f), file_path(r.right_f), file_path(r.gt_f),
                                            file_path(r.calib_f), max_pixels=s.max_pixels,
                                            max_upload_bytes=s.max_upload_bytes)
        sample = by_name(self.samples, r.sample_name or self.first.name)
        return loading.load_sample_pair(sample, max_pixels=s.max_pixels)

    # -- events
    def preview(self, values: dict) -> tuple[Any, str]:
        """(left image, pair info markdown); while uploads are incomplete the message is quiet, not an error."""
        try:
            pair = self.pair(self.request(values))
        except UserError as exc:
            return None, f"_{exc}_"
        info = [f"**{pair.name}** — {pair.left.shape[1]}x{pair.left.shape[0]}",
                "GT: yes" if pair.gt is not None else "GT: none",
                "calibration: yes" if pair.calib is not None else "calibration: none"]
        if pair.licence:
            info.append(f"licence: {pair.licence}")
        notes = "".join(f"\n> {n}" for n in pair.notices)
        return image_file(self.session.out_dir / "images", pair.left), " · ".join(info) + notes

    def run(self, values: dict) -> Iterator[dict]:
        """Stream the Run: {field name: value} of the outputs to update (missing = unchanged)."""
        r = self.request(values)
        pair = self.pair(r)
        settings = r.settings()
        for u in pushed_run(run_stream(self.session, pair, settings, page_id=r.page_id)):
            warn = "".join(f"\n> ⚠️ {w}" for w in u.warnings)
            elapsed = "" if u.done else f" ({u.elapsed_s:.1f} s)"
            out = {"status": f"**{u.status}**{elapsed}{warn}"}
            if u.again and u.run_id == r.run_id:  # this page shows that run already: only what differs
                if self._probe_moved(u):
                    out.update(self._probe_outputs(u.probe, pair.left))
                yield out
                continue
            if u.gallery_changed and u.gallery:
                out["outputs"] = u.gallery
            if u.metrics or u.done:
                out["metrics"] = table(u.metrics, METRIC_COLUMNS)
            if u.done:
                out.update(files=u.files, run_id=u.run_id, **self._probe_outputs(u.probe, pair.left))
                out["viewer_links"] = self._viewer_links(u.files[-1] if u.files else None)
            yield out

    def _probe_outputs(self, p: ProbeResult | None, left: np.ndarray) -> dict:
        """The probe's text, plot, marked left image and pixel box."""
        if p is None:
            return {"probe_md": "", "probe_plot": None}
        return {"probe_md": p.markdown, "probe_plot": probe_figure(p),
                "left_img": image_file(self.session.out_dir / "images", marked(left, p.x, p.y)),
                "probe_text": f"{p.x}, {p.y}"}

    def _probe_moved(self, u) -> bool:
        """Whether a run shown again has a probe of its own (app.run._shown_again keeps the first one unmoved)."""
        return u.probe is not None and u.probe is not self.session.run(u.run_id).final.probe

    def probe(self, values: dict, xy: tuple[int, int] | None = None) -> dict:
        """The probe at a clicked pixel (xy) or at the typed one, from the run's cache."""
        r = self.request(values)
        xy = xy or parse_probe(r.probe_text)
        if xy is None:
            raise UserError("give the probe pixel as x, y (or click the left image)")
        if not r.run_id:
            return {"probe_text": f"{xy[0]}, {xy[1]}", "probe_md": "_probe pixel set: press Run to see the costs_"}
        p = probe_run(self.session, r.run_id, *xy)
        return self._probe_outputs(p, self.session.run(r.run_id).pair.left)

    def sweep(self, values: dict) -> Iterator[dict]:
        """Stream the sweep's table row by row; the plot is sent once, at the end."""
        from app.sweep import sweep_figure, sweep_stream
        from ivf.evaluation.sweep import parse_factors

        r = self.request(values)
        pair = self.pair(r)
        factors = parse_factors(r.sweep_factors or "1:8:1")
        for u in pushed(sweep_stream(self.session, pair, r.settings(probe=False), factors)):
            out = {"sweep_status": f"**{u.status}**", "sweep_table": table(u.rows, ("k", *METRIC_COLUMNS))}
            if u.done:
                out.update(sweep_plot=sweep_figure(u.rows), sweep_file=u.rrd)
            yield out

    def checkpoint(self, values: dict) -> str:
        v = values
        path = file_path(v.get("ckpt_file"))
        self.session.set_checkpoint(v["ckpt_model"], path)
        if path is None:
            return f"{v['ckpt_model']}: back to the default weights"
        _, label = self.session.model(v["ckpt_model"])  # loads now: a checkpoint that does not fit fails here
        return f"{v['ckpt_model']}: {label}"

    def load(self, viser_url: str | None) -> dict:
        """A page opened: its id, and its viser view (which follows this page's runs)."""
        import uuid

        out = {"page_id": uuid.uuid4().hex}
        if viser_url:
            out["viser_html"], out["viser_links"] = viser_embed(viser_url, out["page_id"])
        return out

    def viewer(self, run_id: str | None = None) -> str:
        """The embedded Rerun viewer, loaded on demand (never by default: it needs the browser's GPU): this
        page's latest run's own recording when there is one (not the stream every page shares), else the live
        stream."""
        url = self.session.rerun_page
        if run_id:
            try:
                url = self.session.recording_url(self.session.run(run_id).rrd_path) or url
            except UserError:  # forgotten: fall back to the live stream
                pass
        return (f'<iframe src="{url}" style="width:100%;height:760px;border:0" allow="fullscreen"></iframe>'
                if url else "")

    def _viewer_links(self, rrd: str | None) -> str:
        url = self.session.rerun_page
        if not url:
            return ""
        links = [f"[open the live viewer in its own tab]({url})"]
        if rrd:
            links.append(f"[open this run's recording in the viewer]({self.session.recording_url(rrd)}) "
                         "(only your run, complete)")
        return " · ".join(links)
