"""The one interface every dataset reader implements.

A :class:`Sequence` gives time-ordered rig frames (mono or stereo, optional depth) with random access (for
training clips) and iteration (for the pipeline), the IMU stream, calibration, and optional ground truth.
Readers load the small tables (timestamps, IMU, ground truth) eagerly and the images lazily.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Iterator

import numpy as np

from .types import Frame, ImuData, ImuNoise, PinholeCamera, Trajectory


class Sequence(ABC):
    """A recorded or generated sensor sequence.

    Attributes:
        name: human-readable name (usually the folder name).
        format: reader name (``euroc``, ``tartanair``, ``tum``).
        cameras: the rig's cameras as delivered by :meth:`frame` (after any undistortion / resizing).
        frame_times: (F,) timestamps of the rig frames, strictly increasing.
        imu: IMU samples or ``None``.
        imu_noise: IMU noise parameters or ``None``.
        ground_truth: world-from-body trajectory or ``None``.
        raw_camera_counts: camera name -> number of images present in the source (before stereo pairing).
    """

    name: str
    format: str
    cameras: list[PinholeCamera]
    frame_times: np.ndarray
    imu: ImuData | None = None
    imu_noise: ImuNoise | None = None
    ground_truth: Trajectory | None = None
    raw_camera_counts: dict[str, int]
    has_depth: bool = False

    def __len__(self) -> int:
        return len(self.frame_times)

    @abstractmethod
    def frame(self, index: int) -> Frame:
        """Load rig frame ``index`` (images decoded, undistorted, resized). Raises DataError if unreadable."""

    def frames(self, start: int = 0, stop: int | None = None) -> Iterator[Frame]:
        """Iterate frames ``start .. stop-1`` in time order."""
        stop = len(self) if stop is None else min(stop, len(self))
        for i in range(start, stop):
            yield self.frame(i)

    @property
    def camera(self) -> PinholeCamera:
        """The first (reference) camera."""
        return self.cameras[0]

    @property
    def is_stereo(self) -> bool:
        return len(self.cameras) >= 2

    def duration(self) -> float:
        """Seconds spanned by the rig frames (by the IMU when there are no frames)."""
        t = self.frame_times
        if len(t) < 2 and self.imu is not None:
            t = self.imu.t
        return float(t[-1] - t[0]) if len(t) >= 2 else 0.0

    def info(self) -> dict:
        """Summary used by ``dvi-slam info --json``."""
        cam = self.cameras[0] if self.cameras else None
        return {
            "name": self.name,
            "format": self.format,
            "cameras": dict(self.raw_camera_counts),
            "rig_frames": len(self),
            "imu_samples": 0 if self.imu is None else len(self.imu),
            "imu_gaps": 0 if self.imu is None else len(self.imu.gaps),
            "duration_s": round(self.duration(), 6),
            "imu_duration_s": 0.0 if self.imu is None or len(self.imu) < 2
            else round(float(self.imu.t[-1] - self.imu.t[0]), 6),
            "has_ground_truth": self.ground_truth is not None,
            "has_depth": self.has_depth,
            "resolution": None if cam is None else [cam.width, cam.height],
            "intrinsics": None if cam is None else [round(float(v), 6) for v in cam.intrinsics],
            "stereo": self.is_stereo,
        }
