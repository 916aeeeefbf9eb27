"""Degraded camera frames: motion blur and exposure failures, as real flights lose single frames to them.

Used by training clips (:mod:`frontend.train.vision_fault`) and to corrupt a recorded or rendered ASL
sequence for a robustness benchmark (:func:`fault_asl_frames`, ``launch_scripts/bench_frame_faults.py``).
"""

from __future__ import annotations

import csv
import shutil
from pathlib import Path
from typing import Callable

import cv2
import numpy as np

FAULT_MODES = ("blur", "dark", "bright")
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
    """``image`` (H,W) in [0, 1] with the defect ``mode`` (one of :data:`FAULT_MODES`), strengths drawn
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
    raise ValueError(f"vision fault mode must be one of {FAULT_MODES}, got {mode!r}")



FAULTS_FILE = "frame_faults.csv"  # beside mav0/: which frames of a faulted copy were degraded, and how


def _camera_rows(src: Path, camera: str) -> tuple[np.ndarray, list[str]]:
    """(timestamps ns, image file names) of an ASL camera folder's ``data.csv``."""
    cam = src / "mav0" / camera
    if not (cam / "data.csv").is_file():
        raise FileNotFoundError(f"{cam / 'data.csv'}: not an ASL camera folder")
    with open(cam / "data.csv", newline="") as f:
        rows = [r for r in csv.reader(f) if r and not r[0].lstrip().startswith("#")]
    return np.array([int(r[0]) for r in rows], dtype=np.int64), [r[1].strip() for r in rows]


def _copy_with_faults(src: Path, dst: Path, camera: str, stamps: np.ndarray, names: list[str], chosen,
                      next_mode: Callable[[], str], rng: np.random.Generator) -> list[tuple[int, str]]:
    """Copy ``src`` to ``dst``, then degrade ``camera``'s frames ``chosen`` (indices, in order), each with the
    mode ``next_mode()`` gives and strengths from ``rng``; writes ``dst/frame_faults.csv``, returns the
    (timestamp ns, mode) pairs. ``dst`` must not exist."""
    if dst.exists():
        raise FileExistsError(f"{dst} exists: the faulted copy goes to a new folder")
    shutil.copytree(src, dst)
    faults = []
    for k in chosen:
        path = dst / "mav0" / camera / "data" / names[k]
        image = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
        if image is None:
            raise ValueError(f"{path}: not a readable image")
        mode = next_mode()
        out = degrade(image.astype(np.float32) / GREY_LEVELS, mode, rng)
        cv2.imwrite(str(path), np.round(out * GREY_LEVELS).astype(np.uint8))
        faults.append((int(stamps[k]), mode))
    with open(dst / FAULTS_FILE, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["#timestamp [ns]", "mode"])
        w.writerows(faults)
    return faults


def fault_asl_frames(src: str | Path, dst: str | Path, fraction: float, seed: int = 0, spared_start_s: float = 0.0,
                     camera: str = "cam0") -> list[tuple[int, str]]:
    """Copy the ASL folder ``src`` to ``dst`` with a ``fraction`` of ``camera``'s images degraded.

    Every other file is copied as it is. ``fraction`` of all the camera's frames (at most every one of them later
    than ``spared_start_s`` after the first, so that a run's initialisation is not what is measured) are drawn
    without replacement from those later ones, each with a mode
    drawn uniformly from :data:`FAULT_MODES`. Writes ``dst/frame_faults.csv`` (timestamp ns, mode) and returns
    the (timestamp ns, mode) pairs, sorted. ``dst`` must not exist."""
    src, dst = Path(src), Path(dst)
    if not 0.0 <= fraction <= 1.0:
        raise ValueError(f"fraction must be in [0, 1], got {fraction}")
    stamps, names = _camera_rows(src, camera)
    eligible = np.flatnonzero(stamps > stamps.min() + int(round(spared_start_s * 1e9)))
    rng = np.random.default_rng(seed)
    count = min(int(round(fraction * len(stamps))), len(eligible))
    chosen = np.sort(rng.choice(eligible, size=count, replace=False))
    return _copy_with_faults(src, dst, camera, stamps, names, chosen, lambda: str(rng.choice(FAULT_MODES)), rng)


def fault_first_frames(src: str | Path, dst: str | Path, count: int, mode: str, seed: int = 0,
                       camera: str = "cam0") -> list[tuple[int, str]]:
    """Copy the ASL folder ``src`` to ``dst`` with ``camera``'s first ``count`` images degraded by ``mode``
    (one of :data:`FAULT_MODES`; a camera whose auto-exposure is still settling starts dark or bright).
    Writes ``dst/frame_faults.csv`` as :func:`fault_asl_frames` does. ``dst`` must not exist."""
    src, dst = Path(src), Path(dst)
    if mode not in FAULT_MODES:
        raise ValueError(f"mode must be one of {FAULT_MODES}, got {mode!r}")
    stamps, names = _camera_rows(src, camera)
    if not 0 <= count <= len(stamps):
        raise ValueError(f"count must be in [0, {len(stamps)}], got {count}")
    order = np.argsort(stamps, kind="stable")[:count]
    return _copy_with_faults(src, dst, camera, stamps, names, order, lambda: mode, np.random.default_rng(seed))
