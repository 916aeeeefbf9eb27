"""Backend dense visual factor: numpy Jacobians vs numerical differentiation, and parity with the torch DBA
mirror (the same inputs give the same Gauss-Newton step in GTSAM and in ``frontend/dba.py``), visual-only
and with CombinedImuFactor."""

from __future__ import annotations

from dataclasses import replace

import gtsam
import numpy as np
import pytest
import torch
from gtsam.symbol_shorthand import B, V, X

from backend.dense_factor import DenseVisualFactor, camera_tangent_map
from backend.dense_visual import FM_BASIN_PX as BACKEND_FM_BASIN_PX
from backend.dense_visual import fm_gate as backend_fm_gate
from backend.dense_visual import EdgeData, bilinear, project, reduce_source
from dvi_common.data.types import EUROC_IMU_NOISE as N
from dvi_common.geometry import make_T
from dvi_common.synth.imu import GRAVITY_W
from frontend import lie_torch as lie
from frontend.dba import FM_BASIN_PX, DbaSettings, ImuTerms, dba_step, fm_gate, sample_features, vi_dba_step
from frontend.imu_torch import preintegrate
from frontend.projective import projective_transform

UNDAMPED = DbaSettings(lm=0.0, ep=0.0, eta=1e-3, fm_scale=0.5)
STRIDE = 8


def _se3(xi):
    return lie.se3_exp(torch.as_tensor(xi, dtype=torch.float64)).numpy()


def _problem(seed=0, n=4, h=5, w=7, C=3):
    """Poses, inverse depths, targets (noisy re-projections of a true configuration), weights, features."""
    rng = np.random.default_rng(seed)
    intr = np.array([6.0, 6.5, (w - 1) / 2 + 0.2, (h - 1) / 2 - 0.1])
    xi_true = np.concatenate([0.12 * rng.standard_normal((n, 3)), 0.04 * rng.standard_normal((n, 3))], -1)
    xi_true[0] = 0
    G_true = _se3(xi_true)
    d_true = rng.uniform(0.3, 0.7, (n, h, w))
    # the estimate: perturbed poses and depths
    G = np.stack([_se3(np.concatenate([0.02 * rng.standard_normal(3), 0.01 * rng.standard_normal(3)])) @ g
                  for g in G_true])
    disps = d_true * rng.uniform(0.8, 1.2, d_true.shape)
    ii, jj = zip(*[(i, j) for i in range(n) for j in range(n) if i != j and abs(i - j) <= 2])
    ii, jj = np.array(ii), np.array(jj)
    tgt = np.stack([project(G_true[i], G_true[j], d_true[i], intr)[0] for i, j in zip(ii, jj)])
    tgt = tgt + 0.05 * rng.standard_normal(tgt.shape)
    wr = rng.uniform(0.1, 1.0, tgt.shape)
    wf = rng.uniform(0.1, 1.0, tgt.shape[:-1])
    # smooth appearance maps at full resolution (bilinear sampling needs smoothness to linearise well)
    Hf, Wf = h * STRIDE, w * STRIDE
    yy, xx = np.mgrid[0:Hf, 0:Wf] / 10.0
    feats = np.stack([np.stack([np.sin(xx * (c + 1) * 0.7 + k) + np.cos(yy * (0.5 + 0.3 * c) - k)
                                for c in range(C)]) for k in range(n)])
    return G, disps, intr, ii, jj, tgt, wr, wf, feats


def _t(x):
    return torch.as_tensor(np.asarray(x), dtype=torch.float64)


def test_projection_and_jacobians_match_torch_and_numerical():
    G, disps, intr, ii, jj, *_ = _problem()
    coords_t, valid_t, Ji_t, Jj_t, Jz_t = projective_transform(_t(G), _t(disps), _t(intr), _t(ii).long(),
                                                               _t(jj).long(), jacobian=True)
    for e, (i, j) in enumerate(zip(ii, jj)):
        coords, valid, Ji, Jj, Jz = project(G[i], G[j], disps[i], intr, jacobian=True)
        assert np.allclose(coords, coords_t[e].numpy(), atol=1e-10)
        assert np.array_equal(valid, valid_t[e].numpy() > 0)
        assert np.allclose(Ji, Ji_t[e].numpy(), atol=1e-9) and np.allclose(Jj, Jj_t[e].numpy(), atol=1e-9)
        assert np.allclose(Jz, Jz_t[e].numpy(), atol=1e-9)
    # numerical differentiation of the numpy projection (left perturbations, central differences)
    i, j = ii[0], jj[0]
    _, _, Ji, Jj, Jz = project(G[i], G[j], disps[i], intr, jacobian=True)
    eps = 1e-6
    for a in range(6):
        d = np.zeros(6)
        d[a] = eps
        num_i = (project(_se3(d) @ G[i], G[j], disps[i], intr)[0] - project(_se3(-d) @ G[i], G[j], disps[i], intr)[0]) / (2 * eps)
        num_j = (project(G[i], _se3(d) @ G[j], disps[i], intr)[0] - project(G[i], _se3(-d) @ G[j], disps[i], intr)[0]) / (2 * eps)
        assert np.allclose(Ji[..., a], num_i, atol=1e-6) and np.allclose(Jj[..., a], num_j, atol=1e-6)
    num_z = (project(G[i], G[j], disps[i] + eps, intr)[0] - project(G[i], G[j], disps[i] - eps, intr)[0]) / (2 * eps)
    assert np.allclose(Jz, num_z, atol=1e-6)


def test_bilinear_sampling_matches_torch():
    *_, feats = _problem()
    rng = np.random.default_rng(3)
    xy = rng.uniform(-3, [feats.shape[-1] + 3, feats.shape[-2] + 3], (4, 6, 2))  # some outside: clamped
    ours = bilinear(feats[1], xy)
    ref = sample_features(_t(feats[1:2]), _t(xy[None]))[0].numpy()
    assert np.allclose(ours, ref, atol=1e-9)


def test_camera_tangent_map_is_exact():
    rng = np.random.default_rng(1)
    T_bc = make_T(gtsam.Rot3.Expmap(rng.standard_normal(3)).matrix(), rng.standard_normal(3))
    T_wb = gtsam.Pose3(gtsam.Rot3.Expmap(rng.standard_normal(3)), rng.standard_normal(3))
    xi = 0.3 * rng.standard_normal(6)
    T_cw = np.linalg.inv(T_wb.matrix() @ T_bc)
    T_cw_new = np.linalg.inv(T_wb.compose(gtsam.Pose3.Expmap(xi)).matrix() @ T_bc)
    assert np.allclose(_se3(camera_tangent_map(T_bc) @ xi) @ T_cw, T_cw_new, atol=1e-12)


def _factors(G, disps, intr, ii, jj, tgt, wr, wf, feats, T_bc, fixed, fm_gate_px=FM_BASIN_PX):
    """One DenseVisualFactor per source keyframe (camera poses G, T_wb = G^-1 T_bc^-1)."""
    T_cw = {k: G[k] for k in range(len(G))}
    T_wb = {k: np.linalg.inv(G[k]) @ np.linalg.inv(T_bc) for k in range(len(G))}
    fe = {k: feats[k] for k in range(len(G))}
    out = []
    for s in range(len(G)):
        e = np.nonzero(ii == s)[0]
        red = reduce_source(s, T_cw, disps[s], intr, list(jj[e]), EdgeData(tgt[e], wr[e], wf[e]), fe,
                            UNDAMPED.fm_scale, fixed, UNDAMPED.eta, fm_gate_px=fm_gate_px)
        out.append(DenseVisualFactor(red, T_wb, T_bc))
    return out, T_wb


def _T_bc():
    return make_T(gtsam.Rot3.Expmap(np.array([0.3, -1.2, 0.4])).matrix(), np.array([0.05, 0.03, -0.02]))


def test_factor_jacobian_matches_numerical():
    G, disps, intr, ii, jj, tgt, wr, wf, feats = _problem(seed=2)
    T_bc = _T_bc()
    facs, T_wb = _factors(G, disps, intr, ii, jj, tgt, wr, wf, feats, T_bc, frozenset({0}))
    f = facs[1].factor()
    vals = gtsam.Values()
    rng = np.random.default_rng(4)
    for k, T in T_wb.items():  # evaluate away from the linearisation point
        vals.insert(X(k), gtsam.Pose3(T).compose(gtsam.Pose3.Expmap(0.05 * rng.standard_normal(6))))
    lin = f.linearize(vals)
    A, b = lin.jacobian()
    eps = 1e-6
    for n, key in enumerate(f.keys()):
        for a in range(6):
            d = np.zeros(6)
            d[a] = eps
            vp, vm = gtsam.Values(vals), gtsam.Values(vals)
            vp.update(key, vals.atPose3(key).compose(gtsam.Pose3.Expmap(d)))
            vm.update(key, vals.atPose3(key).compose(gtsam.Pose3.Expmap(-d)))
            num = (f.unwhitenedError(vp) - f.unwhitenedError(vm)) / (2 * eps)
            assert np.allclose(A[:, 6 * n + a], num, atol=1e-6)
    assert np.allclose(-b, f.unwhitenedError(vals), atol=1e-12)


def _gn_step(graph: gtsam.NonlinearFactorGraph, values: gtsam.Values) -> gtsam.Values:
    """One undamped Gauss-Newton step."""
    return values.retract(graph.linearize(values).optimize())


def test_feature_metric_gate_constants_agree_and_gate_is_active():
    """Both sides gate alike (same basin, same values per edge), and on the parity problem the gate really
    changes the weights."""
    assert BACKEND_FM_BASIN_PX == FM_BASIN_PX
    G, disps, intr, ii, jj, tgt, *_ = _problem(seed=5, n=5)
    coords, valid = projective_transform(_t(G), _t(disps), _t(intr), _t(ii).long(), _t(jj).long())
    g = fm_gate(_t(tgt), coords, valid, FM_BASIN_PX)
    for e in range(len(ii)):  # the backend's gate of each edge is the mirror's
        g_np = backend_fm_gate(tgt[e], coords[e].numpy(), valid[e].numpy(), BACKEND_FM_BASIN_PX)
        assert np.allclose(g_np, g[e].numpy(), atol=1e-12)
    assert float(g.min()) < 0.8 and float(g.max()) - float(g.min()) > 0.2


@pytest.mark.parametrize("fm_gate_px", [0.0, FM_BASIN_PX])
def test_gauss_newton_step_matches_torch_mirror(fm_gate_px):
    """Visual-only: GTSAM with one dense factor per source == frontend.dba.dba_step (same damping eta), with
    and without the feature-metric gate."""
    G, disps, intr, ii, jj, tgt, wr, wf, feats = _problem(seed=5, n=5)
    T_bc = _T_bc()
    n_fixed = 2
    facs, T_wb = _factors(G, disps, intr, ii, jj, tgt, wr, wf, feats, T_bc, frozenset(range(n_fixed)), fm_gate_px)
    graph = gtsam.NonlinearFactorGraph()
    values = gtsam.Values()
    for f in facs:
        graph.add(f.factor())
    for k in range(n_fixed, len(G)):
        values.insert(X(k), gtsam.Pose3(T_wb[k]))
    new = _gn_step(graph, values)
    G_t, d_t = dba_step(_t(G), _t(disps), _t(intr), _t(ii).long(), _t(jj).long(), n_fixed, _t(tgt),
                        _t(wr), _t(feats), _t(wf), replace(UNDAMPED, fm_gate_px=fm_gate_px))
    for k in range(n_fixed, len(G)):
        G_g = np.linalg.inv(new.atPose3(X(k)).matrix() @ T_bc)
        assert np.allclose(G_g, G_t[k].numpy(), atol=1e-8), k
        assert not np.allclose(G_g, G[k], atol=1e-4)  # the step really moved the pose
    for s, f in enumerate(facs):
        assert np.allclose(f.depth_update(new, disps[s]), d_t[s].numpy(), atol=1e-8)


def _gtsam_pim(imu_t, gyro, accel, t0, t1, params):
    pim = gtsam.PreintegratedCombinedMeasurements(params, gtsam.imuBias.ConstantBias())
    k0, k1 = np.searchsorted(imu_t, t0), np.searchsorted(imu_t, t1)
    for k in range(k0, k1):
        pim.integrateMeasurement(accel[k], gyro[k], imu_t[k + 1] - imu_t[k])
    return pim


@pytest.mark.parametrize("bias_scale, tol", [(0.0, 1e-6), (0.01, 3e-5)])
def test_visual_inertial_step_matches_torch_mirror(bias_scale, tol):
    """Dense factors + CombinedImuFactor + bias priors in GTSAM == frontend.dba.vi_dba_step.

    The visual part agrees to round-off (previous test). The IMU part agrees to second order: the mirror
    differentiates its residual exactly (jacrev) while GTSAM's analytic CombinedImuFactor Jacobians and its
    tangent-space bias correction drop terms quadratic in the residual and in the bias offset, so the
    tolerance grows when the biases leave the preintegration point (``bias_scale``)."""
    from dvi_common.synth.generator import SynthConfig, SyntheticWorld

    n, n_fixed = 4, 1
    world = SyntheticWorld(SynthConfig(seed=3, motion="fast", duration=2.0, width=64, height=48))
    imu, _, _ = world.imu(noisy=True)
    times = imu.t[40] + 0.2 * np.arange(n)
    T_bc = world.cameras[0].T_bc
    T_wb_true = world.body_pose(times)
    vel_true = world.trajectory.position(world.local_time(times), 1)
    G_true = np.linalg.inv(T_wb_true @ T_bc)
    _, disps, intr, ii, jj, _, wr, wf, feats = _problem(seed=6, n=n)
    rng = np.random.default_rng(8)
    tgt = np.stack([project(G_true[i], G_true[j], disps[i] * 1.1, intr)[0] for i, j in zip(ii, jj)])
    tgt += 0.05 * rng.standard_normal(tgt.shape)
    G = np.stack([G_true[0]] + [_se3(0.02 * rng.standard_normal(6)) @ g for g in G_true[1:]])
    vel = vel_true + 0.05 * rng.standard_normal(vel_true.shape)
    bias = bias_scale * rng.standard_normal((n, 6))  # [gyro, accel]

    params = gtsam.PreintegrationCombinedParams.MakeSharedU(-GRAVITY_W[2])
    params.setGyroscopeCovariance(N.gyro_noise_density**2 * np.eye(3))
    params.setAccelerometerCovariance(N.accel_noise_density**2 * np.eye(3))
    params.setBiasOmegaCovariance(N.gyro_random_walk**2 * np.eye(3))
    params.setBiasAccCovariance(N.accel_random_walk**2 * np.eye(3))
    params.setIntegrationCovariance(1e-8 * np.eye(3))
    pims = [_gtsam_pim(imu.t, imu.gyro, imu.accel, times[k], times[k + 1], params) for k in range(n - 1)]
    deltas = [preintegrate(imu.t, imu.gyro, imu.accel, times[k], times[k + 1], np.zeros(6), N.gyro_noise_density,
                           N.accel_noise_density, N.gyro_random_walk, N.accel_random_walk, pim=pims[k])
              for k in range(n - 1)]
    sigma = np.array([1e-2] * 3 + [1e-1] * 3)
    terms = ImuTerms(deltas, _t(T_bc), _t(GRAVITY_W), torch.ones(n - 1, dtype=torch.float64), _t(sigma))
    G_t, d_t, v_t, b_t = vi_dba_step(_t(G), _t(disps), _t(vel), _t(bias), _t(intr), _t(ii).long(), _t(jj).long(),
                                     n_fixed, terms, _t(tgt), _t(wr), _t(feats), _t(wf), UNDAMPED)

    facs, T_wb = _factors(G, disps, intr, ii, jj, tgt, wr, wf, feats, T_bc, frozenset(range(n_fixed)))
    graph = gtsam.NonlinearFactorGraph()
    values = gtsam.Values()
    for f in facs:
        graph.add(f.factor())
    for k in range(n):
        values.insert(X(k), gtsam.Pose3(T_wb[k]))
        values.insert(V(k), vel[k])
        values.insert(B(k), gtsam.imuBias.ConstantBias(bias[k, 3:], bias[k, :3]))
        prior_sigma = np.concatenate([sigma[3:], sigma[:3]])  # GTSAM bias order: [accel, gyro]
        graph.add(gtsam.PriorFactorConstantBias(B(k), gtsam.imuBias.ConstantBias(),
                                                gtsam.noiseModel.Diagonal.Sigmas(prior_sigma)))
    for k in range(n_fixed):  # held poses: a prior far tighter than anything else in the problem
        graph.add(gtsam.PriorFactorPose3(X(k), gtsam.Pose3(T_wb[k]), gtsam.noiseModel.Isotropic.Sigma(6, 1e-9)))
    for k, pim in enumerate(pims):
        graph.add(gtsam.CombinedImuFactor(X(k), V(k), X(k + 1), V(k + 1), B(k), B(k + 1), pim))
    new = _gn_step(graph, values)
    for k in range(n):
        G_g = np.linalg.inv(new.atPose3(X(k)).matrix() @ T_bc)
        assert np.allclose(G_g, G_t[k].numpy(), atol=tol), k
        assert np.allclose(new.atVector(V(k)), v_t[k].numpy(), atol=tol), k
        b = new.atConstantBias(B(k))
        assert np.allclose(np.concatenate([b.gyroscope(), b.accelerometer()]), b_t[k].numpy(), atol=tol), k
    assert not np.allclose(new.atVector(V(2)), vel[2], atol=1e-3)  # the step really moved the velocities
    for s, f in enumerate(facs):
        assert np.allclose(f.depth_update(new, disps[s]), d_t[s].numpy(), atol=tol)


def test_source_without_observations_gives_no_factor():
    G, disps, intr, ii, jj, tgt, wr, wf, feats = _problem(seed=9)
    e = np.nonzero(ii == 1)[0]
    red = reduce_source(1, {k: G[k] for k in range(len(G))}, disps[1], intr, list(jj[e]),
                        EdgeData(tgt[e], np.zeros_like(wr[e]), None))
    T_wb = {k: np.linalg.inv(G[k]) for k in range(len(G))}
    f = DenseVisualFactor(red, T_wb, np.eye(4))
    assert f.factor() is None and f.rank == 0
    assert np.allclose(f.depth_update(gtsam.Values(), disps[1]), disps[1])


@pytest.mark.parametrize("fixed", [frozenset(), frozenset({0, 1})])
def test_reduced_system_is_positive_semidefinite(fixed):
    G, disps, intr, ii, jj, tgt, wr, wf, feats = _problem(seed=11)
    e = np.nonzero(ii == 1)[0]
    red = reduce_source(1, {k: G[k] for k in range(len(G))}, disps[1], intr, list(jj[e]),
                        EdgeData(tgt[e], wr[e], wf[e]), {k: feats[k] for k in range(len(G))}, 0.5, fixed)
    assert red.keys == [k for k in [1] + list(jj[e]) if k not in fixed]
    assert np.linalg.eigvalsh(red.S).min() > -1e-8 * np.abs(red.S).max()


def test_rgbd_depth_prior_matches_torch_mirror():
    """Measured inverse depth (RGB-D) as prior rows: GTSAM step == dba_step with disp_obs / disp_weight."""
    G, disps, intr, ii, jj, tgt, wr, wf, feats = _problem(seed=13, n=4)
    T_bc = _T_bc()
    rng = np.random.default_rng(14)
    obs = disps * rng.uniform(0.9, 1.1, disps.shape)
    w_d = np.where(rng.random(disps.shape) < 0.8, 1.0 / (0.02 * obs) ** 2, 0.0)  # 20 % of the cells unmeasured
    n_fixed = 1
    T_cw = {k: G[k] for k in range(len(G))}
    T_wb = {k: np.linalg.inv(G[k]) @ np.linalg.inv(T_bc) for k in range(len(G))}
    graph, values, facs = gtsam.NonlinearFactorGraph(), gtsam.Values(), []
    for s in range(len(G)):
        e = np.nonzero(ii == s)[0]
        red = reduce_source(s, T_cw, disps[s], intr, list(jj[e]), EdgeData(tgt[e], wr[e], None), None, 0.0,
                            frozenset(range(n_fixed)), UNDAMPED.eta, obs[s], w_d[s])
        facs.append(DenseVisualFactor(red, T_wb, T_bc))
        graph.add(facs[-1].factor())
    for k in range(n_fixed, len(G)):
        values.insert(X(k), gtsam.Pose3(T_wb[k]))
    new = _gn_step(graph, values)
    G_t, d_t = dba_step(_t(G), _t(disps), _t(intr), _t(ii).long(), _t(jj).long(), n_fixed, _t(tgt), _t(wr),
                        settings=UNDAMPED, disp_obs=_t(obs), disp_weight=_t(w_d))
    for k in range(n_fixed, len(G)):
        assert np.allclose(np.linalg.inv(new.atPose3(X(k)).matrix() @ T_bc), G_t[k].numpy(), atol=1e-8)
    for s, f in enumerate(facs):
        d = f.depth_update(new, disps[s])
        assert np.allclose(d, d_t[s].numpy(), atol=1e-8)
        measured = w_d[s] > 0  # the prior pulls measured cells to their observation
        assert np.median(np.abs(d - obs[s])[measured]) < np.median(np.abs(disps[s] - obs[s])[measured])


def test_kept_feature_stacks_give_the_same_reduced_system():
    """Feature stacks the caller keeps per keyframe (the backend's, computed once) reduce as computed ones."""
    from backend.dense_visual import appearance_stack

    G, disps, intr, ii, jj, tgt, wr, wf, feats = _problem(seed=5)
    T_cw = {k: G[k] for k in range(len(G))}
    fe = {k: feats[k] for k in range(len(G))}
    e = np.nonzero(ii == 1)[0]
    data = EdgeData(tgt[e], wr[e], wf[e])
    args = (1, T_cw, disps[1], intr, list(jj[e]), data, fe, UNDAMPED.fm_scale, frozenset({0}), UNDAMPED.eta)
    plain = reduce_source(*args)
    kept = reduce_source(*args, feat_stacks={k: appearance_stack(f) for k, f in fe.items() if k != jj[e][0]})
    assert UNDAMPED.fm_scale > 0 and len(e) > 1
    for a, b in ((plain.S, kept.S), (plain.y, kept.y), (plain.E, kept.E), (plain.C, kept.C)):
        np.testing.assert_array_equal(a, b)
    C = feats[0].shape[0]
    doubled = {k: appearance_stack(f) * np.repeat([1.0, 2.0, 1.0], C) for k, f in fe.items()}
    assert not np.allclose(reduce_source(*args, feat_stacks=doubled).S, plain.S)  # the kept stacks are used
