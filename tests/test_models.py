"""Networks: official state-dict compatibility, checkpoints, the Prediction/trace contract, IVF behaviour."""
import json
from pathlib import Path

import pytest
import torch

from ivf.errors import UserError
from ivf.losses import model_loss
from ivf.models import load
from ivf.models.checkpoint import read_checkpoint, save_checkpoint, warm_start
from ivf.models.configs import make_config

REFERENCE = Path(__file__).resolve().parents[2] / "shared" / "reference"
TINY = dict(hidden=(16,), context_widths=(8, 8, 16), head_hidden=16, motion_ch=16, motion_mid=8, mask_hidden=16)


def tiny(name="ivf", **kw):
    torch.manual_seed(0)
    extra = dict(message_ch=8) if name == "ivf" else {}
    return load(name, size="small", random_weights=True, **{**TINY, **extra, **kw})


def pair(h=64, w=96, shift=6, seed=0):
    g = torch.Generator().manual_seed(seed)
    left = torch.rand(1, 3, h, w + shift, generator=g) * 255
    left = torch.nn.functional.avg_pool2d(left, 3, 1, 1)
    right = left[..., : w].clone()
    left = left[..., shift:].contiguous()  # x_right = x_left - shift
    return left, right, torch.full((1, 1, h, w), float(shift))


@pytest.mark.parametrize("name,ref", [("igev", "igev_stereo"), ("mc", "mc_stereo")])
def test_state_dict_equals_official_listing(name, ref, tmp_path):
    listing = REFERENCE / f"{ref}_state_dict.json"
    if not listing.exists():
        pytest.skip("no reference listings")
    data = json.loads(listing.read_text())
    model = load(name, size="full", random_weights=True)
    own = {k: list(v.shape) for k, v in model.state_dict().items()}
    want = {k: s for k, s in data["entries"]}
    assert own == want
    assert len(own) == data["num_entries"]
    assert sum(p.numel() for p in model.parameters()) == data["total_parameters"]
    # an official-style bare state dict with the DataParallel prefix loads strictly
    path = tmp_path / "official.pth"
    torch.save({f"module.{k}": v for k, v in model.state_dict().items()}, path)
    again = load(name, checkpoint=path, size="full")
    for k, v in model.state_dict().items():
        assert torch.equal(again.state_dict()[k], v)


def test_checkpoint_round_trip_and_mismatch_error(tmp_path):
    model = tiny("ivf")
    path = tmp_path / "ivf.pt"
    save_checkpoint(path, model, {"steps": 3})
    ck = read_checkpoint(path)
    assert ck.arch == "ivf" and ck.meta["steps"] == 3
    again = load("ivf", checkpoint=path)
    assert again.config == model.config
    for k, v in model.state_dict().items():
        assert torch.equal(again.state_dict()[k], v)
    with pytest.raises(UserError, match="does not fit model 'igev'"):
        load("igev", checkpoint=path, size="small")
    bare = tmp_path / "bare.pth"  # no config inside: the default small IVF is built and must not fit
    torch.save(model.state_dict(), bare)
    with pytest.raises(UserError, match="does not fit model 'ivf': .*'cnet\\.[a-z0-9_.]+'"):
        load("ivf", checkpoint=bare, size="small")
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"not a checkpoint")
    with pytest.raises(UserError, match="cannot read checkpoint"):
        load("ivf", checkpoint=bad)


def test_unknown_model_and_options():
    with pytest.raises(UserError, match="unknown model"):
        load("raftx")
    with pytest.raises(UserError, match="unknown option"):
        load("ivf", size="small", not_a_field=3)
    with pytest.raises(UserError, match="fusion"):
        load("ivf", size="small", fusion=9)


@pytest.mark.parametrize("name", ["igev", "mc", "mc+a", "ivf"])
def test_prediction_contract_train_and_eval(name):
    model = tiny(name)
    left, right, _ = pair()
    small_right = torch.nn.functional.interpolate(right, scale_factor=0.5, mode="bilinear")
    with torch.no_grad():
        pred = model(left, small_right, iters=3, trace=True)
    assert pred.disparity.shape == (1, 1, 64, 96)
    assert len(pred.trace) == 3 and [r.iteration for r in pred.trace] == [1, 2, 3]
    curves = pred.cost_at(10, 20)
    for c in curves.values():
        assert abs(c.probabilities.sum() - 1) < 1e-4 and c.disparities[1] == model.config.stride
    model.train()
    pred = model(left, right, iters=3)
    assert pred.trace is None and pred.volumes is None
    seq = pred.disp_cat_seq or pred.disp_cor_seq
    assert len(seq) == 3 and seq[0].shape == (1, 1, 64, 96)


def test_ivf_trace_phases_and_radii():
    model = tiny("ivf")  # small cascade: 3 iters r=6 (3 peaks), 3 iters r=2, then r=1 (1 peak); phase 2 from 4
    left, right, _ = pair()
    with torch.no_grad():
        pred = model(left, right, iters=10, trace=True)
    assert [r.phase for r in pred.trace] == [1, 1, 1] + [2] * 7
    assert [r.radius for r in pred.trace] == [6, 6, 6, 2, 2, 2, 1, 1, 1, 1]
    assert [r.peaks.shape[1] for r in pred.trace] == [3] * 6 + [1] * 4
    assert all(r.disp_cat is not None and r.disp_cor is not None for r in pred.trace)


def _dcat(model, left, right, left_degraded, iters=6):
    with torch.no_grad():
        pred = model(left, right, iters=iters, trace=True, left_degraded=left_degraded)
    return [r.disp_cat for r in pred.trace]


def test_phase1_gru2_ignores_gru1_cost_phase2_uses_it():
    model = tiny("ivf", phase2_start=4)
    left, right, _ = pair()
    base = _dcat(model, left, right, left)
    other = _dcat(model, left, right, left * 0.5 + 40)  # only the correlation branch sees I_L'
    for i in range(3):  # phase 1: D_cat identical
        assert torch.equal(base[i], other[i])
    assert not torch.allclose(base[4], other[4])  # phase 2: GRU1's cost reaches GRU2


def test_gru1_sees_dcat_every_iteration():
    model = tiny("ivf")
    left, right, _ = pair()
    seen, dcat = [], []
    for i in range(len(model.config.cascade)):
        enc = getattr(model, f"update_block_{i}").encoder
        enc.register_forward_hook(lambda m, args, out: seen.append(args[0][:, -1:].clone()))
    model.update_block.register_forward_hook(lambda m, args, out: dcat.append((args[3] + out[2]).clone()))
    with torch.no_grad():
        model(left, right, iters=5)
    assert len(seen) == len(dcat) == 5
    for s, d in zip(seen, dcat):
        assert torch.allclose(s, d.float())
    # fusion scheme 1 (no exchange): GRU1 gets zeros instead
    model1 = tiny("ivf", fusion=1)
    seen.clear()
    for i in range(len(model1.config.cascade)):
        getattr(model1, f"update_block_{i}").encoder.register_forward_hook(
            lambda m, args, out: seen.append(args[0][:, -1:].clone()))
    with torch.no_grad():
        model1(left, right, iters=3)
    assert all(torch.count_nonzero(s) == 0 for s in seen)


def test_ablation_switches_change_what_they_name():
    left, right, _ = pair()
    ld2 = left * 0.5 + 40
    plain = tiny("ivf", input_mode="plain")
    assert torch.equal(_dcat(plain, left, right, left)[-1], _dcat(plain, left, right, ld2)[-1])
    ours = tiny("ivf", input_mode="ivf", phase2_start=2)
    assert not torch.allclose(_dcat(ours, left, right, left)[-1], _dcat(ours, left, right, ld2)[-1])
    # fusion 3 (GRU2 -> GRU1 only): GRU2 never depends on GRU1
    f3 = tiny("ivf", fusion=3)
    assert torch.equal(_dcat(f3, left, right, left)[-1], _dcat(f3, left, right, ld2)[-1])
    # K: the multi-peak stages use K peaks
    from ivf.models.configs import with_peaks
    k2 = tiny("ivf", cascade=with_peaks(tiny("ivf").config.cascade, 2))
    with torch.no_grad():
        pred = k2(left, right, iters=2, trace=True)
    assert pred.trace[0].peaks.shape[1] == 2


def test_gradients_reach_both_branches():
    model = tiny("ivf", phase2_start=2)
    model.train()
    left, right, gt = pair()
    pred = model(left, right, iters=3)
    loss, _ = model_loss("ivf", pred, gt)
    loss.backward()
    for part in ("fnet", "feature", "cnet", "update_block", "update_block_0", "message_encoders"):
        grads = [p.grad for p in getattr(model, part).parameters() if p.grad is not None]
        assert grads and sum(float(g.abs().sum()) for g in grads) > 0, part


def test_warm_start_copies_matching_branches():
    model = tiny("ivf")
    igev = tiny("igev")
    report = warm_start(model, igev.state_dict())
    assert any(k.startswith("feature.") for k in report["loaded"])
    assert torch.equal(model.state_dict()["feature.conv_stem.weight"], igev.state_dict()["feature.conv_stem.weight"])


@pytest.mark.slow
def test_tiny_ivf_overfits_one_pair():
    torch.manual_seed(0)
    model = tiny("ivf")
    model.train()
    left, right, gt = pair(64, 96, shift=9)
    opt = torch.optim.AdamW(model.parameters(), lr=2e-3)
    losses = []
    for _ in range(12):
        opt.zero_grad()
        loss, _ = model_loss("ivf", model(left, right, iters=2, left_degraded=left), gt)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
        opt.step()
        losses.append(float(loss.detach()))
    assert min(losses[-3:]) < 0.5 * losses[0], losses


def test_batched_views_equal_separate_passes_and_half_res_backbone():
    """image_features runs the views as one batch: each view's features equal a pass on its own (norms are
    per sample), and the small concatenation branch's U-Net sees the half-resolution view."""
    from ivf.models.branches import image_features
    model = tiny("igev").eval()
    assert model.config.concat.backbone_scale == 2 and model.feature.out_stride == 4
    left, right, _ = pair()
    with torch.no_grad():
        both = image_features(model, model.config, [left, right])
        alone = image_features(model, model.config, [right])[0]
    assert torch.allclose(both[1].match, alone.match, rtol=1e-4, atol=1e-4)
    assert all(torch.allclose(a, b, rtol=1e-4, atol=1e-4) for a, b in zip(both[1].pyramid, alone.pyramid))
    assert not torch.allclose(both[0].match, alone.match, rtol=1e-4, atol=1e-4)  # the views are not mixed up
    # U-Net pyramid on the 1/8 grid and below (1/8 .. 1/64 of the full view), stems at 1/2 .. 1/8
    assert [f.shape[-1] for f in both[0].pyramid] == [96 // 8, 96 // 16, 96 // 32, 2]
    assert [s.shape[-1] for s in both[0].stems] == [48, 24, 12]


def test_ivf_shared_backbone_uses_degraded_left_for_correlation():
    """The correlation volume of IVF small comes from I_L' (batched with I_L and I_R), not from I_L."""
    model = tiny("ivf").eval()
    left, right, _ = pair()
    with torch.no_grad():
        same = model.cost_volumes(left, right, left_degraded=left)["cor"]
        darker = model.cost_volumes(left, right, left_degraded=left * 0.5 + 40)["cor"]
        cat_same = model.cost_volumes(left, right, left_degraded=left)["cat"]
        cat_darker = model.cost_volumes(left, right, left_degraded=left * 0.5 + 40)["cat"]
    assert not torch.allclose(same, darker)
    assert torch.allclose(cat_same, cat_darker, atol=1e-5)


def test_load_gives_the_shipped_weights_and_random_ones_only_when_asked(recwarn):
    from ivf.models import default_checkpoint

    shipped = default_checkpoint("igev", "small")
    if shipped is None:
        pytest.skip("no shipped igev_small weights")
    model = load("igev", quiet=True)
    assert model.weights_source == str(shipped)
    want = read_checkpoint(shipped).state_dict
    assert all(torch.equal(v, want[k].to(v.dtype)) for k, v in model.state_dict().items())
    assert not [w for w in recwarn if "random weights" in str(w.message)]
    rand = load("igev", random_weights=True)
    assert rand.weights_source == "random"
    assert any(not torch.equal(v, want[k].to(v.dtype)) for k, v in rand.state_dict().items() if v.is_floating_point())
    left, right, _ = pair(32, 64)
    with pytest.warns(UserWarning, match="random weights"):
        rand(left, right, iters=1)
    with pytest.raises(UserError, match="random_weights=True"):
        load("igev", hidden=(16,))  # the shipped weights cannot fit another width: say how to get random ones
    with pytest.warns(UserWarning, match="no shipped weights"):
        load("igev", size="full")


def test_shipped_files_name_no_path_of_a_development_machine(repo_root):
    folder = repo_root / "assets" / "checkpoints"
    for path in sorted(folder.glob("*.md")) + sorted(folder.glob("*.pt")):
        if path.suffix == ".md":
            texts = [path.read_text()]
        else:
            meta = torch.load(path, map_location="cpu", weights_only=True).get("meta", {})
            texts = [v for v in meta.values() if isinstance(v, str)]
        for text in texts:
            for root in ("/work/", "/home/", "/root/", "/tmp/"):
                assert root not in text, f"{path.name} names {root}: write RUNS or a relative path"


@pytest.mark.parametrize("fusion,depends", [(2, True), (4, True), (3, False), (5, False)])
def test_gru2_gets_c_ml_at_iteration_1_where_the_scheme_sends_gru1_cost(fusion, depends):
    """Table 6: schemes 2 and 4 feed GRU1's cost to GRU2 from the first iteration, where C_R^0 = c_ML (the
    multi-peak local cost at the initial peaks), not zeros; D_cat^1 then depends on the correlation volume."""
    model = tiny("ivf", fusion=fusion, phase2_start=4)
    left, right, _ = pair()
    with torch.no_grad():
        before = model(left, right, iters=1).disparity
        for p in model.fnet.parameters():  # the correlation features only
            p.add_(torch.randn_like(p))
        after = model(left, right, iters=1).disparity
    assert (not torch.allclose(before, after)) == depends


def test_separate_correlation_extractor_gets_gradients_and_shares_nothing_with_the_concat_branch():
    model = tiny("ivf", settings=["corr.backbone=convnext_atto"]).train()
    assert not model.corr_shared
    left, right, gt = pair()
    pred = model(left, right, iters=2)
    loss, _ = model_loss("ivf", pred, gt)
    loss.backward()
    fnet = dict(model.fnet.named_parameters())
    assert fnet and all(p.grad is not None and p.grad.any() for p in fnet.values())
    concat_ids = {id(p) for n, p in model.named_parameters() if not n.startswith("fnet.")}
    assert not concat_ids & {id(p) for p in fnet.values()}
    shared = tiny("ivf")
    assert shared.corr_shared and sum(p.numel() for p in shared.fnet.parameters()) < 0.2 * sum(
        p.numel() for p in fnet.values())


def test_gru2_corr_adds_the_all_pairs_correlation_to_gru2_lookup(monkeypatch):
    import ivf.models.ivf_astereo as ivf_module

    seen = []

    class Spy(ivf_module.GeometryLookup):
        def __init__(self, gev, corr, radius, levels):
            super().__init__(gev, corr, radius, levels)
            seen.append(("corr", None if corr is None else tuple(corr.shape)))

        def __call__(self, disp):
            out = super().__call__(disp)
            seen.append(("taps", out.shape[1]))
            return out

    monkeypatch.setattr(ivf_module, "GeometryLookup", Spy)
    left, right, gt = pair()
    for on in (False, True):
        model = tiny("ivf", gru2_corr=on).train()
        cfg = model.config
        seen.clear()
        loss, _ = model_loss("ivf", model(left, right, iters=2), gt)
        loss.backward()
        taps = cfg.gev_levels * (2 * cfg.gev_radius + 1) * (cfg.concat.groups + int(on))
        assert seen[1:] == [("taps", taps), ("taps", taps)]
        corr = seen[0][1]  # B,W2,h,w: every pixel against every right pixel of its row
        assert (corr is not None) == on and (not on or (len(corr) == 4 and corr[1] == corr[3]))
        assert all(p.grad is not None and p.grad.any() for p in model.update_block.encoder.parameters())


def test_ivf_weights_widened_for_gru2_corr_compute_the_same_disparity():
    from ivf.models.checkpoint import warm_start
    from ivf.models.ivf_astereo import GRU2_COST_KEY, add_gru2_corr

    left, right, _ = pair()
    plain, widened = tiny("ivf").eval(), tiny("ivf", gru2_corr=True).eval()
    source = plain.state_dict()
    state = add_gru2_corr(source, widened.config)
    assert state[GRU2_COST_KEY].shape == widened.state_dict()[GRU2_COST_KEY].shape != source[GRU2_COST_KEY].shape
    report = warm_start(widened, state)
    assert set(report["loaded"]) == set(widened.state_dict()) and not report["skipped"]
    with torch.no_grad():
        a, b = plain(left, right, iters=3).disparity, widened(left, right, iters=3).disparity
    assert torch.allclose(a, b, atol=1e-4)  # the correlation taps start at zero weight: the same function
    assert add_gru2_corr(source, plain.config) is source  # without gru2_corr: nothing to widen
    assert add_gru2_corr(state, widened.config) is state  # already widened


@pytest.mark.parametrize("name", ["ivf", "igev", "mc", "mc+a"])
def test_small_configs_run_at_their_training_iterations(name):
    # a checkpoint straight from `ivf train --size small` evaluates at 8, as the shipped ones do; full size
    # keeps the papers' 22 to train / 32 to evaluate
    small, full = make_config(name, "small"), make_config(name, "full")
    assert small.valid_iters == small.train_iters == 8
    assert (full.train_iters, full.valid_iters) == (22, 32)


def test_warp_correlation_peaks_at_the_true_shift():
    from ivf.nn.refine import warp_correlation

    g = torch.Generator().manual_seed(1)
    feat = torch.randn(1, 8, 6, 40, generator=g)
    fl, fr = feat[..., :-3], feat[..., 3:]  # fl(x) = fr(x - 3): x_right = x_left - 3
    for guess, best in ((3.0, 2), (2.0, 3), (4.0, 1)):  # offset index 2 = no correction (radius 2)
        corr = warp_correlation(fl, fr, torch.full((1, 1, 6, 37), guess), radius=2)  # 1,5,6,37
        assert tuple(corr.shape) == (1, 5, 6, 37)
        assert int(corr[..., 8:].mean((0, 2, 3)).argmax()) == best, guess


@pytest.mark.parametrize("name", ["ivf", "igev", "mc"])
def test_a_refiner_added_to_weights_starts_as_the_identity_and_trains_on_its_own_loss(name):
    left, right, gt = pair()
    base = tiny(name).eval()
    refined = tiny(name, settings=["refine.stride=4"]).eval()
    report = warm_start(refined, base.state_dict())
    assert set(refined.state_dict()) - set(report["loaded"]) == {k for k in refined.state_dict()
                                                                   if k.startswith("refiner.")}
    with torch.no_grad():
        a, p = base(left, right, iters=2), refined(left, right, iters=2)
    assert len(p.disp_refine_seq) == 1 and torch.equal(p.disparity, p.disp_refine_seq[0])
    assert torch.allclose(a.disparity, p.disparity, atol=1e-4)  # the residual conv starts at zero
    refined.train()
    pred = refined(left, right, iters=2)
    assert len(pred.disp_refine_seq) == 2  # both refiner steps enter the loss in training
    loss, _ = model_loss(name, pred, gt)
    loss.backward()
    assert refined.refiner.delta.weight.grad.abs().sum() > 0
    # the refiner's input is detached: its loss alone sends no gradient into the network before it
    refined.zero_grad()
    from ivf.losses import sequence_loss, valid_mask
    pred = refined(left, right, iters=2)
    sequence_loss(pred.disp_refine_seq, gt, valid_mask(gt, None)).backward()
    outside = [p.grad for n, p in refined.named_parameters() if not n.startswith("refiner.")]
    assert all(g is None or not g.any() for g in outside)


@pytest.mark.parametrize("name", ["ivf", "mc"])
def test_a_traced_refiner_reports_its_steps_after_the_gru_iterations(name):
    left, right, _ = pair()
    model = tiny(name, settings=["refine.stride=4"]).eval()
    torch.nn.init.normal_(model.refiner.delta.weight, std=0.1)  # not the identity: each step moves
    streamed = []
    with torch.no_grad():
        pred = model(left, right, iters=2, trace=True, on_iteration=streamed.append)
    assert [r.iteration for r in pred.trace] == [1, 2, 3, 4] and streamed == pred.trace
    gru, ref = pred.trace[:2], pred.trace[2:]
    assert not any(r.is_refiner for r in gru) and all(r.is_refiner and r.phase == 0 for r in ref)
    assert all(r.disp_cat is None and r.disp_cor is None for r in ref)
    assert tuple(ref[0].disp_ref.shape) == tuple(pred.disparity.shape)  # unpadded, full resolution
    assert torch.equal(ref[-1].disp_ref, pred.disparity)  # the last step is the output
    last_gru = gru[-1].disp_cat if gru[-1].disp_cat is not None else gru[-1].disp_cor
    assert not torch.allclose(ref[0].disp_ref, last_gru)
    with torch.no_grad():
        assert model(left, right, iters=2).trace is None  # untraced: no records


def test_refine_settings_are_checked_and_survive_a_checkpoint(tmp_path):
    with pytest.raises(UserError, match="refine.stride"):
        tiny("igev", settings=["refine.stride=3"])
    model = tiny("igev", settings=["refine.stride=2", "refine.steps=1"])
    save_checkpoint(tmp_path / "m.pt", model)
    back = load("igev", checkpoint=tmp_path / "m.pt")
    assert back.config.refine == model.config.refine and back.refiner.stride == 2 and back.refiner.steps == 1
    from ivf.models import checkpoint_has_refiner

    save_checkpoint(tmp_path / "plain.pt", tiny("igev"))
    assert checkpoint_has_refiner(tmp_path / "m.pt") and not checkpoint_has_refiner(tmp_path / "plain.pt")


def test_set_test_time_changes_only_test_time_fields_and_keeps_every_weight(tmp_path):
    from ivf.models.checkpoint import set_test_time

    model = tiny("ivf")
    src, out = tmp_path / "a.pt", tmp_path / "b.pt"
    save_checkpoint(src, model, {"steps": 5})
    cfg = set_test_time(src, out, input_scale=1.25, scale_budget_px=96.0, reason="a rule")
    assert cfg["input_scale"] == 1.25 and cfg["scale_budget_px"] == 96.0
    a, b = read_checkpoint(src), read_checkpoint(out)
    assert a.state_dict.keys() == b.state_dict.keys()
    assert all(torch.equal(a.state_dict[k], b.state_dict[k]) for k in a.state_dict)
    assert b.meta["steps"] == 5 and b.meta["test_time"] == {"input_scale": 1.25, "scale_budget_px": 96.0,
                                                            "reason": "a rule"}
    loaded = load("ivf", checkpoint=out)
    assert loaded.config.input_scale == 1.25 and loaded.config.scale_budget_px == 96.0
    assert load("ivf", checkpoint=out, settings=["input_scale=1"]).config.input_scale == 1.0
    with pytest.raises(UserError, match="hidden: not a test-time setting"):
        set_test_time(src, hidden=(8,), reason="no")
