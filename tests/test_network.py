"""DVI network: shapes and ranges, correlation lookup, training step, exact resume, ONNX parity."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from frontend.clip_solver import clip_edges, fm_scale_for, run_clip
from frontend.net.config import TINY_NET as TINY
from frontend.net.corr import CorrPyramid, window_lookup
from frontend.net.model import DVINet
from frontend.train.data import synthetic_clip
from frontend.train.losses import clip_loss
from frontend.train.trainer import TrainConfig, Trainer


def test_shapes_and_ranges():
    torch.manual_seed(0)
    m = DVINet(TINY)
    img = torch.rand(3, 1, 64, 96)
    e = m.encode(img)
    assert e.fmap.shape == (3, 16, 8, 12) and e.net0.shape == (3, 16, 8, 12) and e.app.shape == (3, 4, 64, 96)
    ii, jj = clip_edges(3, 1)
    corr = m.correlation(e, ii, jj)
    from frontend.projective import coords_grid
    c = corr(coords_grid(8, 12).expand(len(ii), 8, 12, 2))
    assert c.shape == (len(ii), TINY.corr_channels, 8, 12)
    net, delta, w_r, w_f, w_u = m.update(e.net0[ii], e.inp[ii], c, torch.zeros(len(ii), 4, 8, 12))
    assert delta.shape == (len(ii), 2, 8, 12) and w_f.shape == (len(ii), 1, 8, 12) and w_u.shape == (len(ii),)
    assert (w_r > 0).all() and (w_r < 1).all() and (w_u > 0).all() and (w_u < 2).all()
    with pytest.raises(ValueError):
        m.encode(torch.rand(1, 1, 60, 96))


def test_correlation_lookup_is_feature_dot_product():
    g = torch.Generator().manual_seed(1)
    f1, f2 = torch.randn(1, 8, 6, 7, generator=g), torch.randn(1, 8, 6, 7, generator=g)
    pyr = CorrPyramid(f1, f2, levels=1, radius=1)
    coords = torch.zeros(1, 6, 7, 2)
    coords[..., 0], coords[..., 1] = 3.0, 2.0  # every source pixel looks up around target (3, 2)
    out = pyr(coords)  # (1, 9, 6, 7); the centre of the window is channel 4
    expected = (f1[0, :, 4, 5] * f2[0, :, 2, 3]).sum() / 8**0.5
    assert torch.allclose(out[0, 4, 4, 5], expected, atol=1e-5)
    expected_right = (f1[0, :, 4, 5] * f2[0, :, 2, 4]).sum() / 8**0.5  # dx = +1 -> channel 5
    assert torch.allclose(out[0, 5, 4, 5], expected_right, atol=1e-5)


def test_window_lookup_matches_grid_sample_values_and_gradients():
    """The gather lookup is bilinear sampling with zero padding: same values and the same gradients (in the
    maps and in the points) as ``grid_sample`` on the window's points, inside, across and beyond the border."""
    g = torch.Generator().manual_seed(2)
    vol = torch.randn(300, 5, 7, dtype=torch.float64, generator=g).requires_grad_()
    c = torch.rand(300, 2, dtype=torch.float64, generator=g) * torch.tensor([14.0, 11.0]) - 3.5
    c[:3] = torch.tensor([[3.0, 2.0], [-40.0, 1.0], [2.0, 1e6]], dtype=torch.float64)  # on grid, far out
    c.requires_grad_()
    r = 2
    d = torch.arange(-r, r + 1, dtype=torch.float64)
    dy, dx = torch.meshgrid(d, d, indexing="ij")
    pts = c[:, None, None, :] + torch.stack([dx, dy], -1).reshape(1, -1, 1, 2)
    grid = torch.stack([2 * pts[..., 0] / 6 - 1, 2 * pts[..., 1] / 4 - 1], -1)
    ref = F.grid_sample(vol[:, None], grid, mode="bilinear", padding_mode="zeros", align_corners=True).reshape(300, -1)
    out = window_lookup(vol, c, r)
    assert out.shape == ref.shape and torch.allclose(out, ref, atol=1e-12)
    assert out[1].abs().max() == 0 and out[2].abs().max() == 0
    w = torch.randn(out.shape, dtype=torch.float64, generator=g)
    ga = torch.autograd.grad((out * w).sum(), (vol, c))
    gb = torch.autograd.grad((ref * w).sum(), (vol, c))
    assert torch.allclose(ga[0], gb[0], atol=1e-12)
    # on a grid line bilinear sampling has a kink: either one-sided slope is right, so row 0 is left out
    assert torch.allclose(ga[1][1:], gb[1][1:], atol=1e-12)
    nan = window_lookup(vol.detach(), torch.tensor([[float("nan"), 1.0]], dtype=torch.float64).expand(300, 2), r)
    assert torch.isfinite(nan).all()
    # a map one pixel wide (a coarse pyramid level of a tiny image) reads zeros beside its column, as any map
    column = torch.arange(1.0, 4.0).reshape(1, 3, 1)
    out = window_lookup(column, torch.tensor([[0.0, 1.0]]), 1).reshape(3, 3)
    assert torch.equal(out, torch.tensor([[0.0, 1.0, 0.0], [0.0, 2.0, 0.0], [0.0, 3.0, 0.0]]))


def test_fm_schedule():
    assert fm_scale_for("off", 5, 15, 1.0) == 0.0
    assert fm_scale_for("fixed", 0, 15, 1.0) == 1.0
    s = [fm_scale_for("schedule", k, 15, 1.0) for k in range(15)]
    assert s[0] == 0.0 and s[-1] == 1.0 and all(a <= b for a, b in zip(s, s[1:]))


def test_training_steps_reduce_loss_on_a_fixed_clip():
    torch.manual_seed(0)
    m = DVINet(TINY)
    clip = synthetic_clip(123, 96, 64, n_frames=3, edge_radius=1)
    opt = torch.optim.Adam(m.parameters(), 2e-3)  # 3e-3 bounced once the motion input had its residual channels
    losses = []
    for _ in range(15):
        res = run_clip(m, clip.images, clip.intr, clip.G0, clip.disps0, clip.ii, clip.jj, 2, 2)
        loss, _ = clip_loss(res.states, clip.G_gt, clip.coords_gt, clip.valid_gt, clip.ii, clip.jj)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(float(loss))
    assert np.mean(losses[-3:]) < 0.7 * np.mean(losses[:3]), losses


def test_resume_is_exact(tmp_path, whole_and_resumed):
    cfg = dict(stage=1, steps=3, width=64, height=48, frames=3, iters=2, edge_radius=1, checkpoint_every=1)
    a, b2, resumed_at = whole_and_resumed(cfg, 2)
    assert resumed_at == 2  # resumed from last.pt
    for (na, pa), (nb, pb) in zip(a.model.state_dict().items(), b2.model.state_dict().items()):
        assert torch.equal(pa, pb), na
    assert (tmp_path / "resumed" / "log.csv").read_text().count("\n") == 4  # header + 3 steps
    # a stage mismatch in the same folder is refused
    with pytest.raises(ValueError, match="stage-1 run"):
        Trainer(tmp_path / "resumed", TrainConfig(**{**cfg, "stage": 2, "init_from": "x"}), TINY)


def test_onnx_matches_torch(tmp_path):
    pytest.importorskip("onnxruntime")
    from frontend.onnx_runtime import OnnxDVINet, export_onnx

    torch.manual_seed(0)
    m = DVINet(TINY).eval()
    export_onnx(m, tmp_path, 64, 96)
    om = OnnxDVINet(tmp_path, TINY)
    clip = synthetic_clip(7, 96, 64, n_frames=3, edge_radius=1)
    with torch.no_grad():
        rt = run_clip(m, clip.images, clip.intr, clip.G0, clip.disps0, clip.ii, clip.jj, 2, 3, fm_mode="learned")
        ro = run_clip(om, clip.images, clip.intr, clip.G0, clip.disps0, clip.ii, clip.jj, 2, 3, fm_mode="learned")
    for a, b in zip(rt.states, ro.states):
        assert (a.target - b.target).abs().max() < 1e-4
        assert (a.w_r - b.w_r).abs().max() < 1e-4 and (a.w_f - b.w_f).abs().max() < 1e-4
        assert (a.w_u - b.w_u).abs().max() < 1e-4


def test_stage3_step_trains_only_imu_confidence(tmp_path):
    from frontend.train.trainer import save_checkpoint

    torch.manual_seed(0)
    prev = tmp_path / "stage2.pt"
    save_checkpoint(prev, DVINet(TINY), None, None, 0, TINY, TrainConfig(stage=2))
    cfg = TrainConfig(stage=3, steps=1, width=64, height=48, frames=3, iters=2, edge_radius=1, lr=1e-2,
                      init_from=str(prev))
    with pytest.raises(ValueError, match="init-from"):
        Trainer(tmp_path / "s3x", TrainConfig(stage=3), TINY)
    tr = Trainer(tmp_path / "s3", cfg, TINY)
    before = {k: v.clone() for k, v in tr.model.state_dict().items()}
    m = tr.train_step()
    assert np.isfinite(m["loss"])
    changed = {k for k, v in tr.model.state_dict().items() if not torch.equal(v, before[k])}
    assert changed and all(k.startswith("update.w_u") for k in changed), changed
    assert set(tr.phase_seconds) == {"data", "forward", "backward", "optimiser"}
    assert all(v > 0 for v in tr.phase_seconds.values())


def test_trainable_from_replaces_only_the_stage_modules(tmp_path):
    from frontend.train.trainer import save_checkpoint

    torch.manual_seed(0)
    base, other = DVINet(TINY), DVINet(TINY)
    save_checkpoint(tmp_path / "s1.pt", base, None, None, 0, TINY, TrainConfig(stage=1))
    save_checkpoint(tmp_path / "s2.pt", other, None, None, 0, TINY, TrainConfig(stage=2))
    cfg = TrainConfig(stage=2, steps=1, width=64, height=48, frames=3, iters=2, edge_radius=1,
                      init_from=str(tmp_path / "s1.pt"), trainable_from=str(tmp_path / "s2.pt"))
    got = Trainer(tmp_path / "run", cfg, TINY).model.state_dict()
    for k, v in got.items():
        src = other if k.startswith(("unet", "update.w_f")) else base
        assert torch.equal(v, src.state_dict()[k]), k
    assert any(k.startswith("unet") for k in got) and any(k.startswith("update.w_f") for k in got)
    with pytest.raises(ValueError, match="replaces part of the --init-from"):
        Trainer(tmp_path / "run1", replace(cfg, stage=1, init_from=""), TINY)
    bigger = DVINet(replace(TINY, unet_base=TINY.unet_base * 2))
    save_checkpoint(tmp_path / "big.pt", bigger, None, None, 0, TINY, TrainConfig(stage=2))
    with pytest.raises(ValueError, match="other shapes"):
        Trainer(tmp_path / "run2", replace(cfg, trainable_from=str(tmp_path / "big.pt")), TINY)


def test_eval_clips_reports_errors_for_each_mode():
    from frontend.evaluate_clips import ClipEvalSettings, evaluate_clips, synthetic_clips

    torch.manual_seed(0)
    m = DVINet(TINY).eval()
    for fm, imu in (("off", "off"), ("learned", "fixed")):
        s = ClipEvalSettings(clips=1, frames=3, iters=2, width=64, height=48, fm_mode=fm, imu_mode=imu)
        out = evaluate_clips(m, synthetic_clips(s), s)
        assert out["clips"] == 1 and out["pose_err_init"] > 0 and np.isfinite(out["pose_err_final"])
        assert out["flow_epe_init"] > 0 and np.isfinite(out["flow_epe_final"])
        assert len(out["per_clip"]) == 1 and out["per_clip"][0]["pose_err_final"] == out["pose_err_final"]
        assert len(out["pose_err_per_iter"]) == 2
        assert out["pose_err_per_iter"][-1] == pytest.approx(out["pose_err_final"], abs=1e-5)


def test_device_selection_and_clip_placement():
    from frontend.device import resolve_device

    assert resolve_device("cpu").type == "cpu"
    assert resolve_device("auto").type == ("cuda" if torch.cuda.is_available() else "cpu")
    if not torch.cuda.is_available():
        with pytest.raises(ValueError, match="no CUDA"):
            resolve_device("cuda")
    ct = synthetic_clip(5, 64, 48, 3, edge_radius=1, n_fixed=1, with_imu=True)
    moved = ct.to("meta")  # every tensor, IMU deltas included, must follow the clip
    tensors = [v for v in vars(moved).values() if isinstance(v, torch.Tensor)]
    imu = moved.imu
    tensors += [imu.T_bc, imu.gravity, imu.weight, imu.bias_prior_sigma]
    tensors += [v for d in imu.deltas for v in vars(d).values() if isinstance(v, torch.Tensor)]
    assert len(tensors) > 20 and all(t.device.type == "meta" for t in tensors)
    assert ct.images.device.type == "cpu"  # the original is untouched


def test_static_context_terms_give_the_same_update():
    torch.manual_seed(0)
    upd = DVINet(TINY).update
    E, h, w = 3, 6, 8
    net = torch.randn(E, TINY.hidden, h, w)
    inp = torch.randn(E, TINY.cdim, h, w)
    corr = torch.randn(E, TINY.corr_channels, h, w)
    motion = torch.randn(E, 4, h, w)
    full = upd(net, inp, corr, motion)
    fast = upd(net, inp, corr, motion, upd.static_terms(inp))
    for a, b in zip(full, fast):
        assert torch.allclose(a, b, atol=1e-5)


def test_flow_warmup_learns_to_refine_and_trains_only_flow_modules(tmp_path):
    from frontend.train.flow_pretrain import FlowPretrainSettings, flow_refine_loss, start_coords

    clip = synthetic_clip(321, 96, 64, n_frames=3, edge_radius=1)
    a, b = start_coords(clip, torch.Generator().manual_seed(5)), start_coords(clip, torch.Generator().manual_seed(5))
    assert torch.equal(a, b)  # the perturbation is a function of the seed (exact resume)
    torch.manual_seed(0)
    m = DVINet(TINY)
    opt = torch.optim.Adam(m.parameters(), 3e-3)
    s = FlowPretrainSettings(iters=3, train_init_share=0.0)
    errs = []
    for _ in range(25):
        loss, met = flow_refine_loss(m, clip, torch.Generator().manual_seed(1), s)  # same start each time
        opt.zero_grad()
        loss.backward()
        opt.step()
        errs.append(met["target_epe"])
    assert met["start_epe"] > 0.1
    assert np.mean(errs[-3:]) < 0.6 * np.mean(errs[:3]), errs
    assert np.mean(errs[-3:]) < met["start_epe"]  # the refined targets beat the starting correspondences

    cfg = TrainConfig(stage=0, steps=2, width=64, height=48, frames=3, iters=2, edge_radius=1, lr=1e-2)
    tr = Trainer(tmp_path / "s0", cfg, TINY)
    before = {k: v.clone() for k, v in tr.model.state_dict().items()}
    tr.run(progress=False)
    changed = {k for k, v in tr.model.state_dict().items() if not torch.equal(v, before[k])}
    assert any(k.startswith("fnet") for k in changed) and any(k.startswith("update.gru") for k in changed)
    assert not any(k.startswith(("update.w_r", "update.w_f", "update.w_u", "unet")) for k in changed), changed
    rows = (tmp_path / "s0" / "log.csv").read_text().splitlines()
    assert len(rows) == 3 and "start_epe" in rows[0]


def test_bf16_network_layers_stay_close_to_full_precision():
    from frontend.train.trainer import train_config_from

    torch.manual_seed(0)
    m = DVINet(TINY).eval()
    clip = synthetic_clip(11, 96, 64, n_frames=3, edge_radius=1)
    args = (m, clip.images, clip.intr, clip.G0, clip.disps0, clip.ii, clip.jj, 2, 3)
    with torch.no_grad():
        full = run_clip(*args)
        low = run_clip(*args, net_dtype=torch.bfloat16)
    for a, b in zip(full.states, low.states):
        assert b.target.dtype == torch.float32 and b.G.dtype == torch.float32
        assert (a.target - b.target).abs().max() < 0.05  # grid px
        assert (a.w_r - b.w_r).abs().max() < 0.02
    assert not torch.equal(full.states[-1].target, low.states[-1].target)  # the layers really ran in bf16
    with pytest.raises(ValueError, match="autocast must be"):
        train_config_from({"autocast": "fp8"})


def test_fast_layout_changes_strides_not_values():
    from frontend.clip_solver import NetInPrecision, use_fast_layout

    torch.manual_seed(0)
    m = DVINet(TINY).eval()
    clip = synthetic_clip(11, 96, 64, n_frames=3, edge_radius=1)
    args = (clip.images, clip.intr, clip.G0, clip.disps0, clip.ii, clip.jj, 2, 2)
    with torch.no_grad():
        before = run_clip(m, *args)
        use_fast_layout(m, torch.device("cpu"), None)  # float32: left as it is
        assert m.update.gru.convz.weight.is_contiguous()
        use_fast_layout(m, torch.device("cpu"), torch.bfloat16)
        w = m.update.gru.convz.weight
        assert not w.is_contiguous() and w.is_contiguous(memory_format=torch.channels_last)
        after = run_clip(m, *args)
        wrapped = NetInPrecision(DVINet(TINY), torch.bfloat16)  # the wrapper converts its (CPU) network too
        assert wrapped.model.fnet.stem[0].weight.is_contiguous(memory_format=torch.channels_last)
    for a, b in zip(before.states, after.states):
        assert torch.allclose(a.target, b.target, atol=1e-4) and torch.allclose(a.w_r, b.w_r, atol=1e-5)
    state = m.state_dict()  # a checkpoint of a converted network loads into a plain one
    plain = DVINet(TINY)
    plain.load_state_dict(state)
    assert torch.equal(plain.update.gru.convz.weight, m.update.gru.convz.weight)


def test_confidence_command_writes_maps_curve_and_summary(tmp_path):
    import json
    import subprocess
    import sys

    from PIL import Image

    cfg = TrainConfig(stage=1, steps=1, width=64, height=48, frames=7, iters=1, edge_radius=1)
    torch.manual_seed(0)
    Trainer(tmp_path / "run", cfg, TINY).run(progress=False)
    r = subprocess.run([sys.executable, "-m", "dvi_slam.cli", "confidence", "synthetic", "--weights",
                        str(tmp_path / "run" / "last.pt"), "--iters", "3", "--clips", "2", "--out",
                        str(tmp_path / "conf")], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout.strip().splitlines()[-1])["clips"] == 2
    summ = json.loads((tmp_path / "conf" / "summary.json").read_text())
    assert summ["clips"] == 2 and summ["split"] == "held-out"
    assert summ["iteration"] == [1, 2, 3]
    assert all(0.0 < v < 1.0 for v in summ["mean_w_r"] + summ["mean_w_f"])
    assert all(0.0 <= g <= f for g, f in zip(summ["mean_w_f_gated"], summ["mean_w_f"]))
    for key in ("fm_information_share", "fm_information_share_translation", "fm_information_share_rotation"):
        assert len(summ[key]) == 3 and all(0.0 <= v <= 1.0 for v in summ[key])
    for name in ("maps.png", "curve.png"):
        with Image.open(tmp_path / "conf" / name) as im:
            assert im.size[0] > 100


def test_mean_confidence_summary_averages_per_iteration():
    from frontend.confidence_plots import mean_confidence_summary

    a = {"iteration": [1, 2], "mean_w_r": [0.2, 0.4], "mean_w_f": [0.6, 0.0], "mean_w_f_gated": [0.0, 0.0]}
    b = {"iteration": [1, 2], "mean_w_r": [0.4, 0.0], "mean_w_f": [0.2, 0.2], "mean_w_f_gated": [0.0, 0.1]}
    m = mean_confidence_summary([a, b])
    assert m["iteration"] == [1, 2]
    assert np.allclose(m["mean_w_r"], [0.3, 0.2]) and np.allclose(m["mean_w_f"], [0.4, 0.1])
    assert np.allclose(m["mean_w_f_gated"], [0.0, 0.05])
    with pytest.raises(ValueError, match="iteration counts"):
        mean_confidence_summary([a, {**b, "iteration": [1, 2, 3]}])
    with pytest.raises(ValueError, match="different curves"):
        mean_confidence_summary([a, {**b, "fm_information_share": [0.1, 0.2]}])
    assert "fm_information_share" not in m
    m = mean_confidence_summary([{**a, "fm_information_share": [0.0, 0.2]}, {**b, "fm_information_share": [0.2, 0.4]}])
    assert np.allclose(m["fm_information_share"], [0.1, 0.3])
    with pytest.raises(ValueError, match="no confidence"):
        mean_confidence_summary([])


def test_gated_feature_metric_confidence_follows_the_basin_gate():
    """The gated curve is w^f where the flow sits inside the features' basin, 0 outside it, and scaled by the
    iteration's feature-metric scale; it is evaluated at the projection the iteration started from, on the
    points valid and inside the image there, as the solver's feature-metric rows are."""
    from frontend.clip_solver import ClipResult, IterationState
    from frontend.confidence_plots import confidence_summary
    from frontend.dba import FM_BASIN_PX, GRID_STRIDE

    E, h, w = 2, 3, 4
    start = torch.stack(torch.meshgrid(torch.arange(w, dtype=torch.float32), torch.arange(h, dtype=torch.float32),
                                       indexing="xy"), -1).expand(E, h, w, 2)  # every point inside the image
    ones = torch.ones(E, h, w)
    app = torch.zeros(3, 2, GRID_STRIDE * h, GRID_STRIDE * w)

    def state(offset_px: float, scale: float, coords_start=start, valid_start=ones) -> IterationState:
        # the target sits offset_px (full resolution) from where the iteration's first step linearised
        target = coords_start + offset_px / GRID_STRIDE
        return IterationState(G=torch.eye(4).expand(3, 4, 4), disps=torch.ones(3, h, w), coords=target,
                              valid=ones, target=target, w_r=torch.full((E, h, w, 2), 0.5),
                              w_f=torch.full((E, h, w), 0.8), w_u=torch.ones(E), fm_scale=scale,
                              coords_start=coords_start, valid_start=valid_start)

    res = ClipResult([state(2.0 * FM_BASIN_PX, 1.0), state(0.0, 1.0), state(0.0, 0.5), state(0.0, 0.0)], app)
    summ = confidence_summary(res)
    assert np.allclose(summ["mean_w_f"], [0.8] * 4) and np.allclose(summ["mean_w_r"], [0.5] * 4)
    assert np.allclose(summ["mean_w_f_gated"], [0.0, 0.8, 0.4, 0.0])
    half = confidence_summary(ClipResult([state(0.5 * FM_BASIN_PX / np.sqrt(2.0), 1.0)], app))
    # the offset is along both axes, so the misfit is half the basin: the biweight is 0.75^2 per factor
    assert np.isclose(half["mean_w_f_gated"][0], 0.8 * 0.75 ** 4)
    assert np.allclose(confidence_summary(res, gate_px=0.0)["mean_w_f_gated"], [0.8, 0.8, 0.4, 0.0])
    # a point outside the image where the step linearised has no feature-metric row: it counts as 0 there
    outside = start.clone()
    outside[0, 0, 0] = torch.tensor([-1.0, 0.0])
    assert np.isclose(confidence_summary(ClipResult([state(0.0, 1.0, outside)], app))["mean_w_f_gated"][0],
                      0.8 * (E * h * w - 1) / (E * h * w))
    # the mean runs over the points valid at the start of the iteration, not at its end
    valid_start = ones.clone()
    valid_start[1] = 0.0
    st = state(0.0, 1.0, valid_start=valid_start)
    st.w_f[1] = 0.2  # only on the edge invalid at the start
    one_edge = confidence_summary(ClipResult([st], app))
    assert np.isclose(one_edge["mean_w_f_gated"][0], 0.8) and np.isclose(one_edge["mean_w_f"][0], 0.5)
    # no appearance features: the clip ran without the factor
    assert confidence_summary(ClipResult(res.states, None))["mean_w_f_gated"] == [0.0] * 4


def test_eval_clips_validation_split_uses_its_own_seeds(tmp_path):
    import json
    import subprocess
    import sys

    from frontend.train.data import HELD_OUT_SEED_START, VALIDATION_SEED_START

    cfg = TrainConfig(stage=1, steps=1, width=64, height=48, frames=7, iters=1, edge_radius=1, ema_decay=0.5)
    torch.manual_seed(0)
    Trainer(tmp_path / "run", cfg, TINY).run(progress=False)
    out = {}
    for split, extra in (("held-out", []), ("validation", []), ("raw", ["--raw-weights"])):
        r = subprocess.run([sys.executable, "-m", "dvi_slam.cli", "eval-clips", "synthetic", "--weights",
                            str(tmp_path / "run" / "last.pt"), "--clips", "2", "--iters", "1", "--split",
                            "held-out" if split == "raw" else split, "--json", *extra],
                           capture_output=True, text=True, timeout=300)
        assert r.returncode == 0, r.stderr
        out[split] = json.loads(r.stdout)
    assert out["held-out"]["averaged"] and not out["raw"]["averaged"]
    assert out["held-out"]["first_seed"] == HELD_OUT_SEED_START
    assert out["validation"]["first_seed"] == VALIDATION_SEED_START
    assert out["held-out"]["pose_err_init"] != out["validation"]["pose_err_init"]  # other worlds
    assert out["held-out"]["resolution"] == "64x48"  # the checkpoint's training size by default


def test_eval_clips_resolution_overrides_the_training_size(tmp_path):
    import json
    import subprocess
    import sys

    from dvi_slam.cli import EXIT_BAD_INPUT

    cfg = TrainConfig(stage=1, steps=1, width=64, height=48, frames=7, iters=1, edge_radius=1)
    torch.manual_seed(0)
    Trainer(tmp_path / "run", cfg, TINY).run(progress=False)
    base = [sys.executable, "-m", "dvi_slam.cli", "eval-clips", "synthetic", "--weights", str(tmp_path / "run" / "last.pt"),
            "--clips", "1", "--iters", "1", "--json"]
    out = {}
    for size in ("64x48", "96x64"):
        r = subprocess.run(base + ["--resolution", size], capture_output=True, text=True, timeout=300)
        assert r.returncode == 0, r.stderr
        out[size] = json.loads(r.stdout)
        assert out[size]["resolution"] == size and out[size]["step"] == 1
    # the same world seeds rendered at another size: other images, another frame step, another clip
    assert out["96x64"]["flow_epe_init"] != out["64x48"]["flow_epe_init"]
    bad = subprocess.run(base + ["--resolution", "90x64"], capture_output=True, text=True, timeout=300)
    assert bad.returncode == EXIT_BAD_INPUT and "multiple of 8" in bad.stderr


def test_bench_dba_oracle_at_another_resolution(tmp_path):
    """The oracle (ground-truth correspondences + noise, no network) reduces the error and records its size."""
    import json
    import subprocess
    import sys
    from pathlib import Path

    script = Path(__file__).resolve().parents[1] / "launch_scripts" / "bench_dba_oracle.py"
    res = {}
    for size in ("96x64", "128x96"):
        out = tmp_path / f"oracle_{size}.json"
        r = subprocess.run([sys.executable, str(script), "--clips", "1", "--sigmas", "0.05", "--resolution", size,
                            "--out", str(out)], capture_output=True, text=True, timeout=300)
        assert r.returncode == 0, r.stderr
        res[size] = json.loads(out.read_text())
        assert res[size]["resolution"] == size
        assert res[size]["rows"][0]["pose_err_final"] < 0.5 * res[size]["rows"][0]["pose_err_init"]
    # another size renders other images and grids: the same run would give the same answer
    assert res["128x96"]["rows"][0]["pose_err_final"] != res["96x64"]["rows"][0]["pose_err_final"]
    bad = subprocess.run([sys.executable, str(script), "--resolution", "90x64", "--out", str(tmp_path / "x.json")],
                         capture_output=True, text=True, timeout=300)
    assert bad.returncode != 0 and "multiple of 8" in bad.stderr


def test_bench_fixed_point_writes_both_errors_per_clip(bench_on_tiny_checkpoint):
    d = bench_on_tiny_checkpoint("bench_fixed_point.py", 2)
    assert d["clips"] == 2 and len(d["per_clip"]) == 2
    for row in d["per_clip"]:
        assert all(np.isfinite(v) for k, v in row.items() if k != "weight_unseen")  # NaN if every point is seen
        assert row["pose_err_init"] > 0 and row["target_epe_at_truth_grid_px"] >= 0
        assert row["pose_err_fixed_point_from_truth"] >= 0 and 0 < row["weight_seen"] < 1


def test_solver_grad_trains_an_early_weight_by_the_later_iterations():
    """The last iteration's pose depends on the first iteration's w^f through the solver's state: with
    ``solver_grad`` that dependence has a gradient, without it (DROID's truncation) it has none. The
    visual-inertial step is linearised on the detached state, so the option refuses it."""
    torch.manual_seed(0)
    m = DVINet(TINY)
    clip = synthetic_clip(5, 96, 64, n_frames=3, edge_radius=1)
    args = (m, clip.images, clip.intr, clip.G0, clip.disps0, clip.ii, clip.jj, 2, 3)
    grads = []
    for solver_grad in (False, True):
        head_out = []  # the w^f head's logits, one per iteration
        hook = m.update.w_f.register_forward_hook(lambda mod, inp, out: head_out.append(out))
        res = run_clip(*args, fm_mode="learned", solver_grad=solver_grad)
        hook.remove()
        head_out[0].retain_grad()
        res.states[-1].G[2, :3, 3].sum().backward()
        grads.append(head_out[0].grad)
    assert grads[0] is None or float(grads[0].abs().max()) == 0.0
    assert grads[1] is not None and float(grads[1].abs().max()) > 0.0
    vi = synthetic_clip(5, 96, 64, n_frames=3, edge_radius=1, n_fixed=1, with_imu=True)
    with pytest.raises(ValueError, match="solver_grad is for visual clips"):
        run_clip(m, vi.images, vi.intr, vi.G0, vi.disps0, vi.ii, vi.jj, 1, 2, imu=vi.imu, imu_mode="learned",
                 vel0=vi.vel0, solver_grad=True)


def test_imu_weight_scale_reaches_the_visual_inertial_solve():
    """Scale 1 is the default solve to the bit; a much smaller IMU weight moves the free poses; a weight
    scale that is not positive is refused."""
    torch.manual_seed(0)
    m = DVINet(TINY).eval()
    vi = synthetic_clip(5, 96, 64, n_frames=3, edge_radius=1, n_fixed=1, with_imu=True)
    args = (m, vi.images, vi.intr, vi.G0, vi.disps0, vi.ii, vi.jj, 1, 2)
    with torch.no_grad():
        base = run_clip(*args, imu=vi.imu, imu_mode="fixed", vel0=vi.vel0).states[-1].G
        same = run_clip(*args, imu=vi.imu, imu_mode="fixed", vel0=vi.vel0, imu_weight_scale=1.0).states[-1].G
        weak = run_clip(*args, imu=vi.imu, imu_mode="fixed", vel0=vi.vel0, imu_weight_scale=1e-6).states[-1].G
    assert torch.equal(base, same)
    assert float((weak[1:, :3, 3] - base[1:, :3, 3]).abs().max()) > 1e-4
    for bad in (0.0, -1.0, float("nan")):
        with pytest.raises(ValueError, match="imu_weight_scale"):
            run_clip(*args, imu=vi.imu, imu_mode="fixed", vel0=vi.vel0, imu_weight_scale=bad)


def test_a_non_finite_gradient_skips_the_step_and_keeps_the_weights(tmp_path):
    cfg = TrainConfig(stage=1, steps=2, width=64, height=48, frames=3, iters=2, edge_radius=1, lr=1e-2)
    torch.manual_seed(0)
    tr = Trainer(tmp_path / "run", cfg, TINY)
    w = tr.model.update.delta[0].weight
    before = w.detach().clone()
    hook = w.register_hook(lambda g: torch.full_like(g, float("nan")))  # finite loss, NaN gradient
    out = tr.train_step()
    hook.remove()
    assert np.isfinite(out["loss"])
    assert torch.equal(w.detach(), before)
    assert all(p.grad is None for p in tr.model.parameters())
    tr.train_step()  # the next step trains again
    assert not torch.equal(w.detach(), before)
    with pytest.raises(ValueError, match="solver_grad is for the visual stages"):
        Trainer(tmp_path / "s3", TrainConfig(stage=3, init_from=str(tmp_path / "x.pt"), solver_grad=True), TINY)


def test_joined_single_edge_pyramids_read_as_one_pyramid():
    """Kept per-edge pyramids (views, copies) joined read exactly what one pyramid over all edges reads."""
    g = torch.Generator().manual_seed(3)
    f1, f2 = torch.randn(4, 8, 6, 7, generator=g), torch.randn(4, 8, 6, 7, generator=g)
    whole = CorrPyramid(f1, f2, levels=3, radius=2)
    coords = torch.rand(4, 6, 7, 2, generator=g) * torch.tensor([9.0, 8.0]) - 1.0
    pieces = [whole.edge(0).copy(), whole.edge(1), CorrPyramid(f1[2:], f2[2:], levels=3, radius=2)]
    joined = CorrPyramid.join(pieces)
    assert joined.E == 4 and joined.nbytes == whole.nbytes
    assert torch.equal(joined(coords), whole(coords))
    assert torch.equal(joined.edge(3)(coords[3:]), whole(coords)[3:])
    with pytest.raises(ValueError):
        CorrPyramid.join([whole, CorrPyramid(f1, f2, levels=2, radius=2)])
    with pytest.raises(IndexError):
        whole.edge(4)
