"""Classic frontend: Shi-Tomasi corners + KLT tracking + stereo matching + keyframe selection.

Produces :class:`~dvi_common.payloads.TrackedFeaturesPayload` for the GTSAM smart-factor baseline
(DESIGN.md section 6). Modules: ``config`` (all tunables), ``detection`` (bucketed corners),
``tracker`` (KLT, forward-backward and epipolar checks), ``stereo`` (row-constrained matching with a
left-right check), ``keyframes`` (parallax / tracked ratio / interval rules), ``frontend`` (the per-frame
pipeline).

Choices measured on synthetic sequences with ground truth (see the tests):
- Tracks are predicted with constant velocity (new ones with their neighbours' flow): without it, fast
  motion over periodic wallpaper made ~5 % of tracks lock one period (30 px) off.
- Edge-like corners (structure-tensor eigenvalue ratio < 0.1) are not detected: on stripes they slide
  along the edge, invisible to both outlier checks; on a striped scene the 95th-percentile tracking
  error fell from 2.2 to 1.2 px under fast motion.
- KLT window 15 px at 376x240 drifts less under fast rotation / scale change than 21 px.
- The epipolar check uses the fundamental matrix on normalised coordinates: OpenCV 5.1's essential-matrix
  RANSAC left 10-50 % of injected off-epipolar matches in.
- The right image gets the left one's mean and contrast before stereo KLT: EuRoC's cameras differ by
  about 10 % in brightness, and raw KLT matched 36 of 92 features where the normalised pair matched 66.
"""

from .config import ClassicFrontendConfig
from .frontend import ClassicFrontend, FrameStats

__all__ = ["ClassicFrontend", "ClassicFrontendConfig", "FrameStats"]
