"""A degraded camera frame in a clip: the case where vision misleads and the IMU should carry the pair.

Real flights lose single frames to motion blur in fast turns, to auto-exposure lag (a frame far too dark or
washed out) and to the like. :func:`with_vision_fault` gives one free frame of a clip one such defect, so
stage 3 sees clips where the IMU factor's weight matters (on clean clips it hardly does, see
``launch_scripts/bench_imu_weight.py``). The poses, depths and IMU stay the truth: only the pixels lie.
"""

from __future__ import annotations

import numpy as np

from dvi_common.synth.image_faults import FAULT_MODES, degrade

VISION_FAULT_MODES = FAULT_MODES  # the defects (dvi_common.synth.image_faults.degrade)
VISION_FAULT_SEED_OFFSET = 1 << 43  # the fault's generator seed = clip seed + this (clip seeds stay far below)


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
