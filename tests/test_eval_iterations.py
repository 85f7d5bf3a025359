"""ivf.evaluation.iterations and `ivf eval --per-iteration`: per-iteration EPE and slope per branch, their means
over scenes, the JSON and the table."""
from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from ivf.evaluation import evaluate as ev
from ivf.evaluation.iterations import IterationScorer, format_iteration_table, summarize_iterations
from ivf.io import Scene
from ivf.prediction import IterationRecord, Prediction

H, W = 24, 32
GT = np.tile(4 + 2.0 * np.arange(W, dtype=np.float32), (H, 1))  # 4 … 66 px, exact in float32


def _t(a: np.ndarray) -> torch.Tensor:
    return torch.from_numpy(np.ascontiguousarray(a, np.float32))[None, None]  # 1,1,H,W


class Refiner(torch.nn.Module):
    """Stand-in network: GRU2 starts at half the disparity range's spread around its middle and reaches the GT
    over `iters` iterations (slope 0.5 -> 1); GRU1 is off by a constant 2 px throughout (slope 1)."""

    default_iters = 4

    def forward(self, left, right, *, iters, trace=False, left_degraded=None, on_iteration=None):
        mid = float(np.mean(GT))
        for i in range(1, iters + 1):
            s = 0.5 + 0.5 * i / iters
            if on_iteration is not None:
                on_iteration(IterationRecord(iteration=i, phase=1, disp_cat=_t(mid + s * (GT - mid)),
                                             disp_cor=_t(GT + 2.0)))
        return Prediction(disparity=_t(GT))


def iteration_scores(records, gt):
    scorer = IterationScorer(gt)
    for record in records:
        scorer(record)
    return scorer.scores


def test_iteration_scores_per_branch_hand_computed():
    records = [IterationRecord(iteration=1, phase=0, disp_cat=_t(GT + 1.0)),
               IterationRecord(iteration=2, phase=0, disp_cat=_t(0.5 * GT + 10.0))]
    scores = iteration_scores(records, GT)
    assert set(scores) == {"cat"}  # the records carry no GRU1 disparity
    assert scores["cat"]["epe"][0] == pytest.approx(1.0)
    assert scores["cat"]["epe"][1] == pytest.approx(float(np.abs(0.5 * GT + 10.0 - GT).mean()))
    assert scores["cat"]["slope"] == pytest.approx([1.0, 0.5])
    assert iteration_scores([], GT) == {}
    unknown = iteration_scores(records, np.full_like(GT, np.nan))
    assert unknown["cat"]["epe"] == [None, None]


def test_summary_is_the_mean_over_scenes_iteration_by_iteration():
    rows = [{"iterations": {"cat": {"epe": [2.0, 1.0], "slope": [0.5, 0.9]}}},
            {"iterations": {"cat": {"epe": [4.0, 3.0], "slope": [None, 0.7]}}},
            {"iterations": {}}]  # SGBM-like: no entry
    out = summarize_iterations(rows)
    assert out["cat"]["epe"] == pytest.approx([3.0, 2.0])
    assert out["cat"]["slope"] == pytest.approx([0.5, 0.8])  # None left out of its iteration's mean only
    assert summarize_iterations([{"epe": 1.0}, {"iterations": {}}]) is None


def test_eval_per_iteration_rows_summary_json_and_table(tmp_path):
    scene = Scene(name="s", left=np.zeros((H, W, 3), np.uint8), right=np.zeros((H, W, 3), np.uint8), disp=GT)
    config = ev.EvalConfig(models=("ref",), factors=(1.0,), colors=("rgb",), per_iteration=True)
    rows = list(ev.run_evaluation({"ref": Refiner()}, [ev.SceneRef("s", lambda: scene)], config, progress=False))
    cat, cor = rows[0]["iterations"]["cat"], rows[0]["iterations"]["cor"]
    assert len(cat["epe"]) == 4 and cat["epe"][-1] == pytest.approx(0.0, abs=1e-5)
    assert cat["epe"] == sorted(cat["epe"], reverse=True)  # refinement lowers the error step by step
    assert cat["slope"] == pytest.approx([0.625, 0.75, 0.875, 1.0])
    assert cor["epe"] == pytest.approx([2.0] * 4) and cor["slope"] == pytest.approx([1.0] * 4)
    summary = ev.summarize(rows)
    assert summary[0]["iterations"]["cat"]["slope"] == pytest.approx(cat["slope"])
    doc = json.loads(ev.write_json(tmp_path / "e.json", rows, summary).read_text())
    assert doc["results"][0]["iterations"]["cor"]["epe"] == pytest.approx([2.0] * 4)
    assert "iterations" in doc["summary"][0]
    table = format_iteration_table(summary, "slope")
    assert "ref cat k=1 rgb: 0.625 0.750 0.875 1.000   last − first +0.375" in table
    assert format_iteration_table([{"model": "sgbm", "factor": 1.0, "color": "rgb"}]) == ""
    with pytest.raises(ValueError, match="key must be one of"):
        format_iteration_table(summary, "d1")


def test_without_the_option_nothing_changes():
    scene = Scene(name="s", left=np.zeros((H, W, 3), np.uint8), right=np.zeros((H, W, 3), np.uint8), disp=GT)
    config = ev.EvalConfig(models=("ref",), factors=(1.0,), colors=("rgb",))
    rows = list(ev.run_evaluation({"ref": Refiner()}, [ev.SceneRef("s", lambda: scene)], config, progress=False))
    assert "iterations" not in rows[0] and "iterations" not in ev.summarize(rows)[0]


def test_cli_per_iteration_with_a_real_network_and_sgbm(tmp_path, capsys):
    from ivf.cli import main
    from ivf.io import save_scene

    rng = np.random.default_rng(0)
    wide = rng.integers(0, 256, (48, 64 + 6, 3)).astype(np.uint8)
    save_scene(tmp_path / "data" / "p", Scene(name="p", left=wide[:, :64].copy(), right=wide[:, 6:].copy(),
                                              disp=np.full((48, 64), 6.0, np.float32)))
    out = tmp_path / "e.json"
    assert main(["eval", "--data", str(tmp_path / "data"), "--models", "igev,sgbm", "--factors", "1", "--iters", "3",
                 "--per-iteration", "--json", str(out), "--no-progress"]) == 0
    printed = capsys.readouterr().out
    assert "after each refinement iteration" in printed and "igev cat k=1 gray:" in printed
    doc = json.loads(out.read_text())
    igev, sgbm = doc["results"]
    assert len(igev["iterations"]["cat"]["epe"]) == 3 and set(igev["iterations"]) == {"cat"}
    assert igev["iterations"]["cat"]["epe"][-1] == pytest.approx(igev["epe"], rel=1e-4)  # the last is the output
    assert sgbm["iterations"] == {}


def test_the_scorer_keeps_numbers_only_and_drops_a_branch_some_record_lacks():
    scorer = IterationScorer(GT)
    scorer(IterationRecord(iteration=1, phase=1, disp_cat=_t(GT + 1.0), disp_cor=_t(GT)))
    scorer(IterationRecord(iteration=2, phase=1, disp_cat=_t(GT)))  # no GRU1 map this time
    scorer(IterationRecord(iteration=3, phase=1, disp_cat=_t(GT), disp_cor=_t(GT)))
    assert set(scorer.scores) == {"cat"} and scorer.scores["cat"]["epe"] == pytest.approx([1.0, 0.0, 0.0])
    assert all(isinstance(v, float) for v in scorer.scores["cat"]["slope"])


def test_refiner_steps_are_their_own_branch_and_compared_with_the_last_gru_iteration():
    records = [IterationRecord(iteration=1, phase=1, disp_cat=_t(GT + 2.0), disp_cor=_t(GT + 3.0)),
               IterationRecord(iteration=2, phase=2, disp_cat=_t(GT + 1.0), disp_cor=_t(GT + 3.0)),
               IterationRecord(iteration=3, phase=0, disp_ref=_t(GT + 0.5)),
               IterationRecord(iteration=4, phase=0, disp_ref=_t(GT + 0.25))]
    scores = iteration_scores(records, GT)  # the refiner's records lack the GRU maps: no branch is dropped
    assert set(scores) == {"cat", "cor", "ref"}
    assert scores["cat"]["epe"] == pytest.approx([2.0, 1.0]) and scores["cor"]["epe"] == pytest.approx([3.0, 3.0])
    assert scores["ref"]["epe"] == pytest.approx([0.5, 0.25])
    table = format_iteration_table([{"model": "ivf", "factor": 1.0, "color": "gray", "iterations": scores}])
    ref_line = next(line for line in table.splitlines() if " ref " in line)
    assert ref_line.endswith("last − last GRU iteration -0.750")  # 0.25 against GRU2's 1.0
