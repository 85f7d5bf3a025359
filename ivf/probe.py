"""The cost probe: matching-cost distributions and distribution distortion (DD) at one pixel, from a model's
traced `Prediction` and the study's case volumes — nothing runs again.

Cases are those of `ivf analyze` (ivf.evaluation.distortion.CASES): ideal (a), asym (b), degraded (c). A
distribution is called *flat* when its entropy is at least FLAT_ENTROPY of the uniform one: its mode is then
noise, not a match, and `describe` says so instead of reporting a mode.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch

from ivf.evaluation.distortion import CASES, COMPARED, cost_volumes, distribution_distortion, run_scale
from ivf.prediction import CostCurve, Prediction, curve_at, volume_cell

FLAT_ENTROPY = 0.9  # normalised entropy (H / log D) from which a distribution counts as flat
VOLUME_NAMES = {"cor": "C_cor (correlation)", "cat": "C_cat (concatenation)"}


@dataclass
class PixelCosts:
    """One model's costs at pixel (x, y). curves[volume][case]: CostCurve; dd[volume][case]: KL(case ‖ ideal)
    in nats (only when the ideal case exists); disparity: the model's final estimate there (px)."""

    model: str
    x: int
    y: int
    disparity: float
    curves: dict[str, dict[str, CostCurve]] = field(default_factory=dict)
    dd: dict[str, dict[str, float]] = field(default_factory=dict)


def case_volumes(model: Any, left: np.ndarray, right_given: np.ndarray, left_degraded: np.ndarray,
                 right_original: np.ndarray | None = None, *, scale: float | None = None
                 ) -> dict[str, dict[str, torch.Tensor]]:
    """{case: {"cor"|"cat": 1,D,h,w logits}} for the three cases; "ideal" needs the undegraded right view.

    left: the full-quality left view; right_given: the degraded right view as the model gets it; left_degraded:
    I_L' (the left degraded to match); all H,W[,3] 0..255 numpy. scale: the input scale of the run being probed
    (`Prediction.input_scale`), so every case sits on its grid; None: the model's choice for the given pair."""
    if scale is None:  # one grid for the three cases: the one the given pair runs at
        scale = run_scale(model, left, right_given)
    out = {}
    if right_original is not None:
        out["ideal"] = cost_volumes(model, left, right_original, left_degraded=left, scale=scale)
    out["asym"] = cost_volumes(model, left, right_given, left_degraded=left, scale=scale)
    out["degraded"] = cost_volumes(model, left_degraded, right_given, left_degraded=left_degraded, scale=scale)
    return out


def pixel_dd(case: torch.Tensor, ideal: torch.Tensor, x: int, y: int, scale: float, origin: tuple[float, float]
             ) -> float:
    """KL(softmax(case) ‖ softmax(ideal)) of two 1,D,h,w volumes at full-resolution pixel (x, y), in nats."""
    xs, ys = volume_cell(x, y, scale, origin, tuple(ideal.shape[-2:]))
    return float(distribution_distortion(case[:, :, ys:ys + 1, xs:xs + 1], ideal[:, :, ys:ys + 1, xs:xs + 1])[0, 0, 0])


def pixel_costs(model: str, prediction: Prediction, x: int, y: int,
                cases: dict[str, dict[str, torch.Tensor]] | None = None) -> PixelCosts:
    """The probe of one model at (x, y): its case volumes when given, else the traced volumes of the run as
    the "asym" case (what the model matched). prediction: traced (forward(..., trace=True))."""
    scale, origin = prediction.volume_scale, tuple(prediction.volume_origin)
    out = PixelCosts(model=model, x=x, y=y, disparity=float(prediction.disparity[0, 0, y, x]))
    if cases:
        for case, vols in cases.items():
            for vol, logits in vols.items():
                out.curves.setdefault(vol, {})[case] = curve_at(logits, x, y, scale, origin)
        for case in COMPARED:
            for vol, logits in cases.get(case, {}).items():
                if vol in cases.get("ideal", {}):
                    out.dd.setdefault(vol, {})[case] = pixel_dd(logits, cases["ideal"][vol], x, y, scale, origin)
    elif prediction.volumes:
        for vol, curve in prediction.cost_at(x, y).items():
            out.curves.setdefault(vol, {})["asym"] = curve
    return out


def normalised_entropy(curve: CostCurve) -> float:
    """H(p) / log(D) in [0, 1]: 0 for a single spike, 1 for the uniform distribution."""
    p = np.asarray(curve.probabilities, dtype=np.float64)
    p = p[p > 0]
    d = len(curve.probabilities)
    return float(-(p * np.log(p)).sum() / math.log(d)) if d > 1 else 0.0


def is_flat(curve: CostCurve) -> bool:
    """True when the distribution is too flat for its mode to mean anything (FLAT_ENTROPY)."""
    return normalised_entropy(curve) >= FLAT_ENTROPY


def mode_text(curve: CostCurve) -> str:
    """'34 px (p 0.41)' or 'flat (max p 0.04)'."""
    i = int(np.argmax(curve.probabilities))
    p = float(curve.probabilities[i])
    if is_flat(curve):
        return f"flat (max p {p:.2f}: no clear match)"
    return f"{float(curve.disparities[i]):.0f} px (p {p:.2f})"


def describe(costs: PixelCosts) -> list[str]:
    """Markdown lines: the estimate, then per volume the mode of each case (or 'flat') and its DD."""
    lines = [f"- **{costs.model}**: disparity {costs.disparity:.2f} px"]
    for vol in ("cor", "cat"):
        if vol not in costs.curves:
            continue
        modes = "; ".join(f"{case} {mode_text(c)}" for case in CASES if (c := costs.curves[vol].get(case)))
        dd = costs.dd.get(vol, {})
        dd_txt = ("; DD " + ", ".join(f"{k} {v:.3f}" for k, v in dd.items())) if dd else ""
        lines.append(f"  - {VOLUME_NAMES[vol]}: mode {modes}{dd_txt}")
    return lines
