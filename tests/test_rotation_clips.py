"""Pure-rotation clips (frontend/rotation_clips.py): exact flow on real pixels, the static-camera check,
the rotation error and the ``eval-rotation`` command."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from dvi_common.errors import DataError
from frontend.evaluate_clips import free_pose_rotation_error_deg, free_pose_rotation_scale_terms, scaled_turn
from frontend.rotation_clips import (SourceCamera, draw_rotations, mean_rotation_flow, recorded_sources,
                                     rotation_clip, view_maps, virtual_intrinsics)

EUROC_EXCERPT = Path(__file__).resolve().parents[2] / "shared" / "data" / "euroc_V1_01_excerpt"
needs_excerpt = pytest.mark.skipif(not EUROC_EXCERPT.is_dir(), reason=f"real EuRoC excerpt not found at {EUROC_EXCERPT}")


def _textured_source(width=376, height=240, seed=0) -> tuple[SourceCamera, np.ndarray]:
    rng = np.random.default_rng(seed)
    img = cv2.GaussianBlur(rng.uniform(0, 255, (height, width)).astype(np.float32), (0, 0), 2.0)
    img = cv2.normalize(img, None, 0, 255, cv2.NORM_MINMAX).astype(np.uint8)
    f = 0.61 * width
    K = np.array([[f, 0, (width - 1) / 2], [0, f, (height - 1) / 2], [0, 0, 1.0]])
    return SourceCamera(K, np.zeros(4), width, height), img


def _photometric_misfit(views: np.ndarray, K: np.ndarray, R_j0: np.ndarray, j: int, use_truth: bool) -> float:
    """Mean |I_j(x_j) - I_0(x)| over the pixels whose x_j lies inside view j; x_j = K R_j0 K^-1 x (truth)
    or x (zero flow)."""
    h, w = views.shape[1:]
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    x = np.stack([u.ravel(), v.ravel(), np.ones(u.size)])
    y = K @ (R_j0 if use_truth else np.eye(3)) @ np.linalg.inv(K) @ x
    y = (y[:2] / y[2]).reshape(2, h, w).astype(np.float32)
    warped = cv2.remap(views[j], y[0], y[1], cv2.INTER_LINEAR, borderValue=np.nan)
    ok = np.isfinite(warped)
    return float(np.abs(warped - views[0])[ok].mean())


def test_ground_truth_flow_aligns_the_rotated_views():
    src, img = _textured_source()
    rc = rotation_clip([img] * 7, src, np.random.default_rng(3), 160, 96, target_px=6.0)
    views = rc.tensors.images[:, 0].numpy()
    G = rc.tensors.G_gt.double().numpy()
    K = virtual_intrinsics(160, 96)
    for j in (1, 6):
        R_j0 = G[j, :3, :3] @ G[0, :3, :3].T
        aligned = _photometric_misfit(views, K, R_j0, j, use_truth=True)
        unaligned = _photometric_misfit(views, K, R_j0, j, use_truth=False)
        assert aligned < 0.1 * unaligned, (j, aligned, unaligned)
    # the clip's ground-truth correspondences are the same homography on the grid (translation is zero)
    assert float(rc.tensors.G_gt[:, :3, 3].abs().max()) < 1e-9
    assert rc.mean_flow_px == pytest.approx(6.0, rel=0.02)
    Kg = np.diag([1 / 8, 1 / 8, 1.0]) @ K  # grid intrinsics: full-resolution pixels / 8 (pixel centres)
    Kg[:2, 2] = (K[:2, 2] + 0.5) / 8 - 0.5
    ii, jj = rc.tensors.ii.numpy(), rc.tensors.jj.numpy()
    h, w = rc.tensors.coords_gt.shape[1:3]
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    x = np.stack([u.ravel(), v.ravel(), np.ones(u.size)])
    for e in (0, len(ii) - 1):
        R_ji = G[jj[e], :3, :3] @ G[ii[e], :3, :3].T
        y = Kg @ R_ji @ np.linalg.inv(Kg) @ x
        y = (y[:2] / y[2]).T.reshape(h, w, 2)
        assert np.allclose(rc.tensors.coords_gt[e].double().numpy(), y, atol=2e-3), e


def test_rotations_hit_the_target_flow_and_shrink_to_stay_inside_the_source():
    src, _ = _textured_source()
    K_v = virtual_intrinsics(160, 96)
    Rs, step = draw_rotations(np.random.default_rng(0), 7, src, K_v, 160, 96, target_px=6.0)
    assert mean_rotation_flow(K_v, Rs[1] @ Rs[0].T, 160, 96) == pytest.approx(6.0, rel=0.02)
    big, big_step = draw_rotations(np.random.default_rng(0), 7, src, K_v, 160, 96, target_px=200.0)
    assert big_step < 200.0 / K_v[0, 0]  # shrunk from the requested flow ...
    for R in big:  # ... until every view lies inside the source image
        mx, my = view_maps(src, R, K_v, 160, 96)
        assert mx.min() >= 0 and my.min() >= 0 and mx.max() <= src.width - 1 and my.max() <= src.height - 1


def test_a_virtual_camera_wider_than_the_source_is_refused():
    src, img = _textured_source()
    with pytest.raises(DataError, match="narrower field of view"):
        rotation_clip([img] * 3, src, np.random.default_rng(0), 160, 96, 8.0, hfov_deg=120.0)


def test_rotation_error_is_the_angle_of_the_free_frames():
    G_gt = torch.eye(4).repeat(3, 1, 1)
    G = G_gt.clone()
    c, s = np.cos(np.radians(10.0)), np.sin(np.radians(10.0))
    G[2, :3, :3] = torch.tensor([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])
    assert free_pose_rotation_error_deg(G, G_gt, 2) == pytest.approx(10.0, abs=1e-4)
    assert free_pose_rotation_error_deg(G, G_gt, 1) == pytest.approx(5.0, abs=1e-4)  # mean of 0 and 10 deg


def _camera_from_world(rotvec) -> torch.Tensor:
    G = torch.eye(4, dtype=torch.float64)
    G[:3, :3] = torch.from_numpy(Rotation.from_rotvec(rotvec).as_matrix())
    return G


def test_rotation_scale_reads_a_shrunk_turn_and_not_a_sideways_error():
    """Free frames turned 0.9x as far as the truth about the truth's axes read 0.9; an error across the axis
    (same size as the truth's turn, perpendicular) reads 1: it is no shrinkage."""
    base = np.array([0.02, -0.01, 0.03])  # the first (fixed) frame is not at the identity
    turns = [np.array([0.0, 0.1, 0.0]), np.array([0.05, 0.0, 0.12]), np.array([-0.2, 0.03, 0.0])]
    G_gt = torch.stack([_camera_from_world(base)] * 2 + [_camera_from_world(base) @ _camera_from_world(w) for w in turns])
    shrunk = G_gt.clone()
    for k, w in enumerate(turns):
        shrunk[2 + k] = _camera_from_world(base) @ _camera_from_world(0.9 * w)
    num, den = free_pose_rotation_scale_terms(shrunk, G_gt, 2)
    assert num / den == pytest.approx(0.9, abs=1e-6)
    assert den == pytest.approx(sum(float(w @ w) for w in turns), rel=1e-6)
    side = G_gt.clone()
    side[2] = _camera_from_world(base) @ _camera_from_world(turns[0] + np.array([0.0, 0.0, 0.1]))
    num, den = free_pose_rotation_scale_terms(side[:3], G_gt[:3], 2)
    assert num / den == pytest.approx(1.0, abs=1e-9)


def test_scaled_turn_scales_the_rotation_and_keeps_the_camera_centres():
    base = np.array([0.02, -0.01, 0.03])
    turns = [np.zeros(3), np.array([0.0, 0.1, 0.0]), np.array([0.05, 0.0, 0.12]), np.array([-0.2, 0.03, 0.0])]
    G = torch.stack([_camera_from_world(base) @ _camera_from_world(w) for w in turns])
    G[:, :3, 3] = torch.tensor([[0.0, 0.0, 0.0], [0.3, -0.1, 0.2], [1.0, 0.5, -0.4], [-0.7, 0.2, 0.9]], dtype=G.dtype)
    for f in (0.97, 1.0, 1.25):
        S = scaled_turn(G, f)
        num, den = free_pose_rotation_scale_terms(S, G, 1)
        assert num / den == pytest.approx(f, abs=1e-9)
        centre = lambda T: -(T[:, :3, :3].transpose(-1, -2) @ T[:, :3, 3:])[..., 0]
        assert torch.allclose(centre(S), centre(G), atol=1e-12)
        assert torch.allclose(S[0], G[0], atol=1e-12)  # the first frame is the reference
        assert torch.allclose(S[:, :3, :3] @ S[:, :3, :3].transpose(-1, -2), torch.eye(3, dtype=G.dtype).expand(4, 3, 3), atol=1e-12)


@needs_excerpt
def test_real_excerpt_sources_stand_still_and_a_moving_recording_is_refused(tmp_path):
    src, sources, motions = recorded_sources(str(EUROC_EXCERPT), 2, 7, 2)
    assert (src.width, src.height) == (752, 480) and np.any(src.distortion)  # raw images, raw calibration
    assert len(sources) == 2 and all(len(s) == 7 and s[0].shape == (480, 752) for s in sources)
    assert not np.array_equal(sources[0][0], sources[0][1])  # consecutive frames: their own sensor noise
    assert all(m is not None for m in motions)  # checked against the ground truth
    with pytest.raises(DataError, match="frame step"):
        recorded_sources(str(EUROC_EXCERPT), 1, 7, 0)

    from dvi_common.synth.asl_writer import write_asl
    from dvi_common.synth.generator import SynthConfig

    moving = write_asl(SynthConfig(seed=1, duration=1.5, width=160, height=96, motion="fast"), tmp_path / "seq",
                       workers=1, progress=False)
    with pytest.raises(DataError, match="--single-frame"):
        recorded_sources(str(moving), 1, 7, 2)
    _, single, motions = recorded_sources(str(moving), 1, 7, 2, single_frame=True)
    assert all(np.array_equal(single[0][0], im) for im in single[0]) and motions == [None]
    import shutil

    shutil.rmtree(moving / "state_groundtruth_estimate0")  # write_asl returns mav0/; nothing then shows the camera still
    with pytest.raises(DataError, match="no ground truth"):
        recorded_sources(str(moving), 1, 7, 2)


@needs_excerpt
def test_eval_rotation_command_reports_rotation_and_flow_errors():
    r = subprocess.run([sys.executable, "-m", "dvi_slam.cli", "eval-rotation", str(EUROC_EXCERPT), "--clips", "2",
                        "--iters", "2", "--resolution", "160x96", "--weights", "untrained", "--json"],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    assert out["clips"] == 2 and out["weights"] == "untrained" and out["virtual_hfov_deg"] == 52.0
    assert not any(k.startswith("pose_err") for k in out)  # a clip without scale has no translation error
    for row in out["per_clip"]:
        assert row["rot_err_init_deg"] > 0 and np.isfinite(row["rot_err_final_deg"])
        # zero flow's error is the motion: consecutive views' flow on the radius-1 edges, twice that on radius 2
        assert row["mean_flow_px"] < row["flow_epe_init"] < 2 * row["mean_flow_px"]
        assert "source_motion_deg" in row and "pose_err_final" not in row
        assert np.isfinite(row["rot_scale_final"])
    # free views 2..6 start at view 1's pose, one equal step along the clip's axis: sum(k) / sum(k^2) = 20 / 90
    assert out["rot_scale_init"] == pytest.approx(20.0 / 90.0, abs=1e-6)
    assert np.isfinite(out["rot_scale_final"]) and np.isfinite(out["rot_scale_final_median"])
    bad = subprocess.run([sys.executable, "-m", "dvi_slam.cli", "eval-rotation", "synthetic", "--single-frame"],
                         capture_output=True, text=True, timeout=120)
    assert bad.returncode == 2 and "single-frame" in bad.stderr
