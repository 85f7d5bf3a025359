"""App responsiveness on the demo pair: per model, time from pressing Run to the first streamed frame and to
completion, through the pipeline the page calls (app.run.run_stream: Rerun .rrd, files and gallery PNGs included).

usage: .venv/bin/python benchmarks/app_latency.py [--models sgbm,ivf,igev,mc,mc+a] [--sample NAME]
           [--factor 4] [--color gray] [--iters 16] [--threads 2] [--no-cases] [--json OUT]

Per model one fresh run (empty result cache; the model is built beforehand, its build time is its own column):
  first frame   first update that carries a disparity on the page (a network's first iteration)
  own first     first update with this model's own disparity (SGBM: its result; networks: iteration 1)
  disparity     this model's final disparity is on the page (model_done)
  complete      the run is finished (includes the probe's extra cost-volume passes unless --no-cases)
then the same run again (shown again: the same pair and settings answer with that run), a new run whose
models all come from the result cache (the same settings with the probe's cost cases toggled: a new recording,
files and gallery), and one pixel click (probe) on the run.
"""
from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def measure(session, pair, settings, name: str) -> dict:
    from app.run import run_stream

    t0 = time.perf_counter()
    out = {"model": name, "first_frame_s": None, "own_first_s": None, "disparity_s": None}
    final = None
    for u in run_stream(session, pair, settings):
        t = time.perf_counter() - t0
        if out["first_frame_s"] is None and u.gallery:
            out["first_frame_s"] = t
        if out["own_first_s"] is None and u.model == name and (u.stage == "iteration" or u.stage == "model_done"):
            out["own_first_s"] = t
        if u.stage == "model_done" and u.model == name:
            out["disparity_s"] = t
        final = u
    out["complete_s"] = time.perf_counter() - t0
    out["forward_s"] = next(r["seconds"] for r in final.metrics if r["model"] == name)
    out["run_id"] = final.run_id
    return out


def model_row(session, pair, name: str, args) -> dict:
    """One model's row: a fresh run, the same run again, a new run from the cache, a pixel click."""
    from app import run as app_run
    from app.probe import probe_run
    from app.session import RunSettings

    h, w = pair.left.shape[:2]
    t = time.perf_counter()
    try:
        _, label = session.model(name, phase2_start=7 if name == "ivf" else None)
    except Exception as exc:  # report and go on
        return {"model": name, "error": str(exc)[:120]}
    build_s = time.perf_counter() - t
    settings = RunSettings(models=(name,), factor=args.factor, color=args.color, iters=args.iters,
                           phase2_start=7 if name == "ivf" else None, probe_cases=not args.no_cases)
    session.cache.clear()
    row = measure(session, pair, settings, name)
    row.update(build_s=build_s, weights=label)
    t = time.perf_counter()
    list(app_run.run_stream(session, pair, settings))
    row["cached_rerun_s"] = time.perf_counter() - t
    t = time.perf_counter()
    list(app_run.run_stream(session, pair, replace(settings, probe_cases=not settings.probe_cases)))
    row["cached_models_s"] = time.perf_counter() - t
    t = time.perf_counter()
    probe_run(session, row["run_id"], w // 3, h // 3)
    row["probe_click_s"] = time.perf_counter() - t
    return row


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--models", default="sgbm,ivf,igev,mc,mc+a")
    ap.add_argument("--sample", default=None, help="bundled pair (default: the demo pair)")
    ap.add_argument("--factor", type=float, default=4.0)
    ap.add_argument("--color", default="gray")
    ap.add_argument("--iters", type=int, default=16)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--no-cases", action="store_true", help="skip the probe's ideal/asym/degraded volumes")
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args(argv)

    import torch

    torch.set_num_threads(args.threads)
    from app import loading, samples
    from app import run as app_run
    from app.session import Session

    app_run.STREAM_EVERY_S = 0.0  # report the true first iteration, not a throttled one
    found = samples.discover()
    sample = samples.by_name(found, args.sample) if args.sample else samples.default_sample(found)
    if sample is None:
        print("no bundled pairs in assets/samples", file=sys.stderr)
        return 2
    pair = loading.load_sample_pair(sample)
    h, w = pair.left.shape[:2]
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        session = Session(tmp)
        session.model("sgbm")
        for name in args.models.split(","):
            rows.append(model_row(session, pair, name, args))
            print(f"  {name}: done", file=sys.stderr)

    print(f"\napp latency on {sample.name} ({w}x{h}), right view k={args.factor:g} {args.color}, "
          f"{args.iters} iterations, {args.threads} threads, cost cases {'off' if args.no_cases else 'on'}")
    cols = ["model", "build_s", "first_frame_s", "own_first_s", "disparity_s", "complete_s", "forward_s",
            "cached_rerun_s", "cached_models_s", "probe_click_s"]
    print("| " + " | ".join(cols) + " |")
    print("|" + "---|" * len(cols))
    for r in rows:
        if "error" in r:
            print(f"| {r['model']} | n/a ({r['error']}) |")
            continue
        print("| " + " | ".join(r["model"] if c == "model" else f"{r[c]:.2f}" for c in cols) + " |")
    labels = {r["model"]: r.get("weights", "") for r in rows if "weights" in r}
    print("weights: " + "; ".join(f"{k}: {v}" for k, v in labels.items()))
    if args.json:
        args.json.write_text(json.dumps({"sample": sample.name, "size": [w, h], "factor": args.factor,
                                         "color": args.color, "iters": args.iters, "threads": args.threads,
                                         "rows": rows}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
