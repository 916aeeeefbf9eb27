"""IMU preintegration and CombinedImuFactor chains: exact synthetic IMU, real EuRoC MH_03 IMU, gaps."""

from __future__ import annotations

from pathlib import Path

import gtsam
import numpy as np
import pytest
from gtsam.symbol_shorthand import B, V, X

from dvi_common.data.types import EUROC_IMU_NOISE, ImuData
from dvi_common.synth.generator import SynthConfig, SyntheticWorld

from backend.imu import (imu_factor, make_bias, make_state, preintegrate, preintegration_params, propagate,
                         state_T_wb)

MH03 = Path(__file__).resolve().parents[2] / "shared" / "data" / "euroc_MH_03_imu_gt"
CHAIN_STATES = 10
CHAIN_DT = 0.5
CHAIN_TOL_M = 1e-3
WINDOW_S = 0.5
MH03_MEAN_TOL_M = 0.05
GT_VELOCITY_HALF_SPAN = 5  # GT samples (25 ms) on each side for the central-difference velocity
GT_JUMP_M = 0.02  # a GT step longer than this between 5 ms samples (4 m/s) is a GT glitch
GAP_S = 0.1


def _sub(imu: ImuData, keep: np.ndarray) -> ImuData:
    return ImuData(imu.t[keep], imu.gyro[keep], imu.accel[keep])


@pytest.fixture(scope="module")
def fast_world():
    return SyntheticWorld(SynthConfig(seed=4, motion="fast", duration=CHAIN_STATES * CHAIN_DT + 1.0))


def _truth(world, t):
    t = np.atleast_1d(t)
    return world.body_pose(t), world.trajectory.position(world.local_time(t), order=1)


def test_imu_chain_recovers_exact_poses(fast_world):
    """Noise-free IMU, prior on the first state only, no vision: LM reproduces the trajectory."""
    imu, _, _ = fast_world.imu(noisy=False)
    params = preintegration_params(EUROC_IMU_NOISE)
    ts = imu.t[0] + 0.3 + 0.0021 + CHAIN_DT * np.arange(CHAIN_STATES)  # not on IMU samples
    T, v = _truth(fast_world, ts)
    graph, init = gtsam.NonlinearFactorGraph(), gtsam.Values()
    tight = 1e-6
    graph.add(gtsam.PriorFactorPose3(X(0), gtsam.Pose3(T[0]), gtsam.noiseModel.Isotropic.Sigma(6, tight)))
    graph.add(gtsam.PriorFactorVector(V(0), v[0], gtsam.noiseModel.Isotropic.Sigma(3, tight)))
    graph.add(gtsam.PriorFactorConstantBias(B(0), make_bias(), gtsam.noiseModel.Isotropic.Sigma(6, tight)))
    rng = np.random.default_rng(0)
    for k in range(CHAIN_STATES):
        if k:
            graph.add(imu_factor(k - 1, k, preintegrate(imu, ts[k - 1], ts[k], None, params)))
        perturb = gtsam.Pose3(gtsam.Rot3.Expmap(rng.normal(0, 0.02, 3)), rng.normal(0, 0.1, 3))
        init.insert(X(k), gtsam.Pose3(T[k]).compose(perturb))
        init.insert(V(k), v[k] + rng.normal(0, 0.1, 3))
        init.insert(B(k), make_bias())
    result = gtsam.LevenbergMarquardtOptimizer(graph, init).optimize()
    err = np.array([np.linalg.norm(result.atPose3(X(k)).translation() - T[k][:3, 3]) for k in range(CHAIN_STATES)])
    rot = [np.linalg.norm(gtsam.Rot3.Logmap(result.atPose3(X(k)).rotation().between(gtsam.Rot3(T[k][:3, :3]))))
           for k in range(CHAIN_STATES)]
    print(f"chain over {CHAIN_DT * (CHAIN_STATES - 1):.1f} s: max position error {err.max() * 1e3:.3f} mm, "
          f"max rotation error {np.degrees(max(rot)) * 3600:.2f} arcsec")
    assert err.max() < CHAIN_TOL_M


def test_preintegration_is_exact_over_split_intervals(fast_world):
    """[t0, t1] equals [t0, tm] then [tm, t1] for boundaries between samples (interpolated pieces)."""
    imu, _, _ = fast_world.imu(noisy=False)
    params = preintegration_params(EUROC_IMU_NOISE)
    t0, tm, t1 = imu.t[0] + 1.0013, imu.t[0] + 1.2371, imu.t[0] + 1.5029
    T, v = _truth(fast_world, t0)
    s0 = make_state(T[0], v[0])
    whole = propagate(s0, make_bias(), preintegrate(imu, t0, t1, None, params))
    half = propagate(s0, make_bias(), preintegrate(imu, t0, tm, None, params))
    split = propagate(half, make_bias(), preintegrate(imu, tm, t1, None, params))
    assert preintegrate(imu, t0, t1, None, params).deltaTij() == pytest.approx(t1 - t0, abs=1e-12)
    assert np.linalg.norm(whole.position() - split.position()) < 2e-5
    assert np.linalg.norm(whole.velocity() - split.velocity()) < 1e-4


def test_preintegration_ignores_samples_after_the_interval(fast_world):
    """A buffer read further ahead integrates [t0, t1] bit for bit as one that stops at t1 (streaming
    backends see both, depending on when the IMU arrives)."""
    imu, _, _ = fast_world.imu(noisy=True)
    params = preintegration_params(EUROC_IMU_NOISE)
    for t0, t1 in ((imu.t[40], imu.t[140]), (imu.t[40] + 0.0013, imu.t[140] + 0.0021)):
        short = _sub(imu, imu.t <= imu.t[np.searchsorted(imu.t, t1)])  # through the first sample >= t1
        a = preintegrate(short, t0, t1, make_bias(), params)
        b = preintegrate(imu, t0, t1, make_bias(), params)
        assert np.array_equal(a.deltaRij().matrix(), b.deltaRij().matrix())
        assert np.array_equal(a.deltaPij(), b.deltaPij()) and np.array_equal(a.deltaVij(), b.deltaVij())
        assert np.array_equal(a.preintMeasCov(), b.preintMeasCov())


def test_imu_gap_is_bridged_with_larger_covariance(fast_world, caplog):
    imu, _, _ = fast_world.imu(noisy=True)
    params = preintegration_params(EUROC_IMU_NOISE)
    t0 = imu.t[0] + 2.0013
    t1 = t0 + WINDOW_S
    g0 = t0 + 0.2
    gappy = _sub(imu, ~((imu.t > g0) & (imu.t < g0 + GAP_S)))
    T, v = _truth(fast_world, [t0, t1])
    s0 = make_state(T[0], v[0])
    full = preintegrate(imu, t0, t1, None, params)
    with caplog.at_level("WARNING"):
        bridged = preintegrate(gappy, t0, t1, None, params)
    assert any("IMU gap" in r.message for r in caplog.records)
    err_full = np.linalg.norm(propagate(s0, make_bias(), full).position() - T[1][:3, 3])
    err_gap = np.linalg.norm(propagate(s0, make_bias(), bridged).position() - T[1][:3, 3])
    cov_full, cov_gap = full.preintMeasCov(), bridged.preintMeasCov()
    print(f"0.5 s window, fast motion: error {err_full * 100:.2f} cm without, {err_gap * 100:.2f} cm with a "
          f"{GAP_S * 1e3:.0f} ms gap; position std {np.sqrt(np.trace(cov_full[3:6, 3:6])) * 100:.3f} -> "
          f"{np.sqrt(np.trace(cov_gap[3:6, 3:6])) * 100:.3f} cm")
    assert err_gap < 0.03
    assert np.trace(cov_gap[3:6, 3:6]) > 4 * np.trace(cov_full[3:6, 3:6])
    assert np.trace(cov_gap[6:9, 6:9]) > 4 * np.trace(cov_full[6:9, 6:9])
    # the factor built on it is usable: zero error at the truth, finite elsewhere
    f = imu_factor(0, 1, bridged)
    vals = gtsam.Values()
    for k, (Tk, vk) in enumerate(zip(T, v)):
        vals.insert(X(k), gtsam.Pose3(Tk)), vals.insert(V(k), vk), vals.insert(B(k), make_bias())
    assert np.isfinite(f.error(vals))


def test_preintegrate_rejects_uncovered_interval(fast_world):
    imu, _, _ = fast_world.imu(noisy=False)
    params = preintegration_params(EUROC_IMU_NOISE)
    with pytest.raises(ValueError):
        preintegrate(imu, imu.t[-1] - 0.1, imu.t[-1] + 0.5, None, params)
    with pytest.raises(ValueError):
        preintegrate(imu, imu.t[0] + 1.0, imu.t[0] + 1.0, None, params)


# ------------------------------------------------------------------------------------- real IMU
@pytest.fixture(scope="module")
def mh03():
    if not MH03.is_dir():
        pytest.skip(f"real EuRoC excerpt not found at {MH03}")
    from dvi_common.data.euroc import EurocSequence

    return EurocSequence(MH03)


def _gt_windows(gt, n: int, start_s: float = 1.0, stride_s: float = 1.1):
    """GT sample indices (i, j) of 0.5 s windows; central-difference velocities at i; skips GT glitches."""
    step = int(round(WINDOW_S / np.median(np.diff(gt.t))))
    out = []
    i = int(np.searchsorted(gt.t, gt.t[0] + start_s))
    h = GT_VELOCITY_HALF_SPAN
    jumps = np.linalg.norm(np.diff(gt.positions, axis=0), axis=1) > GT_JUMP_M
    while len(out) < n and i + step + h < len(gt):
        if not jumps[i - h:i + step + h].any():
            out.append((i, i + step))
        i += int(round(stride_s / WINDOW_S * step))
    return out


def _residual_and_jacobian(pim, state, bias, T1):
    """Residual (6,) = [rotation (rad), position (m)] of the prediction against ``T1`` and its Jacobian
    w.r.t. the bias [accel, gyro] (6,6), by finite differences of GTSAM's bias-corrected prediction."""
    def pred(b):
        s = pim.predict(state, b)
        return np.r_[gtsam.Rot3.Logmap(s.attitude().between(gtsam.Rot3(T1[:3, :3]))), T1[:3, 3] - s.position()]

    r = pred(bias)
    J = np.zeros((6, 6))
    eps = 1e-4
    bv = bias.vector()
    for m in range(6):
        d = np.zeros(6)
        d[m] = eps
        J[:, m] = (pred(gtsam.imuBias.ConstantBias(bv[:3] + d[:3], bv[3:] + d[3:])) - r) / eps
    return r, J


def test_real_imu_predicts_ground_truth(mh03):
    """0.5 s windows from GT (pose, finite-difference velocity): fit a constant bias on a few windows,
    predict the GT position on the others."""
    imu, gt = mh03.imu, mh03.ground_truth
    params = preintegration_params(mh03.imu_noise)
    windows = _gt_windows(gt, 80)
    h = GT_VELOCITY_HALF_SPAN
    zero = make_bias()
    rows = []
    for i, j in windows:
        v0 = (gt.positions[i + h] - gt.positions[i - h]) / (gt.t[i + h] - gt.t[i - h])
        state = make_state(gt.T[i], v0)
        pim = preintegrate(imu, gt.t[i], gt.t[j], zero, params)
        rows.append(_residual_and_jacobian(pim, state, zero, gt.T[j]))
    fit = np.arange(len(windows)) % 8 == 0  # 10 windows for the bias, 70 held out
    A = np.concatenate([J for (r, J), f in zip(rows, fit) if f])
    y = np.concatenate([r for (r, J), f in zip(rows, fit) if f])
    db = -np.linalg.lstsq(A, y, rcond=None)[0]  # r(b) ~ r(0) + J b = 0
    err0 = np.array([np.linalg.norm(r[3:]) for (r, _), f in zip(rows, fit) if not f])
    err = np.array([np.linalg.norm((r + J @ db)[3:]) for (r, J), f in zip(rows, fit) if not f])
    print(f"MH_03, {len(err)} held-out 0.5 s windows: mean position error {err.mean() * 100:.2f} cm "
          f"(median {np.median(err) * 100:.2f}, max {err.max() * 100:.2f}) with the fitted bias "
          f"accel {np.round(db[:3], 3)} m/s^2 gyro {np.round(db[3:], 4)} rad/s; {err0.mean() * 100:.2f} cm "
          f"with zero bias")
    assert err.mean() < MH03_MEAN_TOL_M
    assert err.mean() < err0.mean()


def test_real_imu_gap_prediction_stays_sane(mh03, caplog):
    imu, gt = mh03.imu, mh03.ground_truth
    params = preintegration_params(mh03.imu_noise)
    h = GT_VELOCITY_HALF_SPAN
    errs_full, errs_gap = [], []
    for i, j in _gt_windows(gt, 10, start_s=20.0, stride_s=3.0):
        t0, t1 = gt.t[i], gt.t[j]
        g0 = t0 + 0.2
        gappy = _sub(imu, ~((imu.t > g0) & (imu.t < g0 + GAP_S)))
        v0 = (gt.positions[i + h] - gt.positions[i - h]) / (gt.t[i + h] - gt.t[i - h])
        s0 = make_state(gt.T[i], v0)
        with caplog.at_level("WARNING"):
            bridged = preintegrate(gappy, t0, t1, None, params)
        full = preintegrate(imu, t0, t1, None, params)
        errs_full.append(np.linalg.norm(propagate(s0, make_bias(), full).position() - gt.T[j][:3, 3]))
        errs_gap.append(np.linalg.norm(state_T_wb(propagate(s0, make_bias(), bridged))[:3, 3] - gt.T[j][:3, 3]))
        assert np.trace(bridged.preintMeasCov()[3:6, 3:6]) > np.trace(full.preintMeasCov()[3:6, 3:6])
    print(f"MH_03 with a {GAP_S * 1e3:.0f} ms gap: mean error {np.mean(errs_gap) * 100:.2f} cm "
          f"(without the gap {np.mean(errs_full) * 100:.2f} cm, zero bias)")
    assert np.mean(errs_gap) < np.mean(errs_full) + 0.03
