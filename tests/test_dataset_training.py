"""Training and clip evaluation on recorded sequences (here: our generator's ASL output with depth)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from dvi_common.errors import DataError
from dvi_common.synth.asl_writer import write_asl
from dvi_common.synth.generator import SynthConfig
from frontend.evaluate_clips import ClipEvalSettings, dataset_clips, evaluate_clips
from frontend.net.config import TINY_NET as TINY
from frontend.net.model import DVINet
from frontend.projective import coords_grid
from frontend.train.dataset_source import DatasetClipSampler, sequence_folders
from frontend.train.trainer import TrainConfig, Trainer

EUROC_EXCERPT = Path(__file__).resolve().parents[2] / "shared" / "data" / "euroc_V1_01_excerpt"


@pytest.fixture(scope="module")
def recordings(tmp_path_factory):
    """A folder holding two short recorded sequences (ASL with depth0)."""
    root = tmp_path_factory.mktemp("recordings")
    for seed in (21, 22):
        write_asl(SynthConfig(seed=seed, duration=2.0, motion="fast", width=96, height=64), root / f"seq{seed}",
                  workers=1, progress=False)
    return root


def test_sampler_draws_deterministic_clips_with_depth(recordings):
    assert [p.name for p in sequence_folders(recordings)] == ["seq21", "seq22"]
    sampler = DatasetClipSampler(recordings, 64, 48, n_frames=4, edge_radius=1)
    a, b = sampler.clip(5), sampler.clip(5)
    assert torch.equal(a.images, b.images) and torch.equal(a.G_gt, b.G_gt)
    assert a.images.shape == (4, 1, 48, 64) and a.coords_gt.shape == (6, 6, 8, 2)
    assert float(a.valid_gt.mean()) > 0.3
    # GT correspondences agree with the flow target range: the spacing gave real motion
    grid = torch.stack(torch.meshgrid(torch.arange(8.0), torch.arange(6.0), indexing="xy"), -1)
    flow = ((a.coords_gt - grid).norm(dim=-1) * a.valid_gt).sum() / a.valid_gt.sum()
    assert 0.2 < float(flow) < 10.0
    seeds = {float(sampler.clip(s).G_gt[1, 0, 3]) for s in range(6)}
    assert len(seeds) > 1  # different seeds give different clips


def test_training_step_on_recorded_data(recordings, tmp_path):
    cfg = TrainConfig(stage=1, steps=1, width=64, height=48, frames=3, iters=2, edge_radius=1, data=str(recordings),
                      device="cpu")
    tr = Trainer(tmp_path / "run", cfg, TINY)
    m = tr.train_step()
    assert np.isfinite(m["loss"]) and m["flow_epe"] > 0


def test_the_trainers_flow_range_spaces_the_recorded_clips(recordings, tmp_path):
    def mean_flow(fr):
        cfg = TrainConfig(stage=1, steps=1, width=64, height=48, frames=3, iters=2, edge_radius=1,
                          data=str(recordings), device="cpu", flow_range=fr)
        tr = Trainer(tmp_path / f"run{fr[0]}", cfg, TINY)
        assert tr.sampler.flow_range == tuple(float(v) for v in fr)
        flows = []
        for seed in range(4):
            c = tr.sampler.clip(seed)
            flow = (c.coords_gt - coords_grid(*c.coords_gt.shape[1:3])).norm(dim=-1)
            flows.append(float((flow * c.valid_gt).sum() / c.valid_gt.sum()))
        return np.mean(flows)

    assert mean_flow([0.2, 0.2]) < 0.5 * mean_flow([2.0, 2.0])


def test_clip_evaluation_on_a_recording(recordings):
    s = ClipEvalSettings(clips=2, frames=3, iters=2, width=64, height=48, edge_radius=1)
    clips = dataset_clips(str(recordings / "seq21"), s)
    torch.manual_seed(0)
    out = evaluate_clips(DVINet(TINY).eval(), clips, s)
    assert out["clips"] == 2 and out["pose_err_init"] > 0 and out["flow_epe_init"] > 0


def test_data_without_depth_or_layout_is_refused(tmp_path):
    with pytest.raises(DataError, match="dataset folder"):
        DatasetClipSampler(tmp_path, 64, 48)
    if EUROC_EXCERPT.is_dir():  # real EuRoC has poses but no depth: no flow supervision
        with pytest.raises(DataError, match="depth"):
            DatasetClipSampler(EUROC_EXCERPT, 64, 48, n_frames=3)


def test_train_cli_on_recorded_data(recordings, tmp_path):
    import subprocess
    import sys

    cfg = tmp_path / "tiny.yaml"
    cfg.write_text("net: {fdim: 16, hidden: 16, cdim: 16, corr_levels: 2, corr_radius: 2, adim: 4, unet_base: 8,"
                   " enc_base: 8}\ntrain: {width: 64, height: 48, frames: 3, iters: 2, edge_radius: 1}\n")
    r = subprocess.run([sys.executable, "-m", "dvi_slam.cli", "train", "--stage", "1", "--config", str(cfg), "--out",
                        str(tmp_path / "run"), "--steps", "1", "--data", str(recordings), "--device", "cpu",
                        "--quiet", "--no-plot"], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    rows = (tmp_path / "run" / "log.csv").read_text().splitlines()
    assert len(rows) == 2 and (tmp_path / "run" / "last.pt").is_file()
