"""Configuration of the classic (corner + KLT) frontend.

Pixel-valued defaults are tuned for images about 376x240 (EuRoC at half resolution, our synthetic
default); scale them with the image width for other sizes.
"""

from __future__ import annotations

from dataclasses import dataclass

from dvi_common.image_quality import BRIGHTNESS_RATIO, MAX_PASSED_OVER, SHARPNESS_RATIO

GEOMETRIC_CHECKS = ("fundamental", "essential", "none")


@dataclass
class ClassicFrontendConfig:
    """Every tunable of :class:`~frontend.classic.frontend.ClassicFrontend`.

    Detection:
        max_features: features kept alive per frame (tracks + new detections).
        min_distance_px: minimum spacing between features (new ones keep this far from existing ones).
        quality_level: Shi-Tomasi quality relative to the strongest corner outside the live features'
            neighbourhoods (OpenCV takes the maximum inside the mask), so replenishing in a frame whose
            strong corners are already tracked accepts weaker ones than the first detection did.
        grid_cols, grid_rows: bucketing grid; each cell first gets ``max_features / cells`` features,
            slack left by empty (textureless) cells is then filled by quality anywhere.
        border_px: no detection this close to the image border; tracks that leave it are dropped.
        min_eigen_ratio: reject corners whose structure tensor over the KLT window has
            lambda_min / lambda_max below this: edge-like points (stripes) slide along the edge, which
            neither the forward-backward nor the epipolar check can see.
        replenish_ratio: detect new features when the live count drops below ``ratio * max_features``
            (and on every keyframe, so keyframes start with a full set).
    KLT (cv2.calcOpticalFlowPyrLK):
        klt_window_px, klt_max_level, klt_iterations, klt_epsilon, klt_min_eigenvalue.
        predict_motion: start each track's search at its constant-velocity prediction (needed for fast
            motion over periodic texture, where a search from the old position can lock a period off).
    Outlier rejection:
        fb_threshold_px: forward-backward round-trip error above which a track is dropped.
        geometric_check: ``fundamental`` (8-point RANSAC on normalised coordinates), ``essential``
            (5-point RANSAC) or ``none``. Fundamental is the default: on our synthetic tests OpenCV
            5.1's essential RANSAC kept 10-50 % of injected off-epipolar matches that F-RANSAC removed.
        ransac_threshold_px: epipolar distance threshold, in pixels of the left camera.
        ransac_confidence: RANSAC success probability.
        min_geometry_points: below this many tracks the geometric check is skipped (too few to fit).
    Stereo (rectified pairs):
        stereo_max_dv_px: |v_right - v_left| above which a match is rejected.
        min_disparity_px, max_disparity_px: accepted open/closed range of u_left - u_right.
        stereo_lr_threshold_px: right-to-left round-trip error above which a match is rejected.
        stereo_match_photometry: give the right image the left one's mean and contrast before matching.
    Keyframes:
        keyframe_min_parallax_px: mean displacement of the tracks shared with the last keyframe.
        keyframe_min_tracked_ratio: fraction of the last keyframe's tracks still alive.
        keyframe_max_interval_s: longest time between keyframes (keeps IMU preintegration short).
    Unusable frames (a blurred, dark or washed-out image):
        drop_survival: a frame where fewer than this fraction of the arriving tracks survive tracking, and
            whose image also looks degraded against the last usable one (below), is dropped: it emits no
            features and the next frame tracks from the last usable image (0: never). Fast motion also kills
            tracks, but leaves the image as it was.
        drop_brightness_ratio: degraded: the mean grey level changed by more than this factor either way
            (auto-exposure moves far slower between frames).
        drop_sharpness_ratio: degraded: the mean gradient magnitude fell below this fraction (blur).
        drop_min_tracks: only with at least this many arriving tracks (too few say nothing).
        max_dropped_frames: consecutive frames dropped at most; the next one is taken as it is (a real change
            of view, not a bad image, also loses its tracks).
    Output:
        stream_id: header stream id when ``process`` is not given a header.
    """

    max_features: int = 200
    min_distance_px: int = 12
    quality_level: float = 0.01
    grid_cols: int = 8
    grid_rows: int = 5
    border_px: int = 8
    min_eigen_ratio: float = 0.1
    replenish_ratio: float = 0.9

    klt_window_px: int = 15
    klt_max_level: int = 3
    klt_iterations: int = 30
    klt_epsilon: float = 0.01
    klt_min_eigenvalue: float = 1e-4
    predict_motion: bool = True

    fb_threshold_px: float = 0.5
    geometric_check: str = "fundamental"
    ransac_threshold_px: float = 1.0
    ransac_confidence: float = 0.999
    min_geometry_points: int = 12

    stereo_max_dv_px: float = 1.0
    min_disparity_px: float = 0.0
    max_disparity_px: float = 128.0
    stereo_lr_threshold_px: float = 1.0
    stereo_match_photometry: bool = True

    keyframe_min_parallax_px: float = 15.0
    keyframe_min_tracked_ratio: float = 0.6
    keyframe_max_interval_s: float = 0.5

    drop_survival: float = 0.5
    drop_brightness_ratio: float = BRIGHTNESS_RATIO
    drop_sharpness_ratio: float = SHARPNESS_RATIO
    drop_min_tracks: int = 20
    max_dropped_frames: int = MAX_PASSED_OVER

    stream_id: str = "classic_frontend"

    def validate(self) -> None:
        """Raise ValueError for settings that cannot work."""
        if self.max_features < 1:
            raise ValueError("max_features must be >= 1")
        if self.grid_cols < 1 or self.grid_rows < 1:
            raise ValueError("grid_cols and grid_rows must be >= 1")
        if self.klt_window_px < 3 or self.klt_window_px % 2 == 0:
            raise ValueError("klt_window_px must be an odd number >= 3")
        if self.geometric_check not in GEOMETRIC_CHECKS:
            raise ValueError(f"geometric_check must be one of {GEOMETRIC_CHECKS}, got {self.geometric_check!r}")
        if not 0.0 <= self.replenish_ratio <= 1.0:
            raise ValueError("replenish_ratio must be in [0, 1]")
        if not 0.0 <= self.drop_survival <= 1.0:
            raise ValueError("drop_survival must be in [0, 1]")
        if self.drop_brightness_ratio <= 1.0 or not 0.0 < self.drop_sharpness_ratio <= 1.0:
            raise ValueError("drop_brightness_ratio must be > 1 and drop_sharpness_ratio in (0, 1]")
        if self.max_dropped_frames < 0 or self.drop_min_tracks < 1:
            raise ValueError("max_dropped_frames must be >= 0 and drop_min_tracks >= 1")
        if not 0.0 <= self.keyframe_min_tracked_ratio <= 1.0:
            raise ValueError("keyframe_min_tracked_ratio must be in [0, 1]")
        if self.max_disparity_px <= self.min_disparity_px:
            raise ValueError("max_disparity_px must exceed min_disparity_px")
