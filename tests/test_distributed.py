"""Data-parallel training: two CPU ranks on gloo (launched by torchrun) take the same step as one process
averaging the gradients of the two ranks' clips."""

from __future__ import annotations

import subprocess
import sys

import torch

from frontend.net.config import TINY_NET as TINY
from frontend.net.model import DVINet
from frontend.train.data import synthetic_clip
from frontend.train.trainer import TrainConfig, Trainer, save_checkpoint

SEED = 500
GRAD_FLOOR = 2e-6  # typical gradients here are 1e-5 .. 5e-4


def test_two_ranks_average_their_gradients(tmp_path):
    torch.manual_seed(0)
    init = tmp_path / "init.pt"
    save_checkpoint(init, DVINet(TINY), None, None, 0, TINY, TrainConfig())
    cfg = tmp_path / "tiny.yaml"
    cfg.write_text("net: {fdim: 16, hidden: 16, cdim: 16, corr_levels: 2, corr_radius: 2, adim: 4, unet_base: 8,"
                   " enc_base: 8}\ntrain: {width: 64, height: 48, frames: 3, iters: 2, edge_radius: 1, lr: 0.01,"
                   " steps: 100, threads: 1}\n")
    from dvi_common.transport import free_port

    r = subprocess.run([sys.executable, "-m", "torch.distributed.run", "--nproc_per_node", "2", "--master_port",
                        str(free_port()),
                        "-m", "dvi_slam.cli", "train", "--stage", "1", "--config", str(cfg), "--out", str(tmp_path / "ddp"),
                        "--steps", "100", "--init-from", str(init), "--seed", str(SEED), "--device", "cpu", "--quiet",
                        "--no-plot", "--max-seconds", "0"], capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-3000:]
    ddp = torch.load(tmp_path / "ddp" / "last.pt", weights_only=False)
    assert ddp["step"] == 1

    # the same step in one process: the mean of the gradients of clip seeds SEED (rank 0) and SEED + 1 (rank 1)
    tc = TrainConfig(stage=1, width=64, height=48, frames=3, iters=2, edge_radius=1, lr=0.01, steps=100,
                     init_from=str(init), base_seed=SEED, device="cpu")
    tr = Trainer(tmp_path / "single", tc, TINY)
    tr.model.train()
    tr.opt.zero_grad(set_to_none=True)
    for seed in (SEED, SEED + 1):
        clip = synthetic_clip(seed, 64, 48, 3, 1, 2)
        loss, _ = tr._clip_loss(tr.model, clip)
        (loss / 2).backward()
    grads = {n: p.grad.clone() for n, p in tr.model.named_parameters() if p.grad is not None}
    params = [p for g in tr.opt.param_groups for p in g["params"]]
    torch.nn.utils.clip_grad_norm_(params, tc.clip_grad)
    tr.opt.step()
    single = tr.model.state_dict()
    moved = mismatched = total = 0
    for k, v in ddp["model"].items():
        differs = (v - single[k]).abs() > 1e-5
        if k in grads:
            # Adam's first step moves every weight by about lr * sign(grad): where the gradient is ~0, summation
            # order (all-reduce vs. one process) may flip the sign; everywhere else the steps must agree
            assert not (differs & (grads[k].abs() > GRAD_FLOOR)).any(), k
        else:
            assert not differs.any(), k
        mismatched += int(differs.sum())
        total += v.numel()
        moved += int(not torch.equal(v, torch.load(init, weights_only=False)["model"][k]))
    assert mismatched < 0.005 * total and moved > 10  # the step changed the trained weights
