"""tools/final_eval.py: the once-only real-scene measurement's guards, its `ivf eval` commands and its verdict."""
import json
import sys
from pathlib import Path

import pytest
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tools"))

import final_eval  # noqa: E402
from final_eval import RUNS, eval_command, merged_summary, table, unfinished, verdict, weights_file  # noqa: E402

from ivf.cli import build_parser  # noqa: E402


def fake_weights(folder: Path, steps: dict[str, int]) -> None:
    for run in RUNS:
        path = folder / weights_file(run)
        path.parent.mkdir(parents=True, exist_ok=True)
        torch.save({"meta": {"steps": steps.get(run, 30000)}}, path)


def test_unfinished_names_each_run_whose_weights_are_not_at_the_end_of_the_schedule(tmp_path):
    fake_weights(tmp_path, {"mc": 24098, "igev_sym": 26000})
    assert unfinished(tmp_path, 30000) == ["mc at 24,098", "igev_sym at 26,000"]
    fake_weights(tmp_path, {})
    assert unfinished(tmp_path, 30000) == []


def test_missing_weights_stop_with_a_message_naming_the_file(tmp_path):
    with pytest.raises(SystemExit, match="ivf_small.pt"):
        unfinished(tmp_path, 30000)


def test_the_commands_parse_as_ivf_eval_and_give_each_run_its_own_weights(tmp_path):
    main = eval_command("DATA", ["ivf", "igev", "mc", "mc+a"], tmp_path, tmp_path / "a.json", 2)
    sym = eval_command("DATA", ["igev_sym"], tmp_path, tmp_path / "b.json", 2)
    parser = build_parser("eval")
    a, b = parser.parse_args(main[1:]), parser.parse_args(sym[1:])
    assert a.models == "ivf,igev,mc,mc+a,sgbm" and b.models == "igev"
    assert a.factors == b.factors == "1,2,4,6,8" and a.color == b.color == "gray"
    assert a.iters is None  # each model's own iterations
    assert f"mc+a={tmp_path / 'mca_small.pt'}" in a.checkpoint
    assert b.checkpoint == [f"igev={tmp_path / 'igev_sym' / 'igev_small.pt'}"]


def summary_rows(model: str, epe: list[float], bad2: list[float]) -> list[dict]:
    return [{"model": model, "factor": f, "color": "gray", "epe": e, "median": e / 2, "bad2": b}
            for f, e, b in zip((1.0, 2.0, 4.0), epe, bad2)]


def test_verdict_needs_lower_epe_at_every_k_and_lower_bad2_from_k2():
    sgbm = summary_rows("sgbm", [2.0, 3.0, 5.0], [10.0, 15.0, 30.0])
    met, lines = verdict(summary_rows("ivf", [1.9, 2.9, 4.0], [12.0, 14.0, 20.0]) + sgbm)  # bad-2 worse at k=1
    assert met and len(lines) == 3 and "not part of the goal" in lines[0]
    met, lines = verdict(summary_rows("ivf", [1.9, 2.9, 4.0], [9.0, 16.0, 20.0]) + sgbm)  # bad-2 worse at k=2
    assert not met and lines[1].endswith("NOT met")
    met, _ = verdict(summary_rows("ivf", [2.1, 2.9, 4.0], [9.0, 14.0, 20.0]) + sgbm)  # EPE worse at k=1
    assert not met


def test_igev_sym_rows_are_renamed_and_tabled_beside_the_others(tmp_path):
    (tmp_path / "a.json").write_text(json.dumps({"summary": summary_rows("igev", [2.0, 3.0, 4.0], [1, 2, 3])}))
    (tmp_path / "b.json").write_text(json.dumps({"summary": summary_rows("igev", [5.0, 6.0, 7.0], [4, 5, 6])}))
    rows = merged_summary(tmp_path / "a.json", tmp_path / "b.json")
    text = table(rows, "epe", "mean EPE").splitlines()
    assert text[2] == "| model | k=1 | k=2 | k=4 |"
    assert text[4:] == ["| igev | 2.00 | 3.00 | 4.00 |", "| igev_sym | 5.00 | 6.00 | 7.00 |"]


def test_the_commands_are_kept_beside_the_results(tmp_path):
    path, first = tmp_path / "commands.json", {"real_scenes.json": "ivf eval --data D"}
    final_eval.record_commands(path, first)
    final_eval.record_commands(path, {**first, "b.json": "ivf eval X"})
    assert json.loads(path.read_text()) == {"real_scenes.json": "ivf eval --data D", "b.json": "ivf eval X"}


def test_the_shipped_table_takes_the_budget_rows_only_up_to_each_models_largest_factor(tmp_path):
    from shipped_table import budget_factors, compose

    def row(model, factor, epe):
        return {"model": model, "factor": factor, "color": "gray", "epe": epe, "bad2": 1.0, "median": 0.5}

    plain = [row(m, f, 10.0) for m in ("ivf", "mc", "sgbm") for f in (1.0, 4.0, 8.0)]
    budget = [row(m, f, 1.0) for m in ("ivf", "mc") for f in (1.0, 4.0, 8.0)]
    rows, sources = compose(plain, budget, {"ivf": 4.0, "mc": 0.0})
    epe = {(r["model"], r["factor"]): r["epe"] for r in rows}
    assert epe == {("ivf", 1.0): 1.0, ("ivf", 4.0): 1.0, ("ivf", 8.0): 10.0,  # K = 4: plain above it
                   ("mc", 1.0): 1.0, ("mc", 4.0): 1.0, ("mc", 8.0): 1.0,  # K = 0: every k
                   ("sgbm", 1.0): 10.0, ("sgbm", 4.0): 10.0, ("sgbm", 8.0): 10.0}
    assert sources[0] == "ivf: k=1 budget, k=4 budget, k=8 plain"
    for name, cfg in (("plain", {"input_scale": 1.0}), ("budget", {"input_scale": 1.25, "scale_budget_px": 96.0,
                                                                    "scale_max_factor": 4.0})):
        torch.save({"config": cfg, "state_dict": {}}, tmp_path / f"{name}.pt")
    assert budget_factors(tmp_path / "plain.pt") is None and budget_factors(tmp_path / "budget.pt") == (96.0, 4.0)
