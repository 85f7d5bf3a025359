"""tools/learning_curve.py: milestone scores read per run, and the like-for-like gap between two runs."""
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tools"))

from learning_curve import curves, gap  # noqa: E402


def _score(folder: Path, run: str, set_name: str, step: int, epe_by_k: dict[float, float]) -> None:
    rows = [{"model": run, "color": "gray", "factor": k, "epe": e} for k, e in epe_by_k.items()]
    rows.append({"model": run, "color": "rgb", "factor": 1.0, "epe": 99.0})  # not grey: ignored
    d = folder / f"{run}_small"
    d.mkdir(parents=True, exist_ok=True)
    (d / f"synthval_{set_name}_step{step:06d}.json").write_text(json.dumps({"summary": rows}))


def test_gap_is_a_minus_b_only_at_steps_both_runs_scored(tmp_path):
    _score(tmp_path, "ivf", "plain", 2000, {1.0: 4.0, 4.0: 5.0})
    _score(tmp_path, "ivf", "plain", 4000, {1.0: 3.0, 4.0: 3.5})
    _score(tmp_path, "ivf", "plain", 6000, {1.0: 2.0, 4.0: 2.5})  # igev has no 6,000 yet
    _score(tmp_path, "igev", "plain", 2000, {1.0: 4.5, 4.0: 4.0})
    _score(tmp_path, "igev", "plain", 4000, {1.0: 2.5, 4.0: 3.5})
    data = curves(tmp_path)
    assert data[("plain", "1")]["ivf"] == {2000: 4.0, 4000: 3.0, 6000: 2.0}
    rows = gap(data, "ivf", "igev")
    assert rows[2] == "| set | k | 2,000 | 4,000 |"  # 6,000 left out: not like for like
    assert rows[4] == "| plain | 1 | -0.50 | +0.50 |"
    assert rows[5] == "| plain | 4 | +1.00 | +0.00 |"


def test_gap_of_runs_without_a_common_step_is_empty(tmp_path):
    _score(tmp_path, "ivf", "real", 2000, {1.0: 4.0})
    _score(tmp_path, "mc", "real", 4000, {1.0: 5.0})
    assert gap(curves(tmp_path), "ivf", "mc") == []
