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

The speed test has a false negative of its own: an estimate that drifted before the body came to rest (on
the replayed MH_03 flight the learned system reached 0.8 m/s while the MAV stood still, then integrated its
bias ever faster) is never told it stopped. So once image and IMU have both read still for
``sustained_s`` the speed test is waived: a scene that shows no flow for a second while the body really
moves at walking speed would have to be tens of metres away in every direction (``sustained_s: 0`` keeps
the speed test always, for long-range scenes such as high-altitude flight).
"""

from __future__ import annotations

from dataclasses import dataclass

import gtsam
import numpy as np
from gtsam.symbol_shorthand import V, X

from dvi_common.data.tables import STAMP_EPS_S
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
        sustained_s: s; after image and IMU have read still this long, the speed test is waived (0: never).
        imu: what the IMU must show over the pair's interval (:class:`backend.vi_init.StaticThresholds`).
    """

    enabled: bool = True
    max_speed: float = 0.1
    rot_sigma: float = 1e-3
    pos_sigma: float = 2e-3
    vel_sigma: float = 1e-2
    sustained_s: float = 1.0
    imu: StaticThresholds | None = None


def is_quiet(cfg: ZeroMotionConfig, imu: ImuData, t0: float, t1: float, image_motion: float | None,
             image_threshold: float, gravity: float = GRAVITY_MAGNITUDE) -> bool:
    """The image and IMU tests of :func:`is_still` alone (not the speed): both read still over ``[t0, t1]``."""
    if not cfg.enabled or image_motion is None or not np.isfinite(image_motion) or image_motion >= image_threshold:
        return False
    return is_static(imu, t0, t1, gravity, cfg.imu)


def quiet_since(cfg: ZeroMotionConfig, since: float | None, quiet: bool, t0: float) -> float | None:
    """Start (s) of the run of quiet keyframe pairs that the pair starting at ``t0`` extends (``quiet``) or ends."""
    if not quiet:
        return None
    return t0 if since is None else since


def is_still(cfg: ZeroMotionConfig, imu: ImuData, t0: float, t1: float, image_motion: float | None,
             image_threshold: float, predicted_velocity: np.ndarray,
             gravity: float = GRAVITY_MAGNITUDE, quiet_from: float | None = None) -> bool:
    """Whether the body stood still between keyframes at ``t0`` and ``t1`` (s).

    Args:
        cfg: the tests' settings (``cfg.enabled`` False: never still).
        imu: the IMU samples (body frame) covering ``[t0, t1]``; ``gravity``: its magnitude (m/s^2).
        image_motion: how far the image moved between the two keyframes (the caller's unit: median track
            displacement in px, or the network's mean flow in grid px); None (not measured) is never still.
        image_threshold: the same unit; below it the image counts as still.
        predicted_velocity: (3,) the window's velocity estimate for the later keyframe (world frame, m/s).
        quiet_from: start (s) of the run of consecutive quiet pairs ending at ``t1`` (:func:`quiet_since`),
            None if unknown; from ``cfg.sustained_s`` on, the speed test is waived.
    """
    if not is_quiet(cfg, imu, t0, t1, image_motion, image_threshold, gravity):
        return False
    return _slow_or_sustained(cfg, t1, predicted_velocity, quiet_from)


def still_in_run(cfg: ZeroMotionConfig, quiet_from: float | None, imu: ImuData, t0: float, t1: float,
                 image_motion: float | None, image_threshold: float, predicted_velocity: np.ndarray,
                 gravity: float = GRAVITY_MAGNITUDE) -> tuple[bool, float | None]:
    """:func:`is_still` for the next keyframe pair of a sequence, which extends or ends the run of quiet pairs
    that started at ``quiet_from`` (None: no run). Returns (still, the start of the run now) for the next call;
    the image and IMU tests run once."""
    quiet = is_quiet(cfg, imu, t0, t1, image_motion, image_threshold, gravity)
    run = quiet_since(cfg, quiet_from, quiet, t0)
    return quiet and _slow_or_sustained(cfg, t1, predicted_velocity, run), run


def _slow_or_sustained(cfg: ZeroMotionConfig, t1: float, predicted_velocity: np.ndarray,
                       quiet_from: float | None) -> bool:
    """The speed test of :func:`is_still`, waived once the quiet run (from ``quiet_from``) lasts ``sustained_s``."""
    if np.all(np.isfinite(predicted_velocity)) and np.linalg.norm(predicted_velocity) < cfg.max_speed:
        return True
    return (cfg.sustained_s > 0 and quiet_from is not None
            and t1 - quiet_from >= cfg.sustained_s - STAMP_EPS_S)


def zero_motion_factors(k0: int, k1: int, cfg: ZeroMotionConfig) -> tuple[gtsam.NonlinearFactor, gtsam.NonlinearFactor]:
    """(no-motion factor, zero-velocity prior) for keyframes k0 -> k1.

    The no-motion factor is ``BetweenFactorPose3(X(k0), X(k1), identity)`` on the body poses ``T_wb``: its error
    is the relative pose ``T_wb(k0)^-1 T_wb(k1)`` in GTSAM's Pose3 tangent order (rotation, then translation in
    the k0 body frame), so ``rot_sigma`` and ``pos_sigma`` are in that frame. The prior holds the world-frame
    velocity ``V(k1)`` at zero."""
    pose_noise = gtsam.noiseModel.Diagonal.Sigmas(np.r_[np.full(3, cfg.rot_sigma), np.full(3, cfg.pos_sigma)])
    return (gtsam.BetweenFactorPose3(X(k0), X(k1), gtsam.Pose3(), pose_noise),
            gtsam.PriorFactorVector(V(k1), np.zeros(3), gtsam.noiseModel.Isotropic.Sigma(3, cfg.vel_sigma)))
