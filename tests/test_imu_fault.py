"""Injected IMU faults (training option ``imu_fault``) and the log-scale w^u head that can switch one off."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest
import torch

from frontend.net.config import TINY_NET, NetConfig
from frontend.net.model import DVINet
from frontend.net.update import IMU_WEIGHT_MAX, ImuWeightConv, imu_weight, neutral_imu_logit
from frontend.train.data import IMU_FAULT_ACCEL, IMU_FAULT_GYRO, synthetic_clip, with_imu_fault
from frontend.train.trainer import TrainConfig, Trainer, reinitialise


def test_imu_weight_spans_its_range_and_is_one_at_the_neutral_logit():
    for w_min in (0.0, 1e-6, 1e-3):
        x0 = neutral_imu_logit(w_min)
        assert float(imu_weight(torch.tensor(x0, dtype=torch.float64), w_min)) == pytest.approx(1.0, abs=1e-12)
        far = imu_weight(torch.tensor([-40.0, 40.0], dtype=torch.float64), w_min)
        assert float(far[1]) == pytest.approx(IMU_WEIGHT_MAX, rel=1e-9)
        assert float(far[0]) == pytest.approx(w_min, abs=1e-15, rel=1e-9)
    # the log-scale head is monotonic and covers decades: half-way in the logit is the geometric middle
    w = imu_weight(torch.linspace(-3, 3, 61, dtype=torch.float64), 1e-6)
    assert bool((w[1:] > w[:-1]).all())
    assert float(imu_weight(torch.tensor(0.0, dtype=torch.float64), 1e-6)) == pytest.approx((1e-6 * IMU_WEIGHT_MAX) ** 0.5)


def test_the_log_scale_head_starts_neutral_and_the_sigmoid_head_keeps_its_weights_layout():
    conv = ImuWeightConv(16, 1e-6)
    assert float(conv.weight.detach().abs().max()) == 0.0 and float(conv.bias.detach()) == pytest.approx(neutral_imu_logit(1e-6))
    model = DVINet(NetConfig(**{**TINY_NET.__dict__, "imu_weight_min": 1e-6}))
    with torch.no_grad():
        model.update.w_u.weight.normal_()
    reinitialise(model, ["update.w_u"])  # the stage-3 switch: back to w^u = 1
    assert float(model.update.w_u.weight.abs().max()) == 0.0
    net = torch.randn(3, TINY_NET.hidden, 4, 5)
    w_u = imu_weight(torch.nn.functional.adaptive_avg_pool2d(model.update.w_u(net), 1).reshape(-1), 1e-6)
    assert torch.allclose(w_u, torch.ones(3), atol=1e-6)
    # the original head: same parameter names and shapes, so every earlier checkpoint loads unchanged
    old = DVINet(TINY_NET).state_dict()
    new = model.state_dict()
    assert old.keys() == new.keys() and all(old[k].shape == new[k].shape for k in old)
    with pytest.raises(ValueError, match="imu_weight_min"):
        NetConfig(imu_weight_min=1.5)
    assert NetConfig(imu_weight_min="1e-6").imu_weight_min == 1e-6  # YAML's reading of 1e-6


def test_a_fault_offsets_one_pair_only_and_leaves_the_input_alone():
    clip = synthetic_clip(7, 64, 48, n_frames=4, edge_radius=1, n_fixed=1, with_imu=True)
    from dvi_common.synth.generator import random_clip

    c = random_clip(7, n_frames=4, width=64, height=48)
    before = c.imu.gyro.copy(), c.imu.accel.copy()
    faulty, k = with_imu_fault(c.imu, c.times, np.random.default_rng(3))
    assert np.array_equal(c.imu.gyro, before[0]) and np.array_equal(c.imu.accel, before[1])
    start = c.imu.t[c.imu.t <= c.times[k]][-1]
    inside = (c.imu.t >= start) & (c.imu.t < c.times[k + 1])
    assert inside.sum() > 2
    dg, da = faulty.gyro - c.imu.gyro, faulty.accel - c.imu.accel
    assert np.all(dg[~inside] == 0) and np.all(da[~inside] == 0)
    assert np.allclose(dg[inside], dg[inside][0]) and np.allclose(da[inside], da[inside][0])  # one constant offset
    assert IMU_FAULT_GYRO[0] <= np.linalg.norm(dg[inside][0]) <= IMU_FAULT_GYRO[1]
    assert IMU_FAULT_ACCEL[0] <= np.linalg.norm(da[inside][0]) <= IMU_FAULT_ACCEL[1]
    assert clip.imu_fault_pair is None  # imu_fault 0 (the default) injects nothing


def test_synthetic_faults_follow_the_seed_and_move_only_their_pair():
    kw = dict(n_frames=4, edge_radius=1, n_fixed=1, with_imu=True)
    clean = synthetic_clip(11, 64, 48, **kw)
    a = synthetic_clip(11, 64, 48, imu_fault=1.0, **kw)
    b = synthetic_clip(11, 64, 48, imu_fault=1.0, **kw)
    k = a.imu_fault_pair
    assert k is not None and b.imu_fault_pair == k
    for j, (dc, df) in enumerate(zip(clean.imu.deltas, a.imu.deltas)):
        moved = float((torch.as_tensor(np.asarray(dc.dR)) - torch.as_tensor(np.asarray(df.dR))).abs().max())
        assert (moved > 1e-4) == (j == k)
    with pytest.raises(ValueError, match="imu_fault"):
        synthetic_clip(11, 64, 48, imu_fault=1.5, **kw)
    with pytest.raises(ValueError, match="imu_fault"):
        Trainer("/nonexistent", TrainConfig(stage=1, imu_fault=0.5), TINY_NET)


def test_train_cli_sets_a_net_option_and_the_checkpoint_keeps_it(tmp_path):
    cfg = tmp_path / "tiny.yaml"
    cfg.write_text("net: {fdim: 16, hidden: 16, cdim: 16, corr_levels: 2, corr_radius: 2, adim: 4, unet_base: 8,"
                   " enc_base: 8}\ntrain: {width: 64, height: 48, frames: 3, iters: 2, edge_radius: 1}\n")
    base = [sys.executable, "-m", "dvi_slam.cli", "train", "--config", str(cfg), "--device", "cpu", "--quiet", "--no-plot",
            "--steps", "1"]
    r = subprocess.run(base + ["--stage", "1", "--out", str(tmp_path / "s1")], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    r = subprocess.run(base + ["--stage", "3", "--out", str(tmp_path / "s3"), "--init-from", str(tmp_path / "s1" / "last.pt"),
                               "--net-set", "imu_weight_min=1e-6", "--set", "reinit=update.w_u", "--set", "imu_fault=1"],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    ck = torch.load(tmp_path / "s3" / "last.pt", map_location="cpu", weights_only=False)
    assert ck["net_config"]["imu_weight_min"] == 1e-6 and ck["train_config"]["imu_fault"] == 1.0
    r = subprocess.run(base + ["--stage", "1", "--out", str(tmp_path / "bad"), "--net-set", "imu_weight_min=2"],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode != 0 and "imu_weight_min" in r.stderr


def test_the_residual_input_starts_silent_and_then_lowers_w_u_where_the_targets_disagree():
    from frontend.net.update import load_weights

    cfg = NetConfig(**{**TINY_NET.__dict__, "imu_weight_min": 1e-6, "imu_weight_residual": True})
    torch.manual_seed(0)
    plain = DVINet(NetConfig(**{**TINY_NET.__dict__, "imu_weight_min": 1e-6}))
    with_res = DVINet(cfg)
    load_weights(with_res, plain.state_dict())  # a checkpoint from before the option: the new factor stays 0
    assert float(with_res.update.w_u_residual) == 0.0
    E, h, w = 2, 4, 5
    net = torch.randn(E, TINY_NET.hidden, h, w)
    inp = torch.randn(E, TINY_NET.cdim, h, w)
    corr = torch.randn(E, TINY_NET.corr_channels, h, w)
    motion = torch.zeros(E, 4, h, w)
    motion[1, 2] = 3.0  # edge 1: the previous targets 3 grid px off the solver's correspondences
    with torch.no_grad():
        a = plain.update(net, inp, corr, motion)[4]
        b = with_res.update(net, inp, corr, motion)[4]
        assert torch.equal(a, b)
        with_res.update.w_u_residual.fill_(-1.0)
        c = with_res.update(net, inp, corr, motion)[4]
    assert float(c[0]) == pytest.approx(float(a[0]), rel=1e-6)  # no residual: unchanged
    assert float(c[1]) < 0.5 * float(a[1])
    broken = {k: v for k, v in plain.state_dict().items() if k != "update.delta.0.weight"}
    with pytest.raises(RuntimeError, match="missing"):
        load_weights(with_res, broken)


def test_onnx_runs_the_log_scale_residual_head_as_torch_does(tmp_path):
    pytest.importorskip("onnxruntime")
    from frontend.clip_solver import run_clip
    from frontend.onnx_runtime import OnnxDVINet, export_onnx

    cfg = NetConfig(**{**TINY_NET.__dict__, "imu_weight_min": 1e-6, "imu_weight_residual": True})
    torch.manual_seed(0)
    m = DVINet(cfg).eval()
    with torch.no_grad():  # a head that is not at its neutral start
        m.update.w_u.weight.normal_(std=0.5)
        m.update.w_u_residual.fill_(-0.7)
    export_onnx(m, tmp_path, 64, 96)
    om = OnnxDVINet(tmp_path, cfg)
    vi = synthetic_clip(7, 96, 64, n_frames=3, edge_radius=1, n_fixed=1, with_imu=True, imu_fault=1.0)
    with torch.no_grad():
        rt = run_clip(m, vi.images, vi.intr, vi.G0, vi.disps0, vi.ii, vi.jj, 1, 3, imu=vi.imu, imu_mode="learned", vel0=vi.vel0)
        ro = run_clip(om, vi.images, vi.intr, vi.G0, vi.disps0, vi.ii, vi.jj, 1, 3, imu=vi.imu, imu_mode="learned", vel0=vi.vel0)
    for a, b in zip(rt.states, ro.states):
        assert (a.w_u - b.w_u).abs().max() < 1e-4 * max(1.0, float(a.w_u.abs().max()))
        assert (a.target - b.target).abs().max() < 1e-4
    assert float(rt.states[-1].w_u.std()) > 0  # the head is really in play


def test_stage3_train_all_trains_every_module_with_the_rest_at_a_lower_rate(tmp_path):
    from frontend.train.trainer import save_checkpoint

    torch.manual_seed(0)
    prev = tmp_path / "stage2.pt"
    save_checkpoint(prev, DVINet(TINY_NET), None, None, 0, TINY_NET, TrainConfig(stage=2))
    cfg = TrainConfig(stage=3, steps=4, width=64, height=48, frames=3, iters=2, edge_radius=1, lr=1e-2,
                      init_from=str(prev), train_all=True, rest_lr_scale=0.1, imu_fault=1.0)
    tr = Trainer(tmp_path / "s3", cfg, TINY_NET)
    before = {k: v.clone() for k, v in tr.model.state_dict().items()}
    tr.train_step()
    after = tr.model.state_dict()
    assert not torch.equal(before["update.w_u.weight"], after["update.w_u.weight"])
    frozen_before = [k for k in before if k.startswith(("fnet", "update.gru")) and before[k].is_floating_point()]
    assert frozen_before and any(not torch.equal(before[k], after[k]) for k in frozen_before)  # nothing is fixed
    own, rest = tr.opt.param_groups
    assert len(own["params"]) == 2 and own["lr"] == pytest.approx(10 * rest["lr"])
    with pytest.raises(ValueError, match="train_all is for stage 3"):
        Trainer(tmp_path / "s1", TrainConfig(stage=1, train_all=True), TINY_NET)
