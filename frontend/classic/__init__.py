"""Classic frontend: Shi-Tomasi corners + KLT tracking + stereo matching + keyframe selection.

Produces :class:`~dvi_common.payloads.TrackedFeaturesPayload` for the GTSAM smart-factor baseline
(DESIGN.md section 6).
"""

from .config import ClassicFrontendConfig
from .frontend import ClassicFrontend, FrameStats

__all__ = ["ClassicFrontend", "ClassicFrontendConfig", "FrameStats"]
