"""Visual-inertial initialisation: VINS-Mono style alignment and a static-start initialiser.

Alignment (Qin et al., VINS-Mono, T-RO 2018, section V): visual keyframe poses ``T_vc`` in an arbitrary
visual frame v (up to scale for mono), the camera extrinsic ``T_bc`` and the IMU between keyframes give,
by linear least squares,

1. the gyro bias, from the relative rotations ``R_bi^T R_bj`` against the preintegrated ``dR_ij(bg)``;
2. gravity ``g_v`` in the visual frame, per-keyframe velocities and (mono) the metric scale, from the
   preintegrated position and velocity increments;
3. the same again with ``|g_v|`` fixed to the known magnitude, solving for a 2-D correction on the
   tangent plane of the current gravity direction (a few iterations).

The result is rotated into a world frame with gravity along -z, yaw fixed so that the first body's
heading is zero, origin at the first body. The accelerometer bias is not observable in this short,
linear problem and is returned as zero (the joint optimisation estimates it).
"""

from __future__ import annotations

from dataclasses import dataclass

import gtsam
import numpy as np

from dvi_common.data.types import ImuData, ImuNoise
from dvi_common.geometry import GRAVITY_MAGNITUDE, make_T

from .imu import make_bias, preintegrate, preintegration_params

GYRO_BIAS_ITERATIONS = 2  # re-preintegrate at the new bias; the linearisation is already very good
GRAVITY_REFINE_ITERATIONS = 4  # VINS-Mono uses 4
GRAVITY_TOLERANCE = 0.35
"""Largest relative deviation of the unconstrained ``|g_v|`` from the known magnitude; beyond it the
alignment is declared failed (too little excitation or bad visual poses)."""
POSITION_SPAN_S = 0.5
"""Position equations pair keyframes this far apart, velocity equations consecutive ones. Visual
position jitter enters the velocity it implies as 1/dt, and in an errors-in-variables least squares
that noise shrinks the scale towards zero (with 0.1 s pairs and SfM poses our synthetic mono runs
got scales of 0.03..0.3); over 0.5 s the jitter is 25 times weaker against the inertial signal."""
POSITION_ROW_SIGMA = 0.01  # m, expected misfit of a position equation (visual jitter, IMU noise)
MAX_SCALE_REL_STD = 0.1
VELOCITY_ROW_SIGMA = 0.01  # m/s, of a velocity equation (rotation error times |dv|, IMU noise)
BIAS_JACOBIAN_STEP = 1e-4  # rad/s, finite-difference step on GTSAM's bias-corrected prediction


class InitialisationError(RuntimeError):
    """The data do not support an initialisation (too little motion, inconsistent inputs)."""


@dataclass
class ViInitResult:
    """A world-aligned initial estimate for keyframes.

    Attributes:
        times: (K,) keyframe times (s).
        T_wb: (K,4,4) world-from-body poses; world z up (gravity along -z).
        velocities: (K,3) world-frame velocities (m/s).
        gyro_bias, accel_bias: (3,) biases (accel bias zero from the alignment).
        scale: metres per visual unit (1.0 for metric visual poses).
        gravity_v: (3,) gravity vector in the visual frame v (m/s^2).
        R_wv: (3,3) world-from-visual rotation; body positions are ``R_wv (p_vb - p_vb[0])`` with
            ``p_vb = s p_vc - R_vb p_bc``.
        scale_std: standard deviation of ``scale`` from the least-squares residual (0 when not estimated).
        gyro_bias_std: (3,) standard deviation of ``gyro_bias`` (rad/s) from the alignment's rotation fit;
            None where the bias comes from a static start's mean rate.
    """

    times: np.ndarray
    T_wb: np.ndarray
    velocities: np.ndarray
    gyro_bias: np.ndarray
    accel_bias: np.ndarray
    scale: float
    gravity_v: np.ndarray
    R_wv: np.ndarray
    scale_std: float = 0.0
    gyro_bias_std: np.ndarray | None = None


@dataclass
class StaticThresholds:
    """What counts as standing still (defaults for a MEMS IMU like EuRoC's ADIS16448 on a MAV whose
    motors may be running: vibration of ~1 m/s^2 and ~0.1 rad/s std is tolerated).

    Attributes:
        accel_std: largest per-axis accelerometer std (m/s^2).
        gyro_std: largest per-axis gyro std (rad/s).
        gyro_mean: largest norm of the mean rate (rad/s); it is all bias when static.
        gravity_norm: largest deviation of the mean specific-force norm from g (m/s^2).
        tilt_change_deg: largest angle between the mean force direction of the first and last third.
    """

    accel_std: float = 1.5
    gyro_std: float = 0.15
    gyro_mean: float = 0.15
    gravity_norm: float = 0.3
    tilt_change_deg: float = 1.5


def _rot_log(R: np.ndarray) -> np.ndarray:
    return gtsam.Rot3.Logmap(gtsam.Rot3(R))


def rotation_bias_jacobian(pim: gtsam.PreintegratedCombinedMeasurements) -> np.ndarray:
    """(3,3) d Log(dR(bg_hat)^T dR(bg)) / d bg of the preintegrated rotation, at the pim's bias.

    Taken by central differences of GTSAM's own first-order bias correction (``predict``), so it is
    exactly the model the CombinedImuFactor uses.
    """
    b = pim.biasHat()
    base = gtsam.NavState()

    def dR(dbg):
        return pim.predict(base, make_bias(b.gyroscope() + dbg, b.accelerometer())).attitude().matrix()

    R0 = dR(np.zeros(3))
    J = np.zeros((3, 3))
    for m in range(3):
        e = np.zeros(3)
        e[m] = BIAS_JACOBIAN_STEP
        J[:, m] = (_rot_log(R0.T @ dR(e)) - _rot_log(R0.T @ dR(-e))) / (2 * BIAS_JACOBIAN_STEP)
    return J


def _gyro_bias_system(times, R_vb, imu, params, bg) -> tuple[np.ndarray, np.ndarray]:
    """Stacked (3(K-1),3) Jacobian and residuals Log(dR_k,k+1(bg)^T R_vb_k^T R_vb_k+1) at bias ``bg``."""
    A, r = [], []
    for k in range(len(times) - 1):
        pim = preintegrate(imu, times[k], times[k + 1], make_bias(bg), params)
        A.append(rotation_bias_jacobian(pim))
        r.append(_rot_log(pim.deltaRij().matrix().T @ R_vb[k].T @ R_vb[k + 1]))
    return np.concatenate(A), np.concatenate(r)


def estimate_gyro_bias(times: np.ndarray, R_vb: np.ndarray, imu: ImuData,
                       params: gtsam.PreintegrationCombinedParams,
                       gyro_bias0: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Gyro bias (3,) rad/s from keyframe body attitudes ``R_vb`` (K,3,3) at ``times`` (K,), and the per-axis
    standard deviation (3,) rad/s of the estimate.

    Minimises sum_k |Log(dR_k,k+1(bg)^T R_vb_k^T R_vb_k+1)|^2 (linearised, iterated). The deviation is the
    least-squares one, with the rotations' noise taken from the fit's own residual: with the visual attitudes
    of a mono SfM on a fast synthetic start it read 0.015-0.023 rad/s, against the 0.005 rad/s the classic
    window had assumed after an alignment (and the estimate was off by up to 0.1 rad/s).
    """
    bg = np.zeros(3) if gyro_bias0 is None else np.asarray(gyro_bias0, float).copy()
    for _ in range(GYRO_BIAS_ITERATIONS):
        A, r = _gyro_bias_system(times, R_vb, imu, params, bg)
        bg = bg + np.linalg.lstsq(A, r, rcond=None)[0]
    A, r = _gyro_bias_system(times, R_vb, imu, params, bg)
    dof = max(len(r) - 3, 1)
    sigma2 = float(r @ r) / dof
    cov = sigma2 * np.linalg.pinv(A.T @ A)
    return bg, np.sqrt(np.clip(np.diag(cov), 0.0, None))


def _tangent_basis(n: np.ndarray) -> np.ndarray:
    """(3,2) orthonormal basis of the plane orthogonal to unit vector ``n``."""
    a = np.array([1.0, 0.0, 0.0]) if abs(n[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    b1 = np.cross(n, a)
    b1 /= np.linalg.norm(b1)
    return np.stack([b1, np.cross(n, b1)], axis=1)


def _pairs(times: np.ndarray, span: float) -> list[tuple[int, int]]:
    """(i, j): for every i the first j with t_j - t_i >= span (the last keyframe if none)."""
    out = []
    for i in range(len(times) - 1):
        j = int(np.searchsorted(times, times[i] + span - 1e-9))
        out.append((i, min(max(j, i + 1), len(times) - 1)))
    return sorted(set(out))


def _linear_alignment(times, p_vc, R_vb, p_bc, vel_pims, pos_pairs, pos_pims, mono,
                      g_basis=None, g_fixed=None):
    """Least squares for x = [v_0..v_K-1, g-part, (s)] (all in the visual frame).

    Velocity rows (consecutive keyframes):  v_j - v_i - g dt = R_i beta_ij.
    Position rows (``pos_pairs``):  v_i dt + 1/2 g dt^2 - s (p_cj - p_ci) = -(R_j - R_i) p_bc - R_i alpha_ij.
    Without ``g_basis`` the gravity unknown is the 3-vector; with it gravity = g_fixed + g_basis @ w.

    Returns:
        v (K,3), g (3,), s, and the standard deviation of s (from the residual and the normal matrix).
    """
    K = len(times)
    ng = 3 if g_basis is None else 2
    G = np.eye(3) if g_basis is None else g_basis
    g0 = np.zeros(3) if g_fixed is None else g_fixed
    n = 3 * K + ng + (1 if mono else 0)
    rows, rhs = [], []
    for i, pim in enumerate(vel_pims):
        dt = times[i + 1] - times[i]
        A = np.zeros((3, n))
        A[:, 3 * i + 3:3 * i + 6] = np.eye(3)
        A[:, 3 * i:3 * i + 3] = -np.eye(3)
        A[:, 3 * K:3 * K + ng] = -dt * G
        rows.append(A / VELOCITY_ROW_SIGMA)
        rhs.append((R_vb[i] @ pim.deltaVij() + dt * g0) / VELOCITY_ROW_SIGMA)
    for (i, j), pim in zip(pos_pairs, pos_pims):
        dt = times[j] - times[i]
        dp = p_vc[j] - p_vc[i]
        A = np.zeros((3, n))
        A[:, 3 * i:3 * i + 3] = dt * np.eye(3)
        A[:, 3 * K:3 * K + ng] = 0.5 * dt**2 * G
        b = -(R_vb[j] - R_vb[i]) @ p_bc - R_vb[i] @ pim.deltaPij() - 0.5 * dt**2 * g0
        if mono:
            A[:, -1] = -dp
        else:
            b = b + dp
        rows.append(A / POSITION_ROW_SIGMA), rhs.append(b / POSITION_ROW_SIGMA)
    A, b = np.concatenate(rows), np.concatenate(rhs)
    x, *_ = np.linalg.lstsq(A, b, rcond=None)
    v = x[:3 * K].reshape(K, 3)
    gpart = x[3 * K:3 * K + ng]
    g = gpart if g_basis is None else g_fixed + g_basis @ gpart
    s, s_std = 1.0, 0.0
    if mono:
        s = float(x[-1])
        dof = max(len(b) - n, 1)
        var = float(np.sum((A @ x - b) ** 2)) / dof
        e = np.zeros(n)
        e[-1] = 1.0
        s_std = float(np.sqrt(var * np.linalg.lstsq(A.T @ A, e, rcond=None)[0][-1]))
    return v, g, s, s_std


def gravity_aligned_rotation(g_v: np.ndarray, R_vb0: np.ndarray) -> np.ndarray:
    """(3,3) ``R_wv`` taking gravity ``g_v`` to -z, with the heading of body 0 (its x axis) at yaw 0."""
    n = g_v / np.linalg.norm(g_v)
    target = np.array([0.0, 0.0, -1.0])
    axis = np.cross(n, target)
    s, c = np.linalg.norm(axis), float(n @ target)
    if s < 1e-12:
        R = np.eye(3) if c > 0 else np.diag([1.0, -1.0, -1.0])
    else:
        R = gtsam.Rot3.Expmap(axis / s * np.arctan2(s, c)).matrix()
    x_w = R @ R_vb0[:, 0]
    yaw = np.arctan2(x_w[1], x_w[0])
    return gtsam.Rot3.Rz(-yaw).matrix() @ R


def align_visual_inertial(times: np.ndarray, T_vc: np.ndarray, T_bc: np.ndarray, imu: ImuData,
                          noise: ImuNoise, mono: bool = True, gravity: float = GRAVITY_MAGNITUDE,
                          params: gtsam.PreintegrationCombinedParams | None = None,
                          position_span_s: float = POSITION_SPAN_S,
                          max_scale_rel_std: float = MAX_SCALE_REL_STD) -> ViInitResult:
    """VINS-Mono visual-inertial alignment.

    Args:
        times: (K,) keyframe times, K >= 3, increasing.
        T_vc: (K,4,4) camera poses in a visual frame v (any orientation; positions up to scale if mono).
        T_bc: (4,4) body-from-camera extrinsic.
        imu: IMU covering the keyframe times.
        noise: IMU noise (for the preintegration parameters).
        mono: estimate the metric scale; False treats ``T_vc`` as metric (stereo).
        gravity: magnitude (m/s^2).
        params: preintegration parameters (default from ``noise`` and ``gravity``).
        position_span_s: time span of the position equations (see :data:`POSITION_SPAN_S`).
        max_scale_rel_std: mono only: fail when the scale's standard deviation exceeds this fraction.

    Returns:
        :class:`ViInitResult`.

    Raises:
        InitialisationError: non-positive or (mono) poorly determined scale, or a gravity magnitude off
            by more than :data:`GRAVITY_TOLERANCE` (too little excitation or inconsistent visual poses).
    """
    times = np.asarray(times, float)
    if len(times) < 3 or np.any(np.diff(times) <= 0):
        raise InitialisationError("need at least 3 keyframes with increasing times")
    params = params or preintegration_params(noise, gravity)
    R_bc, p_bc = T_bc[:3, :3], T_bc[:3, 3]
    R_vb = T_vc[:, :3, :3] @ R_bc.T
    p_vc = T_vc[:, :3, 3]

    bg, bg_std = estimate_gyro_bias(times, R_vb, imu, params)
    vel_pims = [preintegrate(imu, times[k], times[k + 1], make_bias(bg), params) for k in range(len(times) - 1)]
    pos_pairs = _pairs(times, position_span_s)
    pos_pims = [preintegrate(imu, times[i], times[j], make_bias(bg), params) for i, j in pos_pairs]
    args = (times, p_vc, R_vb, p_bc, vel_pims, pos_pairs, pos_pims, mono)

    v, g, s, s_std = _linear_alignment(*args)
    if abs(np.linalg.norm(g) / gravity - 1.0) > GRAVITY_TOLERANCE:
        raise InitialisationError(f"gravity magnitude {np.linalg.norm(g):.2f} m/s^2 is implausible")
    for _ in range(GRAVITY_REFINE_ITERATIONS):
        g_fixed = gravity * g / np.linalg.norm(g)
        v, g, s, s_std = _linear_alignment(*args, _tangent_basis(g_fixed / gravity), g_fixed)
    g = gravity * g / np.linalg.norm(g)
    if s <= 0:
        raise InitialisationError(f"non-positive scale {s:.3g}")
    if mono and s_std > max_scale_rel_std * s:
        raise InitialisationError(f"scale {s:.3g} +- {s_std:.2g} is not determined yet")

    R_wv = gravity_aligned_rotation(g, R_vb[0])
    p_vb = s * p_vc - np.einsum("kij,j->ki", R_vb, p_bc)
    R_wb = np.einsum("ij,kjl->kil", R_wv, R_vb)
    p_wb = (p_vb - p_vb[0]) @ R_wv.T
    return ViInitResult(times, make_T(R_wb, p_wb), v @ R_wv.T, bg, np.zeros(3), s, g, R_wv, s_std, bg_std)


# ------------------------------------------------------------------------------------- static start
def _window(imu: ImuData, t0: float, t1: float) -> tuple[np.ndarray, np.ndarray]:
    m = (imu.t >= t0) & (imu.t <= t1)
    return imu.gyro[m], imu.accel[m]


def is_static(imu: ImuData, t0: float, t1: float, gravity: float = GRAVITY_MAGNITUDE,
              thresholds: StaticThresholds | None = None) -> bool:
    """Whether the IMU stands still over ``[t0, t1]`` (needs >= 30 samples).

    Tests the force norm against g, the force direction stability (first vs last third), the sample
    spread and the mean rate (see :class:`StaticThresholds`). Pure rotation at a rate below
    ``gyro_mean`` cannot be told from gyro bias by the IMU alone; callers with vision should also
    require near-zero feature motion.
    """
    th = thresholds or StaticThresholds()
    gyro, acc = _window(imu, t0, t1)
    if len(acc) < 30:
        return False
    f = acc.mean(0)
    third = len(acc) // 3
    f_a, f_b = acc[:third].mean(0), acc[-third:].mean(0)
    tilt = np.degrees(np.arccos(np.clip(f_a @ f_b / (np.linalg.norm(f_a) * np.linalg.norm(f_b)), -1, 1)))
    return bool(abs(np.linalg.norm(f) - gravity) < th.gravity_norm
                and tilt < th.tilt_change_deg
                and acc.std(0).max() < th.accel_std
                and gyro.std(0).max() < th.gyro_std
                and np.linalg.norm(gyro.mean(0)) < th.gyro_mean)


def static_init(imu: ImuData, t0: float, t1: float, t_state: float | None = None,
                gravity: float = GRAVITY_MAGNITUDE) -> ViInitResult:
    """Initial state of a body standing still over ``[t0, t1]``.

    Attitude: the mean specific force is body "up" (yaw zero, origin at zero); velocity zero; gyro
    bias the mean rate; accel bias zero (not separable from tilt when static).

    Args:
        t_state: time of the returned single state (default ``t1``).

    Returns:
        :class:`ViInitResult` with one state (``scale`` 1; ``gravity_v`` in the body frame, ``R_wv`` = R_wb).
    """
    gyro, acc = _window(imu, t0, t1)
    if len(acc) < 2:
        raise InitialisationError(f"no IMU samples in [{t0}, {t1}]")
    up_b = acc.mean(0) / np.linalg.norm(acc.mean(0))
    # gravity in body is -g up_b; the aligning rotation (body x at yaw 0) is R_wb itself
    R = gravity_aligned_rotation(-up_b, np.eye(3))
    t_state = t1 if t_state is None else t_state
    T = make_T(R, np.zeros(3))[None]
    return ViInitResult(np.array([t_state]), T, np.zeros((1, 3)), gyro.mean(0), np.zeros(3), 1.0,
                        -gravity * up_b, R)
