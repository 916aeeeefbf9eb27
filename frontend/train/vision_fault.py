"""A degraded camera frame in a clip: the case where vision misleads and the IMU should carry the pair.

Real flights lose single frames to motion blur in fast turns, to auto-exposure lag (a frame far too dark or
washed out) and to the like. :func:`with_vision_fault` gives one free frame of a clip one such defect, so
stage 3 sees clips where the IMU factor's weight matters (on clean clips it hardly does, see
``launch_scripts/bench_imu_weight.py``). The poses, depths and IMU stay the truth: only the pixels lie.
"""

from __future__ import annotations

import cv2
import numpy as np

VISION_FAULT_SEED_OFFSET = 1 << 43  # the fault's generator seed = clip seed + this (clip seeds stay far below)
VISION_FAULT_MODES = ("blur", "dark", "bright")
BLUR_LENGTH = (0.04, 0.10)  # motion-blur streak, fraction of the image width (13-32 px at 320 wide)
DARK_GAIN = (0.04, 0.12)  # an under-exposed frame: the radiance scaled by this ...
DARK_NOISE_GREY = (1.0, 3.0)  # ... and read noise (grey levels) added after, then 8-bit quantised
BRIGHT_GAIN = (3.0, 6.0)  # an over-exposed frame: scaled by this and clipped at full scale
GREY_LEVELS = 255.0


def motion_blur(image: np.ndarray, length_px: float, angle_rad: float) -> np.ndarray:
    """A straight motion-blur streak: ``image`` (H,W) float averaged along a line of ``length_px`` pixels at
    ``angle_rad`` from the image x axis (borders replicated)."""
    n = max(int(round(length_px)), 1) | 1  # odd: the kernel is centred
    kernel = np.zeros((n, n), np.float32)
    c = n // 2
    for s in np.linspace(-c, c, 4 * n):
        kernel[int(round(c + s * np.sin(angle_rad))), int(round(c + s * np.cos(angle_rad)))] = 1.0
    kernel /= kernel.sum()
    return cv2.filter2D(image.astype(np.float32), -1, kernel, borderType=cv2.BORDER_REPLICATE)


def degrade(image: np.ndarray, mode: str, rng: np.random.Generator) -> np.ndarray:
    """``image`` (H,W) in [0, 1] with the defect ``mode`` (one of :data:`VISION_FAULT_MODES`), strengths drawn
    from ``rng``; returns a new float32 array in [0, 1]."""
    if mode == "blur":
        length = rng.uniform(*BLUR_LENGTH) * image.shape[1]
        return np.clip(motion_blur(image, length, rng.uniform(0.0, np.pi)), 0.0, 1.0)
    if mode == "dark":
        noisy = image * rng.uniform(*DARK_GAIN) + rng.normal(0.0, rng.uniform(*DARK_NOISE_GREY) / GREY_LEVELS,
                                                              image.shape)
        return (np.round(np.clip(noisy, 0.0, 1.0) * GREY_LEVELS) / GREY_LEVELS).astype(np.float32)
    if mode == "bright":
        return np.clip(image * rng.uniform(*BRIGHT_GAIN), 0.0, 1.0).astype(np.float32)
    raise ValueError(f"vision fault mode must be one of {VISION_FAULT_MODES}, got {mode!r}")


def with_vision_fault(images: np.ndarray, first_free: int, rng: np.random.Generator) -> tuple[np.ndarray, int, str]:
    """(a copy of ``images`` (N,H,W) in [0, 1] with one frame degraded, its index, the defect's mode).

    The frame is drawn from ``first_free .. N-1`` (the fixed frames keep their pixels: they anchor the clip)
    and the mode uniformly from :data:`VISION_FAULT_MODES`. ``images`` is left as it is."""
    n = len(images)
    if not 1 <= first_free < n:
        raise ValueError(f"first_free must be in [1, {n - 1}] for a clip of {n} frames, got {first_free}")
    k = int(rng.integers(first_free, n))
    mode = str(rng.choice(VISION_FAULT_MODES))
    out = np.array(images, dtype=np.float32, copy=True)
    out[k] = degrade(out[k], mode, rng)
    return out, k, mode
