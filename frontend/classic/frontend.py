"""The classic frontend: Shi-Tomasi corners, KLT tracks with outlier rejection, stereo, keyframes.

Per frame: track the live features from the previous left image (forward-backward and epipolar checks),
decide the keyframe from the tracks, top up with new corners, match every feature into the right image,
and emit a :class:`~dvi_common.payloads.TrackedFeaturesPayload`. A frame where most tracks die at once and
whose image is much darker, brighter or blurrier than the last usable one is dropped instead: it emits no
features, and the next frame tracks from the last usable image, so one bad image does not cut every track
(the backend carries the frame on the IMU). Everything is a pure function of the frames seen so far
(OpenCV's RANSAC uses a fixed seed), so a rerun gives identical payloads.
"""

from __future__ import annotations

import logging
from dataclasses import asdict, dataclass

import cv2
import numpy as np

from dvi_common.data.types import Frame, PinholeCamera
from dvi_common.image_quality import DegradedFrameGate, image_quality
from dvi_common.payloads import Header, TrackedFeaturesPayload

from .config import ClassicFrontendConfig
from .detection import detect_features
from .keyframes import KeyframeSelector
from .stereo import is_rectified_pair, match_stereo
from .tracker import epipolar_inliers, forward_backward_error, klt_track

log = logging.getLogger(__name__)

PREDICTION_NEIGHBOURS = 5  # tracked neighbours whose median flow predicts a new track's first step


@dataclass
class FrameStats:
    """What happened to the features in one frame (counts are numbers of features).

    Attributes:
        frame_index: the frame.
        tracked_in: live tracks arriving from the previous frame.
        lost_klt: KLT did not converge or the point left the image (minus the border).
        rejected_fb: dropped by the forward-backward check.
        rejected_geometry: dropped by the epipolar RANSAC check.
        alive: tracks that survived all checks.
        new: corners detected in this frame (new track ids).
        total: features emitted (alive + new).
        stereo_matched: features with a right-image match; stereo_rejected_*: see StereoResult.
        is_keyframe, keyframe_reason, mean_parallax_px, tracked_ratio: see KeyframeDecision.
        dropped: the frame was unusable (see the module notes): no features emitted, the tracks kept as they
            were before it; the counts above then describe the attempt.
    """

    frame_index: int
    tracked_in: int = 0
    lost_klt: int = 0
    rejected_fb: int = 0
    rejected_geometry: int = 0
    alive: int = 0
    new: int = 0
    total: int = 0
    stereo_matched: int = 0
    stereo_rejected_klt: int = 0
    stereo_rejected_row: int = 0
    stereo_rejected_disparity: int = 0
    stereo_rejected_lr: int = 0
    is_keyframe: bool = False
    keyframe_reason: str = ""
    mean_parallax_px: float = 0.0
    tracked_ratio: float = 1.0
    dropped: bool = False


COUNT_FIELDS = ("tracked_in", "lost_klt", "rejected_fb", "rejected_geometry", "alive", "new", "total",
                "stereo_matched", "stereo_rejected_klt", "stereo_rejected_row", "stereo_rejected_disparity",
                "stereo_rejected_lr")
"""FrameStats fields that :attr:`ClassicFrontend.totals` sums over frames."""


class ClassicFrontend:
    """Feature tracker for a mono or rectified-stereo rig.

    Args:
        cameras: the rig as the sequence delivers it (undistorted; a pair must be rectified). The first
            camera is the tracking (left) camera; a second one enables stereo matching; more are ignored.
        config: tunables, :class:`ClassicFrontendConfig` defaults when None.

    Attributes:
        last_stats: :class:`FrameStats` of the latest frame (None before the first).
        totals: sums of the :data:`COUNT_FIELDS` plus ``frames``, ``keyframes`` and ``dropped`` over all frames.
    """

    def __init__(self, cameras: list[PinholeCamera], config: ClassicFrontendConfig | None = None):
        if not cameras:
            raise ValueError("ClassicFrontend needs at least one camera")
        self.config = config or ClassicFrontendConfig()
        self.config.validate()
        self.cameras = list(cameras)
        self.left = cameras[0]
        self.right = cameras[1] if len(cameras) > 1 else None
        if self.right is not None:
            if (self.right.width, self.right.height) != (self.left.width, self.left.height):
                raise ValueError("stereo cameras must have the same image size")
            if not is_rectified_pair(self.left.T_bc, self.right.T_bc):
                log.warning("cameras %s/%s do not look like a rectified pair (right camera not along +x with "
                            "the same orientation); stereo matches will be poor", self.left.name, self.right.name)
        self.reset()

    def reset(self) -> None:
        """Forget all tracks and statistics (start of a new sequence); ids restart at 0."""
        self._prev_left: np.ndarray | None = None
        self._ids = np.zeros(0, np.int64)
        self._uv = np.zeros((0, 2), np.float32)
        self._disparity = np.zeros(0, np.float32)  # last known disparity per track, NaN if none
        self._flow = np.zeros((0, 2), np.float32)  # last frame-to-frame displacement per track, NaN if new
        self._next_id = 0
        self._seq = 0
        cfg = self.config
        self._gate = DegradedFrameGate(cfg.max_dropped_frames, cfg.drop_brightness_ratio, cfg.drop_sharpness_ratio)
        self._keyframes = KeyframeSelector(self.config)
        self.last_stats: FrameStats | None = None
        self.totals: dict[str, int] = {k: 0 for k in COUNT_FIELDS + ("frames", "keyframes", "dropped")}

    @property
    def is_stereo(self) -> bool:
        """Whether right-image matches are computed."""
        return self.right is not None

    def check_frame(self, frame: Frame) -> None:
        """Raise ValueError if the frame lacks a camera's image or has one of another size or type."""
        for cam in (self.left, self.right):
            if cam is not None:
                self._image(frame, cam)

    def _image(self, frame: Frame, cam: PinholeCamera) -> np.ndarray:
        """The frame's (H,W) uint8 grey image of ``cam`` (BGR input converted)."""
        if cam.name not in frame.images:
            raise ValueError(f"frame {frame.index} has no image for camera {cam.name!r}")
        img = frame.images[cam.name]
        if img.ndim == 3:
            img = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
        if img.dtype != np.uint8:
            raise ValueError(f"frame {frame.index}: {cam.name} image must be uint8, got {img.dtype}")
        if img.shape != (cam.height, cam.width):
            raise ValueError(f"frame {frame.index}: {cam.name} image is {img.shape[1]}x{img.shape[0]}, "
                             f"camera is {cam.width}x{cam.height}")
        return np.ascontiguousarray(img)

    def _track(self, left: np.ndarray, stats: FrameStats) -> None:
        """Move the live features from the previous left image to ``left``, dropping outliers."""
        cfg = self.config
        stats.tracked_in = len(self._ids)
        if self._prev_left is None or len(self._ids) == 0:
            return
        uv_prev = self._uv
        uv, ok = klt_track(self._prev_left, left, uv_prev, cfg, uv_init=self._predict())
        stats.lost_klt = int((~ok).sum())
        idx = np.flatnonzero(ok)
        fb_ok = forward_backward_error(self._prev_left, left, uv_prev[idx], uv[idx], cfg) <= cfg.fb_threshold_px
        stats.rejected_fb = int((~fb_ok).sum())
        idx = idx[fb_ok]
        geo_ok = epipolar_inliers(uv_prev[idx], uv[idx], self.left.K, cfg)
        stats.rejected_geometry = int((~geo_ok).sum())
        idx = idx[geo_ok]
        # per frame interval: after dropped frames the previous image is that many intervals older
        self._flow = ((uv[idx] - uv_prev[idx]) / (1 + self._gate.run)).astype(np.float32)
        self._ids, self._uv, self._disparity = self._ids[idx], uv[idx], self._disparity[idx]

    def _predict(self) -> np.ndarray | None:
        """(N,2) predicted positions of the live features in the next frame, or None (no prediction).

        Constant velocity per track; a new track moves with the median of its nearest tracked
        neighbours (flow varies over the image under rotation and depth changes). Without prediction,
        fast motion over periodic texture lets KLT lock one period off, which FB and RANSAC cannot see.
        """
        if not self.config.predict_motion:
            return None
        flow = self._flow.copy()
        known = np.isfinite(flow[:, 0])
        if not known.any():
            return None
        flow *= 1 + self._gate.run  # from the last usable image: that many frame intervals more
        new = np.flatnonzero(~known)
        if len(new):
            kuv, kflow = self._uv[known], flow[known]
            k = min(PREDICTION_NEIGHBOURS, len(kuv))
            d2 = ((self._uv[new, None, :] - kuv[None, :, :]) ** 2).sum(-1)
            nearest = np.argsort(d2, axis=1, kind="stable")[:, :k]
            flow[new] = np.median(kflow[nearest], axis=1)
        return self._uv + flow

    def _replenish(self, left: np.ndarray, stats: FrameStats, force: bool) -> None:
        """Add new corners (new ids) when the live count is low, or always when ``force``."""
        cfg = self.config
        if not force and len(self._ids) >= cfg.replenish_ratio * cfg.max_features:
            return
        new = detect_features(left, self._uv, cfg.max_features - len(self._ids), cfg)
        stats.new = len(new)
        ids = np.arange(self._next_id, self._next_id + len(new), dtype=np.int64)
        self._next_id += len(new)
        self._ids = np.concatenate([self._ids, ids])
        self._uv = np.concatenate([self._uv, new.astype(np.float32)])
        self._disparity = np.concatenate([self._disparity, np.full(len(new), np.nan, np.float32)])
        self._flow = np.concatenate([self._flow, np.full((len(new), 2), np.nan, np.float32)])

    def _stereo(self, left: np.ndarray, frame: Frame, stats: FrameStats) -> np.ndarray:
        """(M,2) right-image matches of the live features, NaN where none."""
        if self.right is None:
            return np.full((len(self._ids), 2), np.nan, np.float32)
        res = match_stereo(left, self._image(frame, self.right), self._uv, self.config, self._disparity)
        # a lost match keeps the older disparity as the next guess: one bad frame should not reset it
        found = np.isfinite(res.uv_right[:, 0])
        self._disparity[found] = self._uv[found, 0] - res.uv_right[found, 0]
        stats.stereo_matched = res.matched
        stats.stereo_rejected_klt = res.rejected_klt
        stats.stereo_rejected_row = res.rejected_row
        stats.stereo_rejected_disparity = res.rejected_disparity
        stats.stereo_rejected_lr = res.rejected_lr
        return res.uv_right

    def process(self, frame: Frame, header: Header | int | None = None) -> TrackedFeaturesPayload:
        """Track one rig frame and return its features.

        Args:
            frame: images keyed by camera name, (H,W) uint8 grey (BGR is converted), undistorted and
                rectified; frames must come in time order.
            header: the payload header; an int is used as ``seq`` (stream id from the config, stamp
                ``frame.t``); None numbers the frames 0, 1, ...
        Returns:
            TrackedFeaturesPayload with ``track_ids`` (M,) int64 in increasing order, ``uv_left`` (M,2) and
            ``uv_right`` (M,2, NaN without a match) float32 pixels, ``is_keyframe``; a dropped frame (see the
            module notes) gives M = 0 and no keyframe. Per-frame counts are in :attr:`last_stats`.
        """
        self.check_frame(frame)  # before any state changes: a refused frame leaves the tracker as it was
        if header is None or isinstance(header, (int, np.integer)):
            seq = self._seq if header is None else int(header)
            header = Header(self.config.stream_id, seq, float(frame.t))
        self._seq = header.seq + 1
        left = self._image(frame, self.left)
        stats = FrameStats(frame_index=frame.index)

        before = self._ids, self._uv, self._disparity, self._flow
        self._track(left, stats)
        stats.alive = len(self._ids)
        if self._gate.pass_over(image_quality(left), suspect=self._collapsed(stats)):
            self._ids, self._uv, self._disparity, self._flow = before
            stats.dropped = True
            log.info("frame %d dropped: %d of %d tracks survived it (a blurred or badly exposed image?)",
                     frame.index, stats.alive, stats.tracked_in)
            self._count(stats)
            empty = np.zeros((0, 2), np.float32)
            return TrackedFeaturesPayload(header, frame.index, float(frame.t), False, np.zeros(0, np.int64), empty,
                                          empty.copy())
        decision = self._keyframes.decide(frame.t, self._ids, self._uv)
        self._replenish(left, stats, force=decision.is_keyframe)
        stats.total = len(self._ids)
        uv_right = self._stereo(left, frame, stats)
        if decision.is_keyframe:
            self._keyframes.set_keyframe(frame.t, self._ids, self._uv)
        stats.is_keyframe = decision.is_keyframe
        stats.keyframe_reason = decision.reason
        stats.mean_parallax_px = decision.mean_parallax_px
        stats.tracked_ratio = decision.tracked_ratio
        self._prev_left = left.copy()  # the caller may reuse its image buffer

        self._count(stats)
        return TrackedFeaturesPayload(header, frame.index, float(frame.t), decision.is_keyframe,
                                      self._ids.copy(), self._uv.copy(), uv_right.astype(np.float32))

    def _collapsed(self, stats: FrameStats) -> bool:
        """Whether the frame just tracked lost most of its arriving tracks at once (a suspect for the gate,
        which then asks whether its image, not the view, is what changed)."""
        cfg = self.config
        return (cfg.drop_survival > 0 and stats.tracked_in >= cfg.drop_min_tracks
                and stats.alive < cfg.drop_survival * stats.tracked_in)

    def _count(self, stats: FrameStats) -> None:
        self.last_stats = stats
        for k in COUNT_FIELDS:
            self.totals[k] += getattr(stats, k)
        self.totals["frames"] += 1
        self.totals["keyframes"] += int(stats.is_keyframe)
        self.totals["dropped"] += int(stats.dropped)

    def stats_dict(self) -> dict:
        """:attr:`last_stats` as a plain dict (for logs / JSON); empty before the first frame."""
        return {} if self.last_stats is None else asdict(self.last_stats)
