"""The page's severity sweep: the Run's own pipeline at every k (same inputs, same cache, same metrics), so a
Run and a sweep at one k give the same EPE, and blur / noise / JPEG / colour modes are honoured."""
from __future__ import annotations

import time
from dataclasses import dataclass, replace
from typing import Iterator

from app.run import prepare, run_model
from app.session import Pair, RunSettings, Session
from app.sinks import metrics_row
from ivf.errors import UserError


@dataclass
class SweepUpdate:
    """rows: one per (k, model) so far ({"k", "model", "EPE", "median", "D1 %", "bad-3 %", "seconds", "cached"})."""

    status: str
    rows: list[dict]
    done: bool = False
    rrd: str | None = None


def sweep_stream(session: Session, pair: Pair, settings: RunSettings, factors) -> Iterator[SweepUpdate]:
    """EPE / D1 of the selected models at every factor on this pair (needs GT and a symmetric pair), streamed
    row by row to the caller and to Rerun (its own recording, timeline factor_x100)."""
    from ivf import rerun_log

    if pair.gt is None:
        raise UserError("the severity sweep needs ground truth: pick a bundled pair with GT or upload a GT disparity")
    if pair.is_asymmetric:
        raise UserError("the sweep degrades the right view itself: give a symmetric pair (same size, colour)")
    factors = [float(f) for f in factors]
    with session.heavy():
        run_id = time.strftime("sweep-%Y%m%d-%H%M%S")
        rrd = session.out_dir / f"{run_id}.rrd"
        rows: list[dict] = []
        ks = ", ".join(f"{f:g}" for f in factors)
        yield SweepUpdate(f"sweep over k = {ks} ({settings.degradation.color}) …", rows)
        models = settings.ordered_models()
        with rerun_log.SweepLog(run_id, rrd, list(models), viewer_url=session.viewer_url) as log:
            for k in factors:
                at_k = replace(settings, degradation=replace(settings.degradation, factor=k), probe=None)
                prep = prepare(pair, at_k, check=False)
                for name in models:
                    res, cached = run_model(session, pair, prep, at_k, name)
                    row = {"k": k, **metrics_row(name, res, pair.gt, at_k.iters, cached)}
                    rows.append(row)
                    if row["EPE"] is not None:
                        log.log_point(name, k, row["EPE"], row["D1 %"])
                    yield SweepUpdate(f"k = {k:g}: {name} EPE {row['EPE']}", list(rows))
        yield SweepUpdate(f"sweep done: {len(rows)} runs", list(rows), done=True, rrd=str(rrd))


def sweep_figure(rows: list[dict]):
    """EPE and D1 against k, one line per model (plotly), or None without rows."""
    if not rows:
        return None
    import plotly.graph_objects as go
    from plotly.subplots import make_subplots

    from app.probe import MODEL_COLOURS

    fig = make_subplots(rows=1, cols=2, subplot_titles=["EPE (px)", "D1 (%)"])
    for model in dict.fromkeys(r["model"] for r in rows):
        mine = [r for r in rows if r["model"] == model]
        colour = MODEL_COLOURS.get(model, "#444")
        for col, key in ((1, "EPE"), (2, "D1 %")):
            fig.add_trace(go.Scatter(x=[r["k"] for r in mine], y=[r[key] for r in mine], mode="lines+markers",
                                     name=model, legendgroup=model, showlegend=col == 1, line={"color": colour}),
                          row=1, col=col)
            fig.update_xaxes(title_text="downsampling factor k", row=1, col=col)
    fig.update_layout(height=320, margin={"l": 50, "r": 10, "t": 30, "b": 40})
    return fig
