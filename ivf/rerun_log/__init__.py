"""All Rerun logging of the project: viewer servers, one recording per run, the entity tree, the blueprint.

This is the only package that imports `rerun` (DESIGN §8, STYLE). Callers hand it numpy arrays, the
`IterationRecord`s of a `Prediction` trace and `CostCurve`s; it never computes science itself.

Entity tree of a run (one global `iteration` sequence timeline; everything else is static):

    inputs/left, inputs/right (as given), inputs/right_up (I_R↑), inputs/left_degraded (I_L')
    inputs/left/probe                                   Points2D: the probed pixel
    world/camera/<m>/disparity, .../error, .../confidence   DepthImage (disparity px, |d - gt| px, [0, 1])
                                                        under the left camera's pinhole (gt: the GT map)
    models/<m>/iterations/<branch>/phase<p>/disparity   DepthImage per iteration (branch gru2_cat / gru1_cor)
    models/<m>/iterations/refiner/disparity             DepthImage per step of a sub-pixel refiner (config
                                                        `refine`), on the iterations after the GRUs' last
    models/<m>/iterations/peaks/phase<p>/k<j>           DepthImage of the j-th multi-peak centre (px, 1/s)
    models/<m>/iterations/radius, .../phase             Scalars per iteration
    models/<m>/iterations/negative/<branch>             Scalars: % of pixels estimated below 0 px (drawn as
                                                        "no data" in the maps: shown, not clamped)
    models/<m>/iterations/epe/<branch>                  Scalars per iteration (when GT exists)
    models/<m>/probe/<volume>/<case>                    BarChart over real disparity values
                                                        (cor|cat; ideal|asym|degraded)
    models/<m>/probe/dd                                 TextDocument: KL(case ‖ ideal) per volume
    world/camera (+ /image)                             Pinhole of the left camera with the left image
                                                        (the 3D view leaves the per-pixel maps out)
    world/<m>/points, world/gt/points                   Points3D coloured by the left image
    metrics                                             TextDocument (markdown table)

A severity sweep is its own recording (`SweepLog`) on a `factor_x100` timeline, so the run's views keep the
single `iteration` timeline (two sequence timelines in one recording hide each other's views in 0.41).
"""

from ivf.evaluation.distortion import CASES
from ivf.rerun_log.layout import SWEEP_TIMELINE, TIMELINE, iteration_path, map_path, model_entity, run_blueprint
from ivf.rerun_log.recording import RunLog, SweepLog, release_dropped_recordings, set_sinks_with_blueprint
from ivf.rerun_log.viewer import (
    ViewerHub,
    check_viewer_url,
    free_port,
    spawn_native_viewer,
    start_viewer_hub,
    viewer_reachable,
)

__all__ = [
    "CASES", "SWEEP_TIMELINE", "TIMELINE", "RunLog", "SweepLog", "ViewerHub", "check_viewer_url", "free_port",
    "iteration_path", "map_path", "model_entity", "release_dropped_recordings", "run_blueprint",
    "set_sinks_with_blueprint", "spawn_native_viewer", "start_viewer_hub", "viewer_reachable",
]
