"""Visual-inertial initialisation: VINS-Mono alignment on synthetic data, static start on real EuRoC."""

from __future__ import annotations

from pathlib import Path

import gtsam
import numpy as np
import pytest
from gtsam.symbol_shorthand import C
from scipy.spatial.transform import Rotation

from dvi_common.data.types import EUROC_IMU_NOISE
from dvi_common.geometry import interpolate_poses, make_T
from dvi_common.synth.generator import SynthConfig, SyntheticWorld

from backend.imu import preintegration_params
from backend.vi_init import (InitialisationError, align_visual_inertial, estimate_gyro_bias, is_static,
                             static_init)
from backend.visual_sfm import baseline_error, baseline_factor

V101 = Path(__file__).resolve().parents[2] / "shared" / "data" / "euroc_V1_01_excerpt"
N_KEYFRAMES = 20
KEYFRAME_DT = 0.1
TRUE_SCALE = 2.7  # metres per visual unit of the simulated mono SfM
GRAVITY_TOL_DEG = 1.0
SCALE_TOL = 0.02
VELOCITY_TOL = 0.05
GYRO_BIAS_TOL = 2e-3
ATTITUDE_NOISE_RAD = 5e-3  # per keyframe, about what a mono SfM gives on fast motion
BIAS_COVERAGE_SIGMAS = 4.0
STATIC_S = 4.0
STATIC_GRAVITY_TOL_DEG = 2.0


def _visual_inputs(seed: int, mono: bool):
    """Exact visual camera poses from GT in a random rotated/translated frame v (scaled for mono)."""
    world = SyntheticWorld(SynthConfig(seed=seed, motion="fast", duration=N_KEYFRAMES * KEYFRAME_DT + 1.0))
    imu, bg, _ = world.imu(noisy=True)
    ts = imu.t[0] + 0.5 + 0.003 + KEYFRAME_DT * np.arange(N_KEYFRAMES)
    T_wb = world.body_pose(ts)
    vel = world.trajectory.position(world.local_time(ts), order=1)
    T_bc = world.cameras[0].T_bc
    rng = np.random.default_rng(seed)
    R_vw = Rotation.random(random_state=seed).as_matrix()
    T_vc = make_T(R_vw, rng.normal(size=3)) @ T_wb @ T_bc
    if mono:
        T_vc[:, :3, 3] /= TRUE_SCALE
    m = (imu.t >= ts[0]) & (imu.t <= ts[-1])
    return ts, T_vc, T_bc, imu, R_vw, vel, bg[m].mean(0)


@pytest.mark.parametrize("mono", [True, False])
@pytest.mark.parametrize("seed", [0, 1])
def test_alignment_recovers_gravity_scale_velocity_bias(seed, mono):
    ts, T_vc, T_bc, imu, R_vw, vel, bg_true = _visual_inputs(seed, mono)
    res = align_visual_inertial(ts, T_vc, T_bc, imu, EUROC_IMU_NOISE, mono=mono)
    g_true_v = R_vw @ np.array([0.0, 0.0, -1.0])
    ang = np.degrees(np.arccos(np.clip(res.gravity_v @ g_true_v / np.linalg.norm(res.gravity_v), -1, 1)))
    scale = res.scale * (1.0 / TRUE_SCALE if mono else 1.0)
    v_err = np.linalg.norm(res.velocities @ res.R_wv - vel @ R_vw.T, axis=1)  # compared in v
    bg_err = np.linalg.norm(res.gyro_bias - bg_true)
    print(f"seed {seed} mono={mono}: gravity {ang:.3f} deg, scale ratio {scale:.4f} (+- "
          f"{res.scale_std / res.scale * 100:.1f} %), velocity max {v_err.max() * 100:.2f} cm/s, "
          f"gyro bias {bg_err * 1e3:.3f} mrad/s")
    assert ang < GRAVITY_TOL_DEG
    assert abs(scale - 1.0) < SCALE_TOL
    assert v_err.max() < VELOCITY_TOL
    assert bg_err < GYRO_BIAS_TOL
    # world-aligned output: gravity along -z, first body at the origin with zero yaw
    assert np.allclose(res.R_wv @ res.gravity_v / np.linalg.norm(res.gravity_v), [0, 0, -1], atol=1e-9)
    assert np.allclose(res.T_wb[0][:3, 3], 0.0, atol=1e-9)
    x0 = res.T_wb[0][:3, 0]
    assert abs(np.arctan2(x0[1], x0[0])) < 1e-9


def test_gyro_bias_std_follows_the_attitude_noise():
    """The alignment's gyro-bias deviation is small for exact attitudes and grows with their noise, and the
    estimate's error stays within a few deviations (the window's prior on the first bias is no tighter)."""
    ts, T_vc, T_bc, imu, _, _, bg_true = _visual_inputs(0, True)
    params = preintegration_params(EUROC_IMU_NOISE)
    R_vb = T_vc[:, :3, :3] @ T_bc[:3, :3].T
    _, std_exact = estimate_gyro_bias(ts, R_vb, imu, params)
    rng = np.random.default_rng(3)
    noisy = np.stack([Rotation.from_rotvec(rng.normal(scale=ATTITUDE_NOISE_RAD, size=3)).as_matrix() @ R
                      for R in R_vb])
    bg, std_noisy = estimate_gyro_bias(ts, noisy, imu, params)
    print(f"gyro bias std: exact attitudes {std_exact.max():.2e}, noisy {std_noisy.min():.2e}-{std_noisy.max():.2e}"
          f" rad/s, error {np.abs(bg - bg_true).max():.2e}")
    assert std_exact.max() < GYRO_BIAS_TOL
    assert std_noisy.min() > 10 * std_exact.max()
    assert np.all(np.abs(bg - bg_true) < BIAS_COVERAGE_SIGMAS * std_noisy)
    res = align_visual_inertial(ts, T_vc, T_bc, imu, EUROC_IMU_NOISE, mono=True)
    assert res.gyro_bias_std is not None and res.gyro_bias_std.shape == (3,)


def test_alignment_rejects_inconsistent_poses():
    ts, T_vc, T_bc, imu, *_ = _visual_inputs(2, True)
    T_bad = T_vc.copy()
    T_bad[:, :3, 3] = np.random.default_rng(0).normal(size=(len(ts), 3))  # positions unrelated to motion
    with pytest.raises(InitialisationError):
        align_visual_inertial(ts, T_bad, T_bc, imu, EUROC_IMU_NOISE, mono=True)


def test_static_detector_rejects_motion():
    world = SyntheticWorld(SynthConfig(seed=3, motion="fast", duration=4.0))
    imu, _, _ = world.imu()
    assert not is_static(imu, imu.t[0] + 0.5, imu.t[0] + 3.5)


@pytest.fixture(scope="module")
def v101():
    if not V101.is_dir():
        pytest.skip(f"real EuRoC excerpt not found at {V101}")
    from dvi_common.data.euroc import EurocSequence

    return EurocSequence(V101)


def test_static_start_on_real_euroc(v101):
    imu, gt = v101.imu, v101.ground_truth
    t0 = imu.t[0]
    t1 = t0 + STATIC_S
    assert is_static(imu, t0, t1)
    res = static_init(imu, t0, t1)
    R_gt = interpolate_poses(np.array([t1]), gt.t, gt.T)[0][:3, :3]
    up_est = res.T_wb[0][:3, :3].T @ [0.0, 0.0, 1.0]
    up_gt = R_gt.T @ [0.0, 0.0, 1.0]
    tilt = np.degrees(np.arccos(np.clip(up_est @ up_gt, -1, 1)))
    bg_gt = gt.gyro_bias[np.searchsorted(gt.t, t1)]
    print(f"V1_01 static start: gravity direction {tilt:.2f} deg from GT, gyro bias "
          f"{np.round(res.gyro_bias, 4)} vs GT {np.round(bg_gt, 4)} rad/s")
    assert tilt < STATIC_GRAVITY_TOL_DEG
    assert np.linalg.norm(res.velocities[0]) < 1e-9
    assert np.linalg.norm(res.gyro_bias - bg_gt) < GYRO_BIAS_TOL
    # and it is not fooled once the MAV flies
    assert not is_static(imu, t0 + 10.0, t0 + 10.0 + STATIC_S)


def test_baseline_factor_jacobians_match_numerical():
    """The scale-gauge CustomFactor of the SfM: analytic vs central-difference Jacobians."""
    rng = np.random.default_rng(0)
    ka, kb = C(0), C(1)
    values = gtsam.Values()
    values.insert(ka, gtsam.Pose3(gtsam.Rot3.Expmap(rng.normal(size=3)), rng.normal(size=3)))
    values.insert(kb, gtsam.Pose3(gtsam.Rot3.Expmap(rng.normal(size=3)), rng.normal(size=3)))
    factor = baseline_factor(ka, kb, 1.3, sigma=1.0)
    J = [np.zeros((1, 6)), np.zeros((1, 6))]
    baseline_error(1.3, factor, values, J)
    eps = 1e-6
    for i, key in enumerate((ka, kb)):
        num = np.zeros((1, 6))
        for m in range(6):
            d = np.zeros(6)
            d[m] = eps
            vp, vm = gtsam.Values(values), gtsam.Values(values)
            vp.update(key, values.atPose3(key).retract(d))
            vm.update(key, values.atPose3(key).retract(-d))
            num[0, m] = (baseline_error(1.3, factor, vp, None) - baseline_error(1.3, factor, vm, None))[0] / (2 * eps)
        np.testing.assert_allclose(J[i], num, atol=1e-6)
    # GTSAM sees the same Jacobian through the CustomFactor
    A = factor.linearize(values).jacobian()[0]
    np.testing.assert_allclose(A, np.hstack(J), atol=1e-9)
