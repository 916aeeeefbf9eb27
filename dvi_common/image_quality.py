"""How an image compares with the last usable one: the test both frontends use to pass over a frame that a
motion-blur streak or an exposure jump has spoiled.

Between consecutive frames of a sound camera the mean grey level and the mean gradient magnitude hardly move
(on our synthetic flights, slow or fast, they stay within 0.85-1.15 of the previous frame's); a degraded
frame moves them by factors (an exposure 3x off, a blur that takes the gradient to 0.1-0.4 of its value).
A change of view, however fast, leaves both about as they were.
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


def looks_degraded(q: ImageQuality, reference: ImageQuality, brightness_ratio: float = BRIGHTNESS_RATIO,
                   sharpness_ratio: float = SHARPNESS_RATIO) -> bool:
    """Whether ``q`` is much darker, brighter or blurrier than ``reference`` (the last usable image)."""
    exposure = max(q.mean_grey, 1.0) / max(reference.mean_grey, 1.0)  # grey levels: a black frame is 1, not 0
    return not 1.0 / brightness_ratio <= exposure <= brightness_ratio or q.sharpness < sharpness_ratio * reference.sharpness
