"""DDP through torchrun: 2 CPU processes (gloo) train the stand-in model; both end with the same parameters and
only rank 0 writes. Run as a script, this file is the torchrun worker."""
from __future__ import annotations

import gc
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import torch

REPO = Path(__file__).resolve().parents[1]


def worker(out: Path, steps: int, resume: bool) -> None:
    """One torchrun rank: train the toy model, then dump this rank's parameters."""
    sys.path.insert(0, str(Path(__file__).parent))
    from test_trainer import toy_components, toy_config, toy_save

    from ivf.training import train

    def save_and_sign(path, model, meta):  # records who wrote a model checkpoint
        toy_save(path, model, meta)
        with open(out / "writers.txt", "a") as f:
            f.write(os.environ["RANK"] + "\n")

    comps = toy_components()
    comps.save_model = save_and_sign
    gc.disable()  # only train() may collect: the DDP wrapper must be gone when it returns, not at a later collection
    result = train(toy_config(out / "run", steps=steps, resume=resume, ckpt_every=2), comps)
    live = [o for o in gc.get_objects() if isinstance(o, torch.nn.parallel.DistributedDataParallel)]
    assert not live, "the DDP wrapper (and the process group its reducer holds) outlived train()"
    rank = os.environ["RANK"]
    torch.save({"step": result.step, "params": comps.model.state_dict()}, out / f"rank{rank}_{result.step}.pt")


def launch(out: Path, steps: int, resume: bool = False) -> None:
    env = {**os.environ, "PYTHONPATH": str(REPO), "OMP_NUM_THREADS": "1"}
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2", __file__,
           str(out), str(steps), str(int(resume))]
    proc = subprocess.run(cmd, env=env, cwd=REPO, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]


@pytest.mark.slow
def test_two_gloo_processes_train_identically_and_resume(tmp_path):
    launch(tmp_path, steps=3)  # uninterrupted, with a checkpoint at step 2 (ckpt_every=2) and at the end
    straight = [torch.load(tmp_path / f"rank{r}_3.pt", weights_only=True)["params"] for r in (0, 1)]
    for k in straight[0]:
        # BatchNorm trains from scratch: each rank updates its running statistics from its own batch after the
        # last step (DDP broadcasts rank 0's buffers before every forward, and rank 0 writes the checkpoint)
        if k.endswith(("running_mean", "running_var")):
            continue
        assert torch.equal(straight[0][k], straight[1][k]), k
    run = tmp_path / "run"
    state = torch.load(run / "state.pt", weights_only=True)
    assert state["step"] == 3 and state["world_size"] == 2 and len(state["rng"]) == 2
    assert state["samples_seen"] == 3 * 2 * 2  # steps x batch x ranks
    assert not torch.equal(state["rng"][0]["torch"], state["rng"][1]["torch"])  # each rank's own stream
    assert (tmp_path / "writers.txt").read_text().split() == ["0", "0"]  # model.pt at steps 2 and 3, by rank 0
    assert len((run / "train_log.csv").read_text().splitlines()) == 1 + 3

    # as if killed after the step-2 checkpoint: resume from it; the third step repeats the uninterrupted one
    killed = tmp_path / "killed"
    (killed / "run").mkdir(parents=True)
    shutil.copyfile(run / "state_prev.pt", killed / "run" / "state.pt")
    launch(killed, steps=3, resume=True)
    resumed = torch.load(killed / "rank0_3.pt", weights_only=True)["params"]
    for k in straight[0]:
        assert torch.equal(straight[0][k], resumed[k]), k


if __name__ == "__main__":
    out_dir, n_steps, again = sys.argv[1:4]
    worker(Path(out_dir), int(n_steps), bool(int(again)))
