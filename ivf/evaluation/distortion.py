"""`ivf analyze`: the paper's distribution-distortion study (Sec. 3.1, Fig. 2) on a model's cost volumes.

For a pair and a degradation k the matching-cost volumes are built for three inputs:
  (a) ideal                (I_L,  I_R)
  (b) asymmetric           (I_L,  I_R degraded by k; the model aligns it to I_R↑)
  (c) degraded-symmetric   (I_L', I_R degraded by k) with I_L' = match_quality(I_L, spec)
and per pixel DD = KL(softmax(c_case) ‖ softmax(c_ideal)) over the disparity levels, for each volume the model
has ("cor" = correlation, "cat" = concatenation / geometry encoding). The Fig. 2(d) statistic is the % of
valid pixels where (c) has a lower DD than (b).
"""
from __future__ import annotations

import math
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import torch
import torch.nn.functional as F

from ivf.errors import UserError
from ivf.evaluation.evaluate import MAX_DISP_PX, SceneRef, degraded_right, model_device
from ivf.images import as_rgb, image_tensor
from ivf.padding import InputPadder

VOLUMES = ("cor", "cat")
# the study's three inputs, one set of names everywhere (app probe, Rerun, JSON keys): (a) ideal = both views
# undegraded, (b) asym = full-quality left against the degraded right, (c) degraded = the left degraded to match
CASES = ("ideal", "asym", "degraded")
COMPARED = CASES[1:]  # the DD maps: (b) and (c), each against (a)


def distribution_distortion(logits_case: torch.Tensor, logits_ideal: torch.Tensor, dim: int = 1) -> torch.Tensor:
    """DD = KL(softmax(logits_case) ‖ softmax(logits_ideal)) along `dim` (the disparity levels), in nats.

    logits_*: e.g. B,D,h,w matching costs (larger = more likely). Returns B,h,w float32, >= 0.
    Computed from log-softmax in float64, so it stays finite for extreme costs (e.g. ±1e4); an entry of -inf
    means probability 0 (and contributes nothing where the case distribution is 0).
    """
    if logits_case.shape != logits_ideal.shape:
        raise ValueError(f"cost volumes differ in shape: {tuple(logits_case.shape)} vs {tuple(logits_ideal.shape)}")
    if torch.isnan(logits_case).any() or torch.isnan(logits_ideal).any():
        raise ValueError("a cost volume contains NaN")
    log_p = F.log_softmax(logits_case.double(), dim=dim)
    log_q = F.log_softmax(logits_ideal.double(), dim=dim)
    p = log_p.exp()
    terms = torch.where(p > 0, p * (log_p - log_q), torch.zeros_like(p))
    return terms.sum(dim).clamp_min(0).float()


def lower_dd_percent(dd_asym: np.ndarray, dd_degraded: np.ndarray, valid: np.ndarray) -> tuple[float | None, int, int]:
    """Fig. 2(d): (% of valid pixels where DD(c) < DD(b), that pixel count, valid pixel count); h,w arrays."""
    valid = np.asarray(valid, dtype=bool)
    n_valid = int(valid.sum())
    lower = int(np.count_nonzero((np.asarray(dd_degraded) < np.asarray(dd_asym)) & valid))
    return (100.0 * lower / n_valid if n_valid else None), lower, n_valid


def unpadded_window(image_hw: tuple[int, int], volume_hw: tuple[int, int], divisor: int = 1
                    ) -> tuple[tuple[int, int, int, int], slice, slice]:
    """Where an H×W image lies in a volume built on its padded grid (`ivf.padding.InputPadder(divisor)`).

    Returns (pad (left, right, top, bottom) in image px, row slice, column slice of the volume cells that
    overlap the image). divisor 1 = no padding.
    """
    h_img, w_img = image_hw
    h_vol, w_vol = volume_hw
    pad = InputPadder((h_img, w_img), divisor).pad
    sy, sx = (h_img + pad[2] + pad[3]) / h_vol, (w_img + pad[0] + pad[1]) / w_vol  # image px per volume cell
    rows = slice(math.floor(pad[2] / sy), math.ceil((pad[2] + h_img) / sy))
    cols = slice(math.floor(pad[0] / sx), math.ceil((pad[0] + w_img) / sx))
    return pad, rows, cols


def volume_valid_mask(gt_px: np.ndarray, volume_hw: tuple[int, int], divisor: int = 1,
                      max_disp: int = MAX_DISP_PX) -> np.ndarray:
    """Valid volume cells (bool, on the `unpadded_window` crop): GT mostly valid there (finite, 0 < gt <
    max_disp, as ivf.metrics counts) and not padding. No GT: every cell of the crop.

    gt_px: H,W disparity (NaN = unknown); volume_hw: the (padded-grid) volume's h,w.
    """
    gt = np.asarray(gt_px, dtype=np.float32)
    pad, rows, cols = unpadded_window(gt.shape, volume_hw, divisor)
    with np.errstate(invalid="ignore"):
        valid = (np.isfinite(gt) & (gt > 0) & (gt < max_disp)).astype(np.float32)  # H,W
    valid = np.pad(valid, ((pad[2], pad[3]), (pad[0], pad[1])))  # padded H,W; padding is invalid
    cells = cv2.resize(valid, (volume_hw[1], volume_hw[0]), interpolation=cv2.INTER_AREA) >= 0.5  # h,w
    return cells[rows, cols]


def run_scale(model: Any, left: np.ndarray, right: np.ndarray) -> float | None:
    """The input scale `model` runs this pair at (`run_scale` of ivf.models' networks; None for other models).

    left: H,W[,3] 0..255; right: the right view as given."""
    choose = getattr(model, "run_scale", None)
    if not callable(choose):
        return None
    device = model_device(model)
    with torch.inference_mode():
        return float(choose(image_tensor(left, device), image_tensor(right, device)))


def cost_volumes(model: Any, left: np.ndarray, right: np.ndarray,
                 left_degraded: np.ndarray | None = None, *, scale: float | None = None) -> dict[str, torch.Tensor]:
    """`model.cost_volumes` on numpy images (0..255; right as given) -> {"cor"/"cat": 1,D,h,w logits, CPU}.

    left_degraded: I_L' for models whose correlation branch takes it (ivf, mc+a); pass the left view itself
    when it is already degraded (case (c)), so it is not degraded a second time. scale: the input scale to build
    the volumes at (a run's `Prediction.input_scale`); None: the model's own choice for these views.
    """
    if not callable(getattr(model, "cost_volumes", None)):  # not one of ivf.models: no contract to rely on
        raise UserError(f"{type(model).__name__} exposes no cost volumes (no cost_volumes method): use ivf, igev, "
                        "mc or mc+a")
    device = model_device(model)
    ld = None if left_degraded is None else image_tensor(left_degraded, device)
    with torch.inference_mode():
        at = {} if scale is None else {"scale": scale}
        vols = model.cost_volumes(image_tensor(left, device), image_tensor(right, device), left_degraded=ld, **at)
    if not vols:
        raise UserError(f"model {getattr(model, 'name', model)!r} exposes no cost volumes (OpenCV SGBM keeps "
                        "its costs internal): use ivf, igev, mc or mc+a")
    return {name: v.detach().float().cpu() for name, v in vols.items() if name in VOLUMES}


@dataclass
class PairDistortion:
    """DD maps of one pair at one degradation. dd[volume][case]: h,w float32 nats; valid: h,w bool."""

    dd: dict[str, dict[str, np.ndarray]]
    valid: np.ndarray


def distortion_maps(model: Any, left: np.ndarray, right: np.ndarray, factor: float, color: str = "gray",
                    gt_px: np.ndarray | None = None, max_disp: int = MAX_DISP_PX) -> PairDistortion:
    """Cases (a), (b), (c) for one pair (left, right: H,W[,3] 0..255, same size) and degradation (factor, color)."""
    from ivf.degradation import Degradation, match_quality

    left, right = as_rgb(left), as_rgb(right)
    if left.shape != right.shape:
        raise UserError(f"the study needs the original pair at one size: left {left.shape}, right {right.shape}")
    small = degraded_right(right, factor, color)
    left_matched = match_quality(left, Degradation(factor=factor, color=color))  # I_L', H,W,3
    # every case names the correlation branch's left view: models that would otherwise build I_L' themselves
    # (ivf, mc+a) must see the plain left view in the ideal and asymmetric cases, or case (b) equals case (c)
    # at the pair's own grid (scale 1) whatever input scale the model would run at: the study compares volumes
    # cell by cell, and a disparity budget could otherwise put the cases on different grids
    ideal = cost_volumes(model, left, right, left_degraded=left, scale=1.0)
    if not ideal:
        raise UserError(f"model {getattr(model, 'name', model)!r} returned none of the volumes {VOLUMES}")
    cases = {"asym": cost_volumes(model, left, small, left_degraded=left, scale=1.0),
             "degraded": cost_volumes(model, left_matched, small, left_degraded=left_matched, scale=1.0)}
    # Networks build their volumes on the padded input grid: keep only the cells over the image.
    divisor = int(getattr(getattr(model, "config", None), "pad_divisor", 1))
    volume_hw = tuple(next(iter(ideal.values())).shape[-2:])
    _, rows, cols = unpadded_window(left.shape[:2], volume_hw, divisor)
    dd = {volume: {case: distribution_distortion(vols[volume], ideal[volume])[0, rows, cols].numpy()  # h,w
                   for case, vols in cases.items()}
          for volume in ideal}
    if gt_px is None:
        valid = np.ones(next(iter(dd.values()))["asym"].shape, dtype=bool)
    else:
        valid = volume_valid_mask(gt_px, volume_hw, divisor, max_disp)
    return PairDistortion(dd=dd, valid=valid)


def distortion_row(scene: str, factor: float, color: str, volume: str, maps: PairDistortion) -> dict[str, Any]:
    """One JSON row: mean DD of (b) and (c) over valid pixels and the Fig. 2(d) counts."""
    asym, degraded, valid = maps.dd[volume]["asym"], maps.dd[volume]["degraded"], maps.valid
    pct, lower, n_valid = lower_dd_percent(asym, degraded, valid)

    def mean(a: np.ndarray) -> float | None:
        return float(a[valid].mean()) if n_valid else None

    return {"scene": scene, "factor": float(factor), "color": color, "volume": volume,
            "dd_asym_mean": mean(asym), "dd_degraded_mean": mean(degraded),
            "lower_pct": pct, "lower_px": lower, "valid_px": n_valid}


def summarize_distortion(rows: Sequence[Mapping[str, Any]]) -> list[dict[str, Any]]:
    """Per (factor, colour, volume), pooled over the valid pixels of all scenes (first-seen order).

    lower_pct = 100 · Σ lower_px / Σ valid_px; dd_*_mean are pixel-weighted means.
    """
    groups: dict[tuple[float, str, str], list[Mapping[str, Any]]] = {}
    for row in rows:
        groups.setdefault((row["factor"], row["color"], row["volume"]), []).append(row)
    out = []
    for (factor, color, volume), group in groups.items():
        used = [r for r in group if r["valid_px"] > 0]
        n_valid = sum(r["valid_px"] for r in used)

        def weighted(key: str, used=used, n_valid=n_valid) -> float | None:
            return sum(r[key] * r["valid_px"] for r in used) / n_valid if n_valid else None

        out.append({"factor": factor, "color": color, "volume": volume,
                    "lower_pct": 100.0 * sum(r["lower_px"] for r in used) / n_valid if n_valid else None,
                    "dd_asym_mean": weighted("dd_asym_mean"), "dd_degraded_mean": weighted("dd_degraded_mean"),
                    "valid_px": n_valid, "scenes": len(used)})
    return out


def run_analysis(model: Any, scenes: Sequence[SceneRef], factors: Sequence[float], color: str = "gray", *,
                 map_dir: str | Path | None = None, max_disp: int = MAX_DISP_PX, progress: bool = True
                 ) -> Iterator[dict[str, Any]]:
    """Yield `distortion_row`s for every scene × factor × volume; write a DD map PNG per row into `map_dir`."""
    from tqdm import tqdm

    from ivf.evaluation.plots import dd_panel

    if map_dir is not None:
        Path(map_dir).mkdir(parents=True, exist_ok=True)
    with tqdm(total=len(scenes) * len(factors), desc="analyze", unit="pair", disable=not progress,
              dynamic_ncols=True) as bar:
        for ref in scenes:
            scene = ref.load()
            gt = None if scene.disp is None else np.asarray(scene.disp, dtype=np.float32)
            for factor in factors:
                bar.set_postfix_str(f"{ref.name} k={factor:g}")
                maps = distortion_maps(model, scene.left, scene.right, factor, color, gt, max_disp)
                for volume in maps.dd:
                    if map_dir is not None:
                        image = dd_panel(maps.dd[volume]["asym"], maps.dd[volume]["degraded"], maps.valid,
                                         title=f"{ref.name} k={factor:g} {color} {volume}")
                        stem = ref.name.replace("/", "_").replace("\\", "_")  # dataset names may have folders
                        cv2.imwrite(str(Path(map_dir) / f"{stem}_k{factor:g}_{color}_{volume}.png"), image)
                    yield distortion_row(ref.name, factor, color, volume, maps)
                bar.update(1)
