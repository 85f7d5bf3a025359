"""The trainer (ivf.training): config, exact resume, signals, NaN guard, atomic state, sample order, CLI.

Most tests train a tiny stand-in model (ToyStereo, with dropout and BatchNorm so RNG and freeze_bn matter) on a
tiny in-test data set with the training sample format; one slow test trains the real small IVF model.
"""
from __future__ import annotations

import math
import os
import signal
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np
import pytest
import torch
from torch import nn
from torch.nn import functional as F
from torch.utils.data import Dataset

from ivf.errors import UserError
from ivf.prediction import Prediction
from ivf.training import Components, NonFiniteLossError, TrainConfig, train
from ivf.training import state as state_mod
from ivf.training.components import freeze_batchnorm2d
from ivf.training.distributed import SampleStream, SeededSamples, collate_samples
from ivf.training.state import atomic_save, load_training_state, read_state_file, save_training_state
from ivf.training.trainer import make_scheduler


# ----- stand-ins following the model / loss / data / checkpoint interfaces -----
@dataclass(frozen=True)
class ToyConfig:
    width: int = 4


class ToyStereo(nn.Module):
    """A few convs giving disp_init and an `iters`-long disp_cat_seq; dropout draws from the torch RNG."""

    name = "toy"

    def __init__(self, config: ToyConfig = ToyConfig()):
        super().__init__()
        self.config = config
        w = config.width
        self.stem = nn.Conv2d(9, w, 3, padding=1)
        self.bn = nn.BatchNorm2d(w)
        self.drop = nn.Dropout2d(0.25)
        self.init_head = nn.Conv2d(w, 1, 3, padding=1)
        self.update = nn.Conv2d(w + 1, 1, 3, padding=1)

    def forward(self, left, right, *, iters, trace=False, left_degraded=None):
        degraded = left if left_degraded is None else left_degraded
        feat = self.drop(F.relu(self.bn(self.stem(torch.cat([left, right, degraded], 1) / 255.0))))  # B,w,H,W
        disp = 4.0 + self.init_head(feat)  # B,1,H,W
        disp_init, seq = disp, []
        for _ in range(iters):
            disp = disp + self.update(torch.cat([feat, disp / 4.0], 1))
            seq.append(disp)
        return Prediction(disparity=disp, disp_init=disp_init, disp_cat_seq=seq)


def toy_loss(model_name, pred, gt, valid, max_disp=192, gamma=0.9):
    """IGEV-like: smooth-L1 on disp_init + gamma-weighted L1 on the sequence; metrics as floats (the contract)."""
    mask = valid & (gt < max_disp)
    loss = F.smooth_l1_loss(pred.disp_init[mask], gt[mask])
    n = len(pred.disp_cat_seq)
    for i, d in enumerate(pred.disp_cat_seq):
        loss = loss + gamma ** (n - 1 - i) * (d - gt).abs()[mask].mean()
    epe = (pred.disparity.detach() - gt).abs()[mask].mean()
    return loss, {"epe": float(epe)}


class ToyPairs(Dataset):
    """Samples in the training format; the shift and noise come from the global numpy / torch RNGs (augmentation)."""

    def __init__(self, n: int = 10, size: tuple[int, int] = (32, 32)):
        self.n, self.size = n, size

    def __len__(self):
        return self.n

    def __getitem__(self, index):
        h, w = self.size
        left = torch.rand(3, h, w, generator=torch.Generator().manual_seed(index)) * 255
        shift = int(np.random.randint(1, 5))
        right = torch.roll(left, -shift, dims=2) + torch.randn(3, h, w)
        disp = torch.full((1, h, w), float(shift))
        disp[..., :shift] = float("nan")
        return {"left": left, "right": right, "left_degraded": left.mean(0, keepdim=True).expand(3, h, w),
                "disp": disp, "valid": torch.isfinite(disp), "name": f"toy{index}"}


def toy_save(path, model, meta):
    atomic_save({"arch": model.name, "config": asdict(model.config), "state_dict": model.state_dict(),
                 "meta": meta}, path)


def toy_components(loss_fn=toy_loss, n=10) -> Components:
    torch.manual_seed(0)
    return Components(model=ToyStereo(), dataset=ToyPairs(n), loss_fn=loss_fn, save_model=toy_save)


def toy_config(out: Path, **kw) -> TrainConfig:
    base = dict(model="ivf", data="toy", steps=6, out=str(out), batch=2, crop=(32, 32), iters=2, lr=1e-2,
                precision="fp32", ckpt_every=3, log_every=1, threads=1, progress=False)
    base.update(kw)
    return TrainConfig(**base)


def params(model: nn.Module) -> dict[str, torch.Tensor]:
    return {k: v.detach().clone() for k, v in model.state_dict().items()}


# ----- config -----
@pytest.mark.parametrize("bad", [
    dict(model="sgbm"), dict(size="tiny"), dict(steps=0), dict(crop=(30, 64)), dict(precision="fp8"),
    dict(precision="fp16"), dict(keep_at=(20, 10)), dict(device="tpu"), dict(lr=float("nan")), dict(batch=-1),
])
def test_config_rejects_bad_values(tmp_path, bad):
    with pytest.raises(UserError):
        toy_config(tmp_path, **bad)


def test_config_roundtrip_and_precision(tmp_path, monkeypatch):
    cfg = toy_config(tmp_path, keep_at=(2, 4), precision="auto")
    assert TrainConfig.from_dict(cfg.to_dict()) == cfg
    monkeypatch.setattr("ivf.models.base.cpu_has_native_bf16", lambda: True)
    assert cfg.resolved_precision == "bf16"
    monkeypatch.setattr("ivf.models.base.cpu_has_native_bf16", lambda: False)  # bf16 emulated: fp32 is faster
    assert cfg.resolved_precision == "fp32"
    assert replace(cfg, device="cuda").resolved_precision == "fp16"
    locked, recipe = replace(cfg, seed=1, batch=8, workers=3).differences(cfg)
    assert locked == ["seed: 666 -> 1"] and recipe == ["batch: 2 -> 8"]


# ----- sample order -----
def test_sample_stream_shards_cover_the_single_process_stream():
    def take(sampler, k):
        it = iter(sampler)
        return [next(it) for _ in range(k)]

    single = take(SampleStream(7, seed=3, start=0, batch=4), 12)  # 3 steps of batch 4
    rank0 = take(SampleStream(7, seed=3, start=0, batch=2, rank=0, world_size=2), 6)
    rank1 = take(SampleStream(7, seed=3, start=0, batch=2, rank=1, world_size=2), 6)
    for step in range(3):  # each step of the 2-process world consumes the same 4 stream positions
        world = rank0[2 * step:2 * step + 2] + rank1[2 * step:2 * step + 2]
        assert sorted(world) == sorted(single[4 * step:4 * step + 4])
    assert sorted(i for i, _, _ in single[:7]) == list(range(7))  # one epoch is a permutation
    assert [e for _, _, e in single] == [0] * 7 + [1] * 5
    assert take(SampleStream(7, seed=3, start=4, batch=4), 8) == single[4:]  # resuming = starting later
    assert take(SampleStream(7, seed=4, start=0, batch=4), 12) != single


def test_seeded_samples_repeat_and_leave_the_main_rng_alone():
    data = SeededSamples(ToyPairs(3))
    torch.manual_seed(5)
    before = torch.get_rng_state()
    a, b, c = data[(1, 123, 0)], data[(1, 123, 0)], data[(1, 124, 0)]
    assert torch.equal(torch.get_rng_state(), before)
    assert torch.equal(a["right"], b["right"]) and not torch.equal(a["right"], c["right"])
    batch = collate_samples([a, c])
    assert set(batch) == {"left", "right", "left_degraded", "disp", "valid"}  # extra keys dropped
    assert batch["left"].shape == (2, 3, 32, 32) and batch["valid"].dtype == torch.bool
    with pytest.raises(UserError, match="disp"):
        collate_samples([{"left": a["left"], "right": a["right"], "valid": a["valid"]}])


def test_seeded_samples_pass_the_epoch_to_the_datasets():
    class EpochPairs(ToyPairs):
        epoch = 0

        def set_epoch(self, epoch):
            self.epoch = epoch

        def __getitem__(self, index):
            return {**super().__getitem__(index), "epoch": self.epoch}

    parts = [EpochPairs(2), EpochPairs(3)]
    data = SeededSamples(torch.utils.data.ConcatDataset(parts))
    assert data[(4, 1, 3)]["epoch"] == 3 and parts[0].epoch == 3


def test_freeze_batchnorm2d_only():
    net = nn.Sequential(nn.BatchNorm2d(2), nn.BatchNorm3d(2), nn.Conv2d(2, 2, 1)).train()
    freeze_batchnorm2d(net)
    assert [m.training for m in net] == [False, True, True]


@pytest.mark.parametrize("policy,updated", [("auto", True), ("train", True), ("frozen", False)])
def test_from_scratch_step_updates_batchnorm_statistics_unless_frozen(tmp_path, policy, updated):
    comps = toy_components()
    train(toy_config(tmp_path, steps=2, batchnorm=policy), comps)
    bn = comps.model.bn
    assert (int(bn.num_batches_tracked) == 2) == updated
    assert bool(torch.count_nonzero(bn.running_mean)) == updated  # a fresh layer's mean is exactly 0
    assert not bn.weight.requires_grad or bn.weight.grad is not None  # the affine part trains either way


@pytest.mark.parametrize("batchnorm", ["frozen", "train"])
def test_train_only_moves_one_module_and_refuses_a_name_the_model_lacks(tmp_path, batchnorm):
    comps = toy_components()
    before = params(comps.model)
    train(toy_config(tmp_path / "a", steps=2, train_only="update", batchnorm=batchnorm), comps)
    after = params(comps.model)
    moved = {k for k in before if not torch.equal(before[k], after[k])}
    # whatever the BatchNorm policy, the frozen part's running statistics stay as they were
    assert moved == {"update.weight", "update.bias"}
    with pytest.raises(UserError, match="--train-only refiner"):
        train(toy_config(tmp_path / "b", steps=1, train_only="refiner"), toy_components())


def test_auto_freezes_exactly_the_warm_started_batchnorm_and_keeps_that_on_resume(tmp_path):
    comps = toy_components()
    with torch.no_grad():  # as if --init had filled this layer's statistics from a pretrained checkpoint
        comps.model.bn.running_var.fill_(2.0)
    pretrained = comps.model.bn.running_var.clone()
    train(toy_config(tmp_path, steps=4, batchnorm="auto"), comps, stop_at=2)
    assert torch.equal(comps.model.bn.running_var, pretrained)
    assert read_state_file(tmp_path / "state.pt")["frozen_bn"] == ["bn"]
    again = toy_components()  # fresh statistics again, but the run's decision (made at step 0) holds
    train(toy_config(tmp_path, steps=4, batchnorm="auto", resume=True), again)
    assert torch.equal(again.model.bn.running_var, pretrained)


def test_unknown_batchnorm_policy_is_refused(tmp_path):
    with pytest.raises(UserError, match="--batchnorm"):
        toy_config(tmp_path, batchnorm="sync")


# ----- training runs -----
def test_resume_reproduces_the_uninterrupted_run(tmp_path):
    straight = toy_components()
    result = train(toy_config(tmp_path / "a"), straight)
    assert result.step == 6 and not result.interrupted

    first = toy_components()
    stopped = train(toy_config(tmp_path / "b"), first, stop_at=3)
    assert stopped.interrupted and stopped.step == 3
    assert read_state_file(tmp_path / "b" / "state.pt")["step"] == 3
    resumed = toy_components()  # a fresh process would rebuild everything
    result_b = train(toy_config(tmp_path / "b", resume=True), resumed)
    assert result_b.step == 6 and not result_b.interrupted

    pa, pb = params(straight.model), params(resumed.model)
    assert pa.keys() == pb.keys()
    for k in pa:
        assert torch.equal(pa[k], pb[k]), k
    assert not torch.equal(pa["stem.weight"], params(toy_components().model)["stem.weight"])  # it trained
    sa = read_state_file(tmp_path / "a" / "state.pt")
    sb = read_state_file(tmp_path / "b" / "state.pt")
    assert sa["step"] == sb["step"] == 6 and sa["samples_seen"] == sb["samples_seen"] == 12
    assert sa["scheduler"]["last_epoch"] == sb["scheduler"]["last_epoch"] == 6
    for ka, kb in zip(sa["optimizer"]["state"].values(), sb["optimizer"]["state"].values()):
        assert torch.equal(ka["exp_avg_sq"], kb["exp_avg_sq"])
    log_a = (tmp_path / "a" / "train_log.csv").read_text().splitlines()
    log_b = (tmp_path / "b" / "train_log.csv").read_text().splitlines()
    assert [r.split(",")[:4] for r in log_a] == [r.split(",")[:4] for r in log_b]  # step, loss, epe, lr
    assert len(log_a) == 7
    assert (tmp_path / "b" / "state_prev.pt").exists()


def test_continue_from_a_model_checkpoint_keeps_step_schedule_and_data_order(tmp_path):
    straight = toy_components()
    train(toy_config(tmp_path / "a"), straight)
    first = toy_components()
    train(toy_config(tmp_path / "b"), first, stop_at=3)  # model.pt at step 3; then the state is lost
    kept = tmp_path / "milestone.pt"
    os.replace(tmp_path / "b" / "model.pt", kept)
    again = toy_components()
    result = train(toy_config(tmp_path / "c", continue_from=str(kept)), again)
    assert result.step == 6 and not result.interrupted
    state = read_state_file(tmp_path / "c" / "state.pt")
    assert state["samples_seen"] == 12 and state["scheduler"]["last_epoch"] == 6
    assert "continued from the model checkpoint milestone.pt" in state["history"][-1]["changes"][0]
    log_a = [r.split(",") for r in (tmp_path / "a" / "train_log.csv").read_text().splitlines()[1:]]
    log_c = [r.split(",") for r in (tmp_path / "c" / "train_log.csv").read_text().splitlines()[1:]]
    assert [r[0] for r in log_c] == ["4", "5", "6"]
    # the lr schedule goes on at step 4, re-warmed for fresh AdamW moments (1 % of the steps: here one step)
    assert "lr re-warmed over steps 4-4" in state["history"][-1]["changes"][1]
    assert math.isclose(float(log_c[0][3]), float(log_a[3][3]), rel_tol=1e-4)  # (the lr logged is the next step's)
    assert [r[3] for r in log_c[1:]] == [r[3] for r in log_a[4:]]
    # the data order goes on too: step 4's batch is the straight run's, so its loss is close, not from step 1
    assert math.isclose(float(log_c[0][1]), float(log_a[3][1]), rel_tol=0.5)
    assert not torch.equal(params(again.model)["stem.weight"], params(straight.model)["stem.weight"])  # fresh AdamW


def test_continue_refuses_a_foreign_checkpoint_and_another_seed(tmp_path):
    torch.save(ToyStereo().state_dict(), tmp_path / "bare.pt")
    with pytest.raises(UserError, match="not a checkpoint written by ivf train"):
        train(toy_config(tmp_path / "x", continue_from=str(tmp_path / "bare.pt")), toy_components())
    train(toy_config(tmp_path / "b"), toy_components(), stop_at=3)
    with pytest.raises(UserError, match="seed"):
        train(toy_config(tmp_path / "y", seed=1, continue_from=str(tmp_path / "b" / "model.pt")), toy_components())


def test_resume_drops_log_rows_after_the_checkpoint_and_continues(tmp_path):
    out = tmp_path / "run"
    train(toy_config(out, ckpt_every=2), toy_components(), stop_at=3)  # saved at 2 and (stop) 3
    # as if the run had been killed after logging step 3 but before its checkpoint: only the step-2 state
    os.replace(out / "state_prev.pt", out / "state.pt")
    assert read_state_file(out / "state.pt")["step"] == 2
    train(toy_config(out, resume=True, steps=4), toy_components())
    steps = [int(r.split(",")[0]) for r in (out / "train_log.csv").read_text().splitlines()[1:]]
    assert steps == [1, 2, 3, 4]


def test_workers_do_not_change_what_is_learned(tmp_path):
    a, b = toy_components(), toy_components()
    train(toy_config(tmp_path / "w0", steps=3), a)
    train(toy_config(tmp_path / "w2", steps=3, workers=2), b)
    for k, v in params(a.model).items():
        assert torch.equal(v, params(b.model)[k]), k


@pytest.mark.parametrize("signum", [signal.SIGINT, signal.SIGTERM])
def test_a_signal_finishes_the_step_saves_and_exits(tmp_path, signum):
    previous = signal.getsignal(signal.SIGINT), signal.getsignal(signal.SIGTERM)

    def interrupt(trainer, info):
        if info["step"] == 2:
            os.kill(os.getpid(), signum)

    result = train(toy_config(tmp_path, ckpt_every=100), toy_components(), on_step=interrupt)
    assert result.interrupted and result.step == 2
    assert read_state_file(tmp_path / "state.pt")["step"] == 2
    assert torch.load(tmp_path / "model.pt", weights_only=True)["meta"]["steps"] == 2
    assert (signal.getsignal(signal.SIGINT), signal.getsignal(signal.SIGTERM)) == previous


@pytest.mark.parametrize("what", ["loss", "gradient norm"])
def test_nan_stops_without_writing_the_bad_state(tmp_path, what):
    calls = {"n": 0}
    saved_at_2 = {}

    def nan_at_step_4(name, pred, gt, valid, **kw):
        calls["n"] += 1
        loss, metrics = toy_loss(name, pred, gt, valid, **kw)
        if calls["n"] == 4 and what == "loss":
            loss = loss * float("nan")
        elif calls["n"] == 4:  # finite loss, infinite gradient: d sqrt(s)/ds at s = 0
            loss = loss + torch.sqrt((pred.disparity * 0).sum())
        return loss, metrics

    def remember(trainer, info):
        if info["step"] == 2:
            saved_at_2.update(params(trainer.model))

    with pytest.raises(NonFiniteLossError, match=rf"{what} became .*step 4.*--lr.*fp32") as err:
        train(toy_config(tmp_path, ckpt_every=2), toy_components(nan_at_step_4), on_step=remember)
    assert isinstance(err.value, UserError) and "step 2" in str(err.value)
    state = read_state_file(tmp_path / "state.pt")
    assert state["step"] == 2 and not (tmp_path / "state_prev.pt").exists()
    for k, v in saved_at_2.items():
        assert torch.equal(state["model"][k], v)
        assert torch.isfinite(state["model"][k].float()).all()
    model_file = torch.load(tmp_path / "model.pt", weights_only=True)
    assert model_file["meta"]["steps"] == 2


def test_model_checkpoint_meta_and_milestones(tmp_path):
    train(toy_config(tmp_path, steps=4, ckpt_every=10, keep_at=(2,)), toy_components())
    ckpt = torch.load(tmp_path / "model.pt", weights_only=True)
    meta = ckpt["meta"]
    for key in ("data", "steps", "batch", "crop", "iters", "wall_s", "hardware", "final_loss", "commit"):
        assert key in meta, key
    assert meta["steps"] == 4 and meta["batch"] == 2 and meta["crop"] == [32, 32] and meta["data"] == "toy"
    assert math.isfinite(meta["final_loss"]) and meta["wall_s"] > 0 and meta["hardware"]
    milestone = torch.load(tmp_path / "model_step000002.pt", weights_only=True)
    assert milestone["meta"]["steps"] == 2
    assert not torch.equal(milestone["state_dict"]["stem.weight"], ckpt["state_dict"]["stem.weight"])


def test_bf16_autocast_trains(tmp_path):
    result = train(toy_config(tmp_path, steps=2, precision="bf16"), toy_components())
    assert result.step == 2 and math.isfinite(result.last_loss)


def test_refuses_to_overwrite_and_checks_resume_changes(tmp_path):
    train(toy_config(tmp_path, steps=3), toy_components())
    with pytest.raises(UserError, match="--resume"):
        train(toy_config(tmp_path, steps=3), toy_components())
    with pytest.raises(UserError, match="seed"):
        train(toy_config(tmp_path, steps=4, seed=1, resume=True), toy_components())
    done = train(toy_config(tmp_path, steps=3, resume=True), toy_components())  # already there
    assert done.step == 3 and not done.interrupted


def test_resume_with_more_steps_stretches_the_schedule(tmp_path):
    train(toy_config(tmp_path, steps=6), toy_components(), stop_at=3)
    from ivf.training.distributed import DistContext
    from ivf.training.trainer import Trainer

    trainer = Trainer(toy_config(tmp_path, steps=20, resume=True), DistContext(), toy_components())
    reference = make_scheduler(torch.optim.AdamW(nn.Linear(1, 1).parameters()), toy_config(tmp_path, steps=20),
                               at_step=3)
    assert trainer.step == 3 and trainer.scheduler.last_epoch == 3 and trainer.scheduler.total_steps == 120
    assert trainer.scheduler.get_last_lr() == pytest.approx(reference.get_last_lr())


def test_recipe_changes_on_resume_are_recorded_with_the_run(tmp_path):
    train(toy_config(tmp_path, steps=6), toy_components(), stop_at=3)
    train(toy_config(tmp_path, steps=6, resume=True), toy_components(), stop_at=4)  # exact: nothing recorded
    assert read_state_file(tmp_path / "state.pt")["history"] == []
    train(toy_config(tmp_path, steps=8, batch=3, resume=True), toy_components())
    expected = [{"step": 4, "changes": ["batch: 2 -> 3", "steps: 6 -> 8"]}]
    assert read_state_file(tmp_path / "state.pt")["history"] == expected
    meta = torch.load(tmp_path / "model.pt", weights_only=True)["meta"]
    assert meta["history"] == expected and meta["schedule_steps"] == 8 and meta["steps"] == 8


# ----- atomic state files -----
def test_a_failed_write_leaves_the_previous_state_intact(tmp_path, monkeypatch):
    train(toy_config(tmp_path, steps=2, ckpt_every=1), toy_components())
    good = read_state_file(tmp_path / "state.pt")
    real_save = torch.save

    def half_then_crash(obj, f, *a, **kw):
        real_save({"partial": torch.zeros(10)}, f)  # some bytes reach the file...
        raise OSError("disk full")  # ...then the writer dies

    monkeypatch.setattr(torch, "save", half_then_crash)
    with pytest.raises(OSError, match="disk full"):
        save_training_state(tmp_path, {"step": 99})
    with pytest.raises(OSError, match="disk full"):
        atomic_save({"x": 1}, tmp_path / "model.pt")
    monkeypatch.setattr(torch, "save", real_save)
    assert read_state_file(tmp_path / "state.pt")["step"] == good["step"] == 2
    assert read_state_file(tmp_path / "state_prev.pt")["step"] == 1
    assert torch.load(tmp_path / "model.pt", weights_only=True)["meta"]["steps"] == 2
    assert not [p for p in tmp_path.iterdir() if p.name.endswith(".tmp")]


def test_an_unreadable_state_falls_back_to_the_previous_one(tmp_path):
    train(toy_config(tmp_path, steps=2, ckpt_every=1), toy_components())
    data = (tmp_path / "state.pt").read_bytes()
    (tmp_path / "state.pt").write_bytes(data[: len(data) // 2])
    with pytest.warns(UserWarning, match="previous state"):
        assert load_training_state(tmp_path)["step"] == 1
    (tmp_path / "state.pt").unlink()
    (tmp_path / "state_prev.pt").write_bytes(b"junk")
    with pytest.raises(UserError, match="cannot read"), pytest.warns(UserWarning, match="missing"):
        load_training_state(tmp_path)
    assert state_mod.load_training_state(tmp_path / "empty") is None


# ----- CLI -----
def test_cli_builds_the_config_and_rejects_bad_options(tmp_path, capsys):
    import argparse

    from ivf.cli import main
    from ivf.commands.train import add_arguments, config_from_args

    parser = argparse.ArgumentParser()
    add_arguments(parser)
    args = parser.parse_args(["--model", "igev", "--data", "synthetic", "--steps", "50", "--out", str(tmp_path),
                              "--crop", "64", "96", "--keep-at", "10,20", "--precision", "bf16", "--resume"])
    cfg = config_from_args(args)
    assert cfg.crop == (64, 96) and cfg.keep_at == (10, 20) and cfg.resume and cfg.model == "igev"
    assert main(["train", "--model", "ivf", "--data", "synthetic", "--steps", "5", "--out", str(tmp_path),
                 "--crop", "100", "96"]) == 2
    assert "multiples of 32" in capsys.readouterr().err


# ----- the real small IVF model -----
@pytest.mark.slow
def test_real_small_ivf_trains_two_steps_on_synthetic_data(tmp_path):
    """ivf.models.load (random weights), ivf.losses.model_loss, build_dataset("synthetic"), save_checkpoint."""
    pytest.importorskip("ivf.models.networks")
    import ivf.models

    cfg = toy_config(tmp_path, data="synthetic:8", steps=2, iters=2, crop=(64, 96), lr=2e-4, precision="bf16",
                     ckpt_every=2, threads=2)
    torch.manual_seed(cfg.seed)
    initial = ivf.models.load("ivf", size="small", random_weights=True)
    result = train(cfg)
    assert result.step == 2 and math.isfinite(result.last_loss)
    trained = ivf.models.load("ivf", checkpoint=tmp_path / "model.pt")
    changed = [k for k, v in initial.state_dict().items()
               if v.is_floating_point() and not torch.equal(v, trained.state_dict()[k])]
    assert changed
    meta = torch.load(tmp_path / "model.pt", weights_only=True)["meta"]
    assert meta["steps"] == 2 and meta["data"] == "synthetic:8" and meta["crop"] == [64, 96]


@pytest.mark.slow
def test_mc_plus_a_trains_on_its_own_inputs_and_ships_as_its_own_model(tmp_path):
    import ivf.models
    from ivf.cli import main

    rc = main(["train", "--model", "mc+a", "--data", "synthetic:4", "--steps", "1", "--out", str(tmp_path),
               "--crop", "64", "96", "--batch", "1", "--threads", "1", "--no-progress"])
    assert rc == 0
    ckpt = torch.load(tmp_path / "model.pt", weights_only=True)
    assert ckpt["arch"] == "mc+a" and ckpt["config"]["degrade_left"] is True
    model = ivf.models.load("mc+a", checkpoint=tmp_path / "model.pt")
    assert model.name == "mc+a" and model.needs_left_degraded
    assert ivf.models.checkpoint_stem("mc+a") == "mca"


def test_symmetric_training_never_degrades_the_right_view(tmp_path):
    import argparse

    from ivf.commands.train import add_arguments, config_from_args
    from ivf.training.components import build_components

    parser = argparse.ArgumentParser()
    add_arguments(parser)
    args = parser.parse_args(["--model", "igev", "--data", "synthetic:4", "--steps", "1", "--out", str(tmp_path),
                              "--symmetric", "--crop", "64", "96"])
    config = config_from_args(args)
    assert config.degrade_right is False
    comps = build_components(config, torch.device("cpu"), warm_start=True)
    sample = comps.dataset[(0, 0, 0)] if isinstance(comps.dataset, SeededSamples) else comps.dataset[0]
    assert np.array_equal(np.asarray(sample["left_degraded"]), np.asarray(sample["left"]))  # k = 1, rgb: I_L' = I_L


def test_keep_freed_memory_sets_glibc_malloc_or_says_it_cannot():
    import platform

    from ivf.training.process import keep_freed_memory

    done = keep_freed_memory()
    assert done == (platform.libc_ver()[0] == "glibc")  # every Linux CI image here is glibc: the call must work
    block = torch.empty(8 << 20, dtype=torch.uint8)  # 8 MB, under the raised mmap threshold: still allocatable
    block.fill_(1)
    assert int(block[-1]) == 1


def test_init_onto_another_grid_copies_by_name_and_shape_and_the_same_grid_stays_strict(tmp_path):
    from ivf.models import load
    from ivf.models.checkpoint import save_checkpoint
    from ivf.training.components import init_model, reshaped

    torch.manual_seed(0)
    src = load("igev", size="small", random_weights=True)  # the 1/8 grid of the small models
    path = tmp_path / "igev8.pt"
    save_checkpoint(path, src)
    same = toy_config(tmp_path, model="igev", size="small", init=str(path))
    finer = toy_config(tmp_path, model="igev", size="small", init=str(path),
                       settings=("downsample=2", "concat.backbone_scale=1"))
    assert not reshaped(same, str(path)) and reshaped(finer, str(path))
    assert torch.equal(init_model(same, torch.device("cpu"), True).update_block.gru04.convz.weight,
                       src.update_block.gru04.convz.weight)
    model = init_model(finer, torch.device("cpu"), True)
    assert model.config.stride == 4
    own, theirs = model.state_dict(), src.state_dict()
    copied = [k for k, v in own.items() if k in theirs and v.shape == theirs[k].shape and torch.equal(v, theirs[k])]
    assert len(copied) > 0.9 * len(own)  # the GRU, hourglass and U-Net carry over; reshaped tensors start fresh
    assert torch.equal(own["update_block.gru04.convz.weight"], theirs["update_block.gru04.convz.weight"])
