"""tools/ship_checkpoints.py: committed cards name no machine path and say what a run was trained on."""
from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tools"))
import ship_checkpoints as ship  # noqa: E402


def test_data_specs_lose_the_machine_path():
    assert ship.portable_data("corpus:/some/machine/runs/corpus_235x304") == "corpus:RUNS/corpus_235x304"
    assert ship.portable_data("synthetic") == "synthetic"
    assert ship.portable_data("corpus:RUNS/corpus_235x304") == "corpus:RUNS/corpus_235x304"


def test_init_weights_lose_the_machine_path_in_file_and_card():
    inside = str(ship.ROOT / "assets" / "checkpoints" / "ivf_small.pt")
    assert ship.portable_init(f"{inside},/some/machine/igev.pth") == "assets/checkpoints/ivf_small.pt,igev.pth"
    assert ship.portable_init(None) is None
    row = ship.init_lines({"init": inside, "commit": "0123456789abcdef"})
    assert len(row) == 1 and "`--init assets/checkpoints/ivf_small.pt` as of commit 0123456789" in row[0]
    assert ship.init_lines({}) == []


def test_a_milestone_card_of_a_symmetric_run():
    meta = {"data": "synthetic", "steps": 2000, "schedule_steps": 30000, "batch": 4, "crop": [192, 256],
            "iters": 8, "lr": 4e-4, "precision": "bf16", "seed": 0, "degrade_right": False,
            "settings": [], "batchnorm": "frozen"}
    text = ship.card("igev", meta, [{"loss": "1.0", "epe": "2.0"}], [], 1_000_000)
    assert "**no** degradation of the right view" in text and "BatchNorm2d frozen" in text
    assert "Not measured for this copy" in text and "| sgbm |" not in text
    text = ship.card("ivf", {**meta, "degrade_right": True, "settings": ["corr.backbone=convnext_atto"]},
                     [], [{"model": "ivf", "factor": 1.0, "epe": 3.0, "d1": 20.0}], 1_000_000)
    assert "asymmetric degradation of the right view" in text and "`corr.backbone=convnext_atto`" in text
    assert "| ivf | 3.00 / 20.0 |" in text


def test_the_loss_row_says_where_it_comes_from():
    rows = [{"loss": "1.0", "epe": "2.0"}, {"loss": "3.0", "epe": "4.0"}]
    assert ship.loss_line(rows, {}) == ("| final training loss (mean of the last 2 log rows) | 2.000 "
                                        "(training EPE 3.00 px) |")
    assert ship.loss_line([], {"final_loss": 37.4351}).endswith("was not at hand) | 37.435 |")
    assert "not recorded" in ship.loss_line([], {})


def test_a_milestone_card_quotes_the_drivers_held_out_scores(tmp_path):
    import json

    rows = [{"model": "ivf", "factor": 1.0, "color": "gray", "epe": 6.24, "d1": 27.9},
            {"model": "ivf", "factor": 4.0, "color": "gray", "epe": 6.39, "d1": 28.9}]
    (tmp_path / "synthval_plain_step002000.json").write_text(json.dumps({"summary": rows}))
    scores = ship.milestone_scores(tmp_path, 2000)
    assert list(scores) == ["plain"] and ship.milestone_scores(tmp_path, 4000) == {}
    meta = {"data": "synthetic", "steps": 2000, "schedule_steps": 30000, "batch": 4, "crop": [192, 256],
            "iters": 8, "lr": 4e-4, "precision": "bf16", "seed": 0, "degrade_right": True, "settings": [],
            "batchnorm": "frozen"}
    text = ship.card("ivf", meta, [], [], 1_000_000, scores=scores)
    assert "at step 2,000" in text and "| 6.24 / 27.9 | 6.39 / 28.9 |" in text


def test_a_shipped_card_quotes_the_command_that_made_its_real_scene_table():
    meta = {"data": "synthetic", "steps": 30000, "schedule_steps": 30000, "iters": 8}
    summary = [{"model": m, "factor": 1.0, "epe": e, "d1": 10.0} for m, e in (("ivf", 2.5), ("sgbm", 2.6))]
    cmd = "ivf eval --data ../shared/data/stereo --models ivf,sgbm --json docs/results/final/real_scenes.json"
    text = ship.card("ivf", meta, [], summary, 1_000_000, eval_cmd=cmd)
    assert f"Command: `{cmd}`" in text and ship.EVAL_CMD not in text
    assert "| ivf | 2.50 / 10.0 |" in text and "| sgbm | 2.60 / 10.0 |" in text
    assert ship.EVAL_CMD in ship.card("ivf", meta, [], summary, 1_000_000)


def test_promotion_ships_the_committed_bytes_and_fills_only_the_real_scene_section(tmp_path):

    import pytest

    meta = {"data": "synthetic", "steps": 30000, "schedule_steps": 30000, "iters": 8}
    src, dest = tmp_path / "milestones", tmp_path / "shipped"
    src.mkdir()
    scores = {"plain": [{"model": "mc+a", "factor": 1.0, "epe": 3.81, "d1": 15.0}]}
    milestone_card = ship.card("mc+a", meta, [{"loss": "5.0", "epe": "4.0"}], [], 1_000_000, scores=scores)
    (src / "mca_small.md").write_text(milestone_card)
    (src / "mca_small.pt").write_bytes(b"fp16 weights")
    summary = [{"model": "mc+a", "factor": 1.0, "color": "gray", "epe": 2.0, "d1": 9.0},
               {"model": "sgbm", "factor": 1.0, "color": "gray", "epe": 7.0, "d1": 1.0}]
    out = ship.promote("mc+a", src, dest, summary, "ivf eval --json X")
    assert out == dest / "mca_small.pt" and out.read_bytes() == b"fp16 weights"
    text = (dest / "mca_small.md").read_text()
    assert "Not measured for this copy" not in text and "Command: `ivf eval --json X`" in text
    assert f"names in {src} are this file, byte for byte" in text
    assert "| mc+a | 2.00 / 9.0 |" in text and "| sgbm | 7.00 / 1.0 |" in text
    # everything outside the section as the milestone card wrote it (its loss row, its held-out scores)
    note = f"The weights it names in {src} are this file, byte for byte (promoted from there unchanged)."
    assert text.replace("\n".join(ship.real_scene_lines("mc+a", summary, "ivf eval --json X", note)), "") == \
        milestone_card.replace("\n".join(ship.real_scene_lines("mc+a", [], "")), "")
    # a result without SGBM (igev_sym's run) tables the network alone, no row of dashes
    assert ship.table("mc+a", summary[:1])[2:] == ["| mc+a | 2.00 / 9.0 |"]
    with pytest.raises(SystemExit, match="no rows for ivf"):
        ship.promote("ivf", src, dest, summary, "cmd")
    with pytest.raises(SystemExit, match="no .*igev_small.pt"):
        ship.promote("igev", src, dest, [{"model": "igev", "factor": 1.0, "epe": 1.0, "d1": 1.0}], "cmd")


def test_promoting_a_stage_over_the_file_it_started_from_keeps_that_files_card(tmp_path):
    src, dest = tmp_path / "milestones", tmp_path / "shipped"
    src.mkdir()
    dest.mkdir()
    base = "# mc+a small\n\n| steps | 30000 of a 30,000-step OneCycle schedule |\n\n## Held-out synthetic\n"
    (dest / "mca_small.md").write_text(base)
    summary = [{"model": "mc+a", "factor": 1.0, "color": "gray", "epe": 2.0, "d1": 9.0}]
    meta = {"data": "synthetic", "steps": 8000, "schedule_steps": 8000, "iters": 8,
            "init": str(dest / "mca_small.pt"), "train_only": "refiner"}
    (src / "mca_small.md").write_text(ship.card("mc+a", meta, [], [], 1_000_000))
    (src / "mca_small.pt").write_bytes(b"stage weights")
    ship.promote("mc+a", src, dest, summary, "cmd")
    text = (dest / "mca_small.md").read_text()
    head, _, kept = text.partition("## The weights this file started from (the card it replaced)")
    assert "8000 of a 8,000-step" in head and "30000 of a 30,000-step" not in head
    assert "## mc+a small" in kept and "### Held-out synthetic" in kept and "30000 of a 30,000-step" in kept
    # weights not trained on top of the file they replace: its card is not carried over
    (dest / "mca_small.md").write_text(base)
    (src / "mca_small.md").write_text(ship.card("mc+a", {**meta, "init": None}, [], [], 1_000_000))
    ship.promote("mc+a", src, dest, summary, "cmd")
    assert "the card it replaced" not in (dest / "mca_small.md").read_text()
