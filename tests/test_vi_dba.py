"""Visual-inertial DBA mirror: IMU Jacobians vs numerical differentiation, convergence with metric scale."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from dvi_common.data.types import EUROC_IMU_NOISE as N
from dvi_common.synth.generator import SynthConfig, SyntheticWorld
from dvi_common.synth.imu import GRAVITY_W, ideal_imu
from frontend import lie_torch as lie
from frontend.dba import DbaSettings, ImuTerms, _imu_linearisation, vi_dba_step
from frontend.imu_torch import preintegrate
from frontend.projective import projective_transform

pytestmark = pytest.mark.usefixtures("float64")  # these checks need float64 (tests/conftest.py)
FRAME_GAP = 0.25  # s between clip frames


DENSE_IMU_RATE_HZ = 1000.0  # dense noise-free samples: discretisation error far below the IMU noise model


def _vi_problem(n=5, seed=7, h=8, w=10):
    world = SyntheticWorld(SynthConfig(seed=seed, motion="fast", duration=3.0, width=64, height=48,
                                       imu_rate_hz=DENSE_IMU_RATE_HZ))
    imu, _, _ = world.imu(noisy=False)
    # samples taken at interval midpoints: held constant over each interval they integrate the smooth
    # motion to second order, so the ground truth is (very nearly) the optimum of the IMU residual
    dt_s = 1.0 / world.config.imu_rate_hz
    imu.gyro, imu.accel = ideal_imu(world.trajectory, world.local_time(imu.t) + 0.5 * dt_s)
    times = imu.t[100] + FRAME_GAP * np.arange(n)
    T_wb = world.body_pose(times)
    T_bc = world.cameras[0].T_bc
    vel = world.trajectory.position(world.local_time(times), 1)
    deltas = [preintegrate(imu.t, imu.gyro, imu.accel, times[k], times[k + 1], np.zeros(6), N.gyro_noise_density,
                           N.accel_noise_density, N.gyro_random_walk, N.accel_random_walk) for k in range(n - 1)]
    t = lambda x: torch.as_tensor(np.asarray(x), dtype=torch.float64)  # noqa: E731
    G_gt = lie.inv(t(T_wb @ T_bc))
    g = torch.Generator().manual_seed(seed)
    d_gt = 0.2 + 0.5 * torch.rand(n, h, w, generator=g)
    intr = torch.tensor([8.0, 8.0, (w - 1) / 2, (h - 1) / 2])
    ii, jj = zip(*[(i, j) for i in range(n) for j in range(n) if i != j and abs(i - j) <= 2])
    ii, jj = torch.tensor(ii), torch.tensor(jj)
    terms = ImuTerms(deltas, t(T_bc), t(GRAVITY_W), torch.ones(n - 1), torch.tensor([1e-2] * 3 + [1e-1] * 3))
    return G_gt, d_gt, t(vel), intr, ii, jj, terms, g


def test_imu_jacobian_matches_numerical():
    G, d, vel, intr, ii, jj, terms, g = _vi_problem()
    bias = 0.01 * torch.randn(len(vel), 6, generator=g)
    r0, J, _ = _imu_linearisation(G, vel, bias, terms, n_fixed=1)
    n = len(vel)
    nf = n - 1
    eps = 1e-6
    rng = np.random.default_rng(0)
    for col in rng.choice(J.shape[1], 12, replace=False):
        dx = torch.zeros(J.shape[1])
        dx[col] = eps

        def apply(sign):
            xi = torch.cat([torch.zeros(1, 6), sign * dx[: 6 * nf].reshape(nf, 6)])
            vb = sign * dx[6 * nf:].reshape(n, 9)
            return _imu_linearisation(lie.se3_exp(xi) @ G, vel + vb[:, :3], bias + vb[:, 3:], terms, 1)[0]

        num = (apply(1) - apply(-1)) / (2 * eps)
        assert torch.allclose(J[:, col], num, atol=1e-5), col


def test_vi_dba_converges_with_metric_scale_from_one_fixed_pose():
    """One fixed pose (no visual scale): the IMU makes scale observable, so poses converge to metric GT."""
    G_gt, d_gt, vel_gt, intr, ii, jj, terms, g = _vi_problem()
    target, _ = projective_transform(G_gt, d_gt, intr, ii, jj)
    weight = torch.ones_like(target)
    n = len(G_gt)
    xi = torch.cat([0.05 * torch.randn(n, 3, generator=g), 0.02 * torch.randn(n, 3, generator=g)], -1)
    xi[0] = 0
    G = lie.se3_exp(xi) @ G_gt
    disps = d_gt * 0.7  # wrong scale of the whole scene
    vel = vel_gt + 0.1 * torch.randn(vel_gt.shape, generator=g)
    bias = torch.zeros(n, 6)
    s = DbaSettings(lm=1e-4, ep=1e-8, eta=1e-8)
    for _ in range(12):
        G, disps, vel, bias = vi_dba_step(G, disps, vel, bias, intr, ii, jj, 1, terms, target, weight, settings=s)
    c = lie.inv(G)[:, :3, 3]
    c_gt = lie.inv(G_gt)[:, :3, 3]
    assert (c - c_gt).norm(dim=-1).max() < 0.005
    assert (disps / d_gt).mean().sub(1).abs() < 0.02
    assert (vel - vel_gt).norm(dim=-1).max() < 0.05


def test_vi_dba_gradient_reaches_imu_weight():
    G_gt, d_gt, vel_gt, intr, ii, jj, terms, g = _vi_problem(n=3)
    target, _ = projective_transform(G_gt, d_gt, intr, ii, jj)
    target = target + 0.3 * torch.randn(target.shape, generator=g)
    w_u = torch.ones(2, requires_grad=True)
    terms.weight = w_u
    G, disps, vel, bias = vi_dba_step(G_gt, d_gt, vel_gt, torch.zeros(3, 6), intr, ii, jj, 1, terms, target,
                                      torch.ones_like(target))
    loss = (lie.inv(G)[:, :3, 3] - lie.inv(G_gt)[:, :3, 3]).norm()
    loss.backward()
    assert w_u.grad is not None and torch.isfinite(w_u.grad).all() and w_u.grad.abs().sum() > 0


def test_vi_dba_depth_prior_rows_pull_measured_depths():
    """RGB-D prior rows in the visual-inertial step: a strong prior holds the measured inverse depths at the
    measurement; zero information everywhere is the step without a prior."""
    G_gt, d_gt, vel_gt, intr, ii, jj, terms, g = _vi_problem()
    target, _ = projective_transform(G_gt, d_gt, intr, ii, jj)
    weight = torch.ones_like(target)
    disps = d_gt * 0.7
    bias = torch.zeros(len(G_gt), 6)
    s = DbaSettings(lm=1e-4, ep=1e-8, eta=1e-8)
    measured = torch.rand(d_gt.shape, generator=g) < 0.5
    obs = torch.where(measured, 1.1 * d_gt, torch.zeros_like(d_gt))
    strong = 1e8 * measured.to(d_gt.dtype)
    args = (G_gt, disps, vel_gt, bias, intr, ii, jj, 1, terms, target, weight)
    _, d_prior, _, _ = vi_dba_step(*args, settings=s, disp_obs=obs, disp_weight=strong)
    assert torch.allclose(d_prior[measured], obs[measured], rtol=1e-4)
    G0, d0, v0, b0 = vi_dba_step(*args, settings=s)
    G1, d1, v1, b1 = vi_dba_step(*args, settings=s, disp_obs=obs, disp_weight=torch.zeros_like(d_gt))
    for a, b in ((G0, G1), (d0, d1), (v0, v1), (b0, b1)):
        assert torch.allclose(a, b, atol=1e-12)
    assert not torch.allclose(d_prior[~measured], d0[~measured], atol=1e-6)  # and, through the poses, the rest
