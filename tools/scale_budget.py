"""The rule of docs/results/scale_budget/RULE.md: a test-time scale of 1.25 only where the pair's disparities leave
room, decided on the two held-out synthetic sets of docs/results/test_scale.

    .venv/bin/python tools/scale_budget.py --root RUNS [--check] [--report]

Policy P_T: run the network at S = 0.5, p = the 99th percentile of that disparity (pair px); S = 1.25 where
1.25·p <= T, else 1. `--root` computes p for every network × scene × k (into coarse_p99.json; resumable: cells
already there are kept); `--check` first reruns two scene-cells at S = 1 and 1.25 and compares their EPE with the
committed per-scene results, which the policy's scores are read from; `--report` prints the table and the verdict
from the committed files only. `--ship DIR` writes each adopted policy (input_scale 1.25, scale_budget_px T*) into
DIR's checkpoints' stored config (`ivf.models.checkpoint.set_test_time`: weights unchanged) and notes it in their
model cards.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO / "tools"))
import test_scale  # noqa: E402

FACTORS, MIN_GAIN, SETS, score_file = test_scale.FACTORS, test_scale.MIN_GAIN, test_scale.SETS, test_scale.score_file
SCALE_RESULTS = test_scale.RESULTS

RESULTS = REPO / "docs" / "results" / "scale_budget"
COARSE = 0.5
UP = 1.25
BUDGETS = (48.0, 64.0, 96.0, 128.0)
NETWORKS = ("ivf", "igev", "mc", "mc+a")
P99_FILE = "coarse_p99.json"


def cell_key(scene: str, factor: float) -> str:
    return f"{scene}|k={factor:g}"


def load_p99(results: Path = RESULTS) -> dict:
    path = results / P99_FILE
    return json.loads(path.read_text()) if path.exists() else {}


def coarse_p99(root: Path, networks=NETWORKS, results: Path = RESULTS, threads: int = 2, factors=FACTORS) -> dict:
    """p for every set × network × scene × k missing from coarse_p99.json (written after each scene)."""
    import torch

    from ivf.evaluation.evaluate import build_models, degraded_right, list_scenes, predict_disparity

    torch.set_num_threads(threads)
    data = load_p99(results)
    models, _ = build_models(list(networks), settings=[f"input_scale={COARSE}", "scale_budget_px=0"])
    results.mkdir(parents=True, exist_ok=True)
    for name in SETS:
        for ref in list_scenes(root / name):
            todo = [(m, f) for m in networks for f in factors
                    if cell_key(ref.name, f) not in data.get(name, {}).get(m, {})]
            if not todo:
                continue
            scene = ref.load()
            for m, f in todo:
                right = degraded_right(scene.right, f, "gray")
                disp, _, _ = predict_disparity(models[m], scene.left, right)
                data.setdefault(name, {}).setdefault(m, {})[cell_key(ref.name, f)] = float(np.percentile(disp, 99))
            tmp = results / (P99_FILE + ".tmp")
            tmp.write_text(json.dumps(data, indent=1, sort_keys=True))
            tmp.replace(results / P99_FILE)
            print(f"{name}/{ref.name}: {len(todo)} cells", flush=True)
    return data


def per_scene(name: str, scale: float, results: Path = SCALE_RESULTS) -> dict[tuple[str, str], dict]:
    """{(model, cell key): result row} of a committed test_scale JSON (grey rows)."""
    rows = json.loads(score_file(name, scale, results).read_text())["results"]
    return {(r["model"], cell_key(r["scene"], r["factor"])): r for r in rows if r["color"] == "gray"}


def policy_cells(p99: dict, budget: float | None, scale_results: Path = SCALE_RESULTS
                 ) -> dict[str, dict[str, dict[str, float]]]:
    """{network: {cell "set k=..": {"epe", "bad2", "median", "up": share of scenes enlarged}}}; budget None = S = 1."""
    out: dict[str, dict[str, dict[str, float]]] = {}
    for name in SETS:
        at1, up = per_scene(name, 1.0, scale_results), per_scene(name, UP, scale_results)
        for m in NETWORKS:
            for f in FACTORS:
                keys = sorted(k for (mm, k) in at1 if mm == m and k.endswith(f"|k={f:g}"))
                chosen, n_up = [], 0
                for k in keys:
                    enlarge = budget is not None and UP * p99[name][m][k] <= budget
                    n_up += enlarge
                    chosen.append((up if enlarge else at1)[(m, k)])
                out.setdefault(m, {})[f"{name} k={f:g}"] = {
                    "epe": float(np.mean([r["epe"] for r in chosen])),
                    "bad2": float(np.mean([r["bad2"] for r in chosen])),
                    "median": float(np.mean([r["median"] for r in chosen])),
                    "up": n_up / len(keys)}
    return out


def mean_of_cells(cells: dict[str, dict[str, float]], key: str) -> float:
    return float(np.mean([c[key] for c in cells.values()]))


def verdict(p99: dict, scale_results: Path = SCALE_RESULTS) -> dict[str, dict]:
    """Per network: the S = 1 and every P_T mean-of-four (epe, bad2, median, up), T*, and whether P_T* is adopted."""
    base = policy_cells(p99, None, scale_results)
    by_t = {t: policy_cells(p99, t, scale_results) for t in BUDGETS}
    out = {}
    for m in NETWORKS:
        rows = {"S=1": {k: mean_of_cells(base[m], k) for k in ("epe", "bad2", "median", "up")}}
        for t in BUDGETS:
            rows[f"T={t:g}"] = {k: mean_of_cells(by_t[t][m], k) for k in ("epe", "bad2", "median", "up")}
        best = min(BUDGETS, key=lambda t: rows[f"T={t:g}"]["epe"])
        b, s1 = rows[f"T={best:g}"], rows["S=1"]
        adopt = b["epe"] <= s1["epe"] - MIN_GAIN and b["bad2"] <= s1["bad2"]
        out[m] = {"rows": rows, "best": best, "adopt": adopt}
    return out


def report(p99: dict, scale_results: Path = SCALE_RESULTS) -> str:
    v = verdict(p99, scale_results)
    cols = ["S=1"] + [f"T={t:g}" for t in BUDGETS]
    lines = ["mean of four cells: EPE px / bad-2 % / median px / share enlarged",
             "| network | " + " | ".join(cols) + " | verdict |", "|---" * (len(cols) + 2) + "|"]
    for m, r in v.items():
        cells = [" / ".join([f"{r['rows'][c]['epe']:.3f}", f"{r['rows'][c]['bad2']:.2f}",
                             f"{r['rows'][c]['median']:.3f}", f"{r['rows'][c]['up']:.2f}"]) for c in cols]
        say = f"adopts T = {r['best']:g}" if r["adopt"] else f"keeps S = 1 (best T = {r['best']:g})"
        lines.append(f"| {m} | " + " | ".join(cells) + f" | {say} |")
    return "\n".join(lines)


def check(root: Path, scale_results: Path = SCALE_RESULTS) -> list[str]:
    """Rerun ivf on the first two plain scenes at k = 1, S = 1 and 1.25; their EPE against the committed rows."""
    from ivf.evaluation.evaluate import build_models, degraded_right, list_scenes, predict_disparity, score

    name = next(iter(SETS))
    lines, bad = [], 0
    for s in (1.0, UP):
        models, _ = build_models(["ivf"], settings=[f"input_scale={s:g}", "scale_budget_px=0"])
        rows = per_scene(name, s, scale_results)
        for ref in list_scenes(root / name)[:2]:
            scene = ref.load()
            disp, _, _ = predict_disparity(models["ivf"], scene.left, degraded_right(scene.right, 1.0, "gray"))
            epe = score(disp, np.asarray(scene.disp, np.float32))["epe"]
            ref_epe = rows[("ivf", cell_key(ref.name, 1.0))]["epe"]
            bad += abs(epe - ref_epe) > 1e-3
            lines.append(f"{ref.name} S={s:g}: {epe:.4f} now, {ref_epe:.4f} committed")
    if bad:
        raise SystemExit("scale_budget: the committed per-scene results do not reproduce:\n" + "\n".join(lines))
    return lines


K_FACTORS = (4.0, 6.0, 8.0)  # RULE_K.md: the factors beyond k = 1, 2
K_CHOICES = (2.0, 4.0, 6.0, 8.0)


def k_file(name: str, scale: float, results: Path = RESULTS) -> Path:
    return results / f"{name}_s{scale:g}_k468.json"


def run_k_evals(root: Path, networks, results: Path = RESULTS) -> None:
    """`ivf eval` of the networks at S = 1 and 1.25 (no budget), k = 4, 6, 8, on both sets, unless written."""
    import subprocess

    for name in SETS:
        for scale in (1.0, UP):
            out = k_file(name, scale, results)
            if out.exists():
                continue
            tmp = out.with_suffix(".json.tmp")
            cmd = [sys.executable, "-m", "ivf.cli", "eval", "--data", str(root / name), "--models", ",".join(networks),
                   "--set", f"input_scale={scale:g}", "--set", "scale_budget_px=0",
                   "--factors", ",".join(f"{f:g}" for f in K_FACTORS), "--color", "gray", "--threads", "2",
                   "--no-progress", "--json", str(tmp)]
            print(" ".join(cmd[1:]), flush=True)
            subprocess.run(cmd, check=True, cwd=REPO)
            compact(tmp)
            tmp.replace(out)


PER_SCENE_CURVES = ("sparsification", "oracle")  # 10-point curves per row: not needed for the verdict, 2/3 of the size


def compact(path: Path) -> None:
    """Drop the per-scene confidence curves from an `ivf eval --json` file (its summary keeps the mean AUSE)."""
    data = json.loads(path.read_text())
    for row in data["results"]:
        for key in PER_SCENE_CURVES:
            row.pop(key, None)
    path.write_text(json.dumps(data, indent=1, allow_nan=False) + "\n")


def rows_of(path: Path) -> dict[tuple[str, str], dict]:
    """{(model, cell key): result row} of an `ivf eval --json` file (grey rows)."""
    rows = json.loads(path.read_text())["results"]
    return {(r["model"], cell_key(r["scene"], r["factor"])): r for r in rows if r["color"] == "gray"}


def k_verdict(p99: dict, adopted: dict[str, float], results: Path = RESULTS) -> dict[str, dict]:
    """Per adopting network {name: T*}: S = 1's and the policy's mean EPE (two sets) at each k of K_FACTORS, and
    K (RULE_K.md). Empty when the k = 4, 6, 8 results are not there."""
    if not all(k_file(n, s, results).exists() for n in SETS for s in (1.0, UP)):
        return {}
    rows = {(n, s): rows_of(k_file(n, s, results)) for n in SETS for s in (1.0, UP)}
    out = {}
    for m, budget in adopted.items():
        by_k = {}
        for f in K_FACTORS:
            s1, pol = [], []
            for n in SETS:
                keys = sorted(k for (mm, k) in rows[(n, 1.0)] if mm == m and k.endswith(f"|k={f:g}"))
                s1.append(np.mean([rows[(n, 1.0)][(m, k)]["epe"] for k in keys]))
                pol.append(np.mean([rows[(n, UP if UP * p99[n][m][k] <= budget else 1.0)][(m, k)]["epe"]
                                    for k in keys]))
            by_k[f] = {"S=1": float(np.mean(s1)), "policy": float(np.mean(pol))}
        top = 2.0
        for f in K_FACTORS:
            if by_k[f]["policy"] > by_k[f]["S=1"]:
                break
            top = f
        out[m] = {"by_k": by_k, "K": top}
    return out


def k_report(kv: dict) -> str:
    lines = ["mean EPE over the two sets (px): S = 1 / the budgeted policy",
             "| network | " + " | ".join(f"k={f:g}" for f in K_FACTORS) + " | K |", "|---" * (len(K_FACTORS) + 2) + "|"]
    for m, r in kv.items():
        cells = [f"{r['by_k'][f]['S=1']:.3f} / {r['by_k'][f]['policy']:.3f}" for f in K_FACTORS]
        lines.append(f"| {m} | " + " | ".join(cells) + f" | {r['K']:g} |")
    return "\n".join(lines)


CARD_NOTE = """
## Test-time scale (set {date} by tools/scale_budget.py, docs/results/scale_budget/RULE.md)

This file's stored config runs the network at `input_scale` {up:g} within a `scale_budget_px` of {t:g}: a coarse
pass at half size estimates the pair's 99th-percentile disparity p, and the pair is enlarged by {up:g} only where
{up:g}·p <= {t:g} px, else it runs at its own size. Adopted on the held-out synthetic sets (mean of four EPE cells
{epe:.3f} px against {epe1:.3f} at S = 1; bad-2 {bad2:.2f} against {bad21:.2f} %).{k_text} The weights are unchanged;
the tables above were measured at S = 1 (`--set input_scale=1` reproduces them); the shipped configuration's
real-scene tables are README "The finished networks on the shared scenes" (`python tools/shipped_table.py`).
"""
K_TEXT = (" It applies only where the right view is at most {k:g} times narrower than the left (`scale_max_factor`,"
          " docs/results/scale_budget/RULE_K.md); above that the pair runs at its own size.")


def ship(dest: Path, p99: dict, date: str, scale_results: Path = SCALE_RESULTS, results: Path = RESULTS) -> list[str]:
    """Write the adopted policies into dest's checkpoints and cards; the names of the networks changed."""
    from ivf.models import checkpoint_stem
    from ivf.models.checkpoint import set_test_time

    changed = []
    v = verdict(p99, scale_results)
    kv = k_verdict(p99, {m: r["best"] for m, r in v.items() if r["adopt"]}, results)
    for m, r in v.items():
        if not r["adopt"]:
            continue
        stem = f"{checkpoint_stem(m)}_small"
        extra = {"scale_max_factor": kv[m]["K"]} if m in kv else {}
        set_test_time(dest / f"{stem}.pt", input_scale=UP, scale_budget_px=r["best"], **extra,
                      reason="tools/scale_budget.py (docs/results/scale_budget/RULE.md, RULE_K.md)")
        b, s1 = r["rows"][f"T={r['best']:g}"], r["rows"]["S=1"]
        card = dest / f"{stem}.md"
        text = card.read_text() if card.exists() else ""
        text = text.split("\n## Test-time scale")[0]  # a note written before is replaced
        k_text = K_TEXT.format(k=kv[m]["K"]) if m in kv else ""
        card.write_text(text.rstrip("\n") + "\n" + CARD_NOTE.format(date=date, up=UP, t=r["best"], epe=b["epe"],
                        epe1=s1["epe"], bad2=b["bad2"], bad21=s1["bad2"], k_text=k_text))
        changed.append(m)
    return changed


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--root", type=Path, help="RUNS: holds the 470x608 held-out sets (tools/test_scale.py)")
    ap.add_argument("--check", action="store_true", help="first check that committed results reproduce")
    ap.add_argument("--report", action="store_true", help="print the table and verdict from committed files")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--ship", type=Path, metavar="DIR", help="write the adopted policies into DIR's checkpoints")
    ap.add_argument("--k-cover", action="store_true",
                    help="RULE_K.md: also evaluate k = 4, 6, 8 (with --root) and report the largest factor K")
    args = ap.parse_args(argv)
    if not args.report and args.root is None:
        ap.error("give --root RUNS (or --report)")
    if args.root is not None:
        if args.check:
            print("\n".join(check(args.root)))
        coarse_p99(args.root, threads=args.threads)
        if args.k_cover:
            adopters = [m for m, r in verdict(load_p99()).items() if r["adopt"]]
            run_k_evals(args.root, adopters)
            coarse_p99(args.root, adopters, threads=args.threads, factors=K_FACTORS)
    p99 = load_p99()
    if not p99:
        raise SystemExit(f"scale_budget: no {RESULTS / P99_FILE}; run with --root RUNS first")
    print(report(p99))
    if args.k_cover:
        v = verdict(p99)
        print(k_report(k_verdict(p99, {m: r["best"] for m, r in v.items() if r["adopt"]})))
    if args.ship is not None:
        import datetime

        changed = ship(args.ship, p99, datetime.date.today().isoformat())
        print(f"scale_budget: {', '.join(changed) or 'no network'} set in {args.ship}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
