"""KLT tracking between two images and the two outlier checks on the tracks it produces.

All point arrays are (N,2) float32 pixel coordinates ``(u, v)`` in undistorted, rectified images.
"""

from __future__ import annotations

import cv2
import numpy as np

from .config import ClassicFrontendConfig


def klt_track(img_a: np.ndarray, img_b: np.ndarray, uv_a: np.ndarray, config: ClassicFrontendConfig,
              uv_init: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Pyramidal Lucas-Kanade from image a to image b.

    Args:
        img_a, img_b: (H,W) uint8 grey images.
        uv_a: (N,2) positions in a.
        uv_init: optional (N,2) initial guesses in b (e.g. the previous disparity); default ``uv_a``.
    Returns:
        uv_b (N,2) float32 and ok (N,) bool: converged and inside the image minus ``border_px``.
    """
    n = len(uv_a)
    if n == 0:
        return np.zeros((0, 2), np.float32), np.zeros(0, bool)
    cfg = config
    pa = np.ascontiguousarray(uv_a, np.float32).reshape(-1, 1, 2)
    flags = 0
    pb = None
    if uv_init is not None:
        pb = np.ascontiguousarray(uv_init, np.float32).reshape(-1, 1, 2).copy()
        flags = cv2.OPTFLOW_USE_INITIAL_FLOW
    criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, cfg.klt_iterations, cfg.klt_epsilon)
    pb, status, _ = cv2.calcOpticalFlowPyrLK(
        img_a, img_b, pa, pb, winSize=(cfg.klt_window_px, cfg.klt_window_px), maxLevel=cfg.klt_max_level,
        criteria=criteria, flags=flags, minEigThreshold=cfg.klt_min_eigenvalue)
    uv_b = pb.reshape(-1, 2)
    h, w = img_b.shape[:2]
    b = cfg.border_px
    inside = ((uv_b[:, 0] >= b) & (uv_b[:, 0] <= w - 1 - b) & (uv_b[:, 1] >= b) & (uv_b[:, 1] <= h - 1 - b))
    ok = (status.ravel() == 1) & inside & np.isfinite(uv_b).all(axis=1)
    return uv_b, ok


def forward_backward_error(img_a: np.ndarray, img_b: np.ndarray, uv_a: np.ndarray, uv_b: np.ndarray,
                           config: ClassicFrontendConfig) -> np.ndarray:
    """Track ``uv_b`` back from b to a and return the round-trip error |back - uv_a| (N,) in pixels.

    A correct track returns to where it started; a track that slid onto another structure (occlusion,
    repeated texture, aperture problem) usually does not. Points the backward pass loses get +inf.
    """
    if len(uv_a) == 0:
        return np.zeros(0)
    back, ok = klt_track(img_b, img_a, uv_b, config, uv_init=uv_a)
    err = np.linalg.norm(back.astype(np.float64) - uv_a, axis=1)
    err[~ok] = np.inf
    return err


def epipolar_inliers(uv_a: np.ndarray, uv_b: np.ndarray, K: np.ndarray, config: ClassicFrontendConfig) -> np.ndarray:
    """(N,) bool: matches consistent with one rigid camera motion between a and b (RANSAC).

    Works on normalised coordinates K^-1 [u v 1] (the images are undistorted), with the pixel threshold
    divided by the focal length; ``geometric_check`` picks the fundamental (8-point) or essential
    (5-point) model. Returns all True when the check is off or there are too few points to fit
    a model (``min_geometry_points``) or RANSAC fails: the check only removes what it can prove wrong.
    """
    n = len(uv_a)
    cfg = config
    if cfg.geometric_check == "none" or n < max(cfg.min_geometry_points, 8):
        return np.ones(n, bool)
    Kinv = np.linalg.inv(K)
    xa = (uv_a.astype(np.float64) - K[:2, 2]) @ Kinv[:2, :2].T
    xb = (uv_b.astype(np.float64) - K[:2, 2]) @ Kinv[:2, :2].T
    thr = cfg.ransac_threshold_px / (0.5 * (K[0, 0] + K[1, 1]))
    try:
        if cfg.geometric_check == "essential":
            _, mask = cv2.findEssentialMat(xa, xb, np.eye(3), method=cv2.RANSAC, prob=cfg.ransac_confidence,
                                           threshold=thr)
        else:
            _, mask = cv2.findFundamentalMat(xa, xb, cv2.FM_RANSAC, thr, cfg.ransac_confidence)
    except cv2.error:  # degenerate input (e.g. all points coincide); nothing is provably wrong
        return np.ones(n, bool)
    if mask is None or len(mask) != n:
        return np.ones(n, bool)
    return mask.ravel().astype(bool)
