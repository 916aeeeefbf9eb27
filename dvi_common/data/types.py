"""Typed containers for sensor data: cameras, IMU, ground truth, frames.

All times are float64 seconds. All poses are 4x4 matrices, world-from-body ``T_wb`` unless named otherwise;
body is the IMU frame (DESIGN.md section 2).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass
class PinholeCamera:
    """A pinhole camera with optional radial-tangential distortion.

    Attributes:
        name: sensor name (``cam0``, ``cam1``, ``rgb``, ``image_left`` ...).
        width, height: image size in pixels.
        fx, fy, cx, cy: intrinsics in pixels.
        distortion: radial-tangential coefficients ``(k1, k2, p1, p2[, k3])``; all zero once undistorted.
        T_bc: (4,4) body-from-camera extrinsic.
    """

    name: str
    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    distortion: np.ndarray = field(default_factory=lambda: np.zeros(4))
    T_bc: np.ndarray = field(default_factory=lambda: np.eye(4))

    @property
    def K(self) -> np.ndarray:
        """(3,3) intrinsic matrix."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @property
    def intrinsics(self) -> np.ndarray:
        """(4,) ``[fx, fy, cx, cy]``."""
        return np.array([self.fx, self.fy, self.cx, self.cy])

    def scaled(self, width: int, height: int) -> "PinholeCamera":
        """The same camera after resizing its images to ``width x height`` (pixel-centre convention)."""
        sx, sy = width / self.width, height / self.height
        return PinholeCamera(
            self.name, width, height, self.fx * sx, self.fy * sy,
            (self.cx + 0.5) * sx - 0.5, (self.cy + 0.5) * sy - 0.5,
            self.distortion.copy(), self.T_bc.copy(),
        )


@dataclass
class ImuNoise:
    """Continuous-time IMU noise parameters (EuRoC ``sensor.yaml`` convention)."""

    gyro_noise_density: float  # rad / s / sqrt(Hz)
    gyro_random_walk: float  # rad / s^2 / sqrt(Hz)
    accel_noise_density: float  # m / s^2 / sqrt(Hz)
    accel_random_walk: float  # m / s^3 / sqrt(Hz)
    rate_hz: float = 200.0


EUROC_IMU_NOISE = ImuNoise(1.6968e-04, 1.9393e-05, 2.0e-3, 3.0e-3, 200.0)
"""The ADIS16448 parameters EuRoC publishes; the synthetic generator uses them too."""


@dataclass
class ImuData:
    """IMU samples in the body frame.

    Attributes:
        t: (N,) sample times.
        gyro: (N,3) angular velocity of body w.r.t. world, in body, rad/s.
        accel: (N,3) specific force in body, m/s^2 (reads +g upwards at rest).
        gaps: list of ``(t_before, t_after)`` where consecutive samples are further apart than expected.
    """

    t: np.ndarray
    gyro: np.ndarray
    accel: np.ndarray
    gaps: list[tuple[float, float]] = field(default_factory=list)

    def __len__(self) -> int:
        return len(self.t)

    def between(self, t0: float, t1: float) -> "ImuData":
        """Samples with ``t0 <= t <= t1`` (no interpolation)."""
        m = (self.t >= t0) & (self.t <= t1)
        return ImuData(self.t[m], self.gyro[m], self.accel[m],
                       [g for g in self.gaps if g[1] >= t0 and g[0] <= t1])


@dataclass
class Trajectory:
    """A timed sequence of poses ``T`` (N,4,4), world-from-body unless documented otherwise.

    ``velocity`` (N,3, world frame), ``gyro_bias`` and ``accel_bias`` (N,3) are filled where the source has
    them (EuRoC ground truth, our generator).
    """

    t: np.ndarray
    T: np.ndarray
    velocity: np.ndarray | None = None
    gyro_bias: np.ndarray | None = None
    accel_bias: np.ndarray | None = None

    def __len__(self) -> int:
        return len(self.t)

    @property
    def positions(self) -> np.ndarray:
        """(N,3) positions."""
        return self.T[:, :3, 3]

    def length(self) -> float:
        """Path length in metres."""
        return float(np.linalg.norm(np.diff(self.positions, axis=0), axis=1).sum())

    def transformed(self, T_left: np.ndarray | None = None, T_right: np.ndarray | None = None) -> "Trajectory":
        """New trajectory with poses ``T_left @ T @ T_right`` (e.g. ``T_right = T_bc`` gives camera poses)."""
        T = self.T
        if T_left is not None:
            T = T_left @ T
        if T_right is not None:
            T = T @ T_right
        return Trajectory(self.t.copy(), T)


@dataclass
class Frame:
    """One time step of the camera rig.

    Attributes:
        index: position in the sequence (0-based).
        t: timestamp.
        images: camera name -> (H,W) uint8 grey image (or (H,W,3) uint8 BGR for colour sources).
        depth: (H,W) float32 z-depth in metres for the first camera, 0 where unknown; ``None`` if absent.
    """

    index: int
    t: float
    images: dict[str, np.ndarray]
    depth: np.ndarray | None = None
