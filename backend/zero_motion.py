"""Zero-motion updates: when the body stands still between two keyframes, tell the graph so.

At rest a visual-inertial window is weakly constrained where it matters. There is no parallax, so mono
features do not triangulate, and a dense factor can explain zero flow by any translation with the points
at infinity. The preintegrated IMU then integrates its bias into a drift (on the EuRoC V1_01 excerpt,
standing on the ground, both of our systems wandered 0.4-6 m in 4.7 s). Like Kimera-VIO's no-motion and
zero-velocity priors and OpenVINS's ZUPT, a keyframe pair that is still by every test gets:

- a no-motion factor ``BetweenFactorPose3(X(k0), X(k1), identity)``;
- a zero-velocity prior on ``V(k1)``.

A pair counts as still only if all three tests agree, because each alone has a common false positive:
- the image barely moved (a far scene seen at constant velocity also passes this);
- the IMU is static by :func:`backend.vi_init.is_static` (uniform motion also passes this);
- the speed predicted by the window is small (a drifting estimate also passes this, but not a real move).
"""

from __future__ import annotations

from dataclasses import dataclass

import gtsam
import numpy as np
from gtsam.symbol_shorthand import V, X

from dvi_common.data.types import ImuData
from dvi_common.geometry import GRAVITY_MAGNITUDE

from .vi_init import StaticThresholds, is_static


@dataclass
class ZeroMotionConfig:
    """When a keyframe pair counts as still, and how firmly the graph is told.

    Attributes:
        enabled: apply zero-motion updates at all.
        max_speed: m/s; the window's predicted speed at the later keyframe must be below this (OpenVINS's
            ``zupt_max_velocity`` default).
        rot_sigma, pos_sigma: rad, m; std of the no-motion factor between the two keyframes.
        vel_sigma: m/s; std of the zero-velocity prior on the later keyframe.
        imu: what the IMU must show over the pair's interval (:class:`backend.vi_init.StaticThresholds`).
    """

    enabled: bool = True
    max_speed: float = 0.1
    rot_sigma: float = 1e-3
    pos_sigma: float = 2e-3
    vel_sigma: float = 1e-2
    imu: StaticThresholds | None = None


def is_still(cfg: ZeroMotionConfig, imu: ImuData, t0: float, t1: float, image_motion: float | None,
             image_threshold: float, predicted_velocity: np.ndarray,
             gravity: float = GRAVITY_MAGNITUDE) -> bool:
    """Whether the body stood still between keyframes at ``t0`` and ``t1`` (s).

    Args:
        cfg: the tests' settings (``cfg.enabled`` False: never still).
        imu: the IMU samples (body frame) covering ``[t0, t1]``; ``gravity``: its magnitude (m/s^2).
        image_motion: how far the image moved between the two keyframes (the caller's unit: median track
            displacement in px, or the network's mean flow in grid px); None (not measured) is never still.
        image_threshold: the same unit; below it the image counts as still.
        predicted_velocity: (3,) the window's velocity estimate for the later keyframe (world frame, m/s).
    """
    if not cfg.enabled or image_motion is None or not np.isfinite(image_motion) or image_motion >= image_threshold:
        return False
    if not np.all(np.isfinite(predicted_velocity)) or np.linalg.norm(predicted_velocity) >= cfg.max_speed:
        return False
    return is_static(imu, t0, t1, gravity, cfg.imu)


def zero_motion_factors(k0: int, k1: int, cfg: ZeroMotionConfig) -> tuple[gtsam.NonlinearFactor, gtsam.NonlinearFactor]:
    """(no-motion factor, zero-velocity prior) for keyframes k0 -> k1.

    The no-motion factor is ``BetweenFactorPose3(X(k0), X(k1), identity)`` on the body poses ``T_wb``: its error
    is the relative pose ``T_wb(k0)^-1 T_wb(k1)`` in GTSAM's Pose3 tangent order (rotation, then translation in
    the k0 body frame), so ``rot_sigma`` and ``pos_sigma`` are in that frame. The prior holds the world-frame
    velocity ``V(k1)`` at zero."""
    pose_noise = gtsam.noiseModel.Diagonal.Sigmas(np.r_[np.full(3, cfg.rot_sigma), np.full(3, cfg.pos_sigma)])
    return (gtsam.BetweenFactorPose3(X(k0), X(k1), gtsam.Pose3(), pose_noise),
            gtsam.PriorFactorVector(V(k1), np.zeros(3), gtsam.noiseModel.Isotropic.Sigma(3, cfg.vel_sigma)))
