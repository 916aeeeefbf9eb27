"""Trajectory evaluation (ATE / RPE) against ground truth, built on the ``evo`` library.

Both trajectories are world-from-body ``T_wb`` (N,4,4) in their own world frames; :func:`evaluate`
associates them by timestamp, aligns the estimate's world frame onto the ground truth's world frame and
compares the aligned poses. Plotting lives in :mod:`dvi_common.plotting`.

Metrics (all via :mod:`evo.core.metrics`):

- ATE: APE translation part, ``|p_est_aligned(t) - p_gt(t)|`` in metres.
- RPE: relative pose error over pose pairs ``rpe_delta`` apart; translation in metres, rotation angle in
  degrees. Pairs are chosen on the ground truth (``pairs_from_reference``) so "metres travelled" means
  metres the body really travelled, whatever the estimate's scale.
- Heading (yaw) error: the angle of the aligned estimate's world-frame rotation error ``R_est R_gt^T`` about
  the ground truth's world z axis (swing-twist decomposition), in degrees. A VIO's yaw is unobservable, so
  its drift shows here first; the tilt is held by gravity. It is the heading for ground truth whose world z
  is vertical (EuRoC, TartanAir, ours). The SE(3) / Sim(3) alignment takes its heading from the positions, which
  fix it only to about ATE / (their horizontal spread) rad: where the spread is below
  :data:`HEADING_MIN_SPREAD_RATIO` times the ATE (a body at rest), the heading error is undefined (NaN, ``None``
  in :meth:`EvalResult.to_dict`) rather than a number set by the alignment's noise.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, fields
from pathlib import Path

import numpy as np
from evo.core import filters, geometry, metrics, sync
from evo.core.trajectory import PoseTrajectory3D
from evo.core.units import Unit

from .data.types import Trajectory
from .errors import DataError
from .trajectory_io import read_tum

ALIGN_MODES = ("se3", "sim3", "origin", "none")
"""``se3``: Umeyama without scale; ``sim3``: Umeyama with scale; ``origin``: first est pose onto first gt
pose; ``none``: compare in the frames as given."""

RPE_UNITS = {"m": Unit.meters, "f": Unit.frames}
"""``rpe_unit`` strings: ``m`` = metres travelled (along the ground truth), ``f`` = frames (matched poses)."""

MIN_MATCHED_POSES = 3
"""Fewest associated poses an evaluation accepts (Umeyama needs 3 non-collinear points)."""

HEADING_MIN_SPREAD_RATIO = 3.0
"""Horizontal RMS spread of the ground-truth positions, in ATEs, below which an aligned heading is not reported.
A systematic position error can turn the alignment's heading by up to about 1 / ratio rad (here 19 deg), random
error by far less; a bad run in a small room stays reported, a body at rest does not (the standing EuRoC excerpt
reads 0.3)."""

FALLBACK_RPE_DELTA_FRAMES = 1
"""RPE delta used when the requested one yields no pose pair (trajectory too short)."""


@dataclass
class EvalResult:
    """Errors of an estimated trajectory against ground truth.

    Attributes:
        ate_rmse, ate_mean, ate_median, ate_max: ATE statistics (metres) over the matched poses.
        rpe_trans_rmse: RMSE of the RPE translation part (metres) over pose pairs ``rpe_delta`` apart.
        rpe_rot_rmse_deg: RMSE of the RPE rotation angle (degrees) over the same pairs.
        yaw_rmse_deg, yaw_max_deg: RMS and largest magnitude of the heading error (degrees; module
            docstring) over the matched poses; NaN where the alignment leaves the heading undetermined.
        n_matched: number of associated (est, gt) pose pairs.
        n_est, n_gt: number of poses in the inputs.
        align: the alignment mode used (one of :data:`ALIGN_MODES`).
        scale: scale applied to the estimate by the alignment (1.0 unless ``sim3``).
        rpe_delta, rpe_unit: the RPE delta actually used (after any fallback) and its unit (``m`` / ``f``).
        rpe_fallback: True when the requested delta gave no pose pair and ``1`` frame was used instead.
        est_aligned: (n_matched) matched estimate after alignment, in the ground-truth world frame.
        gt_matched: (n_matched) ground-truth poses matched to ``est_aligned``, same order.
    """

    ate_rmse: float
    ate_mean: float
    ate_median: float
    ate_max: float
    rpe_trans_rmse: float
    rpe_rot_rmse_deg: float
    n_matched: int
    n_est: int
    n_gt: int
    align: str
    scale: float
    rpe_delta: float
    rpe_unit: str
    rpe_fallback: bool = False
    yaw_rmse_deg: float = float("nan")
    yaw_max_deg: float = float("nan")
    est_aligned: Trajectory | None = field(default=None, repr=False)
    gt_matched: Trajectory | None = field(default=None, repr=False)

    _NOT_IN_DICT = ("est_aligned", "gt_matched")

    def to_dict(self) -> dict:
        """JSON-safe summary (Python floats / ints / strs / bools, ``None`` for an undefined (NaN) float); the
        trajectories are left out."""
        out = {}
        for f in fields(self):
            if f.name in self._NOT_IN_DICT:
                continue
            v = getattr(self, f.name)
            if isinstance(v, (bool, np.bool_)):
                out[f.name] = bool(v)
            elif isinstance(v, (int, np.integer)):
                out[f.name] = int(v)
            elif isinstance(v, (float, np.floating)):
                out[f.name] = float(v) if math.isfinite(v) else None
            else:
                out[f.name] = str(v)
        return out

    def ate_errors(self) -> np.ndarray:
        """(n_matched,) per-pose ATE (metres), ordered like ``gt_matched.t``."""
        if self.est_aligned is None or self.gt_matched is None:
            raise ValueError("EvalResult has no trajectories to compute per-pose errors from")
        return np.linalg.norm(self.est_aligned.positions - self.gt_matched.positions, axis=1)


def to_evo(traj: Trajectory, name: str | None = None) -> PoseTrajectory3D:
    """Convert ``traj`` (t (N,), T (N,4,4)) to an evo trajectory (poses copied, so evo may mutate them)."""
    if len(traj) == 0:
        raise DataError(f"cannot convert an empty trajectory ({name or 'unnamed'}) to evo")
    return PoseTrajectory3D(
        timestamps=np.asarray(traj.t, dtype=np.float64).copy(),
        poses_se3=[np.array(T, dtype=np.float64) for T in traj.T],
        name=name,
    )


def from_evo(traj: PoseTrajectory3D) -> Trajectory:
    """Convert an evo trajectory back to a :class:`Trajectory` (t (N,), T (N,4,4); no velocity / biases)."""
    return Trajectory(np.asarray(traj.timestamps, dtype=np.float64).copy(),
                      np.stack([np.array(T, dtype=np.float64) for T in traj.poses_se3]))


def _time_range(traj: Trajectory) -> str:
    if len(traj) == 0:
        return "empty"
    return f"{len(traj)} poses, t = [{traj.t[0]:.6f}, {traj.t[-1]:.6f}] s"


def _too_few_matches(n: int, est: Trajectory, gt: Trajectory, max_diff: float) -> DataError:
    return DataError(
        f"only {n} pose(s) matched by timestamp (need at least {MIN_MATCHED_POSES}, "
        f"max time difference {max_diff} s): estimate has {_time_range(est)}; "
        f"ground truth has {_time_range(gt)}"
    )


def _associate(est: Trajectory, gt: Trajectory, max_diff: float) -> tuple[PoseTrajectory3D, PoseTrajectory3D]:
    """Matched copies ``(gt_sync, est_sync)`` with equal length, nearest stamps within ``max_diff``."""
    if len(est) == 0 or len(gt) == 0:
        raise _too_few_matches(0, est, gt, max_diff)
    try:
        gt_sync, est_sync = sync.associate_trajectories(
            to_evo(gt, "ground truth"), to_evo(est, "estimate"), max_diff=max_diff)
    except sync.SyncException:
        raise _too_few_matches(0, est, gt, max_diff) from None
    if est_sync.num_poses < MIN_MATCHED_POSES:
        raise _too_few_matches(est_sync.num_poses, est, gt, max_diff)
    return gt_sync, est_sync


def _align(est_sync: PoseTrajectory3D, gt_sync: PoseTrajectory3D, align: str) -> float:
    """Align ``est_sync`` onto ``gt_sync`` in place; returns the scale applied."""
    if align == "none":
        return 1.0
    if align == "origin":
        est_sync.align_origin(gt_sync)
        return 1.0
    try:
        _, _, s = est_sync.align(gt_sync, correct_scale=(align == "sim3"))
    except geometry.GeometryException as exc:
        raise DataError(
            f"cannot {align}-align the estimate ({exc}); the matched positions are degenerate "
            "(e.g. all equal or collinear). Try align='origin' or 'none'") from None
    return float(s)


def _rpe_rmse(gt_sync: PoseTrajectory3D, est_sync: PoseTrajectory3D,
              relation: metrics.PoseRelation, delta: float, unit: Unit) -> float:
    rpe = metrics.RPE(relation, delta=delta, delta_unit=unit, pairs_from_reference=True)
    rpe.process_data((gt_sync, est_sync))
    return float(rpe.get_statistic(metrics.StatisticsType.rmse))


def _rpe(gt_sync: PoseTrajectory3D, est_sync: PoseTrajectory3D,
         delta: float, unit_name: str) -> tuple[float, float, float, str, bool]:
    """``(trans_rmse_m, rot_rmse_deg, delta_used, unit_used, fell_back)``."""
    unit = RPE_UNITS[unit_name]
    too_short = unit is Unit.meters and gt_sync.path_length < delta
    if not too_short:
        try:
            trans = _rpe_rmse(gt_sync, est_sync, metrics.PoseRelation.translation_part, delta, unit)
            rot = _rpe_rmse(gt_sync, est_sync, metrics.PoseRelation.rotation_angle_deg, delta, unit)
            return trans, rot, delta, unit_name, False
        except filters.FilterException:
            pass  # no pair at this delta: fall back below
    delta = FALLBACK_RPE_DELTA_FRAMES
    trans = _rpe_rmse(gt_sync, est_sync, metrics.PoseRelation.translation_part, delta, Unit.frames)
    rot = _rpe_rmse(gt_sync, est_sync, metrics.PoseRelation.rotation_angle_deg, delta, Unit.frames)
    return trans, rot, float(delta), "f", True


def heading_errors_deg(R_est: np.ndarray, R_gt: np.ndarray) -> np.ndarray:
    """Heading error per pose: the twist angle about world z of ``R_est R_gt^T``.

    Args:
        R_est, R_gt: (N,3,3) world-from-body rotations in one world frame (the estimate already aligned).

    Returns:
        (N,) signed angles in degrees, in (-180, 180].
    """
    dR = R_est @ np.swapaxes(R_gt, 1, 2)
    # the twist of quaternion (w, x, y, z) about z is 2 atan2(z, w); from the matrix, R10 - R01 = 4 w z and
    # 1 + trace = 4 w^2, both unchanged by the quaternion's sign, so no conversion or sign choice is needed
    return np.degrees(2.0 * np.arctan2(dR[:, 1, 0] - dR[:, 0, 1], 1.0 + np.trace(dR, axis1=1, axis2=2)))


def _horizontal_spread(traj: PoseTrajectory3D) -> float:
    """RMS distance (m) of the positions from their mean in the world x-y plane."""
    xy = traj.positions_xyz[:, :2]
    return float(np.sqrt(np.mean(np.sum((xy - xy.mean(axis=0)) ** 2, axis=1))))


def _check_args(align: str, max_diff: float, rpe_delta: float, rpe_unit: str) -> None:
    if align not in ALIGN_MODES:
        raise ValueError(f"align must be one of {ALIGN_MODES}, got {align!r}")
    if rpe_unit not in RPE_UNITS:
        raise ValueError(f"rpe_unit must be one of {tuple(RPE_UNITS)}, got {rpe_unit!r}")
    if not (max_diff >= 0.0 and math.isfinite(max_diff)):
        raise ValueError(f"max_diff must be a finite number >= 0, got {max_diff}")
    if not (rpe_delta > 0.0 and math.isfinite(rpe_delta)):
        raise ValueError(f"rpe_delta must be a finite number > 0, got {rpe_delta}")
    if rpe_unit == "f" and float(rpe_delta) != int(rpe_delta):
        raise ValueError(f"rpe_delta must be a whole number of frames for rpe_unit='f', got {rpe_delta}")


def evaluate(est: Trajectory, gt: Trajectory, align: str = "se3", max_diff: float = 0.02,
             rpe_delta: float = 1.0, rpe_unit: str = "m") -> EvalResult:
    """Compare an estimated trajectory with ground truth.

    Args:
        est: estimated ``T_wb`` (N,4,4) at times ``t`` (N,), in the estimator's world frame.
        gt: ground-truth ``T_wb`` (M,4,4) at times ``t`` (M,), in the ground-truth world frame.
        align: how to map the estimate's world frame onto the ground truth's (:data:`ALIGN_MODES`).
        max_diff: largest time difference (s) for associating an est pose with a gt pose.
        rpe_delta: RPE pair spacing, in ``rpe_unit``.
        rpe_unit: ``m`` (metres travelled along the ground truth) or ``f`` (matched frames). If no pair is
            that far apart, ``1`` frame is used and ``rpe_fallback`` is set in the result.

    Returns:
        :class:`EvalResult` with ATE / RPE statistics and the matched, aligned trajectories.

    Raises:
        DataError: fewer than :data:`MIN_MATCHED_POSES` poses matched, or alignment is degenerate.
        ValueError: invalid arguments.
    """
    _check_args(align, max_diff, rpe_delta, rpe_unit)
    gt_sync, est_sync = _associate(est, gt, max_diff)
    scale = _align(est_sync, gt_sync, align)

    ape = metrics.APE(metrics.PoseRelation.translation_part)
    ape.process_data((gt_sync, est_sync))
    stat = metrics.StatisticsType
    rpe_trans, rpe_rot, delta_used, unit_used, fell_back = _rpe(gt_sync, est_sync, rpe_delta, rpe_unit)
    yaw = heading_errors_deg(np.asarray(est_sync.poses_se3)[:, :3, :3], np.asarray(gt_sync.poses_se3)[:, :3, :3])
    ate_rmse = float(ape.get_statistic(stat.rmse))
    if align in ("se3", "sim3") and _horizontal_spread(gt_sync) < HEADING_MIN_SPREAD_RATIO * ate_rmse:
        yaw = np.full_like(yaw, np.nan)

    return EvalResult(
        ate_rmse=ate_rmse,
        ate_mean=float(ape.get_statistic(stat.mean)),
        ate_median=float(ape.get_statistic(stat.median)),
        ate_max=float(ape.get_statistic(stat.max)),
        rpe_trans_rmse=rpe_trans,
        rpe_rot_rmse_deg=rpe_rot,
        n_matched=int(est_sync.num_poses),
        n_est=len(est),
        n_gt=len(gt),
        align=align,
        scale=scale,
        rpe_delta=float(delta_used),
        rpe_unit=unit_used,
        rpe_fallback=fell_back,
        yaw_rmse_deg=float(np.sqrt(np.mean(yaw ** 2))),
        yaw_max_deg=float(np.max(np.abs(yaw))),
        est_aligned=from_evo(est_sync),
        gt_matched=from_evo(gt_sync),
    )


def bias_errors(est: Trajectory, gt: Trajectory) -> dict | None:
    """IMU bias errors of estimated keyframe states against ground truth carrying biases (our generator,
    EuRoC), both in the IMU frame; no alignment is needed, biases are frame-local.

    Args:
        est: keyframe states with ``gyro_bias`` (rad/s) and ``accel_bias`` (m/s^2), (N,3) at ``t`` (N,).
        gt: ground truth with ``gyro_bias`` and ``accel_bias`` (M,3), linearly interpolated to ``est.t``.

    Returns:
        None when either side lacks biases or no keyframe lies inside the ground truth's time range; else
        ``gyro_bias_rmse`` / ``accel_bias_rmse`` (RMS over keyframes of the error's norm) and
        ``gyro_bias_mean_err`` / ``accel_bias_mean_err`` (the mean error vector: a steady offset, e.g. one
        that absorbs a visual rotation bias, shows here rather than as noise).
    """
    if est.gyro_bias is None or est.accel_bias is None or gt.gyro_bias is None or gt.accel_bias is None:
        return None
    inside = (est.t >= gt.t[0]) & (est.t <= gt.t[-1])
    if not inside.any():
        return None
    out = {}
    for name, e, g in (("gyro", est.gyro_bias, gt.gyro_bias), ("accel", est.accel_bias, gt.accel_bias)):
        ref = np.stack([np.interp(est.t[inside], gt.t, g[:, a]) for a in range(3)], -1)
        err = e[inside] - ref
        out[f"{name}_bias_rmse"] = float(np.sqrt(np.mean(np.sum(err ** 2, axis=1))))
        out[f"{name}_bias_mean_err"] = err.mean(0).tolist()
    return out


def load_trajectory(path: str | Path) -> Trajectory:
    """Load a trajectory from a TUM file, or the ground truth of a dataset folder.

    A folder is opened with :func:`dvi_common.data.open.open_sequence` (any supported dataset layout).

    Raises:
        DataError: the path is missing, the file is malformed, or the dataset has no ground truth.
    """
    path = Path(path)
    if not path.exists():
        raise DataError("no such file or folder", path)
    if path.is_file():
        return read_tum(path)
    from .data.open import open_sequence  # lazy: the dataset readers are heavy (OpenCV)

    seq = open_sequence(path)
    if seq.ground_truth is None or len(seq.ground_truth) == 0:
        raise DataError("dataset has no ground-truth trajectory", path)
    return seq.ground_truth
