"""TartanAir reader (``image_left/``, optional ``image_right/`` and ``depth_left/``, ``pose_left.txt``).

TartanAir is synthetic: every sequence has the same pinhole camera (fx = fy = 320, cx = 320, cy = 240 at
640x480, no distortion), a rectified stereo pair with a 0.25 m baseline, and no IMU. Frames carry no
timestamps; frame ``i`` is at ``i / rate_hz``.

``pose_left.txt`` holds one ``tx ty tz qx qy qz qw`` line per frame: the left camera's pose in NED
convention (world and camera both x forward, y right, z down). We convert to our convention (camera optical
frame x right, y down, z forward; world = the NED world with the same axis permutation applied), so that
``T_ours = P4 @ T_ned @ P4^T``. The body frame is the left camera. ``pose_right.txt`` is not read: the rig is
rigid, so the right camera's pose is always the left pose times the fixed baseline transform.
"""

from __future__ import annotations

import logging
import re
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from ..errors import DataError
from ..geometry import T_from_pos_quat, make_T
from .sequence import Sequence
from .tables import read_table
from .types import Frame, PinholeCamera, Trajectory

log = logging.getLogger(__name__)

TARTANAIR_WIDTH, TARTANAIR_HEIGHT = 640, 480
TARTANAIR_FX = TARTANAIR_FY = 320.0
TARTANAIR_CX, TARTANAIR_CY = 320.0, 240.0
TARTANAIR_BASELINE_M = 0.25
TARTANAIR_DEFAULT_RATE_HZ = 10.0

LEFT_CAMERA, RIGHT_CAMERA = "image_left", "image_right"

P_NED_TO_OPTICAL = np.array([[0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [1.0, 0.0, 0.0]])
"""(3,3) maps NED axes (x fwd, y right, z down) to optical axes (x right, y down, z fwd): ``p_opt = P p_ned``."""

_QUAT_NORM_TOLERANCE = 1e-2  # a quaternion further than this from unit length is a corrupt row, not rounding
_INDEX_RE = re.compile(r"^(\d+)_")  # 000123_left.png -> 123


@dataclass
class TartanAirOptions:
    """How to deliver a TartanAir sequence.

    Attributes:
        stereo: deliver ``image_left`` and ``image_right`` if ``image_right/`` exists; else the left only.
        resolution: ``(width, height)`` to resize to (intrinsics scaled, depth resized nearest), or None.
        rate_hz: frame rate used to make timestamps (TartanAir has none); frame ``i`` is at ``i / rate_hz``.
    """

    stereo: bool = True
    resolution: tuple[int, int] | None = None
    rate_hz: float = TARTANAIR_DEFAULT_RATE_HZ


def ned_to_optical(T_ned: np.ndarray) -> np.ndarray:
    """Re-express pose(s) ``T_ned`` (...,4,4), NED world-from-NED camera, as optical world-from-optical camera.

    Both frames get the same axis permutation, so ``T = P4 @ T_ned @ P4^T``; the rotation stays proper.
    """
    P4 = make_T(P_NED_TO_OPTICAL, np.zeros(3))
    return P4 @ np.asarray(T_ned, dtype=np.float64) @ P4.T


def _indexed_files(folder: Path, suffix: str) -> dict[int, Path]:
    """Frame index -> file for ``folder/NNNNNN_*suffix``; a file without a leading index is an error."""
    out: dict[int, Path] = {}
    for p in sorted(folder.glob(f"*{suffix}")):
        m = _INDEX_RE.match(p.name)
        if m is None:
            raise DataError(f"cannot read a frame index from the file name (expected NNNNNN_...{suffix})", p)
        out[int(m.group(1))] = p
    return out


def _read_grey(path: Path) -> np.ndarray:
    img = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    if img is None:
        raise DataError("cannot read or decode image (missing, truncated or corrupt)", path)
    return img


class TartanAirSequence(Sequence):
    """A TartanAir sequence folder (the one holding ``image_left/`` and ``pose_left.txt``).

    ``cameras`` are ``image_left`` (``T_bc`` = identity) and, for stereo, ``image_right`` (``T_bc``
    translation ``+0.25 m`` along x). ``ground_truth`` is the left-camera (= body) trajectory in the optical
    world frame. ``Frame.depth`` is the left depth (float32 metres) when ``depth_left/`` has it, else None.
    """

    format = "tartanair"

    def __init__(self, root: str | Path, options: TartanAirOptions | None = None):
        root = Path(root)
        self.root = root
        self.name = root.resolve().name or "tartanair"
        self.options = options or TartanAirOptions()
        if self.options.rate_hz <= 0:
            raise ValueError(f"rate_hz must be positive, got {self.options.rate_hz}")
        left_dir = root / LEFT_CAMERA
        if not left_dir.is_dir():
            raise DataError("not a TartanAir folder (no image_left/)", root)

        left = _indexed_files(left_dir, ".png")
        if not left:
            raise DataError("no PNG images", left_dir)
        indices = sorted(left)
        # pose line i belongs to frame i, so the images must be exactly frames 0..N-1
        if indices != list(range(len(indices))):
            first_bad = next(i for k, i in enumerate(indices) if i != k)
            raise DataError(f"image_left/ must hold frames 0..{len(indices) - 1} without gaps", left[first_bad])
        self.raw_camera_counts = {LEFT_CAMERA: len(indices)}

        self._load_ground_truth(root / "pose_left.txt", len(indices))
        self._paths: dict[str, list[Path]] = {LEFT_CAMERA: [left[i] for i in indices]}
        self._setup_stereo(root / RIGHT_CAMERA, indices)
        self._load_depth(root / "depth_left")
        self._setup_cameras()

    # ---------------------------------------------------------------- loading
    def _load_ground_truth(self, path: Path, n_images: int) -> None:
        tab = read_table(path, n_numeric=7)  # missing file / NaN / short rows -> DataError with the line
        v = tab.values
        if len(v) != n_images:
            raise DataError(f"{len(v)} poses for {n_images} images in image_left/ (need one pose per image)", path)
        norms = np.linalg.norm(v[:, 3:7], axis=1)
        bad = np.nonzero(np.abs(norms - 1.0) > _QUAT_NORM_TOLERANCE)[0]
        if len(bad):
            raise DataError(f"quaternion norm {norms[bad[0]]:.4f} is not 1", path, int(tab.lines[bad[0]]))
        T_ned = T_from_pos_quat(v[:, 0:3], v[:, 3:7] / norms[:, None])
        t = np.arange(n_images) / self.options.rate_hz
        self.ground_truth = Trajectory(t, ned_to_optical(T_ned))

    def _setup_stereo(self, right_dir: Path, indices: list[int]) -> None:
        self._stereo = self.options.stereo and right_dir.is_dir()
        kept = np.asarray(indices)
        if self._stereo:
            right = _indexed_files(right_dir, ".png")
            self.raw_camera_counts[RIGHT_CAMERA] = len(right)
            has_pair = np.array([i in right for i in indices], dtype=bool)
            if not has_pair.any():
                raise DataError("no right image matches a left image index", right_dir)
            if not has_pair.all():
                log.warning("%s: %d left image(s) have no right partner; those frames are dropped",
                            right_dir, int((~has_pair).sum()))
            kept = kept[has_pair]
            self._paths = {LEFT_CAMERA: [self._paths[LEFT_CAMERA][i] for i in kept],
                           RIGHT_CAMERA: [right[i] for i in kept]}
        self._frame_index = kept  # TartanAir frame number of each delivered frame
        self.frame_times = kept / self.options.rate_hz

    def _load_depth(self, depth_dir: Path) -> None:
        self._depth_paths: list[Path | None] | None = None
        if not depth_dir.is_dir():
            return
        depth = _indexed_files(depth_dir, ".npy")
        self._depth_paths = [depth.get(int(i)) for i in self._frame_index]
        self.has_depth = any(p is not None for p in self._depth_paths)

    def _setup_cameras(self) -> None:
        # the fixed intrinsics are only right for 640x480 sources; check one image now rather than mid-run
        first = _read_grey(self._paths[LEFT_CAMERA][0])
        self._check_size(first, self._paths[LEFT_CAMERA][0])
        left = PinholeCamera(LEFT_CAMERA, TARTANAIR_WIDTH, TARTANAIR_HEIGHT, TARTANAIR_FX, TARTANAIR_FY,
                             TARTANAIR_CX, TARTANAIR_CY)
        cams = [left]
        if self._stereo:
            T_bc_right = make_T(np.eye(3), np.array([TARTANAIR_BASELINE_M, 0.0, 0.0]))
            cams.append(PinholeCamera(RIGHT_CAMERA, TARTANAIR_WIDTH, TARTANAIR_HEIGHT, TARTANAIR_FX,
                                      TARTANAIR_FY, TARTANAIR_CX, TARTANAIR_CY, T_bc=T_bc_right))
        if self.options.resolution is not None:
            w, h = (int(v) for v in self.options.resolution)
            cams = [c.scaled(w, h) for c in cams]
        self.cameras = cams

    @staticmethod
    def _check_size(arr: np.ndarray, path: Path) -> None:
        if arr.shape[:2] != (TARTANAIR_HEIGHT, TARTANAIR_WIDTH):
            raise DataError(f"expected {TARTANAIR_WIDTH}x{TARTANAIR_HEIGHT} (TartanAir's fixed calibration), "
                            f"got {arr.shape[1]}x{arr.shape[0]}", path)

    # ---------------------------------------------------------------- frames
    def _read_depth(self, path: Path) -> np.ndarray:
        try:
            d = np.load(path, allow_pickle=False)
        except (OSError, ValueError, EOFError) as exc:
            raise DataError(f"cannot read depth array: {exc}", path) from None
        if d.ndim != 2 or not np.issubdtype(d.dtype, np.floating):
            raise DataError(f"depth must be a 2-D float array, got {d.dtype} with shape {d.shape}", path)
        self._check_size(d, path)
        d = d.astype(np.float32)
        d[~np.isfinite(d)] = 0.0  # Frame.depth uses 0 for unknown
        cam = self.camera
        if d.shape != (cam.height, cam.width):
            d = cv2.resize(d, (cam.width, cam.height), interpolation=cv2.INTER_NEAREST)
        return d

    def frame(self, index: int) -> Frame:
        """Rig frame ``index``: (H,W) uint8 grey image per camera, left depth (H,W) float32 metres or None."""
        if not 0 <= index < len(self):
            raise IndexError(f"frame {index} out of range 0..{len(self) - 1}")
        images = {}
        for cam in self.cameras:
            path = self._paths[cam.name][index]
            img = _read_grey(path)
            self._check_size(img, path)
            if img.shape != (cam.height, cam.width):
                img = cv2.resize(img, (cam.width, cam.height), interpolation=cv2.INTER_AREA)
            images[cam.name] = img
        depth = None
        if self._depth_paths is not None and self._depth_paths[index] is not None:
            depth = self._read_depth(self._depth_paths[index])
        return Frame(index, float(self.frame_times[index]), images, depth)
