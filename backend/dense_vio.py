"""DVI backend core: keyframe states, dense visual factors and CombinedImuFactors in a sliding window.

No transport here (the node wraps it): the frontend's factor packets (targets, w^r, w^f, w^u per edge)
come in through :meth:`DenseVioBackend.apply_packet`, which re-linearises one dense visual factor per
source keyframe at the current estimate (:mod:`backend.dense_factor`), re-weights the IMU factors by
w^u, solves the window (Levenberg-Marquardt, :class:`backend.window_solvers.LmWindow`), back-substitutes
the inverse depths and returns the new state for the frontend's next iteration.

Keys: keyframe number n (0, 1, 2, ... in arrival order) -> X(n), V(n), B(n); frame indices map to n.
Marginalisation: when a keyframe leaves the window, every factor touching it (the dense factors of the
sources with an edge into it included) becomes a linear prior on the remaining states. Those sources
are then *frozen* (their depths stop changing and their later edges are ignored): re-adding their
re-linearised factor would count the same measurements twice.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import dataclass, field

import gtsam
import numpy as np
from gtsam.symbol_shorthand import B, V, X

from dvi_common.data.types import ImuNoise, PinholeCamera, Trajectory
from dvi_common.errors import DataError
from dvi_common.payloads import DenseFactorPacketPayload, Header, StatePayload, merge_edges

from .dense_factor import DenseVisualFactor
from .dense_visual import (DEPTH_DAMPING, FM_BASIN_PX, GRID_STRIDE, EdgeData, grid_intrinsics, appearance_stack,
                           reduce_source)
from .imu import MAX_EXTRAPOLATION_S, imu_factor, make_bias, make_state, preintegrate, preintegration_params, state_T_wb, weighted_params
from .imu_buffer import ImuBuffer
from .priors import pose_prior
from .window_solvers import Isam2Window, LmWindow, SolverOptions, copy_state
from .zero_motion import ZeroMotionConfig, is_still, still_in_run, zero_motion_factors

log = logging.getLogger(__name__)

VIS_HANDLE = 1 << 40
"""Window handle of the dense visual factor of keyframe n is VIS_HANDLE + n; IMU factors use the number
of their first keyframe, priors are negative."""
PRIOR_POSE, PRIOR_VEL, PRIOR_BIAS = -1, -2, -3
WEAK_PRIOR_HANDLE = -1000  # - n: visual-only keyframe n's weak prior at its starting guess
ZERO_MOTION_HANDLE = -(1 << 40)  # - 2n and - 2n - 1: keyframe n's zero-motion factors (backend.zero_motion)
WEAK_POSE_SIGMA = (1.0, 10.0)  # rad, m: only keeps a keyframe's pose determined before its edges arrive
SOLVERS = ("lm", "isam2")  # the window: batch LM with marginal priors, or iSAM2 fixed-lag smoothing
IMU_WEIGHT_CHANGE = 0.05  # rebuild an IMU factor when w^u moved by more than this (relative)
IMU_LOOKAHEAD_S = 0.02  # samples past a time that its interpolated measurements use (4 at 200 Hz)
GLOBAL_LM_ITERATIONS = 5  # per global packet (the batch over every keyframe)
MAX_GLOBAL_PART_BYTES = 4 << 30  # edge arrays held for one global iteration sent in parts (about twice that
# while they are merged): guards memory against a frontend that never sends the last part
LEVELLING_HALF_WINDOW_S = 0.1  # accelerometer average around the first keyframe that levels its pose


def _pose_prior(n: int, pose: gtsam.Pose3, sigmas: tuple[float, float],
                yaw_sigma: float | None = None) -> gtsam.PriorFactorPose3:
    """Prior on X(n) at ``pose`` with (rotation rad, translation m) standard deviations; ``yaw_sigma``: the
    heading's own sigma, rad (None: the rotation sigma; see :func:`backend.priors.pose_prior`)."""
    return pose_prior(X(n), pose, sigmas[0], sigmas[1], yaw_sigma)


STILL_FLOW_RAD = 0.02
"""The zero-motion image test's flow limit as an angle: 0.25 grid px of the 160-pixel-wide training grid of a
78-degree camera (EuRoC, our generator), the limit it was first set at in grid pixels."""

DENSE_SUSTAINED_S = 0.0
"""The learned system keeps the zero-motion speed test always (``ZeroMotionConfig.sustained_s`` 0). Its image
test (the network's flow below 0.25 grid px at 160x96) is looser than the classic one: with 1 s, the slow synthetic
sequence got false rest updates while moving (ATE 0.215 -> 1.175 m), and on the replayed MH_03 flight it held
the standing MAV but still diverged in flight (594 m)."""

@dataclass
class DenseVioConfig:
    """Window and priors of the dense VIO.

    Attributes:
        window: keyframes kept; lm_iterations: LM iterations per packet.
        fm_scale: global feature-metric weight (0 disables the factor even when w^f is sent).
        fm_gate_px: the feature-metric factor's gate on the re-projection misfit (full-resolution px; 0: no
            gate; :func:`backend.dense_visual.reduce_source`).
        first_pose_sigma: (rotation rad, translation m) prior on the first keyframe (the gauge).
        first_yaw_sigma: with an IMU, the first keyframe's heading (rotation about world z) prior, rad; None
            keeps ``first_pose_sigma``'s rotation sigma for it. The heading is a gauge freedom of a VIO, like
            the position, so nothing else holds it: the tilt prior may be loose (the accelerometer levels the
            first pose only roughly in motion), the heading's should not be. Held at the tilt's 0.05 rad, the
            LM window turned as a whole between marginalisations, up to 0.5 deg per keyframe on the replayed
            MH_03 flight, against the gyro's 0.03 deg.
        first_velocity_sigma: m/s prior on the first keyframe's velocity (around the given value).
        gyro_bias_sigma, accel_bias_sigma: prior on the first keyframe's biases, around zero; for the gyro
            around the mean rate instead when the first keyframe pair is at rest (:meth:`_rest_start_bias`).
            MEMS turn-on biases can be large (EuRoC's ADIS16448: 0.08 rad/s about z on V1_01); held at zero
            by this prior, the tilt error it integrated sent the standing MAV of the V1_01 excerpt 6 m away
            in 4.7 s.
        depth_rel_sigma: measured (RGB-D) inverse depth std as a fraction of its value.
        mono_scale_rel_sigma: visual-only mono: a loose prior of the first keyframe's starting inverse depth
            (std as a fraction of it) fixes the scale gauge, which nothing else observes.
        still_flow_rad: with an IMU, a keyframe whose motion-filter flow from the previous one is below
            this angle (rad; times the grid focal length: grid px) may get a zero-motion update
            (``zero_motion``; the IMU and the predicted speed must agree, see :mod:`backend.zero_motion`).
            An angle, not grid pixels: the network's flow noise at rest is about constant in angle, so
            the test does not change with the run's resolution (on the replayed MH_03 flight, 0.16 grid px
            at 160x96 and 0.36 at 320x192 while the MAV stood).
    """

    window: int = 8
    lm_iterations: int = 3
    fm_scale: float = 1.0
    fm_gate_px: float = FM_BASIN_PX
    first_pose_sigma: tuple[float, float] = (1e-3, 1e-3)
    first_yaw_sigma: float | None = None
    first_velocity_sigma: float = 0.1
    gyro_bias_sigma: float = 0.01
    accel_bias_sigma: float = 0.1
    depth_damping: float = DEPTH_DAMPING
    depth_rel_sigma: float = 0.02
    mono_scale_rel_sigma: float = 0.5
    still_flow_rad: float = STILL_FLOW_RAD
    zero_motion: ZeroMotionConfig = field(default_factory=lambda: ZeroMotionConfig(sustained_s=DENSE_SUSTAINED_S))


@dataclass
class _Keyframe:
    n: int
    frame: int
    t: float
    disp: np.ndarray
    appearance: np.ndarray | None = None
    frozen: bool = False
    imu_weight: float = 1.0  # w^u of the IMU factor from the previous keyframe to this one
    disp_obs: np.ndarray | None = None  # (h,w) inverse-depth prior (RGB-D measurement, or the mono scale gauge)
    disp_weight: np.ndarray | None = None  # (h,w) its information, 0 where nothing was measured
    _appearance_stack: np.ndarray | None = field(default=None, init=False, repr=False, compare=False)

    def set_appearance(self, app: np.ndarray | None) -> None:
        """The keyframe's (C,H,W) appearance features (None frees them), their kept stack dropped. Assign
        them only through here: a kept stack would go stale."""
        self.appearance = None if app is None else np.asarray(app, np.float64)
        self._appearance_stack = None

    def appearance_stack(self) -> np.ndarray:
        """(H,W,3C) features and their gradients (``dense_visual.appearance_stack``), computed once: every
        linearisation of a feature-metric edge into this keyframe samples them. ``appearance`` then
        becomes a view of the stack's first C channels (one copy of the features, not two)."""
        if self._appearance_stack is None:
            self._appearance_stack = appearance_stack(self.appearance)
            self.appearance = np.moveaxis(self._appearance_stack[..., :self.appearance.shape[0]], -1, 0)
        return self._appearance_stack


class DenseVioBackend:
    """Dense visual(-inertial) sliding window for a monocular or RGB-D camera, with or without an IMU.

    Args:
        camera: the network-resolution camera (K of the full-resolution images the frontend sees, T_bc).
        imu_noise: continuous-time IMU noise, or None for a visual-only window (poses only; the first pose
            fixes the gauge, measured depth or a loose first-keyframe depth prior the scale);
        solver: ``lm`` or ``isam2`` for the window (the global phase is always batch LM);
        imu_rate_hz: nominal IMU rate (gap detection); right_camera: the right camera of a rectified stereo rig
            (its images are edge targets of the left images, which own the inverse depth; the baseline gives scale).
    """

    def __init__(self, camera: PinholeCamera, imu_noise: ImuNoise | None, imu_rate_hz: float | None = None,
                 config: DenseVioConfig | None = None, right_camera: PinholeCamera | None = None,
                 solver: str = "lm"):
        self.cfg = config or DenseVioConfig()
        self.T_bc = camera.T_bc
        self.intr = grid_intrinsics(camera.K)
        self.T_bcs = [camera.T_bc]  # per camera of the rig: 0 left (owns depth), 1 right (stereo)
        if right_camera is not None:
            if not np.allclose(right_camera.K, camera.K, rtol=1e-6):
                raise ValueError("stereo needs rectified cameras with one K (the EuRoC reader rectifies)")
            self.T_bcs.append(right_camera.T_bc)
        self.stereo = right_camera is not None
        self.inertial = imu_noise is not None
        self.params = preintegration_params(imu_noise) if self.inertial else None
        self.imu = ImuBuffer(imu_rate_hz or 200.0)
        if solver not in SOLVERS:
            raise ValueError(f"solver must be one of {SOLVERS}")
        opts = SolverOptions(window=self.cfg.window, lm_iterations=self.cfg.lm_iterations)
        self.window = LmWindow(opts) if solver == "lm" else Isam2Window(opts)
        self.values = gtsam.Values()
        self.active: dict[int, _Keyframe] = {}  # by keyframe number n
        self.by_frame: dict[int, int] = {}  # frame index -> n (window keyframes)
        self._count = 0
        self.packets = 0
        self._written: int | None = None  # keyframe number whose pose went out through handle()
        self.archive: dict[int, _Keyframe] = {}  # every keyframe so far (the window's are the same objects)
        self.imu_factors: dict[int, gtsam.NonlinearFactor] = {}  # n -> the IMU factor from keyframe n to n + 1
        self.first_priors: dict[int, gtsam.NonlinearFactor] = {}
        self.zero_motion_factors: dict[int, gtsam.NonlinearFactor] = {}  # by handle, kept for the global phase
        self.zero_motion_keyframes = 0  # keyframes that got a zero-motion update
        self._quiet_from: float | None = None  # start of the current run of still-looking keyframe pairs
        self.global_values: gtsam.Values | None = None  # the last global (VI-SLAM) solution
        self._global_parts: list[DenseFactorPacketPayload] = []  # of the global iteration being received
        self.heartbeat: Callable[[], None] | None = None  # called during the global solve (a process says it works)

    # ---------------------------------------------------------------------------------------- inputs
    def add_imu(self, t: float, gyro, accel) -> bool:
        """Buffer one IMU sample (body frame); False if it was out of order (dropped, logged)."""
        g, a = np.asarray(gyro, float), np.asarray(accel, float)
        if not (np.isfinite(t) and np.all(np.isfinite(g)) and np.all(np.isfinite(a))):
            log.warning("non-finite IMU sample at t=%s dropped", t)
            return False
        return self.imu.add(float(t), g, a)

    def add_keyframe(self, frame: int, t: float, disp: np.ndarray, appearance: np.ndarray | None = None,
                     T_wb: np.ndarray | None = None, velocity: np.ndarray | None = None,
                     disp_obs: np.ndarray | None = None, image_motion: float | None = None) -> int:
        """Open keyframe ``frame`` at time ``t`` with initial inverse depth ``disp`` (h,w).

        The first keyframe needs ``T_wb`` (gravity-aligned with an IMU, the gauge) and takes ``velocity``
        (default 0); later ones are predicted by IMU preintegration from the previous keyframe (without an
        IMU: by constant velocity) unless given. ``disp_obs`` (h,w) is a measured inverse depth (RGB-D; 0 or
        NaN where unmeasured), a prior with ``depth_rel_sigma``. ``image_motion`` (grid px) is the frontend's
        flow from the previous keyframe; with an IMU it feeds the zero-motion test. Returns the keyframe number.
        """
        disp = np.asarray(disp, dtype=float)
        if disp.ndim != 2 or not np.all(np.isfinite(disp)) or np.any(disp <= 0):
            raise DataError(f"keyframe {frame}: inverse depth must be a finite positive (h,w) map")
        if not np.isfinite(t):
            raise DataError(f"keyframe {frame}: time {t} is not finite")
        if frame in self.by_frame or (self.active and t <= self._latest().t):
            raise DataError(f"keyframe {frame} at t={t:.6f} is not after the previous keyframe")
        n = self._count
        values = gtsam.Values()
        factors: dict[int, gtsam.NonlinearFactor] = {}
        prior_obs, prior_w = self._depth_prior(disp, disp_obs, first=not self.active)
        if not self.inertial:
            self._visual_only_keyframe(n, T_wb, values, factors)
        elif not self.active:
            if T_wb is None:
                raise ValueError("the first keyframe needs its pose T_wb (gravity-aligned world)")
            v0 = np.zeros(3) if velocity is None else np.asarray(velocity, float)
            values.insert(X(n), gtsam.Pose3(T_wb))
            values.insert(V(n), v0)
            values.insert(B(n), make_bias())
            factors[PRIOR_POSE] = _pose_prior(n, gtsam.Pose3(T_wb), self.cfg.first_pose_sigma,
                                              self.cfg.first_yaw_sigma)
            factors[PRIOR_VEL] = gtsam.PriorFactorVector(V(n), v0, gtsam.noiseModel.Isotropic.Sigma(
                3, self.cfg.first_velocity_sigma))
            factors[PRIOR_BIAS] = self._bias_prior(n, make_bias())
        else:
            prev = self._latest()
            rest = self._rest_start_bias(prev, t, image_motion) if n == 1 else None
            if rest is not None:
                rest_bias, pim, pred = rest
                factors[PRIOR_BIAS] = self._bias_prior(prev.n, rest_bias)  # replaces the zero-centred one
            else:
                pim, pred = self._predict(prev, t)
            bias = self.values.atConstantBias(B(prev.n))
            values.insert(X(n), gtsam.Pose3(T_wb) if T_wb is not None else pred.pose())
            values.insert(V(n), np.asarray(velocity, float) if velocity is not None else pred.velocity())
            values.insert(B(n), bias)
            factors[prev.n] = imu_factor(prev.n, n, pim)
            still, self._quiet_from = still_in_run(self.cfg.zero_motion, self._quiet_from, self.imu.data(), prev.t, t,
                                                   image_motion, self._still_flow_grid_px(), values.atVector(V(n)))
            if still:
                still = zero_motion_factors(prev.n, n, self.cfg.zero_motion)
                factors[ZERO_MOTION_HANDLE - 2 * n], factors[ZERO_MOTION_HANDLE - 2 * n - 1] = still
                self.zero_motion_keyframes += 1
                log.debug("keyframe %d (t=%.3f): at rest since keyframe %d (flow %.3f grid px)", n, t, prev.n,
                          image_motion)
        self._count += 1
        for h, f in factors.items():  # kept for the global phase
            if h in (PRIOR_POSE, PRIOR_VEL, PRIOR_BIAS):
                self.first_priors[h] = f
            elif 0 <= h < VIS_HANDLE:
                self.imu_factors[h] = f
            elif h <= ZERO_MOTION_HANDLE:
                self.zero_motion_factors[h] = f
        self.active[n] = _Keyframe(n, frame, float(t), disp.copy(), disp_obs=prior_obs, disp_weight=prior_w)
        self.active[n].set_appearance(appearance)
        self.by_frame[frame] = n
        self.archive[n] = self.active[n]
        self._solve(n, values, factors, [])
        return n

    def _still_flow_grid_px(self) -> float:
        """The zero-motion image test's limit on the motion-filter flow, in grid pixels of this run."""
        return self.cfg.still_flow_rad * float(self.intr[0])

    def _bias_prior(self, n: int, bias: gtsam.imuBias.ConstantBias) -> gtsam.PriorFactorConstantBias:
        """The first keyframe's bias prior at ``bias`` with the configured sigmas."""
        return gtsam.PriorFactorConstantBias(B(n), bias, gtsam.noiseModel.Diagonal.Sigmas(
            np.array([self.cfg.accel_bias_sigma] * 3 + [self.cfg.gyro_bias_sigma] * 3)))

    def _depth_prior(self, disp: np.ndarray, disp_obs: np.ndarray | None, first: bool):
        """(obs, weight) of a new keyframe's inverse-depth prior, or (None, None)."""
        if disp_obs is not None:
            obs = np.nan_to_num(np.asarray(disp_obs, float), nan=0.0)
            if obs.shape != disp.shape:
                raise DataError(f"measured inverse depth {obs.shape} does not match the grid {disp.shape}")
            ok = obs > 0
            w = np.where(ok, 1.0 / (self.cfg.depth_rel_sigma * np.where(ok, obs, 1.0)) ** 2, 0.0)
            return obs, w
        if first and not self.inertial and not self.stereo:  # visual-only mono: the scale gauge
            return disp.copy(), 1.0 / (self.cfg.mono_scale_rel_sigma * disp) ** 2
        return None, None

    def _visual_only_keyframe(self, n: int, T_wb: np.ndarray | None, values: gtsam.Values, factors: dict) -> None:
        """Pose-only keyframe: the first is the gauge (identity unless given), later ones start by constant
        velocity from the last two keyframes and carry a weak prior until their edges arrive."""
        if not self.active:
            T0 = np.eye(4) if T_wb is None else np.asarray(T_wb, float)
            values.insert(X(n), gtsam.Pose3(T0))
            factors[PRIOR_POSE] = _pose_prior(n, gtsam.Pose3(T0), self.cfg.first_pose_sigma)
            return
        guess = gtsam.Pose3(T_wb) if T_wb is not None else gtsam.Pose3(self._extrapolate(None))
        values.insert(X(n), guess)
        factors[WEAK_PRIOR_HANDLE - n] = _pose_prior(n, guess, WEAK_POSE_SIGMA)

    def _extrapolate(self, t: float | None) -> np.ndarray:
        """T_wb at ``t`` (None: one keyframe interval ahead) by constant velocity from the last two keyframes."""
        ns = sorted(self.active)
        last = self.active[ns[-1]]
        T_last = self.values.atPose3(X(last.n))
        if len(ns) < 2:
            return T_last.matrix()
        prev = self.active[ns[-2]]
        rel = self.values.atPose3(X(prev.n)).between(T_last)
        frac = 1.0 if t is None else (t - last.t) / (last.t - prev.t)
        return T_last.compose(gtsam.Pose3.Expmap(frac * gtsam.Pose3.Logmap(rel))).matrix()

    def apply_packet(self, packet: DenseFactorPacketPayload) -> StatePayload:
        """One backend iteration on the frontend's network output; returns the updated window state."""
        ii, jj = np.asarray(packet.ii), np.asarray(packet.jj)
        E = len(ii)
        h, w = self._check_packet(packet)
        fw = packet.feature_weight
        if fw is not None:
            fw = np.asarray(fw).reshape(E, h, w)
        for frame, app in packet.appearance.items():
            if frame in self.by_frame:
                self.active[self.by_frame[frame]].set_appearance(app)
        self.packets += 1
        edges: dict[int, list[int]] = {}
        for e, (fi, fj) in enumerate(zip(ii.tolist(), jj.tolist())):
            ni, nj = self.by_frame.get(fi), self.by_frame.get(fj)
            if ni is None or nj is None or self.active[ni].frozen:
                continue  # outside the window, or its information already lives in the marginal prior
            edges.setdefault(ni, []).append(e)
        T_wb = {n: self.values.atPose3(X(n)).matrix() for n in self.active}
        T_cw = self._camera_poses(T_wb)
        # stacks first: building one turns the keyframe's appearance into a view of it, which feats then holds
        feat_stacks = {(n, 0): kf.appearance_stack() for n, kf in self.active.items()
                       if kf.appearance is not None} if fw is not None and self.cfg.fm_scale > 0 else None
        feats = {(n, 0): kf.appearance for n, kf in self.active.items() if kf.appearance is not None}
        cams = self._edge_cameras(packet, E)
        factors, remove, dense = {}, [], {}
        for n, es in edges.items():
            f = self._dense_factor(self.active[n], es, packet, fw, cams, T_wb, T_cw, feats, self.by_frame,
                                   feat_stacks)
            gf = f.factor()
            if gf is None:
                remove.append(VIS_HANDLE + n)
                continue
            factors[VIS_HANDLE + n] = gf
            dense[n] = f
        if packet.imu_weight is not None and self.inertial:
            factors.update(self._reweighted_imu(ii, jj, np.asarray(packet.imu_weight, float)))
        self._solve(self._latest().n, gtsam.Values(), factors, remove)
        for n, f in dense.items():
            if n in self.active:
                self.active[n].disp = f.depth_update(self.values, self.active[n].disp)
        return self.state(packet.header.stamp)

    def _check_packet(self, packet: DenseFactorPacketPayload) -> tuple[int, int]:
        """DataError unless the packet's targets and weights are finite and match the keyframe grid (h, w)."""
        E = len(packet.ii)
        h, w = self._grid_shape()
        if packet.target.shape != (E, h, w, 2) or packet.weight.shape != (E, h, w, 2):
            raise DataError(f"factor packet: targets/weights must be ({E},{h},{w},2), got "
                            f"{packet.target.shape} / {packet.weight.shape}")
        for arr in (packet.target, packet.weight, packet.feature_weight):
            if arr is not None and not np.all(np.isfinite(arr)):
                raise DataError("factor packet: non-finite targets or weights")
        if packet.feature_weight is not None and np.shape(packet.feature_weight)[:3] != (E, h, w):
            raise DataError(f"factor packet: feature weights must be ({E},{h},{w}), got "
                            f"{np.shape(packet.feature_weight)}")
        channels = {kf.appearance.shape[0] for kf in self.active.values() if kf.appearance is not None}
        channels |= {np.shape(app)[0] for app in packet.appearance.values() if np.ndim(app) == 3}
        if len(channels) > 1:
            raise DataError(f"factor packet: appearance maps with {sorted(channels)} channels (one count expected)")
        for k, app in packet.appearance.items():
            if np.ndim(app) != 3 or np.shape(app)[1:] != (h * GRID_STRIDE, w * GRID_STRIDE):
                raise DataError(f"factor packet: appearance of keyframe {k} must be (C,{h * GRID_STRIDE},"
                                f"{w * GRID_STRIDE}), got {np.shape(app)}")
            if not np.all(np.isfinite(app)):
                raise DataError(f"factor packet: non-finite appearance features of keyframe {k}")
        return h, w

    def _edge_cameras(self, packet: DenseFactorPacketPayload, E: int) -> np.ndarray:
        cams = np.zeros(E, int) if packet.jj_camera is None else np.asarray(packet.jj_camera, int)
        if np.any((cams < 0) | (cams >= len(self.T_bcs))):
            raise DataError(f"factor packet: edge cameras {sorted(set(cams.tolist()))} but the backend has "
                            f"{len(self.T_bcs)} camera(s)")
        return cams

    def _camera_poses(self, T_wb: dict[int, np.ndarray]) -> dict[tuple[int, int], np.ndarray]:
        """(keyframe, camera) -> (4,4) camera-from-world of every camera of the given body poses."""
        return {(n, c): np.linalg.inv(T @ T_bc) for n, T in T_wb.items() for c, T_bc in enumerate(self.T_bcs)}

    def _dense_factor(self, kf: _Keyframe, es: list[int], packet: DenseFactorPacketPayload, fw, cams: np.ndarray,
                      T_wb: dict, T_cw: dict, feats: dict, by_frame: dict,
                      feat_stacks: dict | None = None) -> DenseVisualFactor:
        """The dense factor of source ``kf`` (its left image) over the edges ``es`` of ``packet``; nodes are
        (keyframe, camera) and the two cameras of a stereo keyframe share its body pose (``T_cw`` from
        :meth:`_camera_poses` of ``T_wb``)."""
        targets = [(by_frame[int(packet.jj[e])], int(cams[e])) for e in es]
        src = (kf.n, 0)
        use_fm = fw is not None and self.cfg.fm_scale > 0 and src in feats and all(t in feats for t in targets)
        data = EdgeData(packet.target[es].astype(float), packet.weight[es].astype(float),
                        fw[es].astype(float) if use_fm else None)
        red = reduce_source(src, T_cw, kf.disp, self.intr, targets, data, feats if use_fm else None,
                            self.cfg.fm_scale if use_fm else 0.0, frozenset(), self.cfg.depth_damping,
                            kf.disp_obs, kf.disp_weight, self.cfg.fm_gate_px, feat_stacks if use_fm else None)
        return DenseVisualFactor(red, T_wb, self.T_bc, node_keyframe=lambda nd: nd[0],
                                 node_T_bc=lambda nd: self.T_bcs[nd[1]])

    def handle(self, packet: DenseFactorPacketPayload) -> tuple[StatePayload, list[tuple[float, np.ndarray]]]:
        """A frontend packet, in wire order: poses for its non-keyframe times, the keyframe it opens (the first
        one levelled by the accelerometer, at rest velocity), then its edges.

        Returns the new state and the (t, T_wb) poses that are now final enough to write, in time order: the
        previous keyframe's estimate once a later frame arrives, then IMU predictions for ``pose_times``.
        """
        poses: list[tuple[float, np.ndarray]] = []
        times = [] if packet.pose_times is None else [float(t) for t in packet.pose_times]
        if packet.new_keyframe is not None or times:
            poses += self.flush()
        for t in times:
            T = self.predict_pose(t)
            if T is None:
                log.warning("no pose for the frame at t=%.6f (before the first keyframe or without IMU)", t)
            else:
                poses.append((t, T))
        if packet.new_keyframe is not None:
            t = float(packet.new_keyframe_t)
            depth = np.asarray(packet.new_keyframe_depth, float)
            obs = packet.observed_depth
            if not self.active and self.inertial:
                self.add_keyframe(int(packet.new_keyframe), t, depth, T_wb=self.levelled_pose(t), velocity=np.zeros(3),
                                  disp_obs=obs)
            else:
                self.add_keyframe(int(packet.new_keyframe), t, depth, disp_obs=obs, image_motion=packet.new_keyframe_flow)
        if self._global_parts and not packet.global_phase:
            log.warning("%d parts of an unfinished global iteration dropped", len(self._global_parts))
            self._global_parts = []
        if packet.global_phase:
            if packet.more_parts:
                return self._buffer_global_part(packet), poses
            if self._global_parts:
                parts, self._global_parts = [*self._global_parts, packet], []
                if any(p.iteration != packet.iteration for p in parts):
                    raise DataError("the parts of a global iteration carry different iteration numbers")
                packet = merge_edges(parts)
            # without edges: the request for every keyframe's state that opens the phase
            return (self.apply_global(packet) if len(packet.ii) else self.global_state(packet.header.stamp)), poses
        if len(packet.ii):
            return self.apply_packet(packet), poses
        return self.state(packet.header.stamp), poses

    # --------------------------------------------------------------------------------- global phase
    def all_values(self) -> gtsam.Values:
        """Current estimates of every keyframe: the global solution if there is one, else the window's."""
        return gtsam.Values(self.global_values) if self.global_values is not None else self._window_values()

    def _window_values(self) -> gtsam.Values:
        """The window's estimates, with the marginalised keyframes at their last window estimate."""
        out = gtsam.Values(self.window.retired)
        for key in self.values.keys():
            copy_state(self.values, out, key)
        return out

    def _trajectory(self, values: gtsam.Values) -> Trajectory:
        """Every keyframe so far, in order, at its pose in ``values`` (with an IMU: and its velocity and biases)."""
        kfs = [self.archive[n] for n in sorted(self.archive)]
        t, T = np.array([k.t for k in kfs]), np.stack([values.atPose3(X(k.n)).matrix() for k in kfs])
        if not self.inertial:
            return Trajectory(t, T)
        biases = [values.atConstantBias(B(k.n)) for k in kfs]
        return Trajectory(t, T, np.stack([values.atVector(V(k.n)) for k in kfs]),
                          np.stack([b.gyroscope() for b in biases]), np.stack([b.accelerometer() for b in biases]))

    def global_state(self, stamp: float = 0.0) -> StatePayload:
        """Every keyframe (oldest first) at its current estimate, with inverse depths."""
        return self._state_of([self.archive[n] for n in sorted(self.archive)], self.all_values(), stamp)

    def _buffer_global_part(self, packet: DenseFactorPacketPayload) -> StatePayload:
        """Keep one part of a global iteration sent in parts (``more_parts``) until its last part; the answer
        is an empty state (no keyframes)."""
        self._check_packet(packet)
        held = sum(p.target.nbytes + p.weight.nbytes for p in self._global_parts)
        if held + packet.target.nbytes + packet.weight.nbytes > MAX_GLOBAL_PART_BYTES:
            self._global_parts = []
            raise DataError(f"a global iteration's parts exceed {MAX_GLOBAL_PART_BYTES >> 20} MiB; parts dropped")
        self._global_parts.append(packet)
        return StatePayload(Header("state", self.packets, packet.header.stamp), np.zeros(0, np.int64), np.zeros(0),
                            np.zeros((0, 4, 4)), np.zeros((0, 3)), np.zeros((0, 3)), np.zeros((0, 3)))

    def apply_global(self, packet: DenseFactorPacketPayload) -> StatePayload:
        """One global (VI-SLAM) iteration: every keyframe's states, the first-keyframe priors, every IMU factor
        and one dense factor per source with edges in ``packet`` (temporal and spatial), solved by LM in batch;
        depths back-substituted. Returns the global state."""
        self._check_packet(packet)
        ii, jj = np.asarray(packet.ii), np.asarray(packet.jj)
        E = len(ii)
        by_frame = {kf.frame: n for n, kf in self.archive.items()}
        values = self.all_values()
        T_wb = {n: values.atPose3(X(n)).matrix() for n in self.archive}
        T_cw = self._camera_poses(T_wb)
        cams = self._edge_cameras(packet, E)
        edges: dict[int, list[int]] = {}
        for e, (fi, fj) in enumerate(zip(ii.tolist(), jj.tolist())):
            if fi in by_frame and fj in by_frame:
                edges.setdefault(by_frame[fi], []).append(e)
        graph = gtsam.NonlinearFactorGraph()
        for f in [*self.first_priors.values(), *self.imu_factors.values(), *self.zero_motion_factors.values()]:
            graph.add(f)
        dense = {}
        beat = self.heartbeat or (lambda: None)
        for n, es in edges.items():
            f = self._dense_factor(self.archive[n], es, packet, None, cams, T_wb, T_cw, {}, by_frame)
            if (gf := f.factor()) is not None:
                graph.add(gf)
                dense[n] = f
            beat()
        if not self.inertial:  # keep every pose determined even if some keyframe has no edge
            for n in self.archive:
                if n != min(self.archive):
                    graph.add(_pose_prior(n, values.atPose3(X(n)), WEAK_POSE_SIGMA))
        params = gtsam.LevenbergMarquardtParams()
        params.setMaxIterations(GLOBAL_LM_ITERATIONS)
        params.iterationHook = lambda *_: beat()
        self.global_values = gtsam.LevenbergMarquardtOptimizer(graph, values, params).optimize()
        for n, f in dense.items():
            self.archive[n].disp = f.depth_update(self.global_values, self.archive[n].disp)
        return self.global_state(packet.header.stamp)

    def global_trajectory(self) -> Trajectory | None:
        """Every keyframe at the global solution (None before a global phase)."""
        return None if self.global_values is None else self._trajectory(self.global_values)

    def imu_needed(self, packet: DenseFactorPacketPayload) -> float:
        """Time up to which IMU samples must be buffered before :meth:`handle` can process ``packet``."""
        if not self.inertial:
            return -np.inf
        t = max([float(x) for x in packet.pose_times] if packet.pose_times is not None else [], default=-np.inf)
        if packet.new_keyframe is not None:
            t = max(t, float(packet.new_keyframe_t) + (0.0 if self.active else LEVELLING_HALF_WINDOW_S))
        return t + IMU_LOOKAHEAD_S

    def flush(self) -> list[tuple[float, np.ndarray]]:
        """The newest keyframe's (t, T_wb) if it has not been handed out yet (call at the end of a run)."""
        if not self.active or self._written == self._latest().n:
            return []
        last = self._latest()
        self._written = last.n
        return [(last.t, self.values.atPose3(X(last.n)).matrix())]

    def _predict(self, prev: _Keyframe, t: float):
        """(preintegrated IMU from ``prev`` to ``t`` at ``prev``'s bias estimate, the ``gtsam.NavState`` it
        predicts at ``t`` from ``prev``'s estimate)."""
        pim = self._preintegrate(prev, t, 1.0)
        state = make_state(self.values.atPose3(X(prev.n)).matrix(), self.values.atVector(V(prev.n)))
        return pim, pim.predict(state, self.values.atConstantBias(B(prev.n)))

    def _rest_start_bias(self, prev: _Keyframe, t: float, image_motion: float | None):
        """The first keyframe pair (``prev`` -> the keyframe at ``t``): if it is still by every zero-motion
        test, with the speed predicted from the gyro bias that rest implies (the mean rate over the pair, as
        in the classic system's static start; accel bias stays zero, not separable from tilt at rest),
        (that bias as ``gtsam.imuBias.ConstantBias``, now also ``prev``'s estimate, and :meth:`_predict` at it);
        else None, nothing changed."""
        imu = self.imu.data()
        m = (imu.t >= prev.t) & (imu.t <= t)
        if not m.any():
            return None
        old = self.values.atConstantBias(B(prev.n))
        trial = make_bias(imu.gyro[m].mean(0))
        self.values.update(B(prev.n), trial)
        pim, pred = self._predict(prev, t)
        if is_still(self.cfg.zero_motion, imu, prev.t, t, image_motion, self._still_flow_grid_px(), pred.velocity()):
            return trial, pim, pred
        self.values.update(B(prev.n), old)
        return None

    def levelled_pose(self, t: float) -> np.ndarray:
        """(4,4) T_wb at the origin, yaw 0, whose roll and pitch put the mean specific force of the IMU samples
        within LEVELLING_HALF_WINDOW_S of ``t`` along world +z (exact at rest; tilted by the motion's acceleration
        otherwise, which the window's IMU factors then correct within the first-pose prior)."""
        from .vi_init import gravity_aligned_rotation

        imu = self.imu.data()
        m = np.abs(imu.t - t) <= LEVELLING_HALF_WINDOW_S
        if m.sum() < 3:
            raise DataError(f"no IMU samples around the first keyframe (t={t:.3f}) to level it")
        T = np.eye(4)
        T[:3, :3] = gravity_aligned_rotation(-imu.accel[m].mean(0), np.eye(3))
        return T

    # ---------------------------------------------------------------------------------------- outputs
    def state(self, stamp: float = 0.0) -> StatePayload:
        """The window's keyframes (oldest first) with poses, velocities, biases and inverse depths."""
        return self._state_of([self.active[n] for n in sorted(self.active)], self.values, stamp)

    def _state_of(self, kfs: list, values: gtsam.Values, stamp: float) -> StatePayload:
        K = len(kfs)
        if self.inertial:
            biases = [values.atConstantBias(B(k.n)) for k in kfs]
            vel = np.stack([values.atVector(V(k.n)) for k in kfs])
            bg, ba = np.stack([b.gyroscope() for b in biases]), np.stack([b.accelerometer() for b in biases])
        else:  # visual-only: no velocity or bias states
            vel = bg = ba = np.zeros((K, 3))
        return StatePayload(
            Header("state", self.packets, stamp), np.array([k.frame for k in kfs], np.int64),
            np.array([k.t for k in kfs]), np.stack([values.atPose3(X(k.n)).matrix() for k in kfs]),
            vel, bg, ba, {k.frame: k.disp.astype(np.float32) for k in kfs})

    def predict_pose(self, t: float) -> np.ndarray | None:
        """(4,4) T_wb at time ``t`` after the newest keyframe, by IMU propagation from its estimate (None
        before the first keyframe or without IMU up to ``t``)."""
        if not self.active:
            return None
        last = self._latest()
        if t <= last.t:
            return self.values.atPose3(X(last.n)).matrix() if t == last.t else None
        if not self.inertial:
            return self._extrapolate(t)
        if self.imu.t_last < t - MAX_EXTRAPOLATION_S:
            return None
        return state_T_wb(self._predict(last, t)[1])

    def frozen_frames(self) -> list[int]:
        """Frame indices of window keyframes whose edges are no longer used (see module notes)."""
        return sorted(k.frame for k in self.active.values() if k.frozen)

    def keyframe_trajectory(self) -> Trajectory:
        """Every keyframe so far as the window estimated it: marginalised ones at their last estimate."""
        return self._trajectory(self._window_values())

    # -------------------------------------------------------------------------------------- internals
    def _latest(self) -> _Keyframe:
        return self.active[max(self.active)]

    def _grid_shape(self) -> tuple[int, int]:
        return next(iter(self.active.values())).disp.shape if self.active else (0, 0)

    def _preintegrate(self, prev: _Keyframe, t: float, weight: float) -> gtsam.PreintegratedCombinedMeasurements:
        if self.imu.t_last < t - MAX_EXTRAPOLATION_S:
            raise DataError(f"no IMU samples up to t={t:.6f} (last at {self.imu.t_last:.6f})")
        bias = self.values.atConstantBias(B(prev.n))
        params = self.params if weight == 1.0 else weighted_params(self.params, weight)
        return preintegrate(self.imu.data(), prev.t, t, bias, params, 1.0 / self.imu.rate_hz)

    def _reweighted_imu(self, ii: np.ndarray, jj: np.ndarray, w_u: np.ndarray) -> dict[int, gtsam.NonlinearFactor]:
        """IMU factors rebuilt for consecutive window keyframes whose w^u (edge prev -> next) changed."""
        out = {}
        for e, (fi, fj) in enumerate(zip(ii.tolist(), jj.tolist())):
            ni, nj = self.by_frame.get(fi), self.by_frame.get(fj)
            if ni is None or nj is None or nj != ni + 1 or not np.isfinite(w_u[e]) or w_u[e] <= 0:
                continue
            kf = self.active[nj]
            if abs(w_u[e] - kf.imu_weight) <= IMU_WEIGHT_CHANGE * kf.imu_weight:
                continue
            kf.imu_weight = float(w_u[e])
            out[ni] = imu_factor(ni, nj, self._preintegrate(self.active[ni], kf.t, kf.imu_weight))
            self.imu_factors[ni] = out[ni]
        return out

    def _solve(self, n: int, values: gtsam.Values, factors: dict, remove: list[int]) -> None:
        self.values, consumed = self.window.update(n, values, factors, remove)
        gone = [m for m in self.active if not self.values.exists(X(m))]
        for m in gone:
            kf = self.active.pop(m)
            del self.by_frame[kf.frame]
            kf.set_appearance(None)  # the global phase has no feature-metric factor; a full-resolution map per
            # archived keyframe was most of a long run's memory (6 GB over the 1134 keyframes of MH_03)
        for h in consumed:
            src = h - VIS_HANDLE
            if h >= VIS_HANDLE and src in self.active:
                self.active[src].frozen = True
        if self.active:
            self.imu.trim_before(self.active[min(self.active)].t)
