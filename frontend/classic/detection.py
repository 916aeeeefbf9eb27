"""Shi-Tomasi corner detection with grid bucketing, so features spread over the whole image."""

from __future__ import annotations

import cv2
import numpy as np

from .config import ClassicFrontendConfig

CANDIDATE_FACTOR = 4  # ask OpenCV for this many times the needed corners, then bucket them


def border_mask(width: int, height: int, border_px: int) -> np.ndarray:
    """(H,W) uint8 mask, 255 inside the image minus a ``border_px`` frame, 0 on the frame."""
    mask = np.zeros((height, width), np.uint8)
    mask[border_px:height - border_px, border_px:width - border_px] = 255
    return mask


def eigen_ratio(image: np.ndarray, uv: np.ndarray, window_px: int) -> np.ndarray:
    """(N,) ratio lambda_min / lambda_max of the structure tensor summed over a ``window_px`` square at
    each integer position ``uv`` (N,2): near 0 on an edge (KLT slides along it), near 1 on a corner."""
    img = image.astype(np.float32)
    gx = cv2.Sobel(img, cv2.CV_32F, 1, 0, ksize=3)
    gy = cv2.Sobel(img, cv2.CV_32F, 0, 1, ksize=3)
    u, v = np.rint(uv).astype(np.int64).T
    k = (window_px, window_px)
    a = cv2.boxFilter(gx * gx, -1, k)[v, u]
    b = cv2.boxFilter(gx * gy, -1, k)[v, u]
    c = cv2.boxFilter(gy * gy, -1, k)[v, u]
    root = np.sqrt(0.25 * (a - c) ** 2 + b * b)
    lmax = 0.5 * (a + c) + root
    lmin = 0.5 * (a + c) - root
    return np.where(lmax > 0, lmin / np.maximum(lmax, 1e-12), 0.0)


def _cell_index(uv: np.ndarray, width: int, height: int, cols: int, rows: int) -> np.ndarray:
    """(N,) flat grid-cell index of pixel positions ``uv`` (N,2)."""
    c = np.clip((uv[:, 0] * cols / width).astype(np.int64), 0, cols - 1)
    r = np.clip((uv[:, 1] * rows / height).astype(np.int64), 0, rows - 1)
    return r * cols + c


def detect_features(image: np.ndarray, existing_uv: np.ndarray, n_new: int,
                    config: ClassicFrontendConfig) -> np.ndarray:
    """Detect up to ``n_new`` corners away from the features already tracked.

    Args:
        image: (H,W) uint8 grey image.
        existing_uv: (M,2) pixel positions of live features; new corners keep ``min_distance_px`` from
            them, and they count towards their grid cell's quota.
        n_new: how many corners to add at most.
    Returns:
        (N,2) float32 pixel positions (integer-valued, as Shi-Tomasi gives them), N <= n_new, ordered by
        grid cell pass then corner strength (deterministic).
    """
    if n_new <= 0:
        return np.zeros((0, 2), np.float32)
    h, w = image.shape[:2]
    cfg = config
    mask = border_mask(w, h, cfg.border_px)
    for u, v in np.rint(existing_uv).astype(int):
        cv2.circle(mask, (int(u), int(v)), cfg.min_distance_px, 0, -1)
    # corners come back sorted by decreasing strength, min distance already enforced among them
    cand = cv2.goodFeaturesToTrack(image, CANDIDATE_FACTOR * (n_new + len(existing_uv)), cfg.quality_level,
                                   cfg.min_distance_px, mask=mask)
    if cand is None:
        return np.zeros((0, 2), np.float32)
    cand = cand.reshape(-1, 2).astype(np.float32)
    if cfg.min_eigen_ratio > 0:
        cand = cand[eigen_ratio(image, cand, cfg.klt_window_px) >= cfg.min_eigen_ratio]

    n_cells = cfg.grid_cols * cfg.grid_rows
    quota = max(1, (len(existing_uv) + n_new) // n_cells)
    counts = np.bincount(_cell_index(existing_uv, w, h, cfg.grid_cols, cfg.grid_rows),
                         minlength=n_cells) if len(existing_uv) else np.zeros(n_cells, np.int64)
    cells = _cell_index(cand, w, h, cfg.grid_cols, cfg.grid_rows)
    taken = np.zeros(len(cand), bool)
    n_taken = 0
    # pass 1: strongest corners per cell up to the quota (spread); pass 2: fill the slack by strength
    for i, c in enumerate(cells):
        if n_taken == n_new:
            break
        if counts[c] < quota:
            counts[c] += 1
            taken[i] = True
            n_taken += 1
    order = list(np.flatnonzero(taken))
    for i in np.flatnonzero(~taken)[: n_new - n_taken]:
        order.append(i)
    return cand[np.array(order, dtype=np.int64)] if order else np.zeros((0, 2), np.float32)
