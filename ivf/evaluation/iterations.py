"""Scores of every refinement iteration (`ivf eval --per-iteration`): what the GRU iterations of each branch add.

Each network reports its per-iteration disparities through the model contract's `on_iteration` callback
(`IterationRecord.disp_cat`: GRU2 / IGEV, `disp_cor`: GRU1 / MC-Stereo; `disp_ref`: each step of a sub-pixel
refiner after them, branch "ref"), at full resolution. Per scene and branch this gives the EPE and the disparity
slope (ivf.metrics) after iteration 1, 2, …; the summary is their mean over scenes, like every other metric of
`ivf eval`. SGBM has no iterations and no entry.
"""
from __future__ import annotations

import math
from collections.abc import Iterable, Mapping, Sequence
from typing import Any

import numpy as np

from ivf.metrics import MAX_DISP
from ivf.prediction import IterationRecord

GRU_BRANCHES = {"cat": "disp_cat", "cor": "disp_cor"}  # branch -> IterationRecord field (GRU2 / IGEV, GRU1 / MC)
BRANCHES = {**GRU_BRANCHES, "ref": "disp_ref"}  # and the refiner's steps (config `refine`)
ITERATION_METRICS = ("epe", "slope")


class IterationScorer:
    """An `on_iteration` callback that scores each record as it arrives and keeps only the numbers (a large
    pair's per-iteration maps are never held together).

    `scores`: {branch: {"epe": [after iteration 1, 2, …], "slope": [...]}} for the branches every record carries
    (disparities B,1,H,W, the first batch element scored, full-res px; gt_px: H,W, NaN = unknown); a value is
    None when it cannot be computed (no valid pixel, constant gt). GRU iterations and refiner steps are counted
    apart: "ref" holds one value per refiner step."""

    def __init__(self, gt_px: np.ndarray, max_disp: float = MAX_DISP):
        self.gt_px, self.max_disp = gt_px, max_disp
        self.scores: dict[str, dict[str, list[float | None]]] = {}
        self._skipped: set[str] = set()  # branches a record lacked: not scored at all

    def __call__(self, record: IterationRecord) -> None:
        from ivf.metrics import compute_metrics

        kinds = {"ref": BRANCHES["ref"]} if record.is_refiner else GRU_BRANCHES
        for branch, field in kinds.items():
            disp = getattr(record, field)
            if disp is None or branch in self._skipped:
                self._skipped.add(branch)
                self.scores.pop(branch, None)
                continue
            raw = compute_metrics(disp[0, 0], self.gt_px, max_disp=self.max_disp)
            kept = self.scores.setdefault(branch, {k: [] for k in ITERATION_METRICS})
            for key in ITERATION_METRICS:
                value = float(raw[key])
                kept[key].append(value if raw["valid_px"] and math.isfinite(value) else None)


def summarize_iterations(rows: Iterable[Mapping[str, Any]]) -> dict[str, dict[str, list[float | None]]] | None:
    """Mean over `rows` (one model at one factor and colour) of their "iterations" entries, iteration by
    iteration; None when no row has any (SGBM, or a run without --per-iteration)."""
    found = [r["iterations"] for r in rows if r.get("iterations")]
    if not found:
        return None
    out: dict[str, dict[str, list[float | None]]] = {}
    for branch in BRANCHES:
        per_scene = [f[branch] for f in found if branch in f]
        if not per_scene:
            continue
        n = min(len(s["epe"]) for s in per_scene)
        out[branch] = {key: [_mean([s[key][i] for s in per_scene]) for i in range(n)] for key in ITERATION_METRICS}
    return out


def format_iteration_table(summary: Sequence[Mapping[str, Any]], key: str = "epe") -> str:
    """One line per (model, branch, factor, colour): the mean `key` after each iteration, then the change from
    the first iteration to the last. Empty when no summary entry has iterations."""
    if key not in ITERATION_METRICS:
        raise ValueError(f"key must be one of {ITERATION_METRICS}, got {key!r}")
    lines = []
    for entry in summary:
        iterations = entry.get("iterations") or {}
        for branch, scores in iterations.items():
            values = scores[key]
            cells = " ".join("-" if v is None else f"{v:.2f}" if key == "epe" else f"{v:.3f}" for v in values)
            first, last, what = values[0], values[-1], "first"
            if branch == "ref":  # what the refiner adds: against the last GRU iteration of the final branch
                gru = next((iterations[b][key] for b in GRU_BRANCHES if b in iterations), None)
                first, what = (gru[-1] if gru else None), "last GRU iteration"
            change = "" if first is None or last is None else f"   last − {what} {last - first:+.3f}"
            lines.append(f"{entry['model']:>5} {branch} k={entry['factor']:g} {entry['color']}: {cells}{change}")
    if not lines:
        return ""
    unit = "EPE (px)" if key == "epe" else "disparity slope"
    return (f"{unit} after each refinement iteration, mean over scenes (cat: GRU2 / IGEV, cor: GRU1 / MC, "
            "ref: each step of the sub-pixel refiner after them)\n") + \
        "\n".join(lines)


def _mean(values: list[float | None]) -> float | None:
    kept = [v for v in values if v is not None]
    return float(np.mean(kept)) if kept else None
