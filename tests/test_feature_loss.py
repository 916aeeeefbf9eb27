"""The appearance features' Gauss-Newton loss and the stage-2 appearance pre-training that uses it."""

from __future__ import annotations

import csv
from dataclasses import replace

import numpy as np
import pytest
import torch

from frontend.clip_solver import clip_edges
from frontend.dba import GRID_STRIDE
from frontend.net.config import TINY_NET as TINY
from frontend.net.model import DVINet
from frontend.projective import coords_grid
from frontend.train.feature_loss import feature_gn_loss
from frontend.train.losses import LossWeights
from frontend.train.trainer import TrainConfig, Trainer, save_checkpoint


def _shifted_frames(pattern, shifts, H: int = 48, W: int = 64):
    """Feature maps (N,C,H,W) of a pattern translated by ``shifts`` (N,2) full-res px, with the ground-truth
    correspondences of every edge (frame j sees frame i's point at x + s_j - s_i)."""
    ys, xs = torch.meshgrid(torch.arange(H, dtype=torch.float64), torch.arange(W, dtype=torch.float64),
                            indexing="ij")
    maps = torch.stack([pattern(xs - s[0], ys - s[1]) for s in shifts])  # (N,C,H,W)
    ii, jj = clip_edges(len(shifts), 1)
    grid = coords_grid(H // GRID_STRIDE, W // GRID_STRIDE, torch.float64, "cpu")
    d = (shifts[jj] - shifts[ii]) / GRID_STRIDE  # grid pixels
    coords_gt = grid[None] + d[:, None, None, :]
    valid = torch.ones(coords_gt.shape[:3], dtype=torch.float64)
    return maps, ii, jj, coords_gt, valid


def _smooth(x, y):
    return torch.stack([torch.sin(x / 7.0) + 0.3 * torch.cos(y / 5.0), torch.cos(y / 6.0) - 0.2 * torch.sin(x / 9.0)])


def test_informative_features_pull_the_point_back_and_constant_ones_do_not():
    shifts = torch.tensor([[0.0, 0.0], [3.0, -2.0], [-1.5, 4.0]], dtype=torch.float64)
    maps, ii, jj, coords_gt, valid = _shifted_frames(_smooth, shifts)
    good = feature_gn_loss(maps, ii, jj, coords_gt, valid, torch.Generator().manual_seed(0), max_offset=2.0)
    assert good.start_px > 1.0
    assert good.landing_px < 0.4 * good.start_px  # one step from a 2-px shift lands much closer to the truth
    flat = feature_gn_loss(torch.full_like(maps, 0.7), ii, jj, coords_gt, valid, torch.Generator().manual_seed(0),
                           max_offset=2.0)
    assert flat.start_px == pytest.approx(good.start_px)  # the same shifts: the loss is a function of the seed
    assert flat.landing_px == pytest.approx(flat.start_px, rel=1e-6)  # no gradient, no step
    assert float(flat.loss) > float(good.loss)


def test_the_loss_trains_the_features_it_is_given():
    shifts = torch.tensor([[0.0, 0.0], [2.0, 1.0]], dtype=torch.float64)
    maps, ii, jj, coords_gt, valid = _shifted_frames(_smooth, shifts)
    weak = (0.05 * maps).requires_grad_(True)
    res = feature_gn_loss(weak, ii, jj, coords_gt, valid, torch.Generator().manual_seed(1))
    res.loss.backward()
    assert torch.isfinite(weak.grad).all() and float(weak.grad.abs().max()) > 0
    # a point outside the target image or not seen there does not count
    none_seen = feature_gn_loss(maps, ii, jj, coords_gt, torch.zeros_like(valid), torch.Generator().manual_seed(1))
    assert float(none_seen.loss) == 0.0


def _stage1_checkpoint(tmp_path):
    torch.manual_seed(0)
    path = tmp_path / "s1.pt"
    save_checkpoint(path, DVINet(TINY), None, None, 0, TINY, TrainConfig(stage=1))
    return path


def test_appearance_only_trains_the_unet_alone_from_fresh_weights(tmp_path):
    prev = _stage1_checkpoint(tmp_path)
    cfg = TrainConfig(stage=2, steps=3, width=64, height=48, frames=3, iters=2, edge_radius=1, lr=1e-3,
                      init_from=str(prev), appearance_only=True, reinit="unet")
    tr = Trainer(tmp_path / "app", cfg, TINY)
    start = torch.load(prev, weights_only=False)["model"]
    fresh = {k for k, v in tr.model.state_dict().items() if not torch.equal(v, start[k])}
    assert fresh and all(k.startswith("unet") for k in fresh)  # reinit gave the U-Net new weights only
    before = {k: v.clone() for k, v in tr.model.state_dict().items()}
    tr.run(progress=False)
    changed = {k for k, v in tr.model.state_dict().items() if not torch.equal(v, before[k])}
    assert changed and all(k.startswith("unet") for k in changed), changed
    with open(tmp_path / "app" / "log.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))
    assert len(rows) == 3 and all(float(r["feature_start_px"]) > 0 for r in rows)
    assert all(np.isfinite(float(r["feature_landing_px"])) and r["pose"] == "" for r in rows)
    with pytest.raises(ValueError, match="stage 2"):
        Trainer(tmp_path / "x", replace(cfg, stage=1, init_from=""), TINY)
    with pytest.raises(ValueError, match="no module"):
        Trainer(tmp_path / "y", replace(cfg, reinit="nothing_here"), TINY)


def test_stage2_adds_the_feature_loss_when_weighted(tmp_path):
    prev = _stage1_checkpoint(tmp_path)
    cfg = TrainConfig(stage=2, steps=1, width=64, height=48, frames=3, iters=2, edge_radius=1,
                      init_from=str(prev), losses=LossWeights(feature_gn=0.5))
    m = Trainer(tmp_path / "s2", cfg, TINY).train_step()
    assert np.isfinite(m["loss"]) and m["feature_start_px"] > 0 and m["feature_gn"] > 0
    m0 = Trainer(tmp_path / "s2b", replace(cfg, losses=LossWeights()), TINY).train_step()
    assert "feature_gn" not in m0
    # the same weights, clip and solver run: the two losses differ by exactly the weighted term
    assert m["loss"] - m0["loss"] == pytest.approx(0.5 * m["feature_gn"], rel=1e-4)


def test_a_resume_keeps_appearance_only(tmp_path):
    prev = _stage1_checkpoint(tmp_path)
    cfg = TrainConfig(stage=2, steps=1, width=64, height=48, frames=3, iters=2, edge_radius=1, lr=1e-3,
                      init_from=str(prev), appearance_only=True)
    Trainer(tmp_path / "run", cfg, TINY).run(progress=False)
    resumed = Trainer(tmp_path / "run", replace(cfg, steps=2, appearance_only=False), TINY)
    assert resumed.cfg.appearance_only and resumed.step == 1
    m = resumed.train_step()
    assert "feature_landing_px" in m and "pose" not in m


def test_bench_fm_optimum_writes_both_feature_sources_per_clip(bench_on_tiny_checkpoint):
    d = bench_on_tiny_checkpoint("bench_fm_optimum.py", 2)
    assert d["clips"] == 2 and len(d["per_clip"]) == 2
    for row in d["per_clip"]:
        assert all(np.isfinite(v) for v in row.values())
        for name in ("unet", "image"):
            assert row[f"{name}_start_px"] > 0 and row[f"{name}_spread"] > 0
    assert d["per_clip"][0]["image_offset_spread"] == 0.0  # one channel: no spread between channels
