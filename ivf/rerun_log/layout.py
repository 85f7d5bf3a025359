"""Where a run's data lives in Rerun and how it is shown: the entity paths and the default blueprints."""
from __future__ import annotations

from typing import Sequence

import rerun.blueprint as rrb

APPLICATION_ID = "ivf-astereo"
TIMELINE = "iteration"
SWEEP_TIMELINE = "factor_x100"
BRANCHES = {"cat": "gru2_cat", "cor": "gru1_cor", "ref": "refiner"}  # IterationRecord field suffix -> entity name
CASE_COLORS = {"ideal": (46, 160, 67), "asym": (220, 50, 47), "degraded": (38, 139, 210)}
MODEL_COLORS = [(230, 159, 0), (86, 180, 233), (0, 158, 115), (204, 121, 167), (213, 94, 0), (240, 228, 66)]


def model_entity(model: str) -> str:
    """Entity-path-safe model name ("mc+a" -> "mc_a")."""
    return "".join(c if c.isalnum() or c in "_-" else "_" for c in model)


def phase_entity(phase: int) -> str:
    """Entity segment for a phase: phase1 / phase2 for IVF, single_phase for models without phases."""
    return f"phase{phase}" if phase > 0 else "single_phase"


def map_path(model: str, kind: str) -> str:
    """Where a model's full-resolution map lives: under the left camera's pinhole, like Rerun's depth examples,
    so its 2D view shares the camera's image space with the 3D scene (kind: disparity / error / confidence;
    model "gt" for the ground truth)."""
    return f"world/camera/{model_entity(model)}/{kind}"


def iteration_path(model: str, branch: str, phase: int) -> str:
    """Path of one branch's per-iteration disparity, e.g. models/ivf/iterations/gru2_cat/phase1/disparity; the
    refiner's steps (branch "ref") have no phase: models/ivf/iterations/refiner/disparity."""
    if branch == "ref":
        return f"models/{model_entity(model)}/iterations/{BRANCHES[branch]}/disparity"
    return f"models/{model_entity(model)}/iterations/{BRANCHES[branch]}/{phase_entity(phase)}/disparity"



def run_blueprint(models: Sequence[str], *, has_gt: bool = False, refined: Sequence[str] = ()) -> rrb.Blueprint:
    """Default layout of a run: inputs | per-model outputs (| GT) over iterations | cost probe | 3D + metrics.

    Iteration and probe tabs are made for the iterative networks only (SGBM has neither); the networks named in
    `refined` (those with a sub-pixel refiner) get a view of its steps beside their GRU branches."""
    ms = [model_entity(m) for m in models]
    nets = [m for m in ms if m != "sgbm"]
    refined_entities = {model_entity(m) for m in refined}
    inputs = rrb.Tabs(
        rrb.Spatial2DView(origin="inputs/left", name="left (click target)"),
        rrb.Spatial2DView(origin="inputs/right", name="right as given"),
        rrb.Spatial2DView(origin="inputs/right_up", name="I_R↑"),
        rrb.Spatial2DView(origin="inputs/left_degraded", name="I_L'"),
        name="inputs",
    )
    maps = [rrb.Spatial2DView(origin=map_path(m, "disparity"), name=f"{m} disparity") for m in ms]
    maps += [rrb.Spatial2DView(origin=map_path(m, "confidence"), name=f"{m} confidence") for m in ms]
    if has_gt:
        maps += [rrb.Spatial2DView(origin=map_path(m, "error"), name=f"{m} error (0–5 px)") for m in ms]
        maps.append(rrb.Spatial2DView(origin=map_path("gt", "disparity"), name="GT disparity"))
    outputs = rrb.Grid(*maps, grid_columns=max(1, len(ms)) + (1 if has_gt else 0), name="disparities")
    # the maps are pixel-space images under the pinhole: the 3D view shows the clouds and the camera, not them
    hidden = [f"- world/camera/*/{kind}" for kind in ("disparity", "error", "confidence")]
    world = rrb.Spatial3DView(origin="world", name="point clouds (left camera)", contents=["+ world/**", *hidden])
    metrics = rrb.TextDocumentView(origin="metrics", name="metrics")
    bottom = []
    if nets:
        per_model_iters = []
        for m in nets:
            shown = [b for key, b in BRANCHES.items() if key != "ref" or m in refined_entities]
            views = [rrb.Spatial2DView(origin=f"models/{m}/iterations/{b}", name=f"{m} {b}") for b in shown]
            views.append(rrb.TimeSeriesView(origin=f"models/{m}/iterations", name=f"{m} radius / phase / EPE",
                                            contents=["$origin/radius", "$origin/phase", "$origin/epe/**",
                                                      "$origin/negative/**"]))
            if m != "igev":  # the multi-peak centres of GRU1 / MC (1/s resolution), apart from the disparity
                views.append(rrb.Spatial2DView(origin=f"models/{m}/iterations/peaks", name=f"{m} GRU1 peaks"))
            per_model_iters.append(rrb.Horizontal(*views, name=m))
        probes = [rrb.Vertical(
            rrb.BarChartView(origin=f"models/{m}/probe/cor", name=f"{m} C_cor at probe"),
            rrb.BarChartView(origin=f"models/{m}/probe/cat", name=f"{m} C_cat at probe"),
            rrb.TextDocumentView(origin=f"models/{m}/probe/dd", name=f"{m} DD (KL)"),
            row_shares=[2, 2, 1], name=m) for m in nets]
        bottom = [rrb.Tabs(*per_model_iters, name="iterations"), rrb.Tabs(*probes, name="cost probe")]
    shares = [2, 1, 1] if bottom else [1]
    return rrb.Blueprint(
        rrb.Vertical(
            rrb.Horizontal(inputs, outputs, column_shares=[1, 2]),
            rrb.Horizontal(*bottom, rrb.Vertical(world, metrics, row_shares=[3, 1]), column_shares=shares),
            row_shares=[1, 1],
        ),
        rrb.TimePanel(timeline=TIMELINE, state="collapsed"),
        collapse_panels=True,
    )


def sweep_blueprint() -> rrb.Blueprint:
    """Layout of a severity sweep: EPE and D1 against the factor."""
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.TimeSeriesView(origin="sweep/epe", name="EPE vs factor (x100)"),
            rrb.TimeSeriesView(origin="sweep/d1", name="D1 % vs factor (x100)"),
        ),
        rrb.TimePanel(timeline=SWEEP_TIMELINE, state="collapsed"),
        collapse_panels=True,
    )

