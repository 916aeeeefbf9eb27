"""Torch IMU preintegration and residual agree with GTSAM's (parity), on synthetic IMU."""

from __future__ import annotations

import gtsam
import numpy as np
import torch
from gtsam.symbol_shorthand import B, V, X

from dvi_common.data.types import EUROC_IMU_NOISE as N
from dvi_common.synth.generator import SynthConfig, SyntheticWorld
from dvi_common.synth.imu import GRAVITY_W
from frontend import lie_torch as lie
from frontend.imu_torch import GTSAM_COV_ORDER, imu_information, imu_residual, preintegrate


def _gtsam_pim(imu, k0, k1, bias):
    p = gtsam.PreintegrationCombinedParams.MakeSharedU(-GRAVITY_W[2])
    p.setGyroscopeCovariance(np.eye(3) * N.gyro_noise_density**2)
    p.setAccelerometerCovariance(np.eye(3) * N.accel_noise_density**2)
    p.setIntegrationCovariance(np.eye(3) * 1e-12)
    p.setBiasOmegaCovariance(np.eye(3) * N.gyro_random_walk**2)
    p.setBiasAccCovariance(np.eye(3) * N.accel_random_walk**2)
    pim = gtsam.PreintegratedCombinedMeasurements(p, gtsam.imuBias.ConstantBias(bias[3:], bias[:3]))
    for k in range(k0, k1):
        pim.integrateMeasurement(imu.accel[k], imu.gyro[k], imu.t[k + 1] - imu.t[k])
    return pim


def _setup(seed=3):
    world = SyntheticWorld(SynthConfig(seed=seed, motion="fast", duration=3.0, width=64, height=48))
    imu, bg, ba = world.imu(noisy=True)
    return world, imu


def test_preintegration_matches_gtsam():
    world, imu = _setup()
    k0, k1 = 20, 120  # 0.5 s
    bias = np.array([0.01, -0.02, 0.005, 0.1, -0.05, 0.02])
    pim = _gtsam_pim(imu, k0, k1, bias)
    d = preintegrate(imu.t, imu.gyro, imu.accel, imu.t[k0], imu.t[k1], bias, N.gyro_noise_density,
                     N.accel_noise_density, N.gyro_random_walk, N.accel_random_walk)
    assert abs(d.dt - pim.deltaTij()) < 1e-9
    # GTSAM integrates in the tangent space of the start rotation, we on the manifold: both hold samples
    # constant, and differ only at second order (measured ~3e-5 over 0.5 s of fast motion)
    assert np.allclose(d.dR.numpy(), pim.deltaRij().matrix(), atol=1e-4)
    assert np.allclose(d.dp.numpy(), pim.deltaPij(), atol=1e-4)
    assert np.allclose(d.dv.numpy(), pim.deltaVij(), atol=1e-4)
    # our own covariance (manifold propagation) is close to GTSAM's tangent-space one on the diagonal
    cov_g = pim.preintMeasCov()
    ours = d.cov.numpy()[np.ix_(GTSAM_COV_ORDER, GTSAM_COV_ORDER)]
    assert np.allclose(np.diag(ours), np.diag(cov_g), rtol=0.15)
    # with the pim given, the mirror uses GTSAM's deltas and covariance exactly
    dg = preintegrate(imu.t, imu.gyro, imu.accel, imu.t[k0], imu.t[k1], bias, N.gyro_noise_density,
                      N.accel_noise_density, N.gyro_random_walk, N.accel_random_walk, pim=pim)
    assert np.array_equal(dg.cov.numpy()[np.ix_(GTSAM_COV_ORDER, GTSAM_COV_ORDER)], cov_g)
    assert np.allclose(dg.dp.numpy(), pim.deltaPij(), atol=1e-12)


def test_residual_matches_combined_imu_factor():
    world, imu = _setup(seed=4)
    k0, k1 = 40, 140
    bias_hat = np.zeros(6)
    pim = _gtsam_pim(imu, k0, k1, bias_hat)
    d = preintegrate(imu.t, imu.gyro, imu.accel, imu.t[k0], imu.t[k1], bias_hat, N.gyro_noise_density,
                     N.accel_noise_density, N.gyro_random_walk, N.accel_random_walk, pim=pim)
    rng = np.random.default_rng(0)
    Ti = world.body_pose(imu.t[[k0]])[0]
    Tj = world.body_pose(imu.t[[k1]])[0]
    vi = world.trajectory.position(world.local_time(imu.t[[k0]]), 1)[0]
    vj = world.trajectory.position(world.local_time(imu.t[[k1]]), 1)[0]
    for trial in range(5):
        # perturb the states (and the bias a little) so the residual is non-trivial
        Pi = gtsam.Pose3(Ti).retract(rng.normal(0, 0.02, 6))
        Pj = gtsam.Pose3(Tj).retract(rng.normal(0, 0.02, 6))
        vi_, vj_ = vi + rng.normal(0, 0.05, 3), vj + rng.normal(0, 0.05, 3)
        bi = rng.normal(0, 1e-3, 6)
        bj = bi + rng.normal(0, 1e-4, 6)
        f = gtsam.CombinedImuFactor(X(0), V(0), X(1), V(1), B(0), B(1), pim)
        vals = gtsam.Values()
        vals.insert(X(0), Pi)
        vals.insert(X(1), Pj)
        vals.insert(V(0), vi_)
        vals.insert(V(1), vj_)
        vals.insert(B(0), gtsam.imuBias.ConstantBias(bi[3:], bi[:3]))
        vals.insert(B(1), gtsam.imuBias.ConstantBias(bj[3:], bj[:3]))
        e_g = f.unwhitenedError(vals)
        t = lambda x: torch.as_tensor(np.asarray(x), dtype=torch.float64)  # noqa: E731
        # gtsam bias vector is [accel, gyro]; ours is [gyro, accel]
        e_t = imu_residual(d, t(Pi.matrix()), t(vi_), t(bi), t(Pj.matrix()), t(vj_), t(bj),
                           t(GRAVITY_W)).numpy()
        e_t_g_order = np.concatenate([e_t[:9], e_t[12:15], e_t[9:12]])
        assert np.allclose(e_t_g_order, e_g, atol=1e-4), (trial, e_t_g_order - e_g)
        # same whitened cost: the mirror's information is the inverse of GTSAM's covariance
        cost_t = float(torch.as_tensor(e_t) @ imu_information(d) @ torch.as_tensor(e_t))
        # (the bias correction differs at second order: our first-order Jacobians vs GTSAM tangent ones)
        assert abs(cost_t - 2 * f.error(vals)) < 1e-2 * max(1.0, cost_t)


def test_noise_free_residual_is_zero_at_ground_truth():
    world = SyntheticWorld(SynthConfig(seed=5, motion="fast", duration=3.0, width=64, height=48))
    imu, _, _ = world.imu(noisy=False)
    k0, k1 = 10, 110
    d = preintegrate(imu.t, imu.gyro, imu.accel, imu.t[k0], imu.t[k1], np.zeros(6), N.gyro_noise_density,
                     N.accel_noise_density, N.gyro_random_walk, N.accel_random_walk)
    t = lambda x: torch.as_tensor(np.asarray(x), dtype=torch.float64)  # noqa: E731
    T = world.body_pose(imu.t[[k0, k1]])
    v = world.trajectory.position(world.local_time(imu.t[[k0, k1]]), 1)
    r = imu_residual(d, t(T[0]), t(v[0]), t(np.zeros(6)), t(T[1]), t(v[1]), t(np.zeros(6)), t(GRAVITY_W))
    # samples held constant over 5 ms of fast, smooth motion: zero-order-hold error only
    assert r[:3].abs().max() < 5e-3 and r[3:6].abs().max() < 1e-2 and r[6:9].abs().max() < 3e-2
