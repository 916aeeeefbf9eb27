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


def test_visual_inertial_clips_preintegrate_at_the_ground_truth_bias(recordings):
    """A recording whose ground truth carries the IMU bias (EuRoC does): its clips preintegrate at that bias
    and start the solver there, so a gyro bias of 0.08 rad/s (EuRoC-sized) leaves the rotation deltas right."""
    from scipy.spatial.transform import Rotation

    from dvi_common.data.open import open_sequence
    from frontend.evaluate_clips import ground_truth_bias, sequence_clip

    seq = open_sequence(str(recordings / "seq21"), stereo=False, resolution=(64, 48))
    gt = seq.ground_truth
    assert gt.gyro_bias is not None and ground_truth_bias(gt, float(seq.frame_times[3])) is not None
    b = np.array([0.0, 0.02, 0.08])
    seq.imu.gyro = seq.imu.gyro + b
    idx = np.arange(3, 19, 5)  # 0.25 s apart: the bias turns 1.2 deg between frames

    def rotation_error_deg(bias_known: bool) -> float:
        gt.gyro_bias = (gt.gyro_bias * 0 + b) if bias_known else None
        ct = sequence_clip(seq, idx, 1, 1, True, "seq21")
        if bias_known:
            assert torch.allclose(ct.imu.bias_prior_mean[:3], torch.as_tensor(b))
        else:
            assert ct.imu.bias_prior_mean is None
        R = gt.T[np.searchsorted(gt.t, seq.frame_times[idx]), :3, :3]
        errs = [Rotation.from_matrix(R[k].T @ R[k + 1] @ ct.imu.deltas[k].dR.numpy().T).magnitude()
                for k in range(len(idx) - 1)]
        return float(np.degrees(max(errs)))

    known, unknown = rotation_error_deg(True), rotation_error_deg(False)
    assert known < 0.2 and unknown > 1.0, (known, unknown)


def test_without_a_ground_truth_bias_the_gyro_bias_is_estimated_from_the_rotation(recordings):
    from dvi_common.data.open import open_sequence
    from dvi_slam.cli import build_parser
    from frontend.evaluate_clips import IMU_BIAS_MODES, clip_bias_source, gyro_bias_from_rotation

    seq = open_sequence(str(recordings / "seq21"), stereo=False, resolution=(64, 48))
    b = np.array([-0.003, 0.021, 0.077])
    seq.imu.gyro = seq.imu.gyro + b
    seq.ground_truth.gyro_bias = seq.ground_truth.accel_bias = None  # a replay: its biases are unknown
    assert np.abs(gyro_bias_from_rotation(seq, window=0.5) - b).max() < 0.01
    t = float(seq.frame_times[5])
    assert clip_bias_source(seq, "auto")(t) is None and clip_bias_source(seq, "zero")(t) is None
    est = clip_bias_source(seq, "estimate")(t)
    assert est.shape == (6,) and np.abs(est[:3] - b).max() < 0.01 and not est[3:].any()
    with pytest.raises(ValueError, match="imu bias mode"):
        clip_bias_source(seq, "guess")
    action = next(a for a in build_parser()._subparsers._group_actions[0].choices["eval-clips"]._actions
                  if a.dest == "imu_bias")
    assert tuple(action.choices) == IMU_BIAS_MODES


@pytest.mark.skipif(not EUROC_EXCERPT.is_dir(), reason="needs ../shared/data/euroc_V1_01_excerpt")
def test_the_gyro_bias_estimate_matches_euroc_ground_truth_on_the_real_excerpt():
    from dvi_common.data.open import open_sequence
    from frontend.evaluate_clips import gyro_bias_from_rotation

    seq = open_sequence(str(EUROC_EXCERPT), stereo=False)
    assert np.abs(gyro_bias_from_rotation(seq) - seq.ground_truth.gyro_bias.mean(0)).max() < 1e-3


def test_the_solver_starts_visual_inertial_clips_at_the_known_bias(recordings, monkeypatch):
    import frontend.dba as dba
    from dvi_common.data.open import open_sequence
    from frontend.clip_solver import run_clip
    from frontend.evaluate_clips import sequence_clip

    seq = open_sequence(str(recordings / "seq21"), stereo=False, resolution=(64, 48))
    b = np.array([0.0, 0.02, 0.08, 0.05, -0.03, 0.02])
    ct = sequence_clip(seq, np.arange(3, 12, 4), 1, 1, True, "seq21", bias_at=lambda t: b)
    seen, real_step = [], dba.vi_dba_step

    def spy(G, d, vel, bias, *rest, **kw):
        seen.append(bias.detach().clone())
        return real_step(G, d, vel, bias, *rest, **kw)

    monkeypatch.setattr(dba, "vi_dba_step", spy)
    torch.manual_seed(0)
    run_clip(DVINet(TINY).eval(), ct.images, ct.intr, ct.G0, ct.disps0, ct.ii, ct.jj, 1, 1, imu=ct.imu,
             imu_mode="fixed", vel0=ct.vel0)
    assert seen and torch.allclose(seen[0], torch.as_tensor(b).expand(3, 6))
