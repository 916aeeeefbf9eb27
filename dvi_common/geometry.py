"""Geometry conventions shared by frontend and backend.

Conventions (see DESIGN.md section 2):
- Poses are 4x4 homogeneous matrices named ``T_ab`` (frame a from frame b): ``p_a = T_ab @ p_b``.
  ``T_wb`` is world-from-body (body = IMU frame), ``T_bc`` body-from-camera, ``T_wc = T_wb @ T_bc``.
- Quaternions are stored as ``(qx, qy, qz, qw)`` (TUM order, scipy order).
- Camera frames are OpenCV optical frames: x right, y down, z forward.
- GTSAM ``Pose3`` tangents are ``[rotation, translation]``; pypose/lietorch SE3 tangents are
  ``[translation, rotation]``. :func:`tangent_gtsam_to_torch` / :func:`tangent_torch_to_gtsam` are the only
  place where the two orders meet.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation, Slerp

GRAVITY_MAGNITUDE = 9.81
"""Standard gravity used by the synthetic generator and as the default for IMU processing (m/s^2)."""


def make_T(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Build homogeneous transform(s) from rotation(s) ``R`` (...,3,3) and translation(s) ``t`` (...,3)."""
    R = np.asarray(R, dtype=np.float64)
    t = np.asarray(t, dtype=np.float64)
    T = np.zeros(R.shape[:-2] + (4, 4))
    T[..., :3, :3] = R
    T[..., :3, 3] = t
    T[..., 3, 3] = 1.0
    return T


def inv_T(T: np.ndarray) -> np.ndarray:
    """Invert rigid transform(s) ``T`` (...,4,4) without a general matrix inverse."""
    R = T[..., :3, :3]
    t = T[..., :3, 3]
    Rt = np.swapaxes(R, -1, -2)
    return make_T(Rt, -np.einsum("...ij,...j->...i", Rt, t))


def quat_to_R(q_xyzw: np.ndarray) -> np.ndarray:
    """Rotation matrices (...,3,3) from unit quaternions (...,4) in ``(qx, qy, qz, qw)`` order."""
    q = np.asarray(q_xyzw, dtype=np.float64)
    return Rotation.from_quat(q.reshape(-1, 4)).as_matrix().reshape(q.shape[:-1] + (3, 3))


def R_to_quat(R: np.ndarray) -> np.ndarray:
    """Unit quaternions (...,4) in ``(qx, qy, qz, qw)`` order, ``qw >= 0``, from rotations (...,3,3)."""
    R = np.asarray(R, dtype=np.float64)
    q = Rotation.from_matrix(R.reshape(-1, 3, 3)).as_quat()
    q *= np.where(q[:, 3:4] < 0, -1.0, 1.0)
    return q.reshape(R.shape[:-2] + (4,))


def T_from_pos_quat(pos: np.ndarray, q_xyzw: np.ndarray) -> np.ndarray:
    """Transforms (N,4,4) from positions (N,3) and ``(qx,qy,qz,qw)`` quaternions (N,4)."""
    return make_T(quat_to_R(q_xyzw), pos)


def pos_quat_from_T(T: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Positions (N,3) and ``(qx,qy,qz,qw)`` quaternions (N,4) from transforms (N,4,4)."""
    return T[..., :3, 3].copy(), R_to_quat(T[..., :3, :3])


def skew(v: np.ndarray) -> np.ndarray:
    """Skew-symmetric matrices (...,3,3) with ``skew(v) @ u == cross(v, u)``."""
    v = np.asarray(v, dtype=np.float64)
    S = np.zeros(v.shape[:-1] + (3, 3))
    S[..., 0, 1], S[..., 0, 2] = -v[..., 2], v[..., 1]
    S[..., 1, 0], S[..., 1, 2] = v[..., 2], -v[..., 0]
    S[..., 2, 0], S[..., 2, 1] = -v[..., 1], v[..., 0]
    return S


class PoseInterpolator:
    """Poses between samples ``(t_ref (N,), T_ref (N,4,4))``: translation linear, rotation slerp. Built once,
    for many queries (the slerp's set-up over all samples is the costly part)."""

    def __init__(self, t_ref: np.ndarray, T_ref: np.ndarray):
        self.t = np.asarray(t_ref, dtype=np.float64)
        self.p = np.asarray(T_ref, dtype=np.float64)[:, :3, 3].copy()
        self._slerp = Slerp(self.t, Rotation.from_matrix(T_ref[:, :3, :3]))

    def __call__(self, t_query: np.ndarray) -> np.ndarray:
        """(M,4,4) poses at ``t_query`` (M,), which must lie inside ``[t_ref[0], t_ref[-1]]``."""
        t_query = np.atleast_1d(np.asarray(t_query, dtype=np.float64))
        if t_query.min() < self.t[0] or t_query.max() > self.t[-1]:
            raise ValueError("interpolate_poses: query times outside the reference time range")
        p = np.stack([np.interp(t_query, self.t, self.p[:, k]) for k in range(3)], axis=-1)
        return make_T(self._slerp(t_query).as_matrix(), p)


def interpolate_poses(t_query: np.ndarray, t_ref: np.ndarray, T_ref: np.ndarray) -> np.ndarray:
    """Interpolate poses at ``t_query`` (M,) from samples ``(t_ref (N,), T_ref (N,4,4))``.

    Translation is linear, rotation is slerp. ``t_query`` must lie inside ``[t_ref[0], t_ref[-1]]``.
    """
    return PoseInterpolator(t_ref, T_ref)(t_query)


def tangent_gtsam_to_torch(xi: np.ndarray) -> np.ndarray:
    """Reorder SE(3) tangent(s) (...,6) from GTSAM ``[rot, trans]`` to pypose ``[trans, rot]``."""
    xi = np.asarray(xi)
    return np.concatenate([xi[..., 3:6], xi[..., 0:3]], axis=-1)


def tangent_torch_to_gtsam(xi: np.ndarray) -> np.ndarray:
    """Reorder SE(3) tangent(s) (...,6) from pypose ``[trans, rot]`` to GTSAM ``[rot, trans]``."""
    xi = np.asarray(xi)
    return np.concatenate([xi[..., 3:6], xi[..., 0:3]], axis=-1)
