"""Sparse stereo matching of left-image features into the right image of a rectified pair."""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from .config import ClassicFrontendConfig
from .tracker import klt_track

RECTIFIED_ROTATION_TOL_RAD = 1e-3  # relative rotation of a rectified pair is the identity up to this
RECTIFIED_OFFAXIS_TOL = 1e-2  # |t_y|, |t_z| of the baseline relative to |t_x|


@dataclass
class StereoResult:
    """Right-image matches of N left features.

    Attributes:
        uv_right: (N,2) float32, NaN where no match.
        rejected_klt: KLT lost the point or it left the right image.
        rejected_row: |v_right - v_left| > ``stereo_max_dv_px``.
        rejected_disparity: disparity outside (min_disparity_px, max_disparity_px].
        rejected_lr: right-to-left round trip does not return to the left feature.
    """

    uv_right: np.ndarray
    rejected_klt: int = 0
    rejected_row: int = 0
    rejected_disparity: int = 0
    rejected_lr: int = 0

    @property
    def matched(self) -> int:
        """Number of features with a right match."""
        return int(np.isfinite(self.uv_right[:, 0]).sum())


def is_rectified_pair(T_bc_left: np.ndarray, T_bc_right: np.ndarray) -> bool:
    """Whether two camera extrinsics (4,4 body-from-camera) form a rectified pair: same orientation and a
    baseline along the left camera's +x axis (right camera to the right)."""
    T_lr = np.linalg.inv(T_bc_left) @ T_bc_right  # right camera in the left camera frame
    R, t = T_lr[:3, :3], T_lr[:3, 3]
    angle = np.arccos(np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0))
    return bool(angle < RECTIFIED_ROTATION_TOL_RAD and t[0] > 0
                and max(abs(t[1]), abs(t[2])) < RECTIFIED_OFFAXIS_TOL * t[0])


def match_photometry(image: np.ndarray, reference: np.ndarray) -> np.ndarray:
    """(H,W) uint8 ``image`` with a global gain and offset applied so its mean and standard deviation
    match ``reference``'s. The two cameras of a rig expose differently (EuRoC: about 10 %), and KLT
    assumes equal brightness."""
    img = image.astype(np.float32)
    std = float(img.std())
    if std < 1e-6:
        return image
    ref_mean, ref_std = cv2.meanStdDev(reference)
    out = (img - float(img.mean())) * (float(ref_std.ravel()[0]) / std) + float(ref_mean.ravel()[0])
    return np.clip(np.rint(out), 0, 255).astype(np.uint8)


def match_stereo(left: np.ndarray, right: np.ndarray, uv_left: np.ndarray, config: ClassicFrontendConfig,
                 disparity_guess: np.ndarray | None = None) -> StereoResult:
    """Match left features into the right image of a rectified pair.

    KLT searches in 2-D (OpenCV has no 1-D mode); the row constraint is applied afterwards, then the
    disparity range, then a left-right consistency check (track the match back into the left image).
    The right image is first brought to the left one's brightness (``stereo_match_photometry``).

    Args:
        left, right: (H,W) uint8 rectified grey images.
        uv_left: (N,2) left pixel positions.
        disparity_guess: optional (N,) expected disparities (NaN = unknown, searched from 0), e.g. the
            track's disparity in the previous frame; it keeps large disparities within KLT's reach.
    Returns:
        :class:`StereoResult` with ``uv_right`` (N,2), NaN where rejected.
    """
    cfg = config
    n = len(uv_left)
    out = np.full((n, 2), np.nan, np.float32)
    if n == 0:
        return StereoResult(out)
    uv_left = np.asarray(uv_left, np.float32)
    if cfg.stereo_match_photometry:
        right = match_photometry(right, left)
    init = uv_left.copy()
    if disparity_guess is not None:
        g = np.nan_to_num(np.asarray(disparity_guess, np.float32), nan=0.0)
        init[:, 0] -= g
    uv_r, ok = klt_track(left, right, uv_left, cfg, uv_init=init)
    res = StereoResult(out, rejected_klt=int((~ok).sum()))

    row_ok = np.abs(uv_r[:, 1] - uv_left[:, 1]) <= cfg.stereo_max_dv_px
    res.rejected_row = int((ok & ~row_ok).sum())
    ok &= row_ok
    disp = uv_left[:, 0] - uv_r[:, 0]
    disp_ok = (disp > cfg.min_disparity_px) & (disp <= cfg.max_disparity_px)
    res.rejected_disparity = int((ok & ~disp_ok).sum())
    ok &= disp_ok

    idx = np.flatnonzero(ok)
    if len(idx):
        back, back_ok = klt_track(right, left, uv_r[idx], cfg, uv_init=uv_left[idx])
        lr_ok = back_ok & (np.linalg.norm(back - uv_left[idx], axis=1) <= cfg.stereo_lr_threshold_px)
        res.rejected_lr = int((~lr_ok).sum())
        idx = idx[lr_ok]
    out[idx] = uv_r[idx]
    return res
