"""Dense visual residuals of one source keyframe, linearised and reduced over its inverse depth (numpy).

The backend's own implementation of DESIGN.md section 3, steps 1-2 (the torch mirror in
``frontend/dba.py`` is the training-side twin; a parity test holds them equal). For a source keyframe i
with edges (i -> j):

- re-projection rows ``x*_ij - proj(T_cw_j T_cw_i^-1 X(x_i, d_i))`` (2 per grid point), weights w^r;
- feature-metric rows ``F_i(x_i) - F_j(proj(...))`` (C per grid point, full-resolution appearance maps
  sampled bilinearly), weights ``fm_scale * w^f`` times a gate on the re-projection misfit ``|x*_ij - proj|``
  of the point and of the edge's median (:func:`fm_gate`): the factor refines only where the flow has
  converged to within the basin its features were trained for.

Every row depends on the inverse depth ``d_i`` of its own grid point only, so the depth block of the
normal equations is diagonal and eliminating it (Schur complement) leaves a dense quadratic on the
poses of i and its neighbours: ``1/2 dx^T S dx - y^T dx``.

Tangents here are left perturbations of camera-from-world poses ``T_cw <- exp(delta) T_cw`` with
``delta = [translation, rotation]`` (the frontend's convention); :mod:`backend.dense_factor` maps them
to GTSAM's ``T_wb`` charts.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

GRID_STRIDE = 8
"""Full-resolution pixels per grid cell: full = STRIDE * grid + GRID_OFFSET (as the frontend)."""
GRID_OFFSET = (GRID_STRIDE - 1) / 2.0
MIN_Z = 0.1  # points closer than this (homogeneous z) in either camera are invalid
DEPTH_DAMPING = 1e-3  # added to the depth diagonal: keeps unobserved depths put (frontend's eta)
MIN_DISP = 1e-3  # inverse-depth floor after a back-substituted update
FM_BASIN_PX = 4.0
"""Feature-metric gate radius, full-resolution px (as the frontend's ``frontend.dba.FM_BASIN_PX``)."""


@dataclass
class EdgeData:
    """Network output for the edges leaving one source keyframe.

    Attributes:
        targets: (E,h,w,2) target correspondences x*_ij (grid pixels); weights: (E,h,w,2) w^r.
        fweights: (E,h,w) w^f or None (no feature-metric rows).
    """

    targets: np.ndarray
    weights: np.ndarray
    fweights: np.ndarray | None = None


def grid_intrinsics(K: np.ndarray) -> np.ndarray:
    """(4,) grid intrinsics (fx, fy, cx, cy) of the 1/8 grid for full-resolution K (3,3) (pixel centres)."""
    s = GRID_STRIDE
    return np.array([K[0, 0] / s, K[1, 1] / s, (K[0, 2] + 0.5) / s - 0.5, (K[1, 2] + 0.5) / s - 0.5])


def _grid(h: int, w: int) -> np.ndarray:
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    return np.stack([u, v], -1)


def _adjoint_trans_rot(T: np.ndarray) -> np.ndarray:
    """(6,6) adjoint of T (4,4) for [translation, rotation] tangents: exp(Ad xi) = T exp(xi) T^-1."""
    R, t = T[:3, :3], T[:3, 3]
    tx = np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]])
    A = np.zeros((6, 6))
    A[:3, :3] = R
    A[:3, 3:] = tx @ R
    A[3:, 3:] = R
    return A


def project(T_cw_i: np.ndarray, T_cw_j: np.ndarray, disp_i: np.ndarray, intr: np.ndarray,
            jacobian: bool = False):
    """Grid points of keyframe i projected into keyframe j.

    Args:
        T_cw_i, T_cw_j: (4,4) camera-from-world poses; disp_i: (h,w) inverse depths; intr: (4,) grid
            intrinsics (fx, fy, cx, cy).
    Returns:
        coords (h,w,2), valid (h,w) bool, and with ``jacobian``: Ji, Jj (h,w,2,6) for left perturbations of
        T_cw_i / T_cw_j ([translation, rotation]) and Jz (h,w,2) for the inverse depth.
    """
    fx, fy, cx, cy = intr
    g = _grid(*disp_i.shape)
    X0 = np.stack([(g[..., 0] - cx) / fx, (g[..., 1] - cy) / fy, np.ones_like(disp_i), disp_i], -1)
    T_ji = T_cw_j @ np.linalg.inv(T_cw_i)
    X1 = X0 @ T_ji.T
    Z = np.where(np.abs(X1[..., 2]) < 1e-6, 1e-6, X1[..., 2])
    coords = np.stack([fx * X1[..., 0] / Z + cx, fy * X1[..., 1] / Z + cy], -1)
    valid = (X1[..., 2] > MIN_Z) & (X0[..., 2] > MIN_Z)
    if not jacobian:
        return coords, valid
    x, y, W = X1[..., 0], X1[..., 1], X1[..., 3]
    zero = np.zeros_like(Z)
    Jp = np.stack([np.stack([fx / Z, zero, -fx * x / Z**2, zero], -1),
                   np.stack([zero, fy / Z, -fy * y / Z**2, zero], -1)], -2)  # (h,w,2,4)
    z = X1[..., 2]
    Jact = np.stack([np.stack([W, zero, zero, zero, z, -y], -1),
                     np.stack([zero, W, zero, -z, zero, x], -1),
                     np.stack([zero, zero, W, y, -x, zero], -1),
                     np.zeros(Z.shape + (6,))], -2)  # (h,w,4,6): d(exp(xi) X)/d xi
    Jj = Jp @ Jact
    Ji = -Jj @ _adjoint_trans_rot(T_ji)  # T_ji exp(-xi) = exp(-Ad(T_ji) xi) T_ji
    Jz = Jp @ T_ji[:, 3]
    return coords, valid, Ji, Jj, Jz


def grid_to_full(coords: np.ndarray) -> np.ndarray:
    """Grid pixel coordinates (...,2) -> full-resolution pixel coordinates."""
    return coords * GRID_STRIDE + GRID_OFFSET


def bilinear(feat: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """Samples (...,C) of maps (C,H,W) at full-resolution pixel coordinates (...,2), clamped to the border."""
    return bilinear_hwc(np.moveaxis(feat, 0, -1), xy)


def bilinear_hwc(f: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """:func:`bilinear` of channels-last maps (H,W,C): each corner read is one contiguous C-vector."""
    H, W, _ = f.shape
    x = np.clip(xy[..., 0], 0.0, W - 1)
    y = np.clip(xy[..., 1], 0.0, H - 1)
    x0 = np.clip(np.floor(x).astype(int), 0, W - 2)
    y0 = np.clip(np.floor(y).astype(int), 0, H - 2)
    ax, ay = (x - x0)[..., None], (y - y0)[..., None]
    return ((1 - ay) * ((1 - ax) * f[y0, x0] + ax * f[y0, x0 + 1])
            + ay * ((1 - ax) * f[y0 + 1, x0] + ax * f[y0 + 1, x0 + 1]))


def image_gradients(feat: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Central-difference x / y gradients of maps (C,H,W), one-sided at the border."""
    gx = np.gradient(feat, axis=2)
    gy = np.gradient(feat, axis=1)
    return gx, gy


def appearance_stack(feat: np.ndarray) -> np.ndarray:
    """(H,W,3C) channels-last ``[F, dF/dx, dF/dy]`` of maps F (C,H,W): what a feature-metric edge samples at
    each projection, in one bilinear read (a keyframe's is the same at every linearisation: keep it)."""
    gx, gy = image_gradients(feat)
    return np.ascontiguousarray(np.moveaxis(np.concatenate([feat, gx, gy]), 0, -1))


@dataclass
class ReducedSystem:
    """The depth-eliminated quadratic of one source keyframe.

    Attributes:
        source: the source keyframe; keys: keyframes of the pose blocks, in order (fixed ones left out).
        S: (6K,6K) reduced Hessian; y: (6K,) reduced right-hand side (``S dx = y`` is the Newton step).
        E: (6K,P) pose-depth coupling, C: (P,) damped depth diagonal, wz: (P,) depth right-hand side:
            the back-substitution ``dz = (wz - E^T dx) / C``.
        cost: weighted squared residual 1/2 sum(w r^2) at the linearisation point.
    """

    source: int
    keys: list[int]
    S: np.ndarray
    y: np.ndarray
    E: np.ndarray
    C: np.ndarray
    wz: np.ndarray
    cost: float

    def depth_update(self, dx: dict[int, np.ndarray]) -> np.ndarray:
        """(P,) inverse-depth step of the source for pose steps ``dx`` (keyframe -> (6,), absent = 0)."""
        d = np.concatenate([dx.get(k, np.zeros(6)) for k in self.keys]) if self.keys else np.zeros(0)
        return (self.wz - self.E.T @ d) / self.C


def fm_gate(target: np.ndarray, coords: np.ndarray, valid: np.ndarray, basin_px: float) -> np.ndarray:
    """(h,w) feature-metric gate of one edge from the re-projection misfit ``m = |target - coords|``
    (full-resolution px): Tukey's biweight ``(1 - (m / basin)^2)^2`` (0 from the basin on) of the point's
    misfit times the same of the median misfit over the edge's valid points (as ``frontend.dba.fm_gate``).
    target, coords: (h,w,2) grid px; valid: (h,w)."""
    m = np.linalg.norm((target - coords) * GRID_STRIDE, axis=-1)
    edge = float(np.median(m[valid > 0])) if (valid > 0).any() else 0.0

    def biweight(x):
        return np.clip(1.0 - (x / basin_px) ** 2, 0.0, None) ** 2

    return biweight(m) * biweight(edge)


def reduce_source(source: int, T_cw: dict[int, np.ndarray], disp: np.ndarray, intr: np.ndarray,
                  targets: list[int], data: EdgeData, feats: dict[int, np.ndarray] | None = None,
                  fm_scale: float = 0.0, fixed: frozenset[int] | set[int] = frozenset(),
                  depth_damping: float = DEPTH_DAMPING, disp_obs: np.ndarray | None = None,
                  disp_weight: np.ndarray | None = None, fm_gate_px: float = FM_BASIN_PX,
                  feat_stacks: dict | None = None) -> ReducedSystem:
    """Linearise every edge (source -> j in ``targets``) and eliminate the source's inverse depth.

    Args:
        T_cw: keyframe -> (4,4) camera-from-world pose; disp: (h,w) inverse depth of the source.
        intr: (4,) grid intrinsics; data: the edges' targets / weights in the order of ``targets``.
        feats: keyframe -> (C,H,W) appearance features (needed when ``fm_scale`` > 0 and w^f is given).
        fixed: keyframes whose poses are held (conditioned on, not variables).
        disp_obs, disp_weight: (h,w) measured inverse depth (RGB-D) and its information (0: not measured):
            prior rows ``disp_obs - d`` on the source's depth, which the Schur complement folds in.
        fm_gate_px: the feature-metric gate's basin (full-resolution px); 0 turns the gate off.
        feat_stacks: keyframe -> :func:`appearance_stack` of its ``feats`` map, where the caller keeps them
            (they are the same at every linearisation); computed here for the keyframes it leaves out.
    """
    h, w = disp.shape
    P = h * w
    use_fm = fm_scale > 0 and data.fweights is not None and feats is not None
    keys = [k for k in [source] + [j for j in targets if j != source] if k not in fixed]
    col = {k: 6 * n for n, k in enumerate(keys)}
    K = len(keys)
    H = np.zeros((6 * K, 6 * K))
    v = np.zeros(6 * K)
    E = np.zeros((6 * K, P))
    C = np.zeros(P)
    wz = np.zeros(P)
    cost = 0.0
    src_full = grid_to_full(_grid(h, w))
    stacks = feat_stacks or {}
    if use_fm:
        nC = feats[source].shape[0]
        f_src = (bilinear_hwc(stacks[source][..., :nC], src_full) if source in stacks
                 else bilinear(feats[source], src_full))  # (h,w,C)
    for e, j in enumerate(targets):
        coords, valid, Ji, Jj, Jz = project(T_cw[source], T_cw[j], disp, intr, jacobian=True)
        rs = [data.targets[e] - coords]
        Ws = [data.weights[e] * valid[..., None]]
        Jis, Jjs, Jzs = [Ji], [Jj], [Jz]
        if use_fm:
            cf = grid_to_full(coords)
            stack = stacks[j] if j in stacks else appearance_stack(feats[j])
            nC, Hf, Wf = feats[j].shape
            sampled = bilinear_hwc(stack, cf)  # (h,w,3C): F_j, dF_j/dx, dF_j/dy at the projections
            grad = np.stack([sampled[..., nC:2 * nC], sampled[..., 2 * nC:]], -1) * GRID_STRIDE  # (h,w,C,2)
            inside = (cf[..., 0] >= 0) & (cf[..., 0] <= Wf - 1) & (cf[..., 1] >= 0) & (cf[..., 1] <= Hf - 1)
            rs.append(f_src - sampled[..., :nC])
            w_fm = fm_scale * data.fweights[e] * valid * inside
            if fm_gate_px > 0:
                w_fm = w_fm * fm_gate(data.targets[e], coords, valid, fm_gate_px)
            Ws.append(np.repeat(w_fm[..., None], nC, -1))
            Jis.append(grad @ Ji), Jjs.append(grad @ Jj), Jzs.append((grad @ Jz[..., None])[..., 0])
        r = np.concatenate(rs, -1).reshape(P, -1)
        Wt = np.concatenate(Ws, -1).reshape(P, -1)
        Jz_e = np.concatenate(Jzs, -1).reshape(P, -1)
        cost += 0.5 * float((Wt * r * r).sum())
        C += (Wt * Jz_e * Jz_e).sum(-1)
        wz += (Wt * Jz_e * r).sum(-1)
        blocks = []
        for k, Jk in ((source, Jis), (j, Jjs)):
            if k in col:
                blocks.append((col[k], np.concatenate(Jk, -2).reshape(P, -1, 6)))
        for ca, Ja in blocks:  # sums over points and residual rows as matrix products (BLAS, not einsum loops)
            WJa = Wt[..., None] * Ja
            flat = WJa.reshape(-1, 6)
            v[ca:ca + 6] += flat.T @ r.reshape(-1)
            E[ca:ca + 6] += (WJa * Jz_e[..., None]).sum(1).T
            for cb, Jb in blocks:
                H[ca:ca + 6, cb:cb + 6] += flat.T @ Jb.reshape(-1, 6)
    if disp_obs is not None:
        r_d = (disp_obs - disp).reshape(P)
        w_d = np.asarray(disp_weight, float).reshape(P)
        C += w_d
        wz += w_d * r_d
        cost += 0.5 * float((w_d * r_d * r_d).sum())
    C = C + depth_damping
    S = H - (E / C) @ E.T
    y = v - E @ (wz / C)
    return ReducedSystem(source, keys, 0.5 * (S + S.T), y, E, C, wz, cost)
