"""TUM RGB-D reader, also for ETH3D SLAM (``rgb.txt``, ``depth.txt``, ``groundtruth.txt``, ``calibration.txt``).

``rgb.txt`` and ``depth.txt`` list ``timestamp filename`` per line (seconds; paths relative to the folder).
Depth PNGs are 16-bit, metres = value / 5000, 0 = unknown. Each rgb frame is paired with the nearest depth
stamp within ``max_dt``. Timestamps follow :mod:`.tables`' policy (duplicates dropped, decreases rejected).

Intrinsics come from ``calibration.txt`` (ETH3D: one line ``fx fy cx cy``) or, for TUM, from the published
values of the Freiburg camera named in the folder name. The TUM fr1/fr2 images are slightly distorted; we
ignore that distortion and deliver them as pinhole images (fr3 and ETH3D are already undistorted).

There is no IMU: TUM's ``accelerometer.txt`` (Kinect tilt sensor, not a usable IMU) is ignored. The body
frame is the camera, so ``ground_truth`` is the camera trajectory.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from ..errors import DataError
from .sequence import Sequence
from .tables import check_increasing, read_table
from .types import Frame, PinholeCamera

log = logging.getLogger(__name__)

TUM_DEPTH_SCALE = 5000.0
"""Depth PNG units per metre (TUM RGB-D and ETH3D)."""

DEFAULT_MAX_DT_S = 0.02
"""Largest rgb-depth stamp difference accepted as a pair (TUM's ``associate.py`` default)."""

RGB_CAMERA = "rgb"

TUM_INTRINSICS = {
    "freiburg1": (517.3, 516.5, 318.6, 255.3),
    "freiburg2": (520.9, 521.0, 325.1, 249.7),
    "freiburg3": (535.4, 539.2, 320.1, 247.6),
}
"""Published ``(fx, fy, cx, cy)`` of the TUM Kinects, keyed by the token found in the sequence folder name."""


@dataclass
class TumRgbdOptions:
    """How to deliver a TUM RGB-D / ETH3D sequence.

    Attributes:
        resolution: ``(width, height)`` to resize to (intrinsics scaled, depth resized nearest), or None.
        max_dt: largest |t_rgb - t_depth| in seconds for an rgb frame to get that depth image.
        require_depth: drop rgb frames without a depth partner (with a warning); False keeps them with
            ``depth=None``.
        depth_scale: depth PNG units per metre.
    """

    resolution: tuple[int, int] | None = None
    max_dt: float = DEFAULT_MAX_DT_S
    require_depth: bool = False
    depth_scale: float = TUM_DEPTH_SCALE


def _read_image(path: Path, flags: int) -> np.ndarray:
    img = cv2.imread(str(path), flags)
    if img is None:
        raise DataError("cannot read or decode image (missing, truncated or corrupt)", path)
    return img


def read_stamped_list(path: Path) -> tuple[np.ndarray, list[Path]]:
    """Read a ``timestamp filename`` list; returns stamps (N,) seconds and files (N,) under ``path``'s folder.

    Duplicate stamps are dropped, decreasing stamps raise DataError with the line; rows whose file does not
    exist are skipped with a warning.
    """
    tab = read_table(path, n_numeric=1, text_cols=1)
    t = tab.values[:, 0]
    keep = check_increasing(t, tab.path, tab.lines)
    files = [path.parent / e[0] for e, k in zip(tab.extra, keep) if k]
    t = t[keep]
    exists = np.array([f.is_file() for f in files], dtype=bool)
    if not exists.all():
        log.warning("%s: %d row(s) list files that do not exist; those rows are skipped",
                    path, int((~exists).sum()))
    return t[exists], [f for f, e in zip(files, exists) if e]


def associate_nearest(t_query: np.ndarray, t_ref: np.ndarray, max_dt: float) -> np.ndarray:
    """For each ``t_query`` (N,) the index into sorted ``t_ref`` (M,) of the nearest stamp, or -1 if none is
    within ``max_dt`` seconds. A reference stamp may serve several queries."""
    out = np.full(len(t_query), -1, dtype=np.int64)
    if len(t_ref) == 0:
        return out
    right = np.clip(np.searchsorted(t_ref, t_query), 0, len(t_ref) - 1)
    left = np.clip(right - 1, 0, len(t_ref) - 1)
    pick = np.where(np.abs(t_ref[left] - t_query) <= np.abs(t_ref[right] - t_query), left, right)
    ok = np.abs(t_ref[pick] - t_query) <= max_dt
    out[ok] = pick[ok]
    return out


def tum_intrinsics(root: Path) -> tuple[float, float, float, float]:
    """``(fx, fy, cx, cy)`` from ``root/calibration.txt`` or the Freiburg camera in ``root``'s name."""
    calib = root / "calibration.txt"
    if calib.is_file():
        tab = read_table(calib, n_numeric=4)
        fx, fy, cx, cy = (float(v) for v in tab.values[0, :4])
        if fx <= 0 or fy <= 0:
            raise DataError("focal lengths must be positive (expected 'fx fy cx cy')", calib, int(tab.lines[0]))
        return fx, fy, cx, cy
    name = root.resolve().name.lower()
    for token, K in TUM_INTRINSICS.items():
        if token in name:
            return K
    raise DataError("unknown camera: add a calibration.txt with one line 'fx fy cx cy' (folder name names no "
                    f"TUM camera among {', '.join(TUM_INTRINSICS)})", root)


class TumRgbdSequence(Sequence):
    """A TUM RGB-D or ETH3D SLAM sequence folder (the one holding ``rgb.txt``).

    ``cameras`` is the single ``rgb`` camera (``T_bc`` = identity, zero distortion); images are delivered
    (H,W) uint8 grey, ``Frame.depth`` (H,W) float32 metres or None. ``ground_truth`` is read from
    ``groundtruth.txt`` when present.
    """

    format = "tum"

    def __init__(self, root: str | Path, options: TumRgbdOptions | None = None):
        root = Path(root)
        if not (root / "rgb.txt").is_file():
            raise DataError("not a TUM RGB-D folder (no rgb.txt)", root)
        self.root = root
        self.name = root.resolve().name or "tum"
        self.options = options or TumRgbdOptions()

        t_rgb, rgb_files = read_stamped_list(root / "rgb.txt")
        self.raw_camera_counts = {RGB_CAMERA: len(rgb_files)}
        if not rgb_files:
            raise DataError("no rgb image listed in rgb.txt exists", root / "rgb.txt")
        self._associate_depth(root / "depth.txt", t_rgb, rgb_files)
        self._load_ground_truth(root / "groundtruth.txt")
        self._setup_camera(root)

    # ---------------------------------------------------------------- loading
    def _associate_depth(self, depth_txt: Path, t_rgb: np.ndarray, rgb_files: list[Path]) -> None:
        opts = self.options
        if depth_txt.is_file():
            t_depth, depth_files = read_stamped_list(depth_txt)
        elif opts.require_depth:
            raise DataError("file not found (require_depth is set)", depth_txt)
        else:
            t_depth, depth_files = np.zeros(0), []
        match = associate_nearest(t_rgb, t_depth, opts.max_dt)
        unmatched = match < 0
        if not depth_files:
            log.info("%s: no depth images; frames are delivered without depth", depth_txt)
        elif unmatched.any():
            what = "dropped (require_depth)" if opts.require_depth else "delivered without depth"
            log.warning("%s: %d rgb frame(s) have no depth within %.3f s; %s",
                        depth_txt, int(unmatched.sum()), opts.max_dt, what)
        if opts.require_depth:
            keep = ~unmatched
            if not keep.any():
                raise DataError(f"no rgb frame has a depth image within {opts.max_dt} s", depth_txt)
            t_rgb, match = t_rgb[keep], match[keep]
            rgb_files = [f for f, k in zip(rgb_files, keep) if k]
        self.frame_times = t_rgb
        self._rgb_paths = rgb_files
        self._depth_paths = [depth_files[m] if m >= 0 else None for m in match]
        self.has_depth = any(p is not None for p in self._depth_paths)

    def _load_ground_truth(self, path: Path) -> None:
        if not path.is_file():
            return
        # imported here: trajectory_io imports this package's tables module, so a top-level import would cycle
        from ..trajectory_io import read_tum

        self.ground_truth = read_tum(path)

    def _setup_camera(self, root: Path) -> None:
        fx, fy, cx, cy = tum_intrinsics(root)
        first = _read_image(self._rgb_paths[0], cv2.IMREAD_GRAYSCALE)  # sets the source size
        h, w = first.shape[:2]
        self._src_size = (w, h)
        cam = PinholeCamera(RGB_CAMERA, w, h, fx, fy, cx, cy)
        if self.options.resolution is not None:
            rw, rh = (int(v) for v in self.options.resolution)
            cam = cam.scaled(rw, rh)
        self.cameras = [cam]

    # ---------------------------------------------------------------- frames
    def _read_depth(self, path: Path) -> np.ndarray:
        raw = _read_image(path, cv2.IMREAD_UNCHANGED)
        if raw.dtype != np.uint16 or raw.ndim != 2:
            raise DataError(f"depth image must be single-channel 16-bit, got {raw.dtype} {raw.shape}", path)
        if (raw.shape[1], raw.shape[0]) != self._src_size:
            raise DataError(f"depth is {raw.shape[1]}x{raw.shape[0]} but rgb images are "
                            f"{self._src_size[0]}x{self._src_size[1]}", path)
        depth = raw.astype(np.float32) / np.float32(self.options.depth_scale)
        cam = self.camera
        if depth.shape != (cam.height, cam.width):
            depth = cv2.resize(depth, (cam.width, cam.height), interpolation=cv2.INTER_NEAREST)
        return depth

    def frame(self, index: int) -> Frame:
        """Frame ``index``: ``images['rgb']`` (H,W) uint8 grey, depth (H,W) float32 metres (0 unknown) or None."""
        if not 0 <= index < len(self):
            raise IndexError(f"frame {index} out of range 0..{len(self) - 1}")
        cam = self.camera
        path = self._rgb_paths[index]
        img = _read_image(path, cv2.IMREAD_GRAYSCALE)
        if (img.shape[1], img.shape[0]) != self._src_size:
            raise DataError(f"image is {img.shape[1]}x{img.shape[0]}, the first image was "
                            f"{self._src_size[0]}x{self._src_size[1]}", path)
        if img.shape != (cam.height, cam.width):
            img = cv2.resize(img, (cam.width, cam.height), interpolation=cv2.INTER_AREA)
        depth = None
        if self._depth_paths[index] is not None:
            depth = self._read_depth(self._depth_paths[index])
        return Frame(index, float(self.frame_times[index]), {RGB_CAMERA: img}, depth)
