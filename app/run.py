"""One Run, one way: prepare the inputs once → stream each model's iterations → `publish` each finished result
once, to every sink from the same computed arrays (the page's gallery and table, the Rerun recording, the
viser scene, the downloadable files).

    prepare(pair, settings)            degradation, I_R↑, I_L', calibration, pair checks — once per run
    model_steps(session, prep, name)   ("iter" | "replay", IterationRecord)* then ("result", (ModelResult, cached))
    finish(...)  -> Published          error, confidence and metrics row of one model (the cloud: background)
    Publisher.publish(published)       → PageSink at once; RerunSink, ViserSink, FileSink on a background thread
    run_stream(session, pair, settings) -> Iterator[RunUpdate]   the whole Run, for the page and tests
    pushed_run(updates)                the same stream produced on its own thread (what the page consumes)
"""
from __future__ import annotations

import queue
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field, replace
from typing import Any, Callable, Iterator

import numpy as np

from app.session import ModelResult, Pair, RunSettings, RunState, Session, trim_memory
from app.sinks import FileSink, PageSink, Publisher, RerunSink, RunUpdate, ViserSink
from ivf.errors import UserError
from ivf.models import NETWORKS

STREAM_EVERY_S = 0.2  # at most ~5 page updates per second while a model iterates
# every forward runs on this one thread (runs are serialised anyway): a new thread per forward would give
# glibc a new malloc arena each time, and the server would grow with every run
_FORWARD = ThreadPoolExecutor(max_workers=1, thread_name_prefix="ivf-forward")
# the producers of `pushed` streams: one per request in flight (waiting ones included), threads reused
_PRODUCERS = ThreadPoolExecutor(max_workers=32, thread_name_prefix="ivf-run")


@dataclass
class Prepared:
    """The model inputs, made once per run. right_given: what the models get (h,w,3); right_up: I_R↑
    (H,W,3); left_degraded: I_L'; right_original: the undegraded right view (for the probe's ideal case) or
    None for a real asymmetric pair; calib: the pair's calibration or an assumed one (calib_assumed);
    disp_range: colour range of every disparity map of the run (GT, else the pair check's SGBM)."""

    spec: Any
    simulated: bool
    right_given: np.ndarray
    right_up: np.ndarray
    left_degraded: np.ndarray
    right_original: np.ndarray | None
    calib: Any
    calib_assumed: bool
    disp_range: tuple[float, float]
    warnings: list[str] = field(default_factory=list)


def _disp_range(gt: np.ndarray | None, hint: float | None) -> tuple[float, float]:
    if gt is not None and np.isfinite(gt).any():
        return 0.0, float(max(1.0, np.percentile(gt[np.isfinite(gt)], 99.5)))
    return 0.0, float(max(8.0, hint)) if hint is not None else 64.0


def prepare(pair: Pair, settings: RunSettings, *, check: bool = True) -> Prepared:
    """Simulate the degradation on a symmetric pair; take a smaller/grey right view as it is (k inferred).

    check=False skips the swapped / unrectified check (the sweep prepares the same pair at every k and shows
    no warnings; its colour range then comes from the GT it requires)."""
    from ivf.degradation import align, degrade, match_quality
    from ivf.diagnostics import check_pair
    from ivf.geometry import assumed_calibration
    from ivf.images import as_rgb

    right3 = as_rgb(pair.right)
    warnings = list(pair.notices)
    given = pair.given_spec
    if given.is_identity:
        spec, simulated, right_original = settings.degradation, True, right3
        right_given = degrade(right3, spec)
    else:  # a real asymmetric rig: use as given
        spec, simulated, right_original, right_given = given, False, None, right3
        warnings.append(f"the right view given is already asymmetric ({spec.describe()}): used as it is, the "
                        "degradation controls are ignored and there is no ideal view for the cost probe")
    right_up = align(right_given, pair.left.shape[:2])
    found = check_pair(pair.left, right_up) if check else None
    warnings += found.warnings if found else []
    calib, assumed = pair.calib, pair.calib is None
    if assumed:
        calib = assumed_calibration(pair.left.shape[1], pair.left.shape[0])
        warnings.append("no calibration: the point clouds use an assumed camera (fx = image width, baseline "
                        "0.1 m), so their scale is arbitrary")
    return Prepared(spec=spec, simulated=simulated, right_given=right_given, right_up=right_up,
                    left_degraded=match_quality(pair.left, spec), right_original=right_original, calib=calib,
                    calib_assumed=assumed, disp_range=_disp_range(pair.gt, found.disparity_p995 if found else None),
                    warnings=warnings)


# ------------------------------------------------------------------------------------------------ one model
def stream_forward(model, left_t, right_t, left_degraded_t, iters: int) -> Iterator[tuple[str, Any]]:
    """model.forward in a worker thread (every model takes the same keywords: ivf.models contract); yields
    ("iter", IterationRecord) as each iteration exists, then ("done", Prediction). Model errors re-raise here."""
    q: queue.Queue = queue.Queue()

    def work() -> None:
        import torch

        try:
            with torch.inference_mode():
                q.put(("done", model(left_t, right_t, iters=iters, trace=True, left_degraded=left_degraded_t,
                                     on_iteration=lambda rec: q.put(("iter", rec)))))
        except BaseException as exc:  # handed to the consumer
            q.put(("error", exc))

    _FORWARD.submit(work)
    while True:
        kind, obj = q.get()
        if kind == "error":
            raise obj
        yield kind, obj
        if kind == "done":
            return


def model_steps(session: Session, pair: Pair, prep: Prepared, settings: RunSettings, name: str
                ) -> Iterator[tuple[str, Any]]:
    """("iter", IterationRecord)* then ("result", (ModelResult, cached)). A cached result replays its trace as
    ("replay", (IterationRecord, its branch EPEs or None))* (for the recording only: the page need not redraw
    what it shows at once)."""
    from ivf.images import disparity_array, image_tensor

    key = session.cache_key(pair, prep.spec, name, settings)
    hit = session.cache.get(key)
    if hit is not None:
        for i, rec in enumerate(hit.records):
            yield "replay", (rec, hit.iteration_epe[i] if i < len(hit.iteration_epe) else None)
        yield "result", (hit, True)
        return
    model, label = session.model(name, phase2_start=settings.phase2_start, input_scale=settings.input_scale)
    dev = session.device
    ld_t = image_tensor(prep.left_degraded, dev) if name in NETWORKS else None
    session.forward_calls += 1
    t = time.perf_counter()
    records, pred = [], None
    try:
        for kind, obj in stream_forward(model, image_tensor(pair.left, dev), image_tensor(prep.right_given, dev),
                                        ld_t, int(settings.iters)):
            if kind == "iter":
                records.append(obj)
                yield "iter", obj
            else:
                pred = obj
    except UserError:
        raise
    except (RuntimeError, ValueError) as exc:
        raise UserError(f"{name} failed on this pair ({str(exc).splitlines()[0][:200]}); try a smaller image "
                        "or fewer iterations") from exc
    disp = disparity_array(pred.disparity)
    if disp.shape != pair.left.shape[:2]:
        raise UserError(f"{name} returned a {disp.shape[1]}x{disp.shape[0]} disparity for a "
                        f"{pair.left.shape[1]}x{pair.left.shape[0]} left view")
    result = ModelResult(model=name, disparity=disp, records=records, prediction=pred,
                         seconds=time.perf_counter() - t, label=label)
    session.cache.put(key, result)
    yield "result", (result, False)


def run_model(session: Session, pair: Pair, prep: Prepared, settings: RunSettings, name: str
              ) -> tuple[ModelResult, bool]:
    """One model without streaming (the sweep): (result, was_cached)."""
    out = None
    for kind, obj in model_steps(session, pair, prep, settings, name):
        if kind == "result":
            out = obj
    return out


def add_case_volumes(session: Session, pair: Pair, prep: Prepared, settings: RunSettings, res: ModelResult
                     ) -> str | None:
    """The probe's ideal / asymmetric / degraded volumes of a network, kept in the run's result `res` and in its
    cached result; returns a warning when the model has none."""
    from ivf.probe import case_volumes

    if res.case_volumes or res.model not in NETWORKS:
        return None
    model, _ = session.model(res.model, phase2_start=settings.phase2_start, input_scale=settings.input_scale)
    t = time.perf_counter()
    try:
        res.case_volumes = _FORWARD.submit(case_volumes, model, pair.left, prep.right_given, prep.left_degraded,
                                           prep.right_original,  # on the one forward thread, on the run's grid
                                           scale=getattr(res.prediction, "input_scale", None)).result()
    except UserError as exc:
        return f"{res.model}: no cost volumes for the probe ({exc})"
    res.case_seconds = time.perf_counter() - t
    key = session.cache_key(pair, prep.spec, res.model, settings)
    cached = session.cache.get(key)
    if cached is not None:
        cached.case_volumes, cached.case_seconds = res.case_volumes, res.case_seconds
        session.cache.put(key, cached)  # recount its bytes
    return None


# ------------------------------------------------------------------------------------------------ the run
def _stream_model(session, state: RunState, prep: Prepared, pub: Publisher, page: PageSink, name: str,
                  t0: float) -> Iterator[RunUpdate]:
    """Stream one model's iterations to Rerun and (at most every STREAM_EVERY_S) to the page, then publish it."""
    settings = state.settings
    last, epes = 0.0, []
    for kind, obj in model_steps(session, state.pair, prep, settings, name):
        if kind == "replay":  # a cached result: its iterations go to the recording only, flushed once
            rec, epe = obj
            pub.iteration(name, rec, epe, live=False)
        elif kind == "iter":
            pub.iteration(name, obj, collect=epes)  # its branch EPEs are appended to epes off the page's path
            if time.perf_counter() - last >= STREAM_EVERY_S:
                last = time.perf_counter()
                page.preview(name, obj)
                phase = f" (phase {obj.phase})" if obj.phase else ""
                step = (f"refiner step {obj.iteration - settings.iters} after the {settings.iters} iterations"
                        if obj.is_refiner else f"iteration {obj.iteration}/{settings.iters}{phase}")
                yield page.update(f"{name}: {step}", t0, stage="iteration", model=name, iteration=obj.iteration)
        else:
            result, cached = obj
            if not cached:
                result.iteration_epe = epes
            state.results[name] = result.light()  # the trace stays in the (bounded) cache only
            pub.publish(pub.finish(result, cached))
            yield page.update(f"{name} done in {result.seconds:.2f} s" + (" (cached)" if cached else ""), t0,
                              stage="model_done", model=name)


def _shown_again(session: Session, state: RunState, probe_xy: tuple[int, int], t0: float,
                 page_id: str | None) -> RunUpdate:
    """The final update of an earlier run with the same pair and settings: its gallery, table, files and
    recording as they are, its rows marked cached, the probe at this request's pixel (the same object when it
    did not move)."""
    from app.probe import probe_state

    final = state.final
    probe = final.probe
    if probe is None or (probe.x, probe.y) != tuple(probe_xy):
        probe = probe_state(state, *probe_xy, viewer_url=session.viewer_url)
    if session.viser is not None:
        session.viser.show_again(state.run_id, page=page_id)
    status = (f"done in {time.perf_counter() - t0:.2f} s · run {state.run_id} (the same pair and settings as "
              "this earlier run: its results are shown again, nothing was recomputed)")
    return replace(final, status=status, gallery_changed=True, probe=probe, elapsed_s=time.perf_counter() - t0,
                   metrics=[{**row, "cached": "yes"} for row in final.metrics], again=True)


def run_stream(session: Session, pair: Pair, settings: RunSettings, *, page_id: str | None = None
               ) -> Iterator[RunUpdate]:
    """Run the selected models on the pair: SGBM first, then each network's iterations, every result published
    once to the page, Rerun, viser and the files; cached (pair, degradation, model, iterations) results replay.
    page_id: the Gradio page that asked (its viser panel follows its own runs).
    The same pair and settings as a kept finished run (the probe pixel aside) give that run's final update
    again at once, without waiting in the queue.

    While other runs hold the server, yields "waiting" updates with the queue place. The last update has
    done=True, the metrics table, the download files and the probe at settings.probe (default: the centre).
    """
    from app.probe import probe_state
    from ivf.rerun_log import release_dropped_recordings

    h, w = pair.left.shape[:2]
    if settings.probe is not None and not (0 <= settings.probe[0] < w and 0 <= settings.probe[1] < h):
        raise UserError(f"probe pixel {settings.probe} is outside the {w}x{h} left image")
    t0 = time.perf_counter()
    probe_xy = settings.probe or (w // 2, h // 2)
    earlier = session.finished_run(pair, settings)
    if earlier is not None:  # the same inputs and settings: show that run again (no queue, nothing recomputed)
        yield _shown_again(session, earlier, probe_xy, t0, page_id)
        return
    for ahead in session.wait_heavy():
        yield RunUpdate(status=f"waiting: {ahead} run(s) ahead of this one", run_id="", stage="queued",
                        elapsed_s=time.perf_counter() - t0)
    try:
        prep = prepare(pair, settings)
        state = session.new_run(pair, settings, prep.right_given, prep.spec)
        page = PageSink(state, prep)
        refined = [n for n in settings.ordered_models() if session.has_refiner(n)]
        with RerunSink(state, prep, session.viewer_url, probe_xy, refined) as rerun_sink:
            pub = Publisher(state, prep, page, rerun_sink, ViserSink(session.viser, state, prep, page_id),
                            FileSink(state))
            page.warnings += rerun_sink.warnings
            try:
                yield page.update("inputs ready", t0, stage="inputs")
                for name in settings.ordered_models():
                    yield page.update(f"running {name}" + ("" if name == "sgbm" else
                                                           f" ({settings.iters} iterations)") + " …",
                                      t0, stage="start", model=name)
                    yield from _stream_model(session, state, prep, pub, page, name, t0)
            except BaseException:  # a model failed or the page went away: never close the recording under them
                pub.drain(quiet=True)
                raise
            pub.close()
            if settings.probe_cases:
                for name, res in state.results.items():
                    if name in NETWORKS and not res.case_volumes:
                        yield page.update(f"cost volumes for the probe: {name} (ideal / asymmetric / degraded) …",
                                          t0, stage="cases", model=name)
                        warning = add_case_volumes(session, pair, prep, settings, res)
                        if warning:
                            page.warnings.append(warning)
            probe = probe_state(state, *probe_xy, log=rerun_sink.log)
        page.files.append(str(state.rrd_path))
        final = page.update(f"done in {time.perf_counter() - t0:.1f} s · run {state.run_id}", t0, stage="done",
                            done=True, probe=probe)
        session.finish_run(state, final)
        yield final
        # after the page has its final update: the kept run's cost volumes move to its folder (memory-mapped;
        # deleted with it), so it answers clicks without holding them in memory once the cache lets them go
        state.results = {n: r.on_disk(state.out_dir / "volumes") for n, r in state.results.items()}
    finally:
        session.release_heavy()
        release_dropped_recordings()  # this run's recording (and the probe's) once dropped
        trim_memory()


def pushed(updates: Iterator, *, keep: Callable[[Any], bool] = lambda u: u.done,
           merge: Callable[[Any, Any], Any] | None = None) -> Iterator:
    """Produce `updates` on a thread of their own and yield them as they come, only the newest when several are
    waiting — except those `keep(u)` says must be shown; `merge(skipped, next)` gives the update shown in place
    of a skipped one and the next (default: the next as it is).

    A web page pulls a generator: the next step (e.g. starting the next model) would wait until the page has
    fetched the previous update. Here the run goes on while the page catches up. Closing this generator (the
    page went away) stops the run at its next update."""
    q: queue.Queue = queue.Queue()
    stop = threading.Event()

    def produce() -> None:
        try:
            for u in updates:
                q.put(("update", u))
                if stop.is_set():
                    break
        except BaseException as exc:  # handed to the consumer
            q.put(("error", exc))
        finally:
            close = getattr(updates, "close", None)
            if close is not None:
                close()
            q.put(("end", None))

    _PRODUCERS.submit(produce)
    try:
        while True:
            batch = [q.get()]
            while not q.empty():
                batch.append(q.get_nowait())
            for kind, obj in _coalesced(batch, keep, merge):
                if kind == "error":
                    raise obj
                if kind == "end":
                    return
                yield obj
    finally:
        stop.set()


def _coalesced(batch: list[tuple[str, Any]], keep, merge) -> list[tuple[str, Any]]:
    """The batch without the updates a later one in it supersedes (folded into that one by `merge`)."""
    out: list[tuple[str, Any]] = []
    carry = None
    for i, (kind, u) in enumerate(batch):
        if kind == "update" and i + 1 < len(batch) and batch[i + 1][0] == "update" and not keep(u):
            carry = u if carry is None or merge is None else merge(carry, u)
            continue
        if kind == "update" and carry is not None and merge is not None:
            u = merge(carry, u)
        carry = None
        out.append((kind, u))
    return out


def pushed_run(updates: Iterator[RunUpdate]) -> Iterator[RunUpdate]:
    """`pushed` for a Run: a finished model or run is always shown; a skipped update's new gallery is sent with
    the next one shown."""
    return pushed(updates, keep=lambda u: u.done or u.stage == "model_done",
                  merge=lambda skipped, u: replace(u, gallery_changed=u.gallery_changed or skipped.gallery_changed))
