"""Trajectory files in TUM format: ``t tx ty tz qx qy qz qw`` per line, seconds and metres; and the keyframe
states file beside them: ``t vx vy vz bgx bgy bgz bax bay baz`` (world-frame velocity m/s, gyro bias rad/s,
accelerometer bias m/s^2, both in the IMU frame), comma-separated, where a visual-inertial run has them."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .data.tables import check_increasing, read_table
from .data.types import Trajectory
from .errors import DataError
from .geometry import T_from_pos_quat, pos_quat_from_T


def read_tum(path: str | Path) -> Trajectory:
    """Read a TUM trajectory. Duplicate stamps are dropped (logged); unordered stamps raise DataError."""
    tab = read_table(path, n_numeric=8)
    v = tab.values
    keep = check_increasing(v[:, 0], tab.path, tab.lines)
    v = v[keep]
    norms = np.linalg.norm(v[:, 4:8], axis=1)
    bad = np.nonzero(np.abs(norms - 1.0) > 1e-2)[0]
    if len(bad):
        raise DataError(f"quaternion norm {norms[bad[0]]:.4f} is not 1", tab.path, int(tab.lines[keep][bad[0]]))
    return Trajectory(v[:, 0].copy(), T_from_pos_quat(v[:, 1:4], v[:, 4:8] / norms[:, None]))


def format_tum_line(t: float, T: np.ndarray) -> str:
    """One TUM line for pose ``T`` (4,4) at time ``t``."""
    p, q = pos_quat_from_T(T[None])
    vals = " ".join(f"{x:.9f}" for x in np.concatenate([p[0], q[0]]))
    return f"{t:.9f} {vals}\n"


def write_tum(path: str | Path, traj: Trajectory) -> None:
    """Write ``traj`` as a TUM file (overwrites)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "w") as fh:
        fh.write("# timestamp tx ty tz qx qy qz qw\n")
        for t, T in zip(traj.t, traj.T):
            fh.write(format_tum_line(float(t), T))


STATES_FILE = "keyframe_states.csv"  # beside keyframes.tum: each keyframe's velocity and IMU biases
_STATES_HEADER = ("# timestamp [s], v_x [m s^-1], v_y, v_z (world), b_w_x [rad s^-1], b_w_y, b_w_z, "
                  "b_a_x [m s^-2], b_a_y, b_a_z (IMU frame)\n")


def has_states(traj: Trajectory) -> bool:
    """Whether ``traj`` carries velocities and both biases (a visual-inertial estimate)."""
    return traj.velocity is not None and traj.gyro_bias is not None and traj.accel_bias is not None


def write_states(path: str | Path, traj: Trajectory) -> None:
    """Write the velocities and biases of ``traj`` (overwrites); ValueError when it has none."""
    if not has_states(traj):
        raise ValueError("the trajectory has no velocities and biases to write")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    rows = np.column_stack([traj.t, traj.velocity, traj.gyro_bias, traj.accel_bias])
    with open(path, "w") as fh:
        fh.write(_STATES_HEADER)
        for r in rows:
            fh.write(",".join(f"{x:.9f}" for x in r) + "\n")


def read_states(path: str | Path) -> Trajectory:
    """Read a keyframe states file as a Trajectory whose poses are identity (only ``t``, velocity and
    biases carry data). Unordered stamps or a NaN raise DataError; duplicate stamps are dropped (logged)."""
    tab = read_table(path, n_numeric=10, sep=",")
    v = tab.values
    v = v[check_increasing(v[:, 0], tab.path, tab.lines)]
    return Trajectory(v[:, 0].copy(), np.repeat(np.eye(4)[None], len(v), axis=0), v[:, 1:4].copy(),
                      v[:, 4:7].copy(), v[:, 7:10].copy())


def write_keyframes(out: str | Path, traj: Trajectory, name: str = "keyframes.tum") -> None:
    """Write ``traj`` as ``out/name`` (TUM) and, when it carries them, its velocities and biases as
    ``out/STATES_FILE``."""
    write_tum(Path(out) / name, traj)
    if has_states(traj):
        write_states(Path(out) / STATES_FILE, traj)


class TumWriter:
    """Append poses to a TUM file as they are estimated, flushing each line (a crash loses at most the
    pose being written; every complete line on disk is valid)."""

    def __init__(self, path: str | Path):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._fh = open(self.path, "w")
        self._fh.write("# timestamp tx ty tz qx qy qz qw\n")
        self._fh.flush()
        self.count = 0
        self._frames: set[int] = set()

    def write(self, t: float, T: np.ndarray) -> None:
        """Append pose ``T`` (4,4) at time ``t``."""
        self._fh.write(format_tum_line(t, T))
        self._fh.flush()
        self.count += 1

    def write_estimates(self, estimates) -> None:
        """Append online estimates (objects with ``frame_index``, ``t``, ``T_wb``; None skipped), each frame
        once: the first estimate of a frame is the online one, later re-estimates are not written."""
        for e in estimates:
            if e is not None and e.frame_index not in self._frames:
                self.write(e.t, e.T_wb)
                self._frames.add(e.frame_index)

    def close(self) -> None:
        if not self._fh.closed:
            self._fh.close()

    def __enter__(self) -> "TumWriter":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
