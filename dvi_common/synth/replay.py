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

from ..data.euroc import EurocOptions, EurocSequence, read_image_table, read_T_BS
from ..data.types import ImuData, ImuNoise, Trajectory
from ..errors import DataError
from ..geometry import PoseInterpolator, make_T

FLOOR_CLEARANCE_M = 0.25
"""Height of the flight's lowest body position above the synthetic floor (a MAV standing on the ground)."""
MIN_FLIGHT_RADIUS_M = 1.0  # a hovering recording still gets a room of ordinary size
MARGIN_S = 0.1  # IMU and ground truth kept beyond the first and last frame (preintegration to the edges)
MAX_GT_GAP_S = 0.05
"""Longest ground-truth gap the frames may fall into: interpolating across more would invent motion that
the recorded IMU contradicts (EuRoC's ground truth is at 200 Hz)."""


class RecordedTrajectory:
    """Body poses interpolated from ground-truth samples: positions linearly, rotations by slerp.

    Only poses: the replay writes the recorded IMU, so no derivatives are needed (and a recorded ground
    truth's finite differences are noisy).

    Args:
        gt: ``T_wb`` samples (world frame of the room) with increasing times (absolute s).
    """

    def __init__(self, gt: Trajectory):
        if len(gt) < 2:
            raise DataError("a replayed flight needs at least two ground-truth poses")
        self._interp = PoseInterpolator(gt.t, gt.T)
        self.t, self.p = self._interp.t, self._interp.p

    def _check(self, t: np.ndarray) -> np.ndarray:
        t = np.atleast_1d(np.asarray(t, dtype=np.float64))
        if t.min() < self.t[0] or t.max() > self.t[-1]:
            raise DataError(f"times {t.min():.3f}-{t.max():.3f} s outside the ground truth "
                            f"({self.t[0]:.3f}-{self.t[-1]:.3f} s)")
        return t

    def position(self, t: np.ndarray) -> np.ndarray:
        """(N,3) world position of the body at times ``t`` (s)."""
        return self.pose(t)[:, :3, 3]

    def rotation(self, t: np.ndarray) -> np.ndarray:
        """(N,3,3) world-from-body rotations at times ``t``."""
        return self.pose(t)[:, :3, :3]

    def pose(self, t: np.ndarray) -> np.ndarray:
        """(N,4,4) ``T_wb`` at times ``t``."""
        return self._interp(self._check(t))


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


def _camera_extrinsic(root: Path, seq: EurocSequence, camera_yaml: str | Path | None) -> np.ndarray:
    """(4,4) IMU-from-camera of cam0 (the recorded ground truth and IMU are of the IMU frame)."""
    if camera_yaml:
        path = Path(camera_yaml)
        if not path.is_file():
            raise DataError(f"camera yaml {path} not found")
    else:
        path = seq.root / "cam0" / "sensor.yaml"
        if not path.is_file():
            raise DataError(f"{root}: no cam0/sensor.yaml for the camera extrinsic; pass the camera yaml of "
                            f"the same rig (e.g. another sequence's mav0/cam0/sensor.yaml)")
    return np.linalg.inv(seq.T_B_imu) @ read_T_BS(path)


def _camera_times(root: Path, seq: EurocSequence) -> np.ndarray:
    """(F,) cam0 times (s): from ``cam0/data.csv`` whether or not its images exist (a replay renders its
    own), else the reader's (``cam0_timestamps.txt``)."""
    csv = seq.root / "cam0" / "data.csv"
    if csv.is_file():
        t = read_image_table(csv)[0]
    else:
        t = np.asarray(seq.frame_times, dtype=np.float64)
    if len(t) == 0:
        raise DataError(f"{root}: no camera timestamps (mav0/cam0/data.csv or mav0/cam0_timestamps.txt)")
    return t


def load_recording(path: str | Path, camera_yaml: str | Path | None = None,
                   duration: float | None = None) -> Recording:
    """Read a recording for replay.

    Args:
        path: EuRoC ASL folder (the one holding ``mav0``) with imu0 and ground truth.
        camera_yaml: cam0 ``sensor.yaml`` of the same rig when the recording has none.
        duration: keep only this many seconds from the first frame with ground truth (None: all).
    """
    root = Path(path)
    if duration is not None and not (np.isfinite(duration) and duration > 0):
        raise DataError(f"replay duration must be a positive number of seconds, not {duration}")
    seq = EurocSequence(root, EurocOptions(stereo=False))
    gt = seq.ground_truth
    if gt is None:
        raise DataError(f"{root}: no ground truth (state_groundtruth_estimate0) to replay")
    if seq.imu is None or len(seq.imu) < 2:
        raise DataError(f"{root}: no imu0/data.csv to replay")
    t_all = _camera_times(root, seq)
    t_frames = t_all[(t_all >= gt.t[0]) & (t_all <= gt.t[-1])]
    if len(t_frames) < 2:
        raise DataError(f"{root}: the camera times ({t_all[0]:.3f}-{t_all[-1]:.3f} s) and the ground truth "
                        f"({gt.t[0]:.3f}-{gt.t[-1]:.3f} s) share fewer than two frames")
    if duration is not None:
        t_frames = t_frames[t_frames - t_frames[0] <= duration]  # relative times: exact at 1e9 s epochs
        if len(t_frames) < 2:
            raise DataError(f"replay duration {duration} s holds fewer than two frames")
    imu = seq.imu.between(t_frames[0] - MARGIN_S, t_frames[-1] + MARGIN_S)
    if len(imu) < 2 or imu.t[0] > t_frames[0] or imu.t[-1] < t_frames[-1]:
        raise DataError(f"{root}: the IMU log does not cover the frames {t_frames[0]:.3f}-{t_frames[-1]:.3f} s")
    keep = (gt.t >= t_frames[0] - MARGIN_S) & (gt.t <= t_frames[-1] + MARGIN_S)
    gaps = np.diff(gt.t[keep])
    if len(gaps) and gaps.max() > MAX_GT_GAP_S:
        k = int(np.argmax(gaps))
        raise DataError(f"{root}: the ground truth has a {gaps[k]:.3f} s gap at {gt.t[keep][k]:.3f} s, inside the "
                        f"frames (at most {MAX_GT_GAP_S} s is interpolated); replay a --duration before it")
    p = gt.T[keep, :3, 3]
    centre = 0.5 * (p[:, :2].min(0) + p[:, :2].max(0))
    offset = np.array([centre[0], centre[1], p[:, 2].min() - FLOOR_CLEARANCE_M])
    T_shift = make_T(np.eye(3), -offset)
    moved = Trajectory(gt.t[keep], T_shift @ gt.T[keep])
    q = moved.T[:, :3, 3]
    radius = max(float(np.hypot(q[:, 0], q[:, 1]).max()), MIN_FLIGHT_RADIUS_M)
    return Recording(t_frames, RecordedTrajectory(moved), imu, seq.imu_noise,
                     _camera_extrinsic(root, seq, camera_yaml), offset, radius,
                     (float(q[:, 2].min()), float(q[:, 2].max())))
