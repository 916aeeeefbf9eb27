"""IMU preintegration and the preintegrated-IMU residual in torch (mirror of GTSAM's CombinedImuFactor).

Preintegration between two keyframes holds each sample constant over its interval (as GTSAM does), and
tracks the first-order bias Jacobians (Forster et al.) and the 9x9 covariance in GTSAM's ``[rot, pos, vel]``
order. The residual follows GTSAM's definition: predict state j from state i with the bias-corrected
deltas, then ``error = state_j.localCoordinates(predicted)``: GTSAM 4.3's NavState chart is the SE_2(3)
logarithm of ``state_j^-1 predicted``, i.e. ``theta = Log(R_j^T R_p)``, ``rho = Jl(theta)^-1 R_j^T (p_p - p_j)``,
``nu = Jl(theta)^-1 R_j^T (v_p - v_j)``; plus the bias random walk ``b_i - b_j`` (GTSAM's Between(b_j, b_i)).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from . import lie_torch as lie

DTYPE = torch.float64


@dataclass
class ImuDelta:
    """Preintegrated measurement between two keyframes (all in the body frame of keyframe i).

    Attributes:
        dt: seconds; dR (3,3), dp (3,), dv (3,); bias_hat (6,) ``[gyro, accel]`` linearisation bias.
        J_Rg, J_pg, J_pa, J_vg, J_va: (3,3) first-order bias Jacobians.
        cov: (15,15) covariance of ``[rot, pos, vel, bias_gyro, bias_accel]`` (bias random walk propagated
            into the deltas, as GTSAM's combined preintegration does).
    """

    dt: float
    dR: torch.Tensor
    dp: torch.Tensor
    dv: torch.Tensor
    bias_hat: torch.Tensor
    J_Rg: torch.Tensor
    J_pg: torch.Tensor
    J_pa: torch.Tensor
    J_vg: torch.Tensor
    J_va: torch.Tensor
    cov: torch.Tensor

    def to(self, device) -> "ImuDelta":
        """A copy with every tensor on ``device``."""
        from dataclasses import fields, replace

        return replace(self, **{f.name: getattr(self, f.name).to(device) for f in fields(self)
                                if isinstance(getattr(self, f.name), torch.Tensor)})


def _right_jacobian(phi: np.ndarray) -> np.ndarray:
    th = np.linalg.norm(phi)
    K = np.array([[0, -phi[2], phi[1]], [phi[2], 0, -phi[0]], [-phi[1], phi[0], 0]])
    if th < 1e-6:
        return np.eye(3) - 0.5 * K
    return np.eye(3) - (1 - np.cos(th)) / th**2 * K + (th - np.sin(th)) / th**3 * K @ K


def _exp(phi: np.ndarray) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    return Rotation.from_rotvec(phi).as_matrix()


def _hat(v: np.ndarray) -> np.ndarray:
    return np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])


GTSAM_COV_ORDER = [0, 1, 2, 3, 4, 5, 6, 7, 8, 12, 13, 14, 9, 10, 11]
"""Index map between GTSAM's combined covariance order [rot, pos, vel, b_acc, b_gyro] and ours
[rot, pos, vel, b_gyro, b_acc] (the permutation is its own inverse)."""


def preintegrate(t: np.ndarray, gyro: np.ndarray, accel: np.ndarray, t0: float, t1: float,
                 bias_hat: np.ndarray, gyro_noise_density: float, accel_noise_density: float,
                 gyro_random_walk: float, accel_random_walk: float, pim=None) -> ImuDelta:
    """Integrate samples ``(t (N,), gyro (N,3), accel (N,3))`` over ``[t0, t1]``.

    A sample holds from its stamp to the next one; the first interval starts at t0 with the latest sample
    at or before t0. Noise densities are continuous (per sqrt(Hz)); discrete covariance = density^2 / dt.
    If ``pim`` (a ``gtsam.PreintegratedCombinedMeasurements`` over the same samples) is given, its deltas
    and covariance replace ours, so the mirror weighs exactly like the GTSAM factor (GTSAM integrates in
    tangent coordinates; the two agree to second order). The bias Jacobians are always ours: the wheel
    does not expose GTSAM's.
    """
    if t1 <= t0:
        raise ValueError("preintegrate: t1 must be after t0")
    bg, ba = bias_hat[:3], bias_hat[3:]
    k0 = max(int(np.searchsorted(t, t0, side="right")) - 1, 0)
    dR, dp, dv = np.eye(3), np.zeros(3), np.zeros(3)
    J_Rg, J_pg, J_pa, J_vg, J_va = (np.zeros((3, 3)) for _ in range(5))
    cov = np.zeros((15, 15))  # [rot, pos, vel, bias_gyro, bias_accel]
    k = k0
    tc = t0
    while tc < t1 - 1e-12:
        tn = t[k + 1] if k + 1 < len(t) else t1
        dt = min(tn, t1) - tc
        if dt <= 0:
            k += 1
            continue
        w = gyro[k] - bg
        a = accel[k] - ba
        Rinc = _exp(w * dt)
        Jr = _right_jacobian(w * dt)
        aX = _hat(a)
        # covariance propagation (before updating the deltas)
        A = np.eye(15)
        A[0:3, 0:3] = Rinc.T
        A[0:3, 9:12] = -Jr * dt
        A[3:6, 0:3] = -0.5 * dR @ aX * dt**2
        A[3:6, 6:9] = np.eye(3) * dt
        A[3:6, 12:15] = -0.5 * dR * dt**2
        A[6:9, 0:3] = -dR @ aX * dt
        A[6:9, 12:15] = -dR * dt
        Bg = np.zeros((15, 3))
        Bg[0:3] = Jr * dt
        Ba = np.zeros((15, 3))
        Ba[3:6] = 0.5 * dR * dt**2
        Ba[6:9] = dR * dt
        Q = np.zeros((15, 15))
        Q[9:12, 9:12] = np.eye(3) * gyro_random_walk**2 * dt
        Q[12:15, 12:15] = np.eye(3) * accel_random_walk**2 * dt
        cov = (A @ cov @ A.T + Bg @ (np.eye(3) * gyro_noise_density**2 / dt) @ Bg.T
               + Ba @ (np.eye(3) * accel_noise_density**2 / dt) @ Ba.T + Q)
        # bias Jacobians, then deltas (both use the rotation at the start of the interval)
        J_pa = J_pa + J_va * dt - 0.5 * dR * dt**2
        J_pg = J_pg + J_vg * dt - 0.5 * dR @ aX @ J_Rg * dt**2
        J_va = J_va - dR * dt
        J_vg = J_vg - dR @ aX @ J_Rg * dt
        J_Rg = Rinc.T @ J_Rg - Jr * dt
        dp = dp + dv * dt + 0.5 * dR @ a * dt**2
        dv = dv + dR @ a * dt
        dR = dR @ Rinc
        tc += dt
        k += 1
    T = t1 - t0
    if pim is not None:
        dR, dp, dv = pim.deltaRij().matrix(), np.asarray(pim.deltaPij()), np.asarray(pim.deltaVij())
        cov = np.asarray(pim.preintMeasCov())[np.ix_(GTSAM_COV_ORDER, GTSAM_COV_ORDER)]
    f = lambda x: torch.as_tensor(np.asarray(x), dtype=DTYPE)  # noqa: E731
    return ImuDelta(T, f(dR), f(dp), f(dv), f(bias_hat), f(J_Rg), f(J_pg), f(J_pa), f(J_vg), f(J_va), f(cov))


def imu_residual(d: ImuDelta, T_wb_i: torch.Tensor, v_i: torch.Tensor, b_i: torch.Tensor, T_wb_j: torch.Tensor,
                 v_j: torch.Tensor, b_j: torch.Tensor, gravity: torch.Tensor) -> torch.Tensor:
    """(15,) residual ``[rot, pos, vel, bias_gyro, bias_accel]`` as GTSAM's CombinedImuFactor defines it.

    Args:
        T_wb_i, T_wb_j: (4,4) body poses; v_i, v_j: (3,) world velocities; b_i, b_j: (6,) ``[gyro, accel]``.
        gravity: (3,) gravity vector in the world frame (e.g. (0, 0, -9.81)).
    """
    db = b_i - d.bias_hat
    dbg, dba = db[:3], db[3:]
    dR_c = d.dR @ lie.so3_exp(d.J_Rg @ dbg)
    dp_c = d.dp + d.J_pg @ dbg + d.J_pa @ dba
    dv_c = d.dv + d.J_vg @ dbg + d.J_va @ dba
    Ri, pi = T_wb_i[:3, :3], T_wb_i[:3, 3]
    Rj, pj = T_wb_j[:3, :3], T_wb_j[:3, 3]
    dt = d.dt
    R_p = Ri @ dR_c
    p_p = pi + v_i * dt + 0.5 * gravity * dt**2 + Ri @ dp_c
    v_p = v_i + gravity * dt + Ri @ dv_c
    r_R = lie.so3_log(Rj.T @ R_p)
    Jl = lie.so3_left_jacobian(r_R)
    r_pv = torch.linalg.solve(Jl, torch.stack([Rj.T @ (p_p - pj), Rj.T @ (v_p - v_j)], -1))
    r_p, r_v = r_pv[:, 0], r_pv[:, 1]
    return torch.cat([r_R, r_p, r_v, b_i - b_j])


def imu_information(d: ImuDelta) -> torch.Tensor:
    """(15,15) information matrix of :func:`imu_residual` (preintegration block and bias random walk)."""
    return torch.linalg.inv(d.cov + 1e-15 * torch.eye(15, dtype=DTYPE, device=d.cov.device))
