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
