"""How an image compares with the last usable one: the test both frontends use to pass over a frame that a
motion-blur streak or an exposure jump has spoiled.

Between consecutive frames of a sound camera the mean grey level and the mean gradient magnitude move little:
on our synthetic flights (seeds 0 and 1, 320x192 and 376x240) the grey level stays within 0.89-1.13 of the
previous frame's, the gradient within 0.94-1.08 on the slow flights and 0.70-1.34 on the fast ones (the real
V1_01 frames and the MH_03 replay render: within 0.94-1.07). A degraded frame moves them by factors: an
exposure 3x or more off, a blur that takes the gradient to 0.1-0.45 of its value.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

BRIGHTNESS_RATIO = 2.0
"""A frame whose mean grey level differs from the reference's by more than this factor, either way, is
degraded: auto-exposure moves far slower between frames."""
SHARPNESS_RATIO = 0.6
"""A frame whose mean gradient magnitude falls below this fraction of the reference's is degraded (blur)."""
MAX_PASSED_OVER = 2
"""Degraded frames passed over in a row at most: the next one is taken as it is (a real change of light)."""


@dataclass(frozen=True)
class ImageQuality:
    """mean_grey: mean grey level (0-255); sharpness: mean Sobel gradient magnitude (grey levels per px)."""

    mean_grey: float
    sharpness: float


def image_quality(image: np.ndarray) -> ImageQuality:
    """The :class:`ImageQuality` of an (H,W) grey image (uint8, or float in grey levels)."""
    img = np.asarray(image, dtype=np.float32)
    gx, gy = cv2.Sobel(img, cv2.CV_32F, 1, 0), cv2.Sobel(img, cv2.CV_32F, 0, 1)
    return ImageQuality(float(img.mean()), float(np.sqrt(gx * gx + gy * gy).mean()))


def exposure_jump(q: ImageQuality, reference: ImageQuality, brightness_ratio: float = BRIGHTNESS_RATIO) -> bool:
    """Whether ``q``'s mean grey level differs from ``reference``'s by more than ``brightness_ratio``, either way."""
    exposure = max(q.mean_grey, 1.0) / max(reference.mean_grey, 1.0)  # grey levels: a black frame is 1, not 0
    return not 1.0 / brightness_ratio <= exposure <= brightness_ratio


def looks_degraded(q: ImageQuality, reference: ImageQuality, brightness_ratio: float = BRIGHTNESS_RATIO,
                   sharpness_ratio: float = SHARPNESS_RATIO) -> bool:
    """Whether ``q`` is much darker, brighter or blurrier than ``reference`` (the last usable image)."""
    return exposure_jump(q, reference, brightness_ratio) or q.sharpness < sharpness_ratio * reference.sharpness


class DegradedFrameGate:
    """Which frames of a stream to pass over as degraded, at most ``max_run`` in a row.

    The reference is the last frame taken while it looked sound. A frame taken only because the run reached
    ``max_run`` is kept as a second reference until a sound frame comes: a later frame is passed over only if
    it looks degraded against both. So a burst of up to ``max_run + 1`` bad frames costs no good frame after
    it, and a lasting change of light is taken after ``max_run`` frames (a longer burst, which looks the same
    as a lasting change, makes the good frames after it look odd: up to ``max_run`` of them are passed over).
    """

    def __init__(self, max_run: int = MAX_PASSED_OVER, brightness_ratio: float = BRIGHTNESS_RATIO,
                 sharpness_ratio: float = SHARPNESS_RATIO):
        if max_run < 0:
            raise ValueError(f"max_run must be >= 0, got {max_run}")
        self.max_run, self.brightness_ratio, self.sharpness_ratio = max_run, brightness_ratio, sharpness_ratio
        self.reference: ImageQuality | None = None
        self.forced: ImageQuality | None = None
        self.run = 0  # frames passed over since the last one taken
        self.total = 0
        self.light_changed = False  # the last frame taken confirmed a lasting change of light (see pass_over)

    def degraded(self, q: ImageQuality) -> bool:
        """Whether ``q`` looks degraded against the reference (and against a forced frame, if one is held)."""
        def bad(ref: ImageQuality) -> bool:
            return looks_degraded(q, ref, self.brightness_ratio, self.sharpness_ratio)

        return self.reference is not None and bad(self.reference) and (self.forced is None or bad(self.forced))

    def pass_over(self, q: ImageQuality, suspect: bool = True) -> bool:
        """Decide on the next frame: True to pass it over (it looks degraded, ``suspect`` holds and the run has
        room), False to take it (the references move on).

        ``light_changed`` then says whether the frame taken confirms a lasting change of light: it looks sound
        against the forced frame before it, and its mean grey level is more than ``brightness_ratio`` off the old
        reference's. Until then a forced frame may be the last of a burst; after it, whatever was fixed from the
        old light (the learned frontend's brightness gain) is stale. A first frame that was itself degraded (a
        camera's auto-exposure still settling) shows up the same way: ``max_run + 2`` frames later when every
        frame is ``suspect``, on the frame after the first forced one in general."""
        degraded = self.degraded(q)
        self.light_changed = False
        if degraded and suspect and self.run < self.max_run:
            self.run += 1
            self.total += 1
            return True
        if degraded:
            self.forced = q
        else:
            self.light_changed = self.forced is not None and exposure_jump(q, self.reference, self.brightness_ratio)
            self.reference, self.forced = q, None
        self.run = 0
        return False
