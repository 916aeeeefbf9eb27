"""Priors that fix a window's gauge: the first state's pose, with the heading held apart from the tilt."""

from __future__ import annotations

import gtsam
import numpy as np


def pose_prior(key: int, pose: gtsam.Pose3, rot_sigma: float, trans_sigma: float,
               yaw_sigma: float | None = None) -> gtsam.PriorFactorPose3:
    """Prior on the pose ``key`` at ``pose`` (``T_wb``) with rotation (rad) and translation (m) standard deviations.

    ``yaw_sigma`` (rad), when given, replaces ``rot_sigma`` about world z (the heading) and leaves ``rot_sigma`` for
    the tilt. A VIO observes the tilt through gravity but not the heading, which, like the position, is a gauge
    freedom: only this prior (carried on by marginalisation) holds it. GTSAM's pose prior measures rotation in
    the body tangent, where a heading change ``Rz(d) R`` is ``d R^T e_z``, so the rotation block is
    ``rot_sigma^2 (I - u u^T) + yaw_sigma^2 u u^T`` with ``u = R^T e_z``.

    Raises:
        ValueError: a sigma that is not a finite number > 0 (a zero sigma makes the covariance singular).
    """
    for name, v in (("rot_sigma", rot_sigma), ("trans_sigma", trans_sigma), ("yaw_sigma", yaw_sigma)):
        if v is not None and not (v > 0.0 and np.isfinite(v)):
            raise ValueError(f"{name} must be a finite number > 0, got {v}")
    if yaw_sigma is None:
        return gtsam.PriorFactorPose3(key, pose, gtsam.noiseModel.Diagonal.Sigmas(
            np.array([rot_sigma] * 3 + [trans_sigma] * 3)))
    u = pose.rotation().matrix()[2]  # R^T e_z: world z in body coordinates
    cov = np.zeros((6, 6))
    cov[:3, :3] = rot_sigma ** 2 * (np.eye(3) - np.outer(u, u)) + yaw_sigma ** 2 * np.outer(u, u)
    cov[3:, 3:] = trans_sigma ** 2 * np.eye(3)
    return gtsam.PriorFactorPose3(key, pose, gtsam.noiseModel.Gaussian.Covariance(cov))
