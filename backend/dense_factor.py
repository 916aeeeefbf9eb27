"""The dense visual factor in GTSAM (DESIGN.md section 3, steps 3-4).

One factor per source keyframe enters the graph as a whitened linear term on the body poses ``X(k)`` of
the keyframe and its neighbours: ``r(x) = R xi(x) - e`` with ``xi_k = Logmap(T_wb0_k^-1 T_wb_k)`` and
``R^T R = S``, ``R^T e = y`` for the depth-reduced quadratic of :mod:`backend.dense_visual` expressed in
GTSAM's charts. ``S`` may be rank deficient (gauge, scale, points without parallax), so ``R`` comes from an
eigen-decomposition that keeps the positive spectrum (a Cholesky factor would not exist). It is a
``gtsam.CustomFactor`` (any number of keys; the wheel's ``HessianFactor`` takes at most three).

Tangent map: GTSAM perturbs body poses on the right, ``T_wb <- T_wb Exp(xi)`` with ``xi = [rot, trans]``;
the visual linearisation perturbs camera-from-world poses on the left, ``T_cw <- exp(delta) T_cw`` with
``delta = [trans, rot]``. Since ``T_cw = T_bc^-1 T_wb^-1``, ``delta = swap(-Ad(T_cb) xi)`` exactly.
"""

from __future__ import annotations

from functools import partial

import gtsam
import numpy as np
from gtsam.symbol_shorthand import X

from .dense_visual import MIN_DISP, ReducedSystem

EIGEN_RELATIVE_FLOOR = 1e-10
"""Eigenvalues of S below this fraction of the largest are treated as unobserved directions."""


def camera_tangent_map(T_bc: np.ndarray) -> np.ndarray:
    """(6,6) M with ``delta_cam = M xi_body``: GTSAM right tangent of T_wb -> left tangent of T_cw."""
    Ad = gtsam.Pose3(np.linalg.inv(T_bc)).AdjointMap()  # [rot, trans] ordering
    swap = np.zeros((6, 6))
    swap[:3, 3:] = np.eye(3)
    swap[3:, :3] = np.eye(3)
    return -swap @ Ad


def whitened_system(S: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(R (k,n), e (k,)) with ``R^T R = S`` on its positive spectrum and ``R^T e`` = y projected on it."""
    lam, U = np.linalg.eigh(0.5 * (S + S.T))
    keep = lam > EIGEN_RELATIVE_FLOOR * max(float(lam.max()), 1e-300)
    lam, U = lam[keep], U[:, keep]
    sq = np.sqrt(lam)
    return sq[:, None] * U.T, (U.T @ y) / sq


def _error(R: np.ndarray, e: np.ndarray, poses0: list[gtsam.Pose3], this: gtsam.CustomFactor,
           values: gtsam.Values, jacobians: list[np.ndarray] | None) -> np.ndarray:
    keys = this.keys()
    xis = [gtsam.Pose3.Logmap(p0.between(values.atPose3(k))) for p0, k in zip(poses0, keys)]
    if jacobians is not None:
        for n, xi in enumerate(xis):
            jacobians[n] = R[:, 6 * n:6 * n + 6] @ gtsam.Pose3.LogmapDerivative(xi)
    return R @ np.concatenate(xis) - e


class DenseVisualFactor:
    """A source keyframe's reduced visual quadratic as a GTSAM factor, plus its depth back-substitution.

    The reduced system's pose blocks belong to *nodes*: a keyframe's camera. With one camera a node is the
    keyframe itself; with a stereo rig ``node_keyframe`` / ``node_T_bc`` say which keyframe's body pose and
    which extrinsic a node has, and the blocks of the two cameras of one keyframe add up on its ``X(k)``.

    Args:
        red: the reduced system (camera tangents) from :func:`backend.dense_visual.reduce_source`.
        T_wb0: keyframe -> (4,4) body pose at the linearisation point (the same poses ``red`` used).
        T_bc: (4,4) body-from-camera (of every node unless ``node_T_bc`` is given).
        key: keyframe -> GTSAM key (default ``X(k)``).
    """

    def __init__(self, red: ReducedSystem, T_wb0: dict[int, np.ndarray], T_bc: np.ndarray, key=X,
                 node_keyframe=None, node_T_bc=None):
        self.red = red
        node_keyframe = node_keyframe or (lambda node: node)
        node_T_bc = node_T_bc or (lambda node: T_bc)
        self.node_kf = [node_keyframe(nd) for nd in red.keys]
        self.node_M = [camera_tangent_map(node_T_bc(nd)) for nd in red.keys]
        kfs = list(dict.fromkeys(self.node_kf))  # body keys, in first-appearance order
        col = {k: 6 * i for i, k in enumerate(kfs)}
        A = np.zeros((6 * len(red.keys), 6 * len(kfs)))
        for i, (k, M) in enumerate(zip(self.node_kf, self.node_M)):
            A[6 * i:6 * i + 6, col[k]:col[k] + 6] = M
        self.S = A.T @ red.S @ A
        self.y = A.T @ red.y
        self.keyframes = kfs
        self.keys = [key(k) for k in kfs]
        self.poses0 = [gtsam.Pose3(T_wb0[k]) for k in kfs]
        self.R, self.e = whitened_system(self.S, self.y) if kfs else (np.zeros((0, 0)), np.zeros(0))

    @property
    def rank(self) -> int:
        return self.R.shape[0]

    def factor(self) -> gtsam.CustomFactor | None:
        """The GTSAM factor, or None when the source observes nothing (no valid, weighted point)."""
        if not self.keys or self.rank == 0:
            return None
        noise = gtsam.noiseModel.Unit.Create(self.rank)
        return gtsam.CustomFactor(noise, gtsam.KeyVector(self.keys), partial(_error, self.R, self.e, self.poses0))

    def depth_update(self, values: gtsam.Values, disp0: np.ndarray) -> np.ndarray:
        """Back-substituted inverse depth (h,w) of the source after the poses moved to ``values`` (poses
        missing from ``values`` count as unmoved)."""
        xi = {}
        for k, key, p0 in zip(self.keyframes, self.keys, self.poses0):
            if values.exists(key):
                xi[k] = gtsam.Pose3.Logmap(p0.between(values.atPose3(key)))
        dx = {nd: M @ xi[k] for nd, k, M in zip(self.red.keys, self.node_kf, self.node_M) if k in xi}
        dz = self.red.depth_update(dx).reshape(disp0.shape)
        return np.maximum(disp0 + dz, MIN_DISP)
