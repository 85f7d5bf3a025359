"""tools/reproduce_tables.py: each distinct network of Tables 4-6 is trained once."""
from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tools"))
import reproduce_tables as rt  # noqa: E402


def test_the_default_rows_share_one_run_and_the_others_do_not():
    folders = rt.run_folders(Path("RUNS"), ["table4", "table5", "table6"])
    assert len(folders) == 13
    default = Path("RUNS/reproduce/default")
    assert folders["table4/ivf"] == folders["table5/k3"] == folders["table6/f5"] == default
    others = [f for key, f in folders.items() if key not in ("table4/ivf", "table5/k3", "table6/f5")]
    assert len(set(others)) == len(others) == 10 and default not in others


def test_the_shared_run_does_not_depend_on_which_tables_are_asked_for():
    assert rt.run_folders(Path("RUNS"), ["table6"])["table6/f5"] == Path("RUNS/reproduce/default")
    assert rt.run_folders(Path("RUNS"), ["table6"])["table6/f4"] == Path("RUNS/reproduce/table6/f4")


def test_the_report_reads_the_scores_kept_in_the_repo_not_the_run_folders(tmp_path):
    import json

    root = tmp_path / "RUNS"  # no run folders at all: a new machine
    kept = rt.results_dir(tmp_path / "results", root, root / "reproduce" / "default", 1000)
    kept.mkdir(parents=True)
    (kept / "score_synth48.json").write_text(json.dumps({"summary": [{"epe": 3.456, "d1": 21.0}]}))
    text = rt.report(root, tmp_path / "results", ["table4", "table6"], 1000)
    rows = {line.split(" | ")[0]: line for line in text.splitlines() if line.startswith("| ")}
    assert "| 1000/1000 | 3.46 / 21.0 | – |" in rows["| I_L' for f^cor, I_L for f^cat *"]
    assert "| 1000/1000 | 3.46 / 21.0 |" in rows["| 5: both directions, two phases *"]
    assert "| 0/1000 | – |" in rows["| 1: no fusion"]


def test_the_seed_rows_train_the_default_network_from_their_own_seed():
    folders = rt.run_folders(Path("RUNS"), ["table4", "seeds"])
    assert folders["seeds/s0"] == folders["table4/ivf"] == Path("RUNS/reproduce/default")
    assert folders["seeds/s1"] == Path("RUNS/reproduce/seeds/s1") != folders["seeds/s2"]
    assert rt.run_args("seeds", "s2") == rt.run_args("table4", "ivf")[:2] + rt.run_args("seeds", "s2")[2:]
    recipe = rt.recipe(1000, rt.seed_of("seeds/s2"))
    assert recipe[recipe.index("--seed") + 1] == "2" and rt.seed_of("table5/k1") == 0


def test_the_seed_table_reports_the_spread_of_its_scored_runs(tmp_path):
    import json

    root = tmp_path / "RUNS"
    for row, epe in (("default", 7.08), ("seeds/s1", 7.31), ("seeds/s2", 6.95)):
        kept = rt.results_dir(tmp_path / "results", root, root / "reproduce" / row, 1000)
        kept.mkdir(parents=True)
        (kept / "score_synth48.json").write_text(json.dumps({"summary": [{"epe": epe, "d1": 30.0}]}))
    text = rt.report(root, tmp_path / "results", ["seeds"], 1000)
    spread = next(line for line in text.splitlines() if line.startswith("| spread"))
    assert "| 0.36 px over 3 seeds | – | – |" in spread
