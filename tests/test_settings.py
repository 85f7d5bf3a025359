"""`--set NAME=VALUE` network-config overrides (ivf.models.settings) and their CLI plumbing."""
from __future__ import annotations

import pytest

from ivf.errors import UserError
from ivf.models.configs import make_config
from ivf.models.settings import apply_settings


def test_settings_change_what_they_name_and_nothing_else():
    base = make_config("ivf", "small")
    cfg = apply_settings(base, ["fusion=4", "input_mode=degraded", "peaks=2", "phase2_start=5",
                                "corr.backbone=convnext_atto", "hidden=32"])
    assert (cfg.fusion, cfg.input_mode, cfg.phase2_start, cfg.hidden) == (4, "degraded", 5, (32,))
    assert cfg.corr.backbone == "convnext_atto" and cfg.corr.feat_ch == base.corr.feat_ch
    assert [s.peaks for s in cfg.cascade] == [2, 2, 1]  # the single-peak last stage stays
    assert [s.radius for s in cfg.cascade] == [s.radius for s in base.cascade]
    assert cfg.concat == base.concat and cfg.max_disp == base.max_disp
    assert apply_settings(base, []) == base


@pytest.mark.parametrize("text,match", [
    ("fusoin=4", "no such setting.*fusion"),
    ("fusion=9", "fusion"),  # the config's own validation
    ("fusion=four", "not a valid int"),
    ("corr=3", "no such setting"),
    ("cascade=1", "no such setting"),
    ("fusion", "NAME=VALUE"),
    ("corr.nope=1", "no such setting"),
])
def test_bad_settings_are_clear_errors(text, match):
    with pytest.raises(UserError, match=match):
        apply_settings(make_config("ivf", "small"), [text])


def test_igev_has_no_peaks():
    with pytest.raises(UserError, match="no such setting"):
        apply_settings(make_config("igev", "small"), ["peaks=2"])


def test_train_cli_stores_settings_and_the_checkpoint_rebuilds_that_network(tmp_path):
    import torch

    import ivf.models
    from ivf.cli import main

    out = tmp_path / "run"
    rc = main(["train", "--model", "ivf", "--data", "synthetic:4", "--steps", "1", "--out", str(out), "--crop",
               "64", "96", "--iters", "2", "--batch", "1", "--threads", "1", "--no-progress",
               "--set", "fusion=4", "--set", "peaks=2"])
    assert rc == 0
    meta = torch.load(out / "model.pt", weights_only=True)
    assert meta["meta"]["settings"] == ["fusion=4", "peaks=2"]
    model = ivf.models.load("ivf", checkpoint=out / "model.pt")
    assert model.config.fusion == 4 and model.config.num_peaks == 2
    assert main(["train", "--model", "ivf", "--data", "synthetic:4", "--steps", "1", "--out", str(tmp_path / "b"),
                 "--set", "nonsense=1"]) == 2


def test_eval_settings_target_all_networks_or_one_model():
    from ivf.evaluation.evaluate import build_models, settings_for

    assert settings_for("ivf", ["fusion=4", "igev:corr_radius=3"]) == ["fusion=4"]
    assert settings_for("igev", ["igev:corr_radius=3"]) == ["corr_radius=3"]
    assert settings_for("sgbm", ["fusion=4"]) == []
    models, notes = build_models(["ivf", "sgbm"], settings=["ivf:phase2_start=2"])
    assert models["ivf"].config.phase2_start == 2 and "ivf: --set phase2_start=2" in notes
    with pytest.raises(UserError, match="not among"):
        build_models(["ivf"], settings=["mc:peaks=2"])
    with pytest.raises(UserError, match="no such setting"):
        build_models(["ivf"], settings=["ivf:nonsense=2"])


def test_sgbm_takes_its_own_settings_and_refuses_a_network_one():
    from ivf.evaluation.evaluate import build_models
    from ivf.models import load

    models, notes = build_models(["igev", "sgbm"], settings=["sgbm:num_disparities=192", "sgbm:block_size=7"])
    cfg = models["sgbm"].config
    assert (cfg.num_disparities, cfg.block_size) == (192, 7) and "sgbm: --set num_disparities=192 block_size=7" in notes
    assert load("sgbm", settings=["num_disparities=none"]).config.num_disparities is None
    with pytest.raises(UserError, match="multiple of 16"):
        load("sgbm", settings=["num_disparities=100"])
    with pytest.raises(UserError, match="no such setting"):
        load("sgbm", settings=["fusion=4"])
    with pytest.raises(UserError, match="only SGBM runs"):
        build_models(["sgbm"], settings=["num_disparities=192"])
