"""Keyframe selection from the tracks shared with the last keyframe."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from dvi_common.data.tables import STAMP_EPS_S

from .config import ClassicFrontendConfig

# why a frame became a keyframe ("" = it did not)
REASON_FIRST = "first"
REASON_PARALLAX = "parallax"
REASON_TRACKED_RATIO = "tracked_ratio"
REASON_INTERVAL = "interval"


@dataclass
class KeyframeDecision:
    """Outcome for one frame.

    Attributes:
        is_keyframe: whether the frame becomes a keyframe.
        reason: one of the ``REASON_*`` constants, or "" for a non-keyframe.
        mean_parallax_px: mean |uv_now - uv_keyframe| over the shared tracks (0 when none are shared).
        tracked_ratio: shared tracks / tracks of the last keyframe (1 for the first frame).
    """

    is_keyframe: bool
    reason: str
    mean_parallax_px: float
    tracked_ratio: float


class KeyframeSelector:
    """Decides keyframes by mean flow since the last keyframe, surviving track fraction and elapsed time.

    Rules are checked in this order: first frame, parallax, tracked ratio, interval (the reason reports
    the first that fired). The flow is raw (not rotation-compensated): without an IMU prior, a rotation
    also makes the old keyframe's view stale.
    """

    def __init__(self, config: ClassicFrontendConfig):
        self.config = config
        self._kf_ids: np.ndarray | None = None  # (K,) sorted int64
        self._kf_uv: np.ndarray | None = None  # (K,2)
        self._kf_t = 0.0

    def decide(self, t: float, track_ids: np.ndarray, uv: np.ndarray) -> KeyframeDecision:
        """Evaluate the rules for a frame at time ``t`` with tracks ``track_ids`` (M,) at ``uv`` (M,2).

        Only the tracks that existed at the last keyframe matter; the caller calls :meth:`set_keyframe`
        once the keyframe's final feature set (after replenishing) is known.
        """
        cfg = self.config
        if self._kf_ids is None:
            return KeyframeDecision(True, REASON_FIRST, 0.0, 1.0)
        common, i_kf, i_now = np.intersect1d(self._kf_ids, track_ids, assume_unique=True, return_indices=True)
        if len(self._kf_ids):
            ratio = len(common) / len(self._kf_ids)
        else:  # a featureless keyframe: the first features to appear deserve a keyframe of their own
            ratio = 1.0 if len(track_ids) == 0 else 0.0
        parallax = float(np.linalg.norm(uv[i_now] - self._kf_uv[i_kf], axis=1).mean()) if len(common) else 0.0
        reason = ""
        if parallax > cfg.keyframe_min_parallax_px:
            reason = REASON_PARALLAX
        elif ratio < cfg.keyframe_min_tracked_ratio:
            reason = REASON_TRACKED_RATIO
        elif t - self._kf_t >= cfg.keyframe_max_interval_s - STAMP_EPS_S:
            reason = REASON_INTERVAL
        return KeyframeDecision(bool(reason), reason, parallax, ratio)

    def set_keyframe(self, t: float, track_ids: np.ndarray, uv: np.ndarray) -> None:
        """Make the frame at ``t`` with features ``track_ids`` (M,) at ``uv`` (M,2) the reference."""
        order = np.argsort(track_ids, kind="stable")
        self._kf_ids = np.asarray(track_ids, np.int64)[order]
        self._kf_uv = np.asarray(uv, np.float64)[order]
        self._kf_t = float(t)

