"""`ivf eval`: models × degradation factors × colours over a set of scenes (DESIGN §7, contract).

The right view of every scene is degraded by `degrade(right, Degradation(factor, color))` and handed to the
model as it is (small and/or grey); each model aligns it to the left view itself. Metrics come from
`ivf.metrics.compute_metrics` (the one definition); the summary is the mean over scenes of per-scene values.
"""
from __future__ import annotations

import json
import math
import time
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from ivf.errors import UserError
from ivf.evaluation.iterations import IterationScorer, summarize_iterations
from ivf.images import as_rgb, image_tensor
from ivf.metrics import MAX_DISP

METRICS = ("epe", "d1", "bad1", "bad2", "bad3", "median", "slope")  # median px, slope unitless (ivf.metrics)
# ause / sparsification / oracle: confidence quality (ivf.metrics.ause); None for a model without confidence
CONFIDENCE_KEYS = ("ause", "sparsification", "oracle")
RESULT_KEYS = ("model", "scene", "factor", "color", *METRICS, "valid_px", "seconds", "iters", *CONFIDENCE_KEYS)
SUMMARY_KEYS = ("model", "factor", "color", *METRICS, "scenes", "ause")
TABLE_METRICS = (*METRICS, "ause")
UNITS = {"epe": " (px)", "d1": " (%)", "bad1": " (%)", "bad2": " (%)", "bad3": " (%)", "median": " (px)", "slope": "",
         "ause": " (px)"}
COLORS = ("rgb", "gray")
FORMATS = ("shared", "kitti2012", "kitti2015", "middlebury", "sceneflow", "eth3d")
MAX_DISP_PX = int(MAX_DISP)  # ivf.metrics.MAX_DISP as an int (level counts)


@dataclass(frozen=True)
class EvalConfig:
    """What to evaluate: every model at every (factor, colour), `iters` refinement iterations (None: each
    model's own default, `model.default_iters` — 8 for the shipped small models); `per_iteration` adds the
    scores after each iteration to every result row and summary entry (key "iterations")."""

    models: tuple[str, ...]
    factors: tuple[float, ...] = (1.0, 2.0, 4.0, 6.0, 8.0)
    colors: tuple[str, ...] = ("gray",)
    iters: int | None = None
    max_disp: int = MAX_DISP_PX
    per_iteration: bool = False  # also score every refinement iteration of each branch (ivf.evaluation.iterations)

    def __post_init__(self) -> None:
        if not self.models:
            raise UserError("no models to evaluate: pass e.g. --models sgbm,igev")
        if len(set(self.models)) != len(self.models):
            raise UserError(f"a model is listed twice in {','.join(self.models)}")
        if not self.factors:
            raise UserError("no factors: pass e.g. --factors 1,2,4")
        for factor in self.factors:
            if not (math.isfinite(factor) and factor >= 1):
                raise UserError(f"factor {factor} is not a downsampling factor >= 1")
        for color in self.colors:
            if color not in COLORS:
                raise UserError(f"unknown colour {color!r}: choose one of {', '.join(COLORS)}")
        if not self.colors:
            raise UserError("no colour: pass --color gray or --color rgb")
        if self.iters is not None and self.iters < 1:
            raise UserError(f"--iters must be >= 1, got {self.iters}")
        if self.max_disp < 1:
            raise UserError(f"max_disp must be >= 1, got {self.max_disp}")


@dataclass(frozen=True)
class SceneRef:
    """A scene that is loaded only when it is evaluated (`load()` returns an `ivf.io.Scene`-like object)."""

    name: str
    load: Callable[[], Any]


# --- inputs -------------------------------------------------------------------------------------------------

def degraded_right(right: np.ndarray, factor: float, color: str) -> np.ndarray:
    """The right view as an asymmetric rig would deliver it: `degrade(right, Degradation(factor, color))`.

    right: H,W[,3] in 0..255. Returns about H/k × W/k × 3. k = 1 with rgb returns the original view.
    """
    from ivf.degradation import Degradation, degrade

    return degrade(as_rgb(right), Degradation(factor=factor, color=color))


# --- one forward pass -----------------------------------------------------------------------------------------

def model_device(model: Any) -> torch.device:
    """The device of a model's parameters (CPU for parameter-free models such as SGBM)."""
    params = getattr(model, "parameters", None)
    first = next(iter(params()), None) if callable(params) else None
    return first.device if first is not None else torch.device("cpu")


def model_iters(model: Any, iters: int | None) -> int | None:
    """The iterations `model` runs: `iters` when given, else its own default (None for SGBM)."""
    return iters if iters is not None else getattr(model, "default_iters", None)


def iterations_note(models: Mapping[str, Any], iters: int | None) -> str:
    """'iterations: ivf 8 (its own), igev 8 (its own), sgbm -' — what an entry point prints before it runs."""
    parts = []
    for name, model in models.items():
        n = model_iters(model, iters)
        parts.append(f"{name} {'-' if n is None else n}{' (its own)' if iters is None and n is not None else ''}")
    return "iterations: " + ", ".join(parts)


def predict_disparity(model: Any, left: np.ndarray, right: np.ndarray, *, iters: int | None = None,
                      on_iteration: Callable[[Any], None] | None = None
                      ) -> tuple[np.ndarray, float, np.ndarray | None]:
    """Run `model` on one pair: (disparity H,W float32 in full-res left px, forward seconds, confidence H,W
    in [0, 1] or None when the model gives none).

    left: H,W[,3] 0..255; right: the right view as given (may be smaller and/or grey). The timing covers the
    forward pass only (the model's own alignment included), synchronised on CUDA. `on_iteration` (optional)
    receives each refinement iteration's `IterationRecord` (the model contract's callback).
    """
    device = model_device(model)
    left_t = image_tensor(left, device)  # 1,3,H,W
    right_t = image_tensor(right, device)  # 1,3,h_r,w_r
    with torch.inference_mode():
        if device.type == "cuda":
            torch.cuda.synchronize(device)
        start = time.perf_counter()
        hook = {} if on_iteration is None else {"on_iteration": on_iteration}  # stand-ins may not take it
        pred = model(left_t, right_t, iters=model_iters(model, iters), **hook)
        if device.type == "cuda":
            torch.cuda.synchronize(device)
        seconds = time.perf_counter() - start
    disp = pred.disparity  # 1,1,H,W
    if tuple(disp.shape[-2:]) != tuple(left_t.shape[-2:]):
        raise RuntimeError(f"{getattr(model, 'name', model)!r} returned a {tuple(disp.shape)} disparity "
                           f"for a {tuple(left_t.shape)} left view")
    conf = getattr(pred, "confidence", None)
    conf = None if conf is None else conf[0, 0].detach().float().cpu().numpy()
    return disp[0, 0].detach().float().cpu().numpy(), seconds, conf


def score(disp_px: np.ndarray, gt_px: np.ndarray, max_disp: int = MAX_DISP_PX) -> dict[str, float | int | None]:
    """`ivf.metrics.compute_metrics` as JSON-ready numbers: metrics are None when no GT pixel is valid."""
    from ivf.metrics import compute_metrics

    raw = compute_metrics(disp_px, gt_px, max_disp=max_disp)
    valid_px = int(raw["valid_px"])
    out: dict[str, float | int | None] = {}
    for key in METRICS:
        value = float(raw[key])
        out[key] = value if valid_px > 0 and math.isfinite(value) else None
    out["valid_px"] = valid_px
    return out


def evaluate_pair(model: Any, left: np.ndarray, right_given: np.ndarray, gt_px: np.ndarray, *, iters: int | None,
                  max_disp: int = MAX_DISP_PX, per_iteration: bool = False) -> dict[str, Any]:
    """Metrics (METRICS + valid_px) and forward `seconds` of `model` on one pair against GT (H,W, NaN = invalid);
    with `per_iteration`, also "iterations" (ivf.evaluation.iterations; {} for SGBM) — scored as the iterations
    arrive, so `seconds` then includes every iteration's upsampling and scoring: time without it."""
    from ivf.metrics import ause

    scorer = IterationScorer(gt_px, max_disp) if per_iteration else None
    disp, seconds, conf = predict_disparity(model, left, right_given, iters=iters, on_iteration=scorer)
    quality = ause(disp, gt_px, conf, max_disp=max_disp) if conf is not None else dict.fromkeys(CONFIDENCE_KEYS)
    row = {**score(disp, gt_px, max_disp), "seconds": seconds, **quality}
    if scorer is not None:
        row["iterations"] = scorer.scores
    return row


# --- models and scenes ------------------------------------------------------------------------------------------

def parse_checkpoints(items: Iterable[str] | None, models: Sequence[str]) -> dict[str, Path]:
    """['igev=path.pth', ...] -> {"igev": Path}; names must be among `models`, files must exist."""
    out: dict[str, Path] = {}
    for item in items or ():
        name, sep, path = item.partition("=")
        name, path = name.strip(), path.strip()
        if not sep or not name or not path:
            raise UserError(f"--checkpoint {item!r}: write it as NAME=PATH, e.g. igev=weights/sceneflow.pth")
        if name not in models:
            raise UserError(f"--checkpoint {item!r}: {name!r} is not among the evaluated models "
                            f"({', '.join(models)})")
        if not Path(path).is_file():
            raise UserError(f"--checkpoint {item!r}: no such file {path}")
        out[name] = Path(path)
    return out


def _setting_target(text: str) -> tuple[str | None, str]:
    """'ivf:fusion=4' -> ('ivf', 'fusion=4'); 'fusion=4' -> (None, 'fusion=4')."""
    target, sep, rest = text.partition(":")
    return (target.strip(), rest) if sep and "=" not in target else (None, text)


def settings_for(name: str, settings: Sequence[str]) -> list[str]:
    """The `--set` strings that apply to model `name`: 'MODEL:NAME=VALUE' targets one model, 'NAME=VALUE' every
    network (never SGBM)."""
    out = []
    for text in settings:
        target, setting = _setting_target(text)
        if target == name or (target is None and name != "sgbm"):
            out.append(setting)
    return out


def build_models(names: Sequence[str], checkpoints: Mapping[str, str | Path] | None = None, *,
                 device: str = "cpu", size: str = "small", precision: str = "fp32", settings: Sequence[str] = ()
                 ) -> tuple[dict[str, Any], list[str]]:
    """Build every model once: ({name: model in eval mode}, notes such as "igev: ... random weights").

    A model without a given checkpoint gets the shipped one (`ivf.models.default_checkpoint`), else random
    weights, which the notes say. `settings`: `--set` overrides (see `settings_for`).
    """
    import ivf.models as registry

    checkpoints = dict(checkpoints or {})
    for text in settings:
        target, _ = _setting_target(text)
        if target is not None and target not in names:
            raise UserError(f"--set {text!r} names model {target!r}, which is not among {', '.join(names)}")
        if target is None and all(n == "sgbm" for n in names):
            raise UserError(f"--set {text!r} sets a network option and only SGBM runs: write sgbm:{text} for SGBM's "
                            "own options (e.g. sgbm:num_disparities=192)")
    models: dict[str, Any] = {}
    notes: list[str] = []
    for name in names:
        if name not in registry.NAMES:
            raise UserError(f"unknown model {name!r}: choose among {', '.join(registry.NAMES)}")
        ckpt = checkpoints.get(name)
        if ckpt is None and name != "sgbm":
            ckpt = registry.default_checkpoint(name, size)
            if ckpt is None:
                notes.append(f"{name}: no checkpoint given and none shipped for size {size!r} — random weights")
            else:
                notes.append(f"{name}: shipped checkpoint {ckpt}")
        elif ckpt is not None:
            notes.append(f"{name}: checkpoint {ckpt}")
        own = settings_for(name, settings)
        if own:
            notes.append(f"{name}: --set {' '.join(own)}")
        if name == "sgbm":
            model = registry.load(name, settings=own)
        else:
            model = registry.load(name, checkpoint=ckpt, device=device, size=size, precision=precision,
                                  random_weights=ckpt is None, settings=own)
        if hasattr(model, "eval"):
            model.eval()
        models[name] = model
    return models, notes


def list_scenes(data: str | Path, fmt: str = "shared", limit: int | None = None) -> list[SceneRef]:
    """The scenes under `data`, sorted by name, loaded lazily. fmt: one of FORMATS.

    "shared": every sub-folder with left.png (or `data` itself); the others use `ivf.data.datasets.open_dataset`.
    """
    root = Path(data)
    if fmt not in FORMATS:
        raise UserError(f"unknown --format {fmt!r}: choose one of {', '.join(FORMATS)}")
    if not root.is_dir():
        raise UserError(f"--data {root}: no such folder")
    if limit is not None and limit < 1:
        raise UserError(f"--limit must be >= 1, got {limit}")
    if fmt == "shared":
        from ivf.io import find_scenes, load_scene

        dirs = [root] if (root / "left.png").is_file() else find_scenes(root)
        refs = [SceneRef(d.name, lambda d=d: load_scene(d)) for d in dirs]
    else:
        refs = _dataset_scenes(root, fmt)
    if not refs:
        raise UserError(f"--data {root}: no {fmt} scenes found (shared layout: <scene>/left.png, right.png, "
                        "disp.npy)")
    return refs[:limit] if limit else refs


def _dataset_scenes(root: Path, fmt: str) -> list[SceneRef]:
    """Scenes of a dataset root through `ivf.data.datasets` (imported lazily: it is a heavier module)."""
    from ivf.data import datasets

    dataset = datasets.open_dataset(fmt, root)
    return [SceneRef(name, lambda i=i: dataset[i]) for i, name in enumerate(dataset.names)]


# --- the run ---------------------------------------------------------------------------------------------------

def run_evaluation(models: Mapping[str, Any], scenes: Sequence[SceneRef], config: EvalConfig, *,
                   progress: bool = True) -> Iterator[dict[str, Any]]:
    """Yield one result row (RESULT_KEYS) per scene × colour × factor × model.

    Each scene is loaded once and its right view degraded once per (factor, colour); models are reused.
    """
    from tqdm import tqdm

    total = len(scenes) * len(config.colors) * len(config.factors) * len(models)
    with tqdm(total=total, desc="eval", unit="run", disable=not progress, dynamic_ncols=True) as bar:
        for ref in scenes:
            scene = ref.load()
            if scene.disp is None:
                raise UserError(f"scene {ref.name} has no ground truth (disp.npy): eval needs it")
            gt = np.asarray(scene.disp, dtype=np.float32)
            for color in config.colors:
                for factor in config.factors:
                    right = degraded_right(scene.right, factor, color)
                    for name, model in models.items():
                        bar.set_postfix_str(f"{name} {ref.name} k={factor:g} {color}")
                        row = evaluate_pair(model, scene.left, right, gt, iters=config.iters,
                                            max_disp=config.max_disp, per_iteration=config.per_iteration)
                        yield {"model": name, "scene": ref.name, "factor": float(factor), "color": color,
                               "iters": model_iters(model, config.iters),
                               **{k: row[k] for k in (*METRICS, "valid_px")},
                               "seconds": round(float(row["seconds"]), 4),
                               **{k: row[k] for k in CONFIDENCE_KEYS},
                               **({"iterations": row["iterations"]} if config.per_iteration else {})}
                        bar.update(1)


def summarize(results: Iterable[Mapping[str, Any]]) -> list[dict[str, Any]]:
    """Mean over scenes of the per-scene metrics, per (model, factor, colour), in first-seen order (and of the
    per-iteration scores, key "iterations", where the rows have them).

    Scenes without valid GT (metrics None) are left out; `scenes` counts the scenes in each mean.
    """
    groups: dict[tuple[str, float, str], list[Mapping[str, Any]]] = {}
    for row in results:
        groups.setdefault((row["model"], float(row["factor"]), row["color"]), []).append(row)
    summary = []
    for (model, factor, color), rows in groups.items():
        scored = [r for r in rows if r["epe"] is not None]
        entry: dict[str, Any] = {"model": model, "factor": factor, "color": color}
        for key in METRICS:  # a scene's slope is None when its gt is constant: left out of that mean only
            values = [r[key] for r in scored if r.get(key) is not None]  # (older result files lack a key)
            entry[key] = float(np.mean(values)) if values else None
        entry["scenes"] = len(scored)
        with_conf = [r["ause"] for r in scored if r.get("ause") is not None]
        entry["ause"] = float(np.mean(with_conf)) if with_conf else None
        per_iteration = summarize_iterations(scored)
        if per_iteration is not None:
            entry["iterations"] = per_iteration
        summary.append(entry)
    return summary


def format_table(summary: Sequence[Mapping[str, Any]], metric: str | None = None) -> str:
    """The paper's layout: rows = models, columns = factors, one block per colour.

    Cells are "EPE / D1" by default, or the one chosen `metric` (one of TABLE_METRICS; "ause" in px).
    """
    if metric is not None and metric not in TABLE_METRICS:
        raise UserError(f"unknown --metric {metric!r}: choose one of {', '.join(TABLE_METRICS)}")
    keys = (metric,) if metric else ("epe", "d1")
    blocks = []
    for color in dict.fromkeys(s["color"] for s in summary):
        rows = [s for s in summary if s["color"] == color]
        factors = list(dict.fromkeys(s["factor"] for s in rows))
        models = list(dict.fromkeys(s["model"] for s in rows))
        cell = {(s["model"], s["factor"]): s for s in rows}
        scenes = max((s["scenes"] for s in rows), default=0)
        header = ["model", *[f"k={f:g}" for f in factors]]
        lines = [header]
        for model in models:
            line = [model]
            for factor in factors:
                entry = cell.get((model, factor))
                line.append(" / ".join(_fmt(entry[k] if entry else None, k) for k in keys))
            lines.append(line)
        widths = [max(len(line[i]) for line in lines) for i in range(len(header))]
        units = " / ".join(k.upper() + UNITS[k] for k in keys)
        title = f"{units} — right view {color}, mean over {scenes} scene(s)"
        text = [title] + ["  ".join(c.ljust(w) if i == 0 else c.rjust(w) for i, (c, w) in
                                    enumerate(zip(line, widths))) for line in lines]
        text.insert(2, "-" * len(text[1]))
        blocks.append("\n".join(text))
    return "\n\n".join(blocks)


def _fmt(value: float | None, key: str) -> str:
    if value is None:
        return "-"
    return f"{value:.1f}" if UNITS[key] == " (%)" else f"{value:.2f}"


def write_json(path: str | Path, results: Sequence[Mapping[str, Any]], summary: Sequence[Mapping[str, Any]]
               ) -> Path:
    """Write DESIGN §7's file {"results": [...], "summary": [...]} (strict JSON: missing values are null)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    def keep(row: Mapping[str, Any], keys: Sequence[str]) -> dict[str, Any]:  # + "iterations" (--per-iteration)
        return {**{k: row[k] for k in keys}, **({"iterations": row["iterations"]} if "iterations" in row else {})}

    doc = {"results": [keep(r, RESULT_KEYS) for r in results], "summary": [keep(s, SUMMARY_KEYS) for s in summary]}
    path.write_text(json.dumps(doc, indent=1, allow_nan=False) + "\n")
    return path
