"""Small visual structure-from-motion over the first keyframes, for visual-inertial initialisation.

Input: pixel tracks of one (undistorted) pinhole camera over K keyframes. Output: camera poses ``T_vc``
(K,4,4) in the frame v of the first camera, up to scale (the reference pair's baseline is 1), refined
by bundle adjustment. Steps: reference pair by parallax -> essential matrix (5-point RANSAC) and
recoverPose -> triangulation -> PnP RANSAC for the other keyframes -> triangulation of the remaining
tracks -> GTSAM bundle adjustment with a Huber loss, the first pose fixed and the reference baseline
held at its length by :func:`baseline_factor` (a 1-D custom factor: it fixes the scale gauge and
nothing else).
"""

from __future__ import annotations

from functools import partial

import cv2
import gtsam
import numpy as np
from gtsam.symbol_shorthand import C, L

from dvi_common.geometry import inv_T, make_T

from .vi_init import InitialisationError

MIN_COMMON_TRACKS = 25
MIN_PARALLAX_PX = 10.0  # median flow between the reference pair (VINS-Mono: 30 px at 752 wide)
RANSAC_THRESHOLD_PX = 1.0
MAX_REPROJECTION_PX = 3.0  # triangulated points and BA inliers
MIN_PNP_INLIERS = 12
RANSAC_ITERATIONS = 200
OUTLIER_PX = 5.0  # observations this far from the initial reprojection stay out of the BA
HUBER_K = 1.345  # in sigmas
PIXEL_SIGMA = 1.0
BA_ITERATIONS = 30
GAUGE_SIGMA = 1e-3


def baseline_error(measured: float, this: gtsam.CustomFactor, values: gtsam.Values,
                   jacobians: list[np.ndarray] | None) -> np.ndarray:
    """Residual ``|t_b - t_a| - measured`` (1,) of two Pose3 keys; Jacobians w.r.t. [rot, trans] tangents."""
    Ta, Tb = values.atPose3(this.keys()[0]), values.atPose3(this.keys()[1])
    d = Tb.translation() - Ta.translation()
    n = float(np.linalg.norm(d))
    u = d / max(n, 1e-12)
    if jacobians is not None:
        # a Pose3 retract moves the translation by R @ dv (first order) for either chart
        jacobians[0] = np.concatenate([np.zeros(3), -u @ Ta.rotation().matrix()])[None, :]
        jacobians[1] = np.concatenate([np.zeros(3), u @ Tb.rotation().matrix()])[None, :]
    return np.array([n - measured])


def baseline_factor(key_a: int, key_b: int, length: float, sigma: float = GAUGE_SIGMA) -> gtsam.CustomFactor:
    """A CustomFactor holding the distance between two Pose3 positions at ``length``."""
    return gtsam.CustomFactor(gtsam.noiseModel.Isotropic.Sigma(1, sigma), [key_a, key_b],
                              partial(baseline_error, float(length)))


def _normalised(uv: np.ndarray, K: np.ndarray) -> np.ndarray:
    return (uv - K[:2, 2]) / np.array([K[0, 0], K[1, 1]])


def _triangulate(T_cv_a: np.ndarray, T_cv_b: np.ndarray, xa: np.ndarray, xb: np.ndarray) -> np.ndarray:
    """DLT triangulation of normalised points xa, xb (N,2) -> (N,3) in v."""
    X = cv2.triangulatePoints(T_cv_a[:3], T_cv_b[:3], xa.T.astype(np.float64), xb.T.astype(np.float64))
    return (X[:3] / X[3]).T


def _reproj_px(T_cv: np.ndarray, P: np.ndarray, uv: np.ndarray, K: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    pc = P @ T_cv[:3, :3].T + T_cv[:3, 3]
    z = pc[:, 2]
    proj = pc[:, :2] / np.where(np.abs(z) > 1e-9, z, 1e-9)[:, None] * [K[0, 0], K[1, 1]] + K[:2, 2]
    return np.linalg.norm(proj - uv, axis=1), z


def _reference_frame(obs: list[dict[int, np.ndarray]], K: np.ndarray,
                     R_c0c: np.ndarray | None) -> tuple[int, list[int]]:
    """First keyframe j with enough tracks shared with keyframe 0 and enough parallax (rotation
    compensated when the gyro rotations are given)."""
    best_par = 0.0
    for j in range(1, len(obs)):
        ids = [i for i in obs[0] if i in obs[j]]
        if len(ids) < MIN_COMMON_TRACKS:
            break  # tracks only get fewer further on
        u0 = np.array([obs[0][i] for i in ids])
        uj = np.array([obs[j][i] for i in ids])
        if R_c0c is not None:  # where the points would be under pure rotation
            h = np.c_[_normalised(u0, K), np.ones(len(u0))] @ R_c0c[j]  # R_cj_c0 @ x0 for each row
            u0 = h[:, :2] / h[:, 2:3] * [K[0, 0], K[1, 1]] + K[:2, 2]
        par = float(np.median(np.linalg.norm(uj - u0, axis=1)))
        best_par = max(best_par, par)
        if par >= MIN_PARALLAX_PX:
            return j, ids
    raise InitialisationError(f"not enough parallax for visual initialisation ({best_par:.1f} px)")


def _translation_given_rotation(x0: np.ndarray, xj: np.ndarray, R: np.ndarray,
                                rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Unit t of ``x_j = R x_0 + t`` from normalised matches when R is known (gyro): RANSAC on the
    2-point linear epipolar constraint ``t . (R x0 x xj) = 0``, refined on the inliers by SVD."""
    h0 = np.c_[x0, np.ones(len(x0))] @ R.T
    hj = np.c_[xj, np.ones(len(xj))]
    A = np.cross(h0, hj)
    A /= np.linalg.norm(hj, axis=1, keepdims=True) * np.linalg.norm(h0, axis=1, keepdims=True)
    thr = RANSAC_THRESHOLD_PX * 1e-2  # ~ sin of the epipolar angle for a 1 px error at f ~ 100 px
    best = np.zeros(len(A), bool)
    for _ in range(RANSAC_ITERATIONS):
        a, b = rng.choice(len(A), 2, replace=False)
        t = np.cross(A[a], A[b])
        if np.linalg.norm(t) < 1e-12:
            continue
        inl = np.abs(A @ (t / np.linalg.norm(t))) < thr
        if inl.sum() > best.sum():
            best = inl
    t = np.linalg.svd(A[best])[2][-1]
    # sign: points in front of both cameras (depth along the rays, from the mid-point construction)
    z = [np.linalg.lstsq(np.stack([h0[i], -hj[i]], 1), -t, rcond=None)[0] for i in np.nonzero(best)[0]]
    if np.median([min(d) for d in z]) < 0:
        t = -t
    return t, best


def sfm_poses(obs: list[dict[int, np.ndarray]], K: np.ndarray,
              R_c0c: np.ndarray | None = None) -> tuple[np.ndarray, dict[int, np.ndarray]]:
    """Camera poses ``T_vc`` (N,4,4) of N keyframes and points (track id -> (3,) in v), up to scale.

    Args:
        obs: per keyframe, track id -> (2,) pixel in an undistorted pinhole camera.
        K: (3,3) intrinsics.
        R_c0c: optional (N,3,3) camera rotations relative to the first from the gyro; the reference
            pair then takes its rotation from them and only the translation direction from vision.
            Forward motion with small parallax leaves the essential matrix badly conditioned (a few
            degrees of rotation error on our synthetic data), the gyro over a second is ~0.1 deg.

    Raises:
        InitialisationError: too little parallax, too few tracks, or a keyframe PnP fails.
    """
    n = len(obs)
    j, ids = _reference_frame(obs, K, R_c0c)
    x0 = _normalised(np.array([obs[0][i] for i in ids]), K)
    xj = _normalised(np.array([obs[j][i] for i in ids]), K)
    if R_c0c is None:
        E, mask = cv2.findEssentialMat(x0, xj, np.eye(3), cv2.RANSAC, 0.999, RANSAC_THRESHOLD_PX / K[0, 0])
        if E is None or E.shape != (3, 3):
            raise InitialisationError("essential matrix estimation failed")
        _, R, t, mask = cv2.recoverPose(E, x0, xj, np.eye(3), mask=mask)
        inl = mask.ravel() > 0
    else:
        R = R_c0c[j].T
        t, inl = _translation_given_rotation(x0, xj, R, np.random.default_rng(0))
    T_cv: list[np.ndarray | None] = [None] * n  # camera-from-v
    T_cv[0], T_cv[j] = np.eye(4), make_T(R, np.ravel(t))
    points: dict[int, np.ndarray] = {}
    _triangulate_new(obs, K, T_cv, points, candidates=np.array(ids)[inl])
    if len(points) < MIN_COMMON_TRACKS:
        raise InitialisationError(f"only {len(points)} points triangulated from the reference pair")

    # incremental: PnP each keyframe on the points so far, then triangulate what it newly allows
    for k in list(range(1, j)) + list(range(j + 1, n)):
        ids_k = [i for i in obs[k] if i in points]
        if len(ids_k) < MIN_PNP_INLIERS:
            raise InitialisationError(f"keyframe {k} sees only {len(ids_k)} triangulated points")
        ok, rvec, tvec, inliers = cv2.solvePnPRansac(
            np.array([points[i] for i in ids_k]), np.array([obs[k][i] for i in ids_k]), K, None,
            reprojectionError=MAX_REPROJECTION_PX, iterationsCount=100, flags=cv2.SOLVEPNP_EPNP)
        if not ok or inliers is None or len(inliers) < MIN_PNP_INLIERS:
            raise InitialisationError(f"PnP failed for keyframe {k}")
        inl = inliers.ravel()
        rvec, tvec = cv2.solvePnPRefineLM(np.array([points[ids_k[i]] for i in inl]),
                                          np.array([obs[k][ids_k[i]] for i in inl]), K, None, rvec, tvec)
        T_cv[k] = make_T(cv2.Rodrigues(rvec)[0], tvec.ravel())
        _triangulate_new(obs, K, T_cv, points, candidates=[i for i in obs[k] if i not in points])
    return _bundle_adjust(obs, K, T_cv, points, j)


def _triangulate_new(obs, K, T_cv, points, candidates) -> None:
    """Triangulate candidate tracks seen in >= 2 posed keyframes from their widest posed pair; keep
    those in front of and consistent (< MAX_REPROJECTION_PX) with every posed observation."""
    posed = [k for k, T in enumerate(T_cv) if T is not None]
    for i in candidates:
        ks = [k for k in posed if i in obs[k]]
        if len(ks) < 2:
            continue
        a, b = ks[0], ks[-1]
        p = _triangulate(T_cv[a], T_cv[b], _normalised(obs[a][i][None], K), _normalised(obs[b][i][None], K))[0]
        if not np.all(np.isfinite(p)):
            continue
        errs = [_reproj_px(T_cv[k], p[None], obs[k][i][None], K) for k in ks]
        if all(z[0] > 0 and e[0] < MAX_REPROJECTION_PX for e, z in errs):
            points[int(i)] = p


def _bundle_adjust(obs, K, T_cv, points, j_ref) -> np.ndarray:
    cal = gtsam.Cal3_S2(K[0, 0], K[1, 1], 0.0, K[0, 2], K[1, 2])
    noise = gtsam.noiseModel.Robust.Create(gtsam.noiseModel.mEstimator.Huber.Create(HUBER_K),
                                           gtsam.noiseModel.Isotropic.Sigma(2, PIXEL_SIGMA))
    graph, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
    for k, T in enumerate(T_cv):
        values.insert(C(k), gtsam.Pose3(inv_T(T)))
    for i, p in points.items():
        values.insert(L(i), p)
        for k, o in enumerate(obs):
            if i in o and _reproj_px(T_cv[k], p[None], o[i][None], K)[0][0] < OUTLIER_PX:
                graph.add(gtsam.GenericProjectionFactorCal3_S2(o[i], noise, C(k), L(i), cal))
    graph.add(gtsam.PriorFactorPose3(C(0), gtsam.Pose3(), gtsam.noiseModel.Isotropic.Sigma(6, GAUGE_SIGMA)))
    baseline = float(np.linalg.norm(inv_T(T_cv[j_ref])[:3, 3]))
    graph.add(baseline_factor(C(0), C(j_ref), baseline))
    params = gtsam.LevenbergMarquardtParams()
    params.setMaxIterations(BA_ITERATIONS)
    result = gtsam.LevenbergMarquardtOptimizer(graph, values, params).optimize()
    poses = np.stack([result.atPose3(C(k)).matrix() for k in range(len(obs))])
    return poses, {i: result.atPoint3(L(i)) for i in points}


def stereo_scale(obs_left: list[dict[int, np.ndarray]], obs_right: list[dict[int, np.ndarray]],
                 T_vc: np.ndarray, points: dict[int, np.ndarray], K: np.ndarray, baseline_m: float,
                 min_disparity_px: float = 2.0) -> float:
    """Metres per SfM unit: median over stereo observations of z_stereo / z_sfm.

    Args:
        obs_left, obs_right: per keyframe, track id -> (2,) pixel in the rectified left / right image.
        T_vc, points: the SfM result (left camera poses, points in v).
        K: (3,3) left intrinsics; baseline_m: stereo baseline (m).
    """
    ratios = []
    for k, right in enumerate(obs_right):
        T_cv = inv_T(T_vc[k])
        for i, uvr in right.items():
            if i not in points or i not in obs_left[k]:
                continue
            disp = obs_left[k][i][0] - uvr[0]
            z = T_cv[2, :3] @ points[i] + T_cv[2, 3]
            if disp >= min_disparity_px and z > 0:
                ratios.append(K[0, 0] * baseline_m / disp / z)
    if len(ratios) < MIN_COMMON_TRACKS:
        raise InitialisationError(f"only {len(ratios)} stereo depths for the scale")
    return float(np.median(ratios))
