"""Bringing a recording's brightness into the range the network was trained on.

The network's context encoder has no normalisation layer, so its input's absolute brightness matters. Our
rendered rooms are dark (the mean grey level of training clips is about a quarter of full scale), while
real cameras with auto-exposure deliver brighter images: the shipped EuRoC V1_01 excerpt reads 0.57. On
24 pure-rotation clips of those real frames the shipped weights end 1.55 deg off in the mean (0.59 median);
brought to the band's upper edge (this module's rule, gain 0.65) 1.23 / 0.52 deg, and scaled further, to
the training median (a scratch run at gain 0.42), 0.96 / 0.47 deg (README, "Real pixels under pure
rotation"). So a learned run scales each sequence
by one gain, fixed from its first frame, that brings a mean brightness outside the trained band to the
band's nearer edge; inside the band the images pass as they are (so runs on our renders are unchanged).
One gain per sequence (not per frame) keeps the brightness constancy between frames that the correlation
and the feature-metric residual rely on. The learned frontend fixes it again only after a lasting change of
light (:class:`dvi_common.image_quality.DegradedFrameGate`), so a badly exposed first frame does not set it
for the whole run.
"""

from __future__ import annotations

import numpy as np

BRIGHTNESS_MODES = ("auto", "off")
"""auto: bring a sequence into the network's trained band (one gain, :func:`brightness_gain`); off: as recorded."""
RENDERED_BRIGHTNESS_BAND = (0.16, 0.37)
"""Mean brightness (grey / 255) of the generator's standard training clips, 5th to 95th percentile (100
clips at 320x192, seeds 0-99: median 0.258, 0.161-0.370; tests/test_brightness.py checks the generator
still renders inside it). A network trained without ``brightness_range`` has seen these; a band as narrow
as the 10th-90th percentile (0.18-0.35) also moved rendered clips, to mixed effect."""
MIN_MEAN = 1.0 / 255.0  # a black frame gets no gain (there is nothing to scale)
GAIN_LIMITS = (0.25, 4.0)  # a first frame far outside the band (a lens cap, a start-up frame) moves it no further


def trained_brightness_band(train_config: dict | None) -> tuple[float, float] | None:
    """The band of mean brightness a checkpoint's network was trained on: its ``brightness_range`` when it
    set one, else the renderer's (:data:`RENDERED_BRIGHTNESS_BAND`) for a network trained on our synthetic
    clips, and None (no band: images as recorded) for one trained on recorded data (``data`` a folder).
    ``train_config``: the checkpoint's."""
    cfg = train_config or {}
    rng = cfg.get("brightness_range")
    if rng is not None:
        return float(rng[0]), float(rng[1])
    return RENDERED_BRIGHTNESS_BAND if cfg.get("data", "synthetic") == "synthetic" else None


def brightness_gain(mean: float, band: tuple[float, float] | None) -> float:
    """The gain that takes an image of mean brightness ``mean`` (grey / 255) to the nearer edge of ``band``
    (1 inside it, without a band and for an all-black image), within GAIN_LIMITS."""
    if band is None or not np.isfinite(mean) or mean < MIN_MEAN:
        return 1.0
    lo, hi = band
    return float(np.clip(np.clip(mean, lo, hi) / mean, *GAIN_LIMITS))


def apply_gain(images: np.ndarray, gain: float) -> np.ndarray:
    """Float images in [0, 1] scaled by ``gain`` and clipped to [0, 1] (a raised dark image saturates)."""
    return images if gain == 1.0 else np.clip(images * gain, 0.0, 1.0)
