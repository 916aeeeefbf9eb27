"""IMU preintegration for the GTSAM backend (CombinedImuFactor between keyframes).

Frames and conventions (DESIGN.md section 2): body = IMU frame; world z up with gravity
``(0, 0, -g)``; a state is a ``gtsam.NavState`` (``T_wb`` attitude and position, world-frame velocity);
``gtsam.imuBias.ConstantBias(accel_bias, gyro_bias)`` (note GTSAM's accel-first order).

Integration over ``[t0, t1]`` is exact in time: the boundary pieces of the first and last sample
intervals are integrated with interpolated measurements, so keyframe times need not fall on IMU samples.
Measurements are interpolated with 4-point Lagrange polynomials, and each piece is fed to GTSAM so
that its first-order update reproduces Simpson's rule (on the fast synthetic motion the error over
0.5 s drops from ~5 mm, 3e-2 m/s and ~1e-4 rad with plain sample-by-sample integration to ~3e-5 m,
3e-5 m/s and ~2e-6 rad):

- GTSAM rotates the specific force with the attitude at the *start* of a step; we feed it the
  Simpson mean of the force expressed in that start frame (start, rotated midpoint, rotated end).
- The wheel's default ``PreintegratedCombinedMeasurements`` is GTSAM's tangent-space preintegration,
  which Euler-integrates the rotation vector (error grows with the accumulated angle). We feed it the
  angular rate that lands its rotation vector exactly on ``Log(dR_k Exp(w dt))``. A manifold build
  needs no such correction; which one the wheel is is probed once, lazily.

An IMU gap inside ``[t0, t1]`` (samples further apart than ``GAP_RATIO`` nominal periods) is bridged
by linear interpolation in nominal-period sub-steps whose noise densities are inflated (see
:data:`GAP_ACCEL_UNCERTAINTY`), with a logged warning: the prediction stays sane and the factor is
correspondingly weaker.
"""

from __future__ import annotations

import functools
import logging
import math

import gtsam
import numpy as np
from gtsam.symbol_shorthand import B, V, X
from scipy.spatial.transform import Rotation

from dvi_common.data.types import ImuData, ImuNoise
from dvi_common.geometry import GRAVITY_MAGNITUDE, make_T, skew

log = logging.getLogger(__name__)

INTEGRATION_COVARIANCE = 1e-8
"""Continuous covariance (m^2/s^2/Hz) of the position-integration error, a regulariser only."""
GAP_RATIO = 2.5
"""A sample interval longer than this many nominal periods is a gap (like ``tables.find_gaps``)."""
GAP_ACCEL_UNCERTAINTY = 2.0
"""m/s^2 the true specific force may stray from the interpolation across a gap. Over a gap of length g
the white-noise density sigma = u * sqrt(g) gives a velocity error std u * g, what a constant unknown
offset u held for g would cause."""
GAP_GYRO_UNCERTAINTY = 0.5
"""rad/s, same role for the angular rate."""
MAX_EXTRAPOLATION_S = 0.02
"""How far beyond the first/last sample the boundary sample may be held; further is an error."""
_MEDIAN_CONTEXT = 10  # samples on each side of the window used to estimate the nominal period


def preintegration_params(noise: ImuNoise, gravity: float = GRAVITY_MAGNITUDE) -> gtsam.PreintegrationCombinedParams:
    """GTSAM combined-preintegration parameters from continuous-time IMU noise.

    Args:
        noise: white-noise densities (rad/s/sqrt(Hz), m/s^2/sqrt(Hz)) and bias random walks
            (rad/s^2/sqrt(Hz), m/s^3/sqrt(Hz)); GTSAM takes their squares as continuous covariances.
        gravity: magnitude (m/s^2); the world frame is z up, gravity ``(0, 0, -gravity)``.
    """
    p = gtsam.PreintegrationCombinedParams.MakeSharedU(gravity)
    eye = np.eye(3)
    p.setGyroscopeCovariance(noise.gyro_noise_density**2 * eye)
    p.setAccelerometerCovariance(noise.accel_noise_density**2 * eye)
    p.setIntegrationCovariance(INTEGRATION_COVARIANCE * eye)
    p.setBiasOmegaCovariance(noise.gyro_random_walk**2 * eye)
    p.setBiasAccCovariance(noise.accel_random_walk**2 * eye)
    return p


def weighted_params(p: gtsam.PreintegrationCombinedParams, weight: float) -> gtsam.PreintegrationCombinedParams:
    """A copy of ``p`` whose noise covariances are divided by ``weight`` (> 0): the preintegrated covariance
    scales by 1/weight, so a factor built from it carries ``weight`` x the information (the learned IMU
    confidence w^u)."""
    if not weight > 0:
        raise ValueError(f"IMU weight must be positive, got {weight}")
    q = _copy_params(p)
    q.setGyroscopeCovariance(p.getGyroscopeCovariance() / weight)
    q.setAccelerometerCovariance(p.getAccelerometerCovariance() / weight)
    q.setIntegrationCovariance(p.getIntegrationCovariance() / weight)
    q.setBiasOmegaCovariance(p.getBiasOmegaCovariance() / weight)
    q.setBiasAccCovariance(p.getBiasAccCovariance() / weight)
    return q


def make_bias(gyro_bias=None, accel_bias=None) -> gtsam.imuBias.ConstantBias:
    """``ConstantBias`` from (3,) gyro (rad/s) and accel (m/s^2) biases; None is zero."""
    bg = np.zeros(3) if gyro_bias is None else np.asarray(gyro_bias, dtype=float)
    ba = np.zeros(3) if accel_bias is None else np.asarray(accel_bias, dtype=float)
    return gtsam.imuBias.ConstantBias(ba, bg)


def make_state(T_wb: np.ndarray, velocity: np.ndarray) -> gtsam.NavState:
    """``NavState`` from a (4,4) ``T_wb`` and a (3,) world-frame velocity."""
    return gtsam.NavState(gtsam.Rot3(T_wb[:3, :3]), np.asarray(T_wb[:3, 3], float), np.asarray(velocity, float))


def state_T_wb(state: gtsam.NavState) -> np.ndarray:
    """(4,4) ``T_wb`` of a ``NavState``."""
    return make_T(state.attitude().matrix(), state.position())


def imu_factor(k0: int, k1: int, pim: gtsam.PreintegratedCombinedMeasurements) -> gtsam.CombinedImuFactor:
    """``CombinedImuFactor`` on X(k0), V(k0), X(k1), V(k1), B(k0), B(k1) (bias random walk included)."""
    return gtsam.CombinedImuFactor(X(k0), V(k0), X(k1), V(k1), B(k0), B(k1), pim)


def propagate(state: gtsam.NavState, bias: gtsam.imuBias.ConstantBias,
              pim: gtsam.PreintegratedCombinedMeasurements) -> gtsam.NavState:
    """State at the end of ``pim``'s interval from ``state`` at its start (first-order bias correction)."""
    return pim.predict(state, bias)


# ------------------------------------------------------------------------------------------ internals
def _exp_so3(phi: np.ndarray) -> np.ndarray:
    a = float(np.linalg.norm(phi))
    K = skew(phi)
    if a < 1e-8:
        return np.eye(3) + K + 0.5 * K @ K
    return np.eye(3) + math.sin(a) / a * K + (1.0 - math.cos(a)) / a**2 * K @ K


def _log_so3(R: np.ndarray) -> np.ndarray:
    c = min(max(0.5 * (R[0, 0] + R[1, 1] + R[2, 2] - 1.0), -1.0), 1.0)
    a = math.acos(c)
    w = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    if a < 1e-6:
        return 0.5 * w
    if a > math.pi - 1e-4:
        # near pi the antisymmetric part vanishes: take the axis from the symmetric part
        M = 0.5 * (R + np.eye(3))
        axis = M[:, int(np.argmax(np.diag(M)))]
        axis /= np.linalg.norm(axis)
        if axis @ w < 0:
            axis = -axis
        return a * axis
    return a / (2.0 * math.sin(a)) * w


def _skew3(v: np.ndarray) -> np.ndarray:
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


def _right_jacobian(theta: np.ndarray) -> np.ndarray:
    """Jr(theta): Exp(theta + d) ~= Exp(theta) Exp(Jr d)."""
    a = math.sqrt(float(theta @ theta))
    K = _skew3(theta)
    if a < 1e-6:
        return np.eye(3) - 0.5 * K + K @ K / 6.0
    return np.eye(3) - (1.0 - math.cos(a)) / a**2 * K + (a - math.sin(a)) / a**3 * K @ K


_BRANCH_MARGIN = 0.5  # rad below pi where the principal Log is certainly the continuous branch


def _log_near(R: np.ndarray, prev: np.ndarray) -> np.ndarray:
    """Rotation vector of R on the branch continuing ``prev`` (the tangent integrator never wraps at
    pi, so neither may we); R is one small step away from Exp(prev)."""
    th = _log_so3(R)
    a = float(np.linalg.norm(th))
    if a < math.pi - _BRANCH_MARGIN and float(np.linalg.norm(prev)) < math.pi - _BRANCH_MARGIN:
        return th
    if a < 1e-9:
        return th
    cands = [th + 2.0 * math.pi * n * th / a for n in (-2, -1, 0, 1, 2)]
    return min(cands, key=lambda c: float(np.linalg.norm(c - prev)))


@functools.cache
def _tangent_preintegration() -> bool:
    """Whether the wheel's ``PreintegratedCombinedMeasurements`` integrates in the tangent space."""
    p = gtsam.PreintegrationCombinedParams.MakeSharedU(GRAVITY_MAGNITUDE)
    pim = gtsam.PreintegratedCombinedMeasurements(p, gtsam.imuBias.ConstantBias())
    w1, w2 = np.array([1.2, 0.0, 0.0]), np.array([0.0, 1.2, 0.0])
    pim.integrateMeasurement(np.zeros(3), w1, 1.0)
    pim.integrateMeasurement(np.zeros(3), w2, 1.0)
    exact = _exp_so3(w1) @ _exp_so3(w2)
    return not np.allclose(pim.deltaRij().matrix(), exact, atol=1e-9)


def _copy_params(p: gtsam.PreintegrationCombinedParams) -> gtsam.PreintegrationCombinedParams:
    q = gtsam.PreintegrationCombinedParams(p.n_gravity)
    q.setGyroscopeCovariance(p.getGyroscopeCovariance())
    q.setAccelerometerCovariance(p.getAccelerometerCovariance())
    q.setIntegrationCovariance(p.getIntegrationCovariance())
    q.setBiasOmegaCovariance(p.getBiasOmegaCovariance())
    q.setBiasAccCovariance(p.getBiasAccCovariance())
    if p.getBodyPSensor() is not None:
        q.setBodyPSensor(p.getBodyPSensor())
    if p.getOmegaCoriolis() is not None:
        q.setOmegaCoriolis(p.getOmegaCoriolis())
    return q


def _interp(tq: np.ndarray, t: np.ndarray, x: np.ndarray) -> np.ndarray:
    return np.stack([np.interp(tq, t, x[:, k]) for k in range(x.shape[1])], axis=-1)


def _interp_cubic(tq: np.ndarray, t: np.ndarray, x: np.ndarray, nominal_dt: float) -> np.ndarray:
    """4-point Lagrange interpolation of ``x`` (N,C) at ``tq``; linear where the stencil spans a gap.

    Cubic rather than linear midpoints matter on fast motion: linear interpolation of the angular rate
    leaves ~1e-5 rad per 0.5 s (1 mm after a few seconds of dead reckoning).
    """
    out = _interp(tq, t, x)
    if len(t) < 4:
        return out
    i = np.clip(np.searchsorted(t, tq, side="right") - 2, 0, len(t) - 4)
    idx = i[:, None] + np.arange(4)
    ts = t[idx]  # (M,4)
    ok = (ts[:, 3] - ts[:, 0]) < (3.0 + GAP_RATIO) * nominal_dt
    w = np.ones((len(tq), 4))
    for j in range(4):
        for m in range(4):
            if m != j:
                w[:, j] *= (tq - ts[:, m]) / (ts[:, j] - ts[:, m])
    cubic = np.einsum("mj,mjc->mc", w, x[idx])
    out[ok] = cubic[ok]
    return out


def _pieces(imu: ImuData, t0: float, t1: float, nominal_dt: float | None):
    """Integration pieces ``(start, end, is_gap)`` covering [t0, t1], and the nominal period."""
    t = imu.t
    lo = max(int(np.searchsorted(t, t0, side="right")) - 1, 0)
    hi = min(int(np.searchsorted(t, t1, side="left")), len(t) - 1)
    if nominal_dt is None:
        ctx = t[max(lo - _MEDIAN_CONTEXT, 0):hi + _MEDIAN_CONTEXT + 1]
        nominal_dt = float(np.median(np.diff(ctx))) if len(ctx) > 1 else t1 - t0
    inner = t[(t > t0) & (t < t1)]
    nodes = np.concatenate([[t0], inner, [t1]])
    starts, ends = nodes[:-1], nodes[1:]
    # a piece is a gap when the sample interval containing it is long (not the piece itself: boundary
    # pieces are short by construction), or when the reader flagged a gap there
    mids = 0.5 * (starts + ends)
    j = np.clip(np.searchsorted(t, mids) - 1, 0, len(t) - 2)
    gap = (t[j + 1] - t[j]) > GAP_RATIO * nominal_dt
    for g0, g1 in imu.gaps:
        gap |= (mids > g0) & (mids < g1)
    return starts, ends, gap, nominal_dt


def _through(imu: ImuData, t1: float) -> ImuData:
    """The samples up to the first one at or after ``t1``.

    Later samples would shift the interpolation stencil of the last piece, so a streaming backend that has
    read further ahead (processes mode: the IMU arrives before the frame's features) would integrate a
    slightly different interval than one that has not (sequential mode), and a sensitive run amplifies that
    to centimetres. Cutting here makes the result independent of how far the stream has been read.
    """
    end = int(np.searchsorted(imu.t, t1, side="left")) + 1
    if end >= len(imu):
        return imu
    t_end = float(imu.t[end - 1])
    return ImuData(imu.t[:end], imu.gyro[:end], imu.accel[:end], [g for g in imu.gaps if g[0] < t_end])


def preintegrate(imu: ImuData, t0: float, t1: float, bias: gtsam.imuBias.ConstantBias | None,
                 params: gtsam.PreintegrationCombinedParams,
                 nominal_dt: float | None = None) -> gtsam.PreintegratedCombinedMeasurements:
    """Preintegrate body-frame IMU samples exactly over ``[t0, t1]``.

    Args:
        imu: samples ``t`` (N,), ``gyro`` (N,3) rad/s, ``accel`` (N,3) m/s^2 (specific force, body);
            must cover [t0, t1] up to :data:`MAX_EXTRAPOLATION_S`.
        t0, t1: interval (s), ``t1 > t0``; need not coincide with sample times.
        bias: linearisation bias (zero if None).
        params: from :func:`preintegration_params`; not modified (a gap gets a private copy).
        nominal_dt: sample period; None estimates it from the samples around the window.

    Returns:
        ``PreintegratedCombinedMeasurements`` over exactly ``t1 - t0`` seconds.
    """
    if not t1 > t0:
        raise ValueError(f"preintegrate: need t1 > t0, got [{t0}, {t1}]")
    if len(imu) < 2:
        raise ValueError("preintegrate: need at least two IMU samples")
    if t0 < imu.t[0] - MAX_EXTRAPOLATION_S or t1 > imu.t[-1] + MAX_EXTRAPOLATION_S:
        raise ValueError(f"preintegrate: IMU covers [{imu.t[0]:.6f}, {imu.t[-1]:.6f}], "
                         f"asked for [{t0:.6f}, {t1:.6f}]")
    bias = bias if bias is not None else gtsam.imuBias.ConstantBias()
    imu = _through(imu, t1)
    starts, ends, gap, dt_nom = _pieces(imu, t0, t1, nominal_dt)

    if gap.any():
        gap_len = float((ends - starts)[gap].sum())
        log.warning("IMU gap of %.3f s inside [%.6f, %.6f]: integrated across by interpolation with "
                    "inflated noise", gap_len, t0, t1)
        params = _copy_params(params)
        gyro_cov, acc_cov = params.getGyroscopeCovariance(), params.getAccelerometerCovariance()
        gap_gyro_cov = gyro_cov + GAP_GYRO_UNCERTAINTY**2 * gap_len * np.eye(3)
        gap_acc_cov = acc_cov + GAP_ACCEL_UNCERTAINTY**2 * gap_len * np.eye(3)
        # split gap pieces into nominal-period sub-steps so the interpolated motion is followed
        s_list, e_list, g_list = [], [], []
        for s, e, g in zip(starts, ends, gap):
            n = max(int(math.ceil((e - s) / dt_nom - 1e-9)), 1) if g else 1
            edges = np.linspace(s, e, n + 1)
            s_list.append(edges[:-1]), e_list.append(edges[1:]), g_list.append(np.full(n, g))
        starts, ends, gap = np.concatenate(s_list), np.concatenate(e_list), np.concatenate(g_list)

    keep = ends > starts
    starts, ends, gap = starts[keep], ends[keep], gap[keep]
    dts = ends - starts
    bg, ba = bias.gyroscope(), bias.accelerometer()

    def at(tq, x):
        return _interp_cubic(tq, imu.t, x, dt_nom)

    # rotation: Simpson's rule on the bias-corrected rate
    mids = 0.5 * (starts + ends)
    w = (at(starts, imu.gyro) + 4.0 * at(mids, imu.gyro) + at(ends, imu.gyro)) / 6.0 - bg
    dR_half = Rotation.from_rotvec(0.5 * dts[:, None] * w).as_matrix()
    dR = Rotation.from_rotvec(dts[:, None] * w).as_matrix()
    # velocity: Simpson's rule on the force expressed in the step's start frame (GTSAM rotates the fed
    # force by the start attitude only)
    f0, fm, f1 = at(starts, imu.accel) - ba, at(mids, imu.accel) - ba, at(ends, imu.accel) - ba
    acc = (f0 + 4.0 * np.einsum("nij,nj->ni", dR_half, fm) + np.einsum("nij,nj->ni", dR, f1)) / 6.0 + ba

    pim = gtsam.PreintegratedCombinedMeasurements(params, bias)
    tangent = _tangent_preintegration()
    R, theta = np.eye(3), np.zeros(3)
    in_gap = False
    for k in range(len(dts)):
        dt = float(dts[k])
        if gap[k] != in_gap:  # pim points at (our private copy of) params, so noise can change per step
            in_gap = bool(gap[k])
            params.setGyroscopeCovariance(gap_gyro_cov if in_gap else gyro_cov)
            params.setAccelerometerCovariance(gap_acc_cov if in_gap else acc_cov)
        w_fed = w[k]
        if tangent:  # the rate that makes GTSAM's Euler step land on theta_{k+1} = Log(R_k dR_k)
            R_next = R @ dR[k]
            theta_next = _log_near(R_next, theta)
            w_fed = _right_jacobian(theta) @ (theta_next - theta) / dt
            R, theta = R_next, theta_next
        pim.integrateMeasurement(acc[k], w_fed + bg, dt)
    if in_gap:
        params.setGyroscopeCovariance(gyro_cov)
        params.setAccelerometerCovariance(acc_cov)
    return pim
