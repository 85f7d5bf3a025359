"""State the app keeps between requests: loaded models, a result cache keyed by (pair, degradation, model,
iterations, ...), the runs that pixel clicks are answered from, and the lock that allows one heavy run at a time.

Memory and disk are bounded: the result cache by bytes (LRU), the runs by count (a forgotten run's folder of
files is deleted with it), so a long-running server does not grow with every distinct run.
"""
from __future__ import annotations

import hashlib
import shutil
import threading
import time
import uuid
from collections import OrderedDict
from contextlib import contextmanager
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Callable, Iterator

import numpy as np

from app.cache import ResultCache
from ivf.degradation import Degradation
from ivf.errors import UserError
from ivf.models import NETWORKS

MODEL_NAMES = ("sgbm", *NETWORKS)  # the page's order: SGBM first (its disparity is there within a second)
MAX_ITERS = 64


@dataclass(frozen=True)
class RunSettings:
    """What the page asks for. degradation: the simulated degradation of the right view (ignored when the
    right view given is already smaller or grey: then it is inferred). iters: refinement iterations of the
    networks (the page's default is the shipped small models' own, 8); phase2_start: IVF's first phase-2
    iteration (None = the model's default); probe: (x, y) pixel of the cost probe in left-image pixels (None =
    image centre); probe_cases: also build the ideal / asymmetric / degraded-symmetric cost volumes (three
    extra volume passes per network); input_scale: every model runs on the pair resized by exactly this factor
    and answers in the pair's pixels (the `input_scale` setting; 1 = as given); None = each model's own (the
    shipped networks' test-time scale within their disparity budget, SGBM's 1)."""

    models: tuple[str, ...] = ("sgbm",)
    degradation: Degradation = field(default_factory=Degradation)
    iters: int = 8
    phase2_start: int | None = None
    probe: tuple[int, int] | None = None
    probe_cases: bool = True
    input_scale: float | None = None

    def __post_init__(self) -> None:
        if not self.models:
            raise UserError("select at least one model")
        unknown = [m for m in self.models if m not in MODEL_NAMES]
        if unknown:
            raise UserError(f"unknown model(s) {', '.join(unknown)}: choose among {', '.join(MODEL_NAMES)}")
        if len(set(self.models)) != len(self.models):
            raise UserError("a model is selected twice")
        if not 1 <= int(self.iters) <= MAX_ITERS:
            raise UserError(f"iterations must be in 1..{MAX_ITERS}, got {self.iters}")
        if self.phase2_start is not None and not 1 <= int(self.phase2_start) <= MAX_ITERS + 1:
            raise UserError(f"phase-2 start must be in 1..{MAX_ITERS + 1}, got {self.phase2_start}")
        if not isinstance(self.degradation, Degradation):  # the spec validates its own fields
            raise UserError(f"degradation must be an ivf.degradation.Degradation, got {type(self.degradation)}")

    def ordered_models(self) -> tuple[str, ...]:
        """SGBM first (its disparity streams within a second), then the networks in MODEL_NAMES order."""
        return tuple(m for m in MODEL_NAMES if m in self.models)


@dataclass
class Pair:
    """A loaded stereo pair. left: H,W,3 uint8; right: the right view as given (may be smaller/grey);
    gt: H,W float32 px (NaN = unknown) or None; calib: ivf.calibration.Calibration at the left's size or None;
    notices: what was changed on loading (downscaled, ...); key: content hash for the cache."""

    name: str
    left: np.ndarray
    right: np.ndarray
    gt: np.ndarray | None = None
    calib: Any = None
    notices: list[str] = field(default_factory=list)
    licence: str = ""
    key: str = ""

    def __post_init__(self) -> None:
        if not self.key:
            h = hashlib.sha1()
            for a in (self.left, self.right, self.gt):
                if a is not None:
                    h.update(str(a.shape).encode())
                    h.update(np.ascontiguousarray(a).tobytes())
            h.update(repr(self.calib).encode())
            self.key = h.hexdigest()[:16]

    @property
    def given_spec(self) -> Degradation:
        """The degradation the right view already has relative to the left (k from the sizes; grey only counts
        when the left view is in colour: a grey camera pair such as ETH3D's is symmetric)."""
        from ivf.degradation import infer_degradation

        spec = infer_degradation(self.left.shape[:2], self.right)
        if spec.color == "gray" and infer_degradation(self.left.shape[:2], self.left).color == "gray":
            spec = replace(spec, color="rgb")
        return spec

    @property
    def is_asymmetric(self) -> bool:
        """True when the right view given is already smaller than the left, or grey beside a colour left view."""
        return not self.given_spec.is_identity


@dataclass
class ModelResult:
    """One model's output on one prepared pair (what the cache holds).

    disparity: H,W float32 px; records: the trace (IterationRecords, CPU); prediction: the Prediction (its
    volumes answer cost_at); case_volumes: {"ideal"|"asym"|"degraded": {"cor"|"cat": 1,D,h,w logits}} or {};
    seconds: forward time; label: where the weights came from ("random weights" is said plainly)."""

    model: str
    disparity: np.ndarray
    records: list = field(default_factory=list)
    prediction: Any = None
    case_volumes: dict = field(default_factory=dict)
    seconds: float = 0.0
    case_seconds: float = 0.0
    label: str = ""
    iteration_epe: list = field(default_factory=list)  # per record {"cat"|"cor"|"ref": EPE px} (empty without GT)
    files: list = field(default_factory=list)  # the downloads written for it (a cached re-run links them)

    def light(self) -> "ModelResult":
        """This result without its trace (what a kept run needs to answer pixel clicks: the disparity, the
        volumes and the case volumes; the trace, most of a network's bytes, stays in the result cache only)."""
        pred = self.prediction
        if pred is not None and pred.trace is not None:
            pred = replace(pred, trace=None)
        return replace(self, records=[], prediction=pred)

    def on_disk(self, folder: Path) -> "ModelResult":
        """This result with its cost volumes (the prediction's and the probe's cases) memory-mapped from .npy
        files in `folder` (app.cache.mapped): what a kept run needs to answer pixel clicks, without holding
        8–30 MB per network in memory for each of the kept runs."""
        from app.cache import mapped

        pred = self.prediction
        if pred is not None and pred.volumes:
            pred = replace(pred, volumes={k: mapped(v, folder / f"{self.model}_{k}.npy")
                                          for k, v in pred.volumes.items()})
        cases = {case: {k: mapped(v, folder / f"{self.model}_{case}_{k}.npy") for k, v in vols.items()}
                 for case, vols in self.case_volumes.items()}
        return replace(self, prediction=pred, case_volumes=cases)

    @property
    def nbytes(self) -> int:
        """Bytes held by the arrays and tensors of this result (disparity, trace, volumes, case volumes)."""
        from app.cache import nbytes

        return nbytes([self.disparity, self.records, self.prediction, self.case_volumes])


@dataclass
class RunState:
    """What a finished (or running) run keeps for pixel clicks and downloads (results: ModelResult.light())."""

    run_id: str
    pair: Pair
    settings: RunSettings
    right_given: np.ndarray
    spec: Degradation
    results: dict[str, ModelResult] = field(default_factory=dict)
    out_dir: Path | None = None
    rrd_path: Path | None = None
    final: Any = None  # the run's last app.sinks.RunUpdate, once it is done (what a reuse shows again)


def limit_malloc_arenas(arenas: int = 2) -> bool:
    """Cap glibc's malloc arenas (call once, before the server starts its threads). Each thread that allocates
    gets an arena of its own by default, and memory freed in one is rarely given back: a server whose runs
    happen on many worker threads then grows with every run. False where this is not glibc."""
    import ctypes

    try:
        return bool(ctypes.CDLL("libc.so.6").mallopt(-8, int(arenas)))  # M_ARENA_MAX
    except (OSError, AttributeError):
        return False


def trim_memory() -> None:
    """Give the memory freed by a finished run back to the system (glibc malloc_trim; no-op elsewhere)."""
    import ctypes

    try:
        ctypes.CDLL("libc.so.6").malloc_trim(0)
    except (OSError, AttributeError):
        pass


def default_model_factory(name: str, *, checkpoint=None, device: str = "cpu", size: str = "small",
                          precision: str = "fp32", **overrides):
    """ivf.models.load, imported only when a model is first needed (keeps the app's import light)."""
    import ivf.models

    return ivf.models.load(name, checkpoint=checkpoint, device=device, size=size, precision=precision, **overrides)


class Session:
    """Process-wide app state. model_factory(name, checkpoint=, device=, size=, precision=, **overrides)."""

    def __init__(self, out_dir: str | Path, *, device: str = "cpu", size: str = "small", precision: str = "fp32",
                 checkpoints: dict[str, Path] | None = None, viewer_url: str | None = None,
                 model_factory: Callable[..., Any] = default_model_factory, cache_entries: int = 12,
                 cache_bytes: int = 1 << 30, max_pixels: int = 640_000, max_upload_bytes: int = 25 * 2**20,
                 keep_runs: int = 8) -> None:
        self.out_dir = Path(out_dir)
        self.out_dir.mkdir(parents=True, exist_ok=True)
        self.device, self.size, self.precision = device, size, precision
        self.checkpoints = dict(checkpoints or {})
        self.viewer_url = viewer_url
        self.model_factory = model_factory
        self.cache = ResultCache(cache_entries, cache_bytes)  # app.cache
        self.max_pixels = int(max_pixels)
        self.max_upload_bytes = int(max_upload_bytes)
        self.keep_runs = keep_runs
        self.viser = None  # app.viser_view.ViserView when the 3D view is on
        self.rerun_page: str | None = None  # the live web viewer's page (None = not embedded)
        self.page_url: str | None = None  # this app's own URL once launched (for links to its files)
        self._models: dict[tuple, Any] = {}
        self._labels: dict[tuple, str] = {}
        self._refiner: dict[tuple, bool] = {}  # (checkpoint, its mtime) -> has_refiner
        self._heavy = threading.Lock()
        self._tickets = self._served = 0  # requests that asked for / got the heavy lock (the page's queue place)
        self._model_lock = threading.Lock()
        self._key_locks: dict[tuple, threading.Lock] = {}
        self._runs: OrderedDict[str, RunState] = OrderedDict()
        self._finished: dict[tuple, str] = {}  # run_key -> run_id of the finished run with those inputs
        self.forward_calls = 0  # counts real model runs (tests check the cache with it)

    # -- one heavy run at a time
    @contextmanager
    def heavy(self, timeout_s: float = 600.0) -> Iterator[None]:
        """Hold the lock that serialises model runs; raises UserError after timeout_s of waiting."""
        for _ in self.wait_heavy(timeout_s):
            pass
        try:
            yield
        finally:
            self._heavy.release()

    def wait_heavy(self, timeout_s: float = 600.0, poll_s: float = 0.5) -> Iterator[int]:
        """Acquire the heavy lock, yielding how many runs are ahead (the busy one included) every poll_s while
        it is taken, so a page can show its place in the queue; on return the caller holds the lock and must
        call `release_heavy()`. Raises UserError after timeout_s."""
        with self._model_lock:
            ticket = self._tickets
            self._tickets += 1
        deadline = time.monotonic() + timeout_s
        while not self._heavy.acquire(timeout=poll_s):
            if time.monotonic() > deadline:
                with self._model_lock:
                    self._served += 1  # gave up: no longer ahead of anyone
                raise UserError("the server is still busy with other runs; try again in a minute")
            yield max(1, ticket - self._served + 1)
        with self._model_lock:
            self._served += 1

    def release_heavy(self) -> None:
        self._heavy.release()

    # -- models
    def checkpoint_for(self, name: str):
        """The checkpoint a model runs with: --checkpoint NAME=PATH, else the shipped one, else None."""
        if name in self.checkpoints:
            return self.checkpoints[name]
        if name == "sgbm":
            return None
        try:
            import ivf.models

            return ivf.models.default_checkpoint(name, self.size)
        except ImportError:
            return None

    def model(self, name: str, *, phase2_start: int | None = None, input_scale: float | None = None
              ) -> tuple[Any, str]:
        """(model, label) built once per (name, checkpoint, phase2_start, input_scale); a bad checkpoint or
        scale -> UserError. input_scale None: the model's own; a number: exactly that (no disparity budget)."""
        ckpt = self.checkpoint_for(name)
        overrides = {"phase2_start": int(phase2_start)} if (name == "ivf" and phase2_start) else {}
        if input_scale is not None:
            overrides["input_scale"] = float(input_scale)
            if name != "sgbm":
                overrides["scale_budget_px"] = 0.0
        key = (name, str(ckpt), tuple(sorted(overrides.items())))
        with self._model_lock:  # one lock per model: SGBM need not wait while a network is being built
            lock = self._key_locks.setdefault(key, threading.Lock())
        with lock:
            return self._build(name, ckpt, key, overrides)

    def _build(self, name: str, ckpt, key: tuple, overrides: dict) -> tuple[Any, str]:
        if key not in self._models:
            try:
                model = self.model_factory(name, checkpoint=ckpt, device=self.device, size=self.size,
                                           precision=self.precision, **overrides)
            except UserError:
                raise
            except ImportError as exc:
                raise UserError(f"model {name!r} is not available in this installation ({exc})") from exc
            except (RuntimeError, KeyError, ValueError, OSError, EOFError, TypeError) as exc:
                where = f"checkpoint {ckpt}" if ckpt else "the model"
                raise UserError(f"{where} does not fit {name!r}: {str(exc).splitlines()[0][:300]}; "
                                f"give a checkpoint trained for {name} ({self.size})") from exc
            if hasattr(model, "eval"):
                model.eval()
            self._models[key] = model
            if name == "sgbm":
                self._labels[key] = "OpenCV SGBM (no weights)"
            elif ckpt is None:
                self._labels[key] = "RANDOM WEIGHTS (no checkpoint shipped) — output is meaningless"
            else:
                self._labels[key] = f"weights: {Path(str(ckpt)).name}"
        return self._models[key], self._labels[key]

    def has_refiner(self, name: str) -> bool:
        """Whether network `name` runs with a sub-pixel refiner after its GRUs (its checkpoint's config says
        `refine.stride` > 0), read without building it; False for SGBM, random weights or an unreadable file
        (whose error the run itself reports)."""
        ckpt = self.checkpoint_for(name)  # None for SGBM and random weights
        if ckpt is None:
            return False
        try:
            key = (str(ckpt), Path(ckpt).stat().st_mtime)
        except OSError:
            return False
        if key not in self._refiner:
            try:
                import ivf.models

                self._refiner[key] = ivf.models.checkpoint_has_refiner(ckpt)
            except (UserError, ImportError):
                self._refiner[key] = False
        return self._refiner[key]

    def preload(self, names, *, phase2_start: int | None = None) -> threading.Thread:
        """Build models in a background thread (construction takes seconds) so the first Run does not wait."""
        def work() -> None:
            for name in names:
                try:
                    self.model(name, phase2_start=phase2_start)
                except Exception:  # the Run that needs it will report the error visibly
                    pass

        thread = threading.Thread(target=work, daemon=True, name="ivf-preload")
        thread.start()
        return thread

    def set_checkpoint(self, name: str, path: str | Path | None) -> None:
        """Use `path` for model `name` from now on (None = back to the default); drops cached results."""
        if name not in MODEL_NAMES or name == "sgbm":
            raise UserError(f"a checkpoint can be given for {', '.join(NETWORKS)}, not {name!r}")
        if path is None:
            self.checkpoints.pop(name, None)
        else:
            self.checkpoints[name] = Path(path)
        self.cache.clear()
        self._finished.clear()

    def cache_key(self, pair: Pair, spec: Degradation, model: str, settings: RunSettings) -> tuple:
        iters = 0 if model == "sgbm" else int(settings.iters)
        p2 = settings.phase2_start if model == "ivf" else None
        return (pair.key, spec, model, iters, p2, settings.input_scale, str(self.checkpoint_for(model)),
                self.precision)

    def recording_url(self, rrd: str | Path) -> str | None:
        """A web-viewer link that opens one run's .rrd (served by this app) instead of the shared live stream."""
        if not (self.rerun_page and self.page_url):
            return None
        import urllib.parse

        base = self.rerun_page.split("?", 1)[0]
        file_url = f"{self.page_url.rstrip('/')}/gradio_api/file={Path(rrd).resolve()}"
        return f"{base}?url={urllib.parse.quote(file_url, safe='')}"

    # -- runs
    def new_run(self, pair: Pair, settings: RunSettings, right_given: np.ndarray, spec: Degradation) -> RunState:
        run_id = time.strftime("%Y%m%d-%H%M%S-") + uuid.uuid4().hex[:6]
        out = self.out_dir / run_id
        out.mkdir(parents=True, exist_ok=True)
        state = RunState(run_id=run_id, pair=pair, settings=settings, right_given=right_given, spec=spec,
                         out_dir=out, rrd_path=out / f"{run_id}.rrd")
        self._runs[run_id] = state
        while len(self._runs) > self.keep_runs:  # forget the oldest run and delete its files
            _, old = self._runs.popitem(last=False)
            if old.out_dir is not None:
                shutil.rmtree(old.out_dir, ignore_errors=True)
        self._finished = {k: r for k, r in self._finished.items() if r in self._runs}
        return state

    def run_key(self, pair: Pair, settings: RunSettings) -> tuple:
        """What decides a run's outputs: the pair, every setting but the probe pixel, each model's weights."""
        s = replace(settings, probe=None, models=settings.ordered_models())
        return (pair.key, s, tuple(str(self.checkpoint_for(m)) for m in s.models), self.precision)

    def finish_run(self, state: RunState, final) -> None:
        """Keep a finished run's last update; the same pair and settings will be answered from it."""
        state.final = final
        self._finished[self.run_key(state.pair, state.settings)] = state.run_id

    def finished_run(self, pair: Pair, settings: RunSettings) -> RunState | None:
        """The kept run with this pair and these settings whose files are all still there, or None."""
        key = self.run_key(pair, settings)
        state = self._runs.get(self._finished.get(key, ""))
        if state is None or state.final is None or not all(Path(f).is_file() for f in state.final.files):
            self._finished.pop(key, None)
            return None
        self._runs.move_to_end(state.run_id)  # shown again: the last run to be forgotten
        return state

    def run(self, run_id: str | None) -> RunState:
        if not run_id or run_id not in self._runs:
            raise UserError("no finished run to probe: press Run first (old runs are forgotten after a while)")
        return self._runs[run_id]
