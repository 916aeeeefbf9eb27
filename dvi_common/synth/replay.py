"""Replay a recorded flight in a synthetic room: real trajectory and real IMU, rendered images.

A recording is an EuRoC ASL folder with ``imu0`` and ground truth (``state_groundtruth_estimate0``) but
possibly no images (``../shared/data/euroc_MH_03_imu_gt``). Its camera timestamps come from ``cam0`` or
``cam0_timestamps.txt``, its camera extrinsic from a ``cam0/sensor.yaml`` (the recording's own, or one of
the same rig passed explicitly). The room is sized to enclose the flight; frames are rendered at the
recorded camera times from the ground-truth pose interpolated there, and the recorded IMU log (its real
noise, biases and vibration) is written unchanged. So visual-inertial systems meet real dynamics (take-off,
aggressive turns) and a real IMU, with exact ground truth for the images.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation, Slerp

from ..data.euroc import EurocSequence, _T_BS, load_euroc_yaml
from ..data.types import ImuData, ImuNoise, Trajectory
from ..errors import DataError
from ..geometry import make_T

FLOOR_CLEARANCE_M = 0.25
"""Height of the flight's lowest body position above the synthetic floor (a MAV standing on the ground)."""
MIN_FLIGHT_RADIUS_M = 1.0  # a hovering recording still gets a room of ordinary size
IMU_MARGIN_S = 0.1  # IMU kept beyond the first and last frame, for preintegration up to the frame edges


class RecordedTrajectory:
    """Body poses interpolated from ground-truth samples: positions linearly, rotations by slerp.

    Args:
        gt: ``T_wb`` samples (world frame of the room) with increasing times.
    """

    def __init__(self, gt: Trajectory):
        if len(gt) < 2:
            raise DataError("a replayed flight needs at least two ground-truth poses")
        self.t = np.asarray(gt.t, dtype=np.float64)
        self.p = gt.T[:, :3, 3].copy()
        self._slerp = Slerp(self.t, Rotation.from_matrix(gt.T[:, :3, :3]))
        # world-frame velocity by central differences of the samples (one-sided at the ends)
        self._v = np.gradient(self.p, self.t, axis=0)

    def _check(self, t: np.ndarray) -> np.ndarray:
        t = np.atleast_1d(np.asarray(t, dtype=np.float64))
        if t.min() < self.t[0] - 1e-9 or t.max() > self.t[-1] + 1e-9:
            raise DataError(f"times {t.min():.3f}-{t.max():.3f} s outside the ground truth "
                            f"({self.t[0]:.3f}-{self.t[-1]:.3f} s)")
        return np.clip(t, self.t[0], self.t[-1])

    def position(self, t: np.ndarray, order: int = 0) -> np.ndarray:
        """(N,3) world position (order 0) or velocity (order 1) of the body at times ``t`` (s)."""
        t = self._check(t)
        src = {0: self.p, 1: self._v}.get(order)
        if src is None:
            raise ValueError("order must be 0 or 1 for a recorded trajectory")
        return np.stack([np.interp(t, self.t, src[:, k]) for k in range(3)], -1)

    def rotation(self, t: np.ndarray) -> np.ndarray:
        """(N,3,3) world-from-body rotations at times ``t``."""
        return self._slerp(self._check(t)).as_matrix()

    def pose(self, t: np.ndarray) -> np.ndarray:
        """(N,4,4) ``T_wb`` at times ``t``."""
        return make_T(self.rotation(t), self.position(t))


@dataclass
class Recording:
    """A recorded flight moved into the room's frame.

    Attributes:
        frame_times: (F,) camera times (s) inside the ground truth's span.
        trajectory: the body's ground truth in the room frame (``T_room_world @ T_wb``, a translation).
        imu: the recorded IMU from just before the first frame to just after the last.
        imu_noise: the recording's IMU noise densities (None if its yaml has none).
        T_bc: (4,4) body-from-camera of cam0.
        offset: (3,) recorded world position of the room frame's origin.
        flight_radius: horizontal radius (m) of the flight about the room centre; flight_z: (low, high) m.
    """

    frame_times: np.ndarray
    trajectory: RecordedTrajectory
    imu: ImuData
    imu_noise: ImuNoise | None
    T_bc: np.ndarray
    offset: np.ndarray
    flight_radius: float
    flight_z: tuple[float, float]


def _camera_extrinsic(root: Path, camera_yaml: str | Path | None) -> np.ndarray:
    path = Path(camera_yaml) if camera_yaml else root / "mav0" / "cam0" / "sensor.yaml"
    if not path.is_file():
        raise DataError(f"{root}: no cam0/sensor.yaml for the camera extrinsic; pass the camera yaml of the "
                        f"same rig (e.g. another sequence's mav0/cam0/sensor.yaml)")
    T_BS = _T_BS(load_euroc_yaml(path), path)
    imu_yaml = root / "mav0" / "imu0" / "sensor.yaml"
    T_B_imu = _T_BS(load_euroc_yaml(imu_yaml), imu_yaml) if imu_yaml.is_file() else np.eye(4)
    # the recorded ground truth and IMU are of the IMU frame: express the camera in it
    return np.linalg.inv(T_B_imu) @ T_BS


def load_recording(path: str | Path, camera_yaml: str | Path | None = None,
                   duration: float | None = None) -> Recording:
    """Read a recording for replay.

    Args:
        path: EuRoC ASL folder (the one holding ``mav0``) with imu0 and ground truth.
        camera_yaml: cam0 ``sensor.yaml`` of the same rig when the recording has none.
        duration: keep only this many seconds from the first frame with ground truth (None: all).
    """
    root = Path(path)
    seq = EurocSequence(root)
    gt = seq.ground_truth
    if gt is None:
        raise DataError(f"{root}: no ground truth (state_groundtruth_estimate0) to replay")
    t_frames = np.asarray(seq.frame_times, dtype=np.float64)
    t_frames = t_frames[(t_frames >= gt.t[0]) & (t_frames <= gt.t[-1])]
    if duration is not None:
        t_frames = t_frames[t_frames <= t_frames[0] + duration + 1e-9] if len(t_frames) else t_frames
    if len(t_frames) < 2:
        raise DataError(f"{root}: fewer than two camera times inside the ground truth's span")
    imu = seq.imu.between(t_frames[0] - IMU_MARGIN_S, t_frames[-1] + IMU_MARGIN_S)
    if len(imu) < 2 or imu.t[0] > t_frames[0] or imu.t[-1] < t_frames[-1]:
        raise DataError(f"{root}: the IMU log does not cover the frames {t_frames[0]:.3f}-{t_frames[-1]:.3f} s")
    keep = (gt.t >= t_frames[0] - IMU_MARGIN_S) & (gt.t <= t_frames[-1] + IMU_MARGIN_S)
    p = gt.T[keep, :3, 3]
    centre = 0.5 * (p[:, :2].min(0) + p[:, :2].max(0))
    offset = np.array([centre[0], centre[1], p[:, 2].min() - FLOOR_CLEARANCE_M])
    T_shift = make_T(np.eye(3), -offset)
    moved = Trajectory(gt.t[keep], T_shift @ gt.T[keep])
    q = moved.T[:, :3, 3]
    radius = max(float(np.hypot(q[:, 0], q[:, 1]).max()), MIN_FLIGHT_RADIUS_M)
    return Recording(t_frames, RecordedTrajectory(moved), imu, seq.imu_noise, _camera_extrinsic(root, camera_yaml),
                     offset, radius, (float(q[:, 2].min()), float(q[:, 2].max())))
