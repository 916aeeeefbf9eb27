"""Classic GTSAM visual-inertial odometry backend (DESIGN.md sections 4 and 6).

Inputs: IMU samples (:meth:`ClassicVioBackend.add_imu`) and the classic frontend's
:class:`~dvi_common.payloads.TrackedFeaturesPayload` per frame (:meth:`ClassicVioBackend.add_frame`).
Keyframes get states X(k) (``T_wb``), V(k), B(k); consecutive keyframes are joined by a
``CombinedImuFactor``; every feature track is one smart factor on the keyframe poses that observe it
(the landmark is eliminated inside the factor):

- mono: ``SmartProjectionPoseFactorCal3_S2`` with ``body_P_sensor = T_bc``;
- stereo: ``SmartProjectionRigFactorPinholePoseCal3_S2`` with the rig {cam0: T_bc0, cam1: T_bc1}: one
  landmark per track seen by both cameras, right observations simply absent where unmatched. (The
  wheel's ``gtsam_unstable.SmartStereoProjectionPoseFactor`` needs both pixels of every observation.)

Smart factors only take an isotropic noise model, so robustness is done around them: an observation
that re-projects further than ``outlier_px`` from the track's triangulation is removed (gated against
the IMU-predicted pose when it arrives), the remaining misfit sets a Huber weight by inflating the
factor's sigma (IRLS), and factors that become degenerate, far, behind a camera or outliers are left
out / removed.

Marginalisation: when a keyframe leaves the window, every smart factor touching it goes into the prior
with it (it cannot lose one view: the landmark lives inside the factor). The track then restarts from
its observations at the keyframes still in the window (``reuse_observations``), so those are counted
twice, in the prior and in the new factor - the approximation VINS-Mono makes when it re-anchors a
feature. The consistent alternative, restarting from the next observation only, leaves the window
without vision right after initialisation (all tracks share the first keyframe and are marginalised
together; mono tracks need two new views and parallax to come back): on our mono runs iSAM2 then lost
the scale (ATE 14-40 cm instead of 1.5 cm). Dropping only the leaving keyframe's observation from each
factor keeps no visual information in the prior and drifted 8-12 cm in 10 s even with stereo.

Initialisation (section 4): keyframes are buffered until either the IMU and the tracks show a static
start (gravity from the mean force, zero velocity, gyro bias from the mean rate) or a small gyro-aided
SfM over the buffered keyframes (+ stereo scale) allows VINS-Mono alignment; then all buffered
keyframes enter the window with priors on the first state. Non-keyframes get their pose by IMU
propagation from the latest keyframe estimate.
"""

from __future__ import annotations

import dataclasses
import logging
from dataclasses import dataclass, field

import gtsam
import numpy as np
from gtsam.symbol_shorthand import B, V, X

from dvi_common.data.tables import STAMP_EPS_S
from dvi_common.data.types import ImuNoise, PinholeCamera, Trajectory
from dvi_common.geometry import GRAVITY_MAGNITUDE, inv_T
from dvi_common.payloads import Header, StatePayload, TrackedFeaturesPayload

from .imu import imu_factor, make_bias, make_state, preintegrate, preintegration_params, propagate, state_T_wb
from .imu_buffer import ImuBuffer
from .priors import pose_prior
from .vi_init import InitialisationError, ViInitResult, align_visual_inertial, is_static, static_init
from .visual_sfm import sfm_poses, stereo_scale
from .window_solvers import Isam2Window, LmWindow, SolverOptions
from .zero_motion import ZeroMotionConfig, still_in_run, zero_motion_factors

log = logging.getLogger(__name__)

SOLVERS = ("isam2", "lm")
SENSORS = ("stereo-imu", "mono-imu")
_MAX_GATE_REMOVALS = 2  # observations a rebuild may drop from one track
INIT_LM_ITERATIONS_PER_KEYFRAME = 2  # while the buffered keyframes are added for the refinement
INIT_REFINE_ITERATIONS = 30
MIN_SHARED_TRACKS = 10  # tracks two frames must share before their median motion says anything


@dataclass
class ClassicVioConfig:
    """Backend tuning.

    Vision:
        pixel_sigma: isotropic measurement sigma (px). huber_k: Huber threshold in sigmas of the RMS
        misfit. outlier_px: gate on a single observation's re-projection error.
        max_landmark_distance_m: farther triangulations are ignored. dynamic_outlier_px: GTSAM's own
        rejection inside the smart factor (a track whose worst error exceeds it contributes nothing).
        min_parallax_deg: a mono track enters once its rays span this angle.
    Initialisation:
        init_keyframes: keyframes buffered before the first alignment attempt; static_init_keyframes: a
        static start (IMU and features at rest) initialises after this many; max_init_keyframes: the buffer
        slides beyond this. max_scale_rel_std: mono alignment accepted below this relative scale std.
        init_retry_every: after a failed attempt, retry every this many keyframes.
    Keyframes (after initialisation):
        keyframe_min_parallax_px: a frontend keyframe becomes a state only if its tracks moved this much
            since the last state once the gyro's rotation is taken out (0 keeps every frontend keyframe).
            The frontend has no IMU, so its parallax includes rotation: in a fast turn it marks nearly
            every frame, and a window of 10 such keyframes spans half a second, too short to hold the
            gauge (on the replayed MH_03 flight the whole LM window turned 10 degrees in yaw in 0.6 s).
        keyframe_min_tracked_ratio, keyframe_max_interval_s: a frontend keyframe is kept anyway when
            fewer of the last state's tracks survive, or when this long has passed since it.
        static_flow_px: median track motion over the buffer below which a static IMU window counts; the
            same threshold between two keyframes gates the zero-motion update (``zero_motion``).
        prior_*: sigmas of the priors on the first state (rotation rad, position m, velocity m/s after
        alignment / static start, gyro bias rad/s, accel bias m/s^2).
        prior_yaw_sigma: the first state's heading (rotation about world z), rad; None leaves it at
            ``prior_rot_sigma``. The heading is a gauge freedom (:func:`backend.priors.pose_prior`); held at
            0.02 rad it let the window turn as a whole on the replayed MH_03 flight (stereo LM: 0.389 m ATE,
            against 0.112 m with 1e-4).
        init_refine: batch VI-BA over the initial keyframes before they enter the window.
    Marginalisation:
        reuse_observations: a track whose factor was marginalised restarts from its observations
            still in the window (see the module docstring).
    IMU:
        gyro_bias_walk_scale: factor on the gyro bias random walk, like VINS-Mono's EuRoC setting
            (1e-4 against the datasheet's 1.9e-5). With the datasheet value the bias link between
            keyframes 0.1 s apart carries ~3e10 information, ten orders above the weakest mono
            directions; the factor lowers the window's condition number (it did not by itself cure
            the iSAM2 failure noted in :class:`~backend.window_solvers.Isam2Window`).
    """

    pixel_sigma: float = 1.0
    huber_k: float = 1.345
    outlier_px: float = 4.0
    max_landmark_distance_m: float = 20.0
    dynamic_outlier_px: float = 10.0
    min_parallax_deg: float = 1.0
    init_keyframes: int = 10
    static_init_keyframes: int = 3  # a static start initialises as soon as this many keyframes agree
    max_init_keyframes: int = 30
    max_scale_rel_std: float = 0.1
    static_flow_px: float = 1.5
    prior_rot_sigma: float = 0.02
    prior_yaw_sigma: float | None = 1e-4
    prior_pos_sigma: float = 1e-3
    prior_vel_sigma: float = 0.1
    prior_vel_sigma_static: float = 0.01
    prior_gyro_bias_sigma: float = 5e-3
    prior_accel_bias_sigma: float = 0.1
    init_refine: bool = True
    reuse_observations: bool = True
    init_retry_every: int = 3
    keyframe_min_parallax_px: float = 15.0
    keyframe_min_tracked_ratio: float = 0.6
    keyframe_max_interval_s: float = 0.5
    gyro_bias_walk_scale: float = 5.0
    zero_motion: ZeroMotionConfig = field(default_factory=ZeroMotionConfig)
    solver: SolverOptions = field(default_factory=SolverOptions)


@dataclass
class FrameEstimate:
    """Online estimate for one frame: ``T_wb`` (4,4), world velocity (3,)."""

    frame_index: int
    t: float
    T_wb: np.ndarray
    velocity: np.ndarray
    is_keyframe: bool


@dataclass
class _Track:
    obs: dict[int, tuple[np.ndarray, np.ndarray | None]] = field(default_factory=dict)  # k -> (left, right)
    handle: int | None = None
    factor: gtsam.NonlinearFactor | None = None
    last_seen: int = -1


@dataclass
class _Keyframe:
    k: int
    t: float
    frame_index: int
    uv: dict[int, np.ndarray] = field(default_factory=dict)  # track id -> left-image pixel


def median_track_motion(a: dict[int, np.ndarray], b: dict[int, np.ndarray]) -> float:
    """Median pixel displacement of the tracks (id -> (2,) left-image pixel) seen in both ``a`` and ``b``; inf
    when fewer than MIN_SHARED_TRACKS are (the median: robust to the frontend's few gross outliers, but not
    to a handful of survivors deciding for an image whose other tracks were lost)."""
    common = [i for i in a if i in b]
    if len(common) < MIN_SHARED_TRACKS:
        return np.inf
    return float(np.median([np.linalg.norm(b[i] - a[i]) for i in common]))


def _left_tracks(payload: TrackedFeaturesPayload) -> dict[int, np.ndarray]:
    """Track id -> (2,) left-image pixel of one frame's features."""
    return {int(i): uv for i, uv in zip(payload.track_ids, payload.uv_left)}


class ClassicVioBackend:
    """Smart-factor + CombinedImuFactor sliding-window VIO.

    Args:
        cameras: rectified pinhole cameras with ``T_bc``; cam0 (and cam1 for stereo).
        imu_noise: continuous-time IMU noise.
        solver: ``isam2`` (IncrementalFixedLagSmoother) or ``lm`` (batch LM + marginal prior).
        window: keyframes in the window.
        sensors: ``stereo-imu`` or ``mono-imu``.
        config: further tuning (its ``solver.window`` is replaced by ``window``).
    """

    def __init__(self, cameras: list[PinholeCamera], imu_noise: ImuNoise, solver: str = "isam2",
                 window: int = 10, sensors: str = "stereo-imu", config: ClassicVioConfig | None = None,
                 gravity: float = GRAVITY_MAGNITUDE):
        if solver not in SOLVERS:
            raise ValueError(f"solver must be one of {SOLVERS}, got {solver!r}")
        if sensors not in SENSORS:
            raise ValueError(f"sensors must be one of {SENSORS}, got {sensors!r}")
        self.stereo = sensors == "stereo-imu"
        if self.stereo and len(cameras) < 2:
            raise ValueError("stereo-imu needs two cameras")
        if window < 2:
            raise ValueError("window must hold at least 2 keyframes")
        self.config = config or ClassicVioConfig()
        self.config.solver.window = window
        self.cameras = cameras[:2] if self.stereo else cameras[:1]
        self.imu_noise = imu_noise
        self.gravity = gravity
        self._params = preintegration_params(dataclasses.replace(
            imu_noise, gyro_random_walk=imu_noise.gyro_random_walk * self.config.gyro_bias_walk_scale), gravity)
        self._imu = ImuBuffer(imu_noise.rate_hz)
        self._solver = (Isam2Window if solver == "isam2" else LmWindow)(self.config.solver)
        self._cal = [gtsam.Cal3_S2(c.fx, c.fy, 0.0, c.cx, c.cy) for c in self.cameras]
        self._smart_params = self._make_smart_params()
        self._rig = None
        if self.stereo:
            self._rig = gtsam.CameraSetPinholePoseCal3_S2()
            for c, cal in zip(self.cameras, self._cal):
                self._rig.push_back(gtsam.PinholePoseCal3_S2(gtsam.Pose3(c.T_bc), cal))
        self._pending: list[TrackedFeaturesPayload] = []
        self._init_buffer: list[TrackedFeaturesPayload] = []
        self._keyframes: list[_Keyframe] = []
        self._next_k = 0
        self._next_handle = 0
        self._estimate = gtsam.Values()
        self._tracks: dict[int, _Track] = {}
        self._history: dict[int, tuple[float, int, np.ndarray, np.ndarray, np.ndarray, np.ndarray]] = {}
        self._frames: list[FrameEstimate] = []
        self._emitted = 0
        self._seq = 0
        self.initialised_by: str | None = None  # "static" or "alignment"
        self.zero_motion_keyframes = 0  # keyframes that got a zero-motion update (backend.zero_motion)
        self.turn_only_keyframes = 0  # frontend keyframes kept as plain frames (see _only_turned)
        self._quiet_from: float | None = None  # start of the current run of still-looking keyframe pairs
        self._gyro_cache: dict[tuple[float, float], np.ndarray] = {}
        self._poses: dict[int, np.ndarray] = {}
        self._first_gyro_bias_sigma = np.full(3, self.config.prior_gyro_bias_sigma)  # set at initialisation

    # ------------------------------------------------------------------------------ public API
    def add_imu(self, t: float, gyro, accel) -> list[FrameEstimate]:
        """Add one body-frame IMU sample; returns estimates of frames that were waiting for it."""
        self._imu.add(float(t), np.asarray(gyro, float), np.asarray(accel, float))
        out = []
        while self._pending and self._pending[0].t <= self._imu.t_last:
            est = self._process(self._pending.pop(0))
            if est is not None:
                out.append(est)
        return out

    def add_frame(self, payload: TrackedFeaturesPayload) -> FrameEstimate | None:
        """Add one frame's tracks. Returns its estimate, or None before initialisation (or while the
        IMU has not reached the frame time yet: it is processed by a later :meth:`add_imu`)."""
        if self._pending or payload.t > self._imu.t_last:
            self._pending.append(payload)
            return None
        return self._process(payload)

    def estimate(self) -> StatePayload:
        """Current estimate of the keyframes in the window."""
        ks = self._keyframes
        st = [self._state(kf.k) for kf in ks]
        bs = [self._bias(kf.k) for kf in ks]
        self._seq += 1
        return StatePayload(
            Header("backend", self._seq, ks[-1].t if ks else 0.0),
            np.array([kf.frame_index for kf in ks], dtype=np.int64), np.array([kf.t for kf in ks]),
            np.array([state_T_wb(s) for s in st]).reshape(-1, 4, 4),
            np.array([s.velocity() for s in st]).reshape(-1, 3),
            np.array([b.gyroscope() for b in bs]).reshape(-1, 3),
            np.array([b.accelerometer() for b in bs]).reshape(-1, 3))

    @property
    def pending_frames(self) -> int:
        """Frames still waiting for IMU up to their timestamp."""
        return len(self._pending)

    @property
    def initialised(self) -> bool:
        """Whether the window holds states (initialisation succeeded)."""
        return bool(self._keyframes)

    def trajectory(self) -> Trajectory:
        """Online per-frame poses as they were output (keyframes right after their update)."""
        f = self._frames
        return Trajectory(np.array([e.t for e in f]), np.array([e.T_wb for e in f]).reshape(-1, 4, 4),
                          np.array([e.velocity for e in f]).reshape(-1, 3))

    def keyframe_trajectory(self) -> Trajectory:
        """Every keyframe's latest estimate (final for keyframes that left the window)."""
        self._record_window()
        ks = sorted(self._history)
        h = [self._history[k] for k in ks]
        return Trajectory(np.array([e[0] for e in h]), np.array([e[2] for e in h]).reshape(-1, 4, 4),
                          np.array([e[3] for e in h]).reshape(-1, 3), np.array([e[4] for e in h]).reshape(-1, 3),
                          np.array([e[5] for e in h]).reshape(-1, 3))

    # ------------------------------------------------------------------------------ frames
    def _process(self, payload: TrackedFeaturesPayload) -> FrameEstimate | None:
        if not self._keyframes:
            if payload.is_keyframe:
                self._init_buffer.append(payload)
                n = len(self._init_buffer) - self.config.init_keyframes
                early_static = (n < 0 and len(self._init_buffer) >= self.config.static_init_keyframes
                                and self._static_buffer(self._init_buffer))
                if early_static or (n >= 0 and (n % self.config.init_retry_every == 0
                                                or len(self._init_buffer) >= self.config.max_init_keyframes)):
                    self._try_initialise()
            return self._frames[-1] if self._keyframes and payload.is_keyframe else None
        if payload.is_keyframe and not self._only_turned(payload):
            self._add_keyframe(payload)
            kf = self._keyframes[-1]
            s = self._state(kf.k)
            est = FrameEstimate(payload.frame_index, payload.t, state_T_wb(s), s.velocity(), True)
        else:
            kf = self._keyframes[-1]
            s, bias = self._state(kf.k), self._bias(kf.k)
            if payload.t > kf.t:
                s = propagate(s, bias, preintegrate(self._imu.data(), kf.t, payload.t, bias, self._params))
            est = FrameEstimate(payload.frame_index, payload.t, state_T_wb(s), s.velocity(), False)
        self._frames.append(est)
        self._imu.trim_before(self._keyframes[-1].t)
        return est

    # ------------------------------------------------------------------------------ initialisation
    def _try_initialise(self) -> None:
        buf = self._init_buffer
        try:
            init, how = self._initial_states(buf)
        except InitialisationError as exc:
            log.info("initialisation deferred: %s", exc)
            if len(buf) >= self.config.max_init_keyframes:
                buf.pop(0)
            return
        self.initialised_by = how
        self._first_gyro_bias_sigma = self._gyro_bias_prior_sigma(init)
        log.info("initialised (%s) with %d keyframes", how, len(buf))
        self._init_buffer, self._gyro_cache = [], {}
        bias = make_bias(init.gyro_bias, init.accel_bias)
        states = [(make_state(T, v), bias) for T, v in zip(init.T_wb, init.velocities)]
        if how == "alignment" and self.config.init_refine:
            states = self._refine_initial_states(buf, states)
        for p, st in zip(buf, states):
            self._add_keyframe(p, st, static=how == "static")
            s = self._state(self._keyframes[-1].k)
            self._frames.append(FrameEstimate(p.frame_index, p.t, state_T_wb(s), s.velocity(), True))

    def _gyro_bias_prior_sigma(self, init: ViInitResult) -> np.ndarray:
        """(3,) sigma of the first state's gyro-bias prior: the configured one, or the alignment's own
        standard deviation where that is larger. A prior tighter than the estimate locked in the bias of
        a noisy mono SfM (0.08 rad/s off on a fast synthetic start) for the whole run."""
        sigma = np.full(3, self.config.prior_gyro_bias_sigma)
        if init.gyro_bias_std is not None:
            sigma = np.maximum(sigma, np.asarray(init.gyro_bias_std, float))
            if np.any(sigma > self.config.prior_gyro_bias_sigma):
                log.info("initial gyro bias %s +- %s rad/s (alignment)", np.round(init.gyro_bias, 4),
                         np.round(sigma, 4))
        return sigma

    def _refine_initial_states(self, buf, states):
        """Joint visual-inertial refinement of the aligned states by batch LM over all buffered
        keyframes (the linear alignment leaves mono scale errors of 5-20 % on slow motion, which an
        incremental iSAM2 start does not recover from)."""
        solver, zero_motion_before = self._solver, self.zero_motion_keyframes
        self._solver = LmWindow(SolverOptions(window=len(buf) + 1, lm_iterations=INIT_LM_ITERATIONS_PER_KEYFRAME))
        for p, st in zip(buf, states):
            self._add_keyframe(p, st, static=False)
        est = self._solver.refine(INIT_REFINE_ITERATIONS)
        out = [(gtsam.NavState(est.atPose3(X(kf.k)), est.atVector(V(kf.k))), est.atConstantBias(B(kf.k)))
               for kf in self._keyframes]
        self._solver, self._keyframes, self._tracks = solver, [], {}
        self.zero_motion_keyframes = zero_motion_before  # the refinement's keyframes are added again after this
        self._estimate, self._next_k, self._history = gtsam.Values(), 0, {}
        return out

    def _static_buffer(self, buf: list[TrackedFeaturesPayload]) -> bool:
        """Whether the buffered keyframes show a body at rest: near-zero feature motion and a static IMU."""
        times = np.array([p.t for p in buf])
        flow = median_track_motion(_left_tracks(buf[0]), _left_tracks(buf[-1]))
        return flow < self.config.static_flow_px and is_static(self._imu.data(), times[0], times[-1], self.gravity)

    def pop_new_estimates(self) -> list[FrameEstimate]:
        """Online estimates made since the last call, in time order (after initialisation this includes
        the buffered keyframes, estimated then); each frame appears once."""
        out = self._frames[self._emitted:]
        self._emitted = len(self._frames)
        return out

    def _initial_states(self, buf: list[TrackedFeaturesPayload]) -> tuple[ViInitResult, str]:
        imu = self._imu.data()
        times = np.array([p.t for p in buf])
        obs = [{int(i): uv for i, uv in zip(p.track_ids, p.uv_left)} for p in buf]
        if self._static_buffer(buf):
            st = static_init(imu, times[0], times[-1], t_state=times[0], gravity=self.gravity)
            n = len(buf)
            return ViInitResult(times, np.repeat(st.T_wb, n, axis=0), np.zeros((n, 3)), st.gyro_bias,
                                st.accel_bias, 1.0, st.gravity_v, st.R_wv), "static"
        cam0 = self.cameras[0]
        R_bc = cam0.T_bc[:3, :3]
        R_b0b = [np.eye(3)]
        for t0, t1 in zip(times[:-1], times[1:]):
            R_b0b.append(R_b0b[-1] @ self._gyro_rotation(t0, t1))
        R_c0c = np.stack([R_bc.T @ R @ R_bc for R in R_b0b])
        T_vc, points = sfm_poses(obs, cam0.K, R_c0c)
        if self.stereo:
            obs_r = [{int(i): uv for i, uv in zip(p.track_ids, p.uv_right) if np.isfinite(uv[0])} for p in buf]
            baseline = float(np.linalg.norm((inv_T(cam0.T_bc) @ self.cameras[1].T_bc)[:3, 3]))
            T_vc = T_vc.copy()
            T_vc[:, :3, 3] *= stereo_scale(obs, obs_r, T_vc, points, cam0.K, baseline)
        res = align_visual_inertial(times, T_vc, cam0.T_bc, imu, self.imu_noise, mono=not self.stereo,
                                    gravity=self.gravity, params=self._params,
                                    max_scale_rel_std=self.config.max_scale_rel_std)
        return res, "alignment"

    def _gyro_rotation(self, t0: float, t1: float) -> np.ndarray:
        """Zero-bias gyro rotation R_b(t0)b(t1), cached (initialisation retries reuse it)."""
        key = (t0, t1)
        if key not in self._gyro_cache:
            self._gyro_cache[key] = preintegrate(self._imu.data(), t0, t1, None, self._params).deltaRij().matrix()
        return self._gyro_cache[key]

    # ------------------------------------------------------------------------------ keyframes
    def _handle(self) -> int:
        self._next_handle += 1
        return self._next_handle

    def _add_keyframe(self, payload: TrackedFeaturesPayload,
                      init: tuple[gtsam.NavState, gtsam.imuBias.ConstantBias] | None = None,
                      static: bool = False) -> None:
        cfg = self.config
        k = self._next_k
        self._next_k += 1
        factors: dict[int, gtsam.NonlinearFactor] = {}
        if self._keyframes:
            prev = self._keyframes[-1]
            bias_prev = self._bias(prev.k)
            pim = preintegrate(self._imu.data(), prev.t, payload.t, bias_prev, self._params)
            factors[self._handle()] = imu_factor(prev.k, k, pim)
            state, bias = init if init is not None else (propagate(self._state(prev.k), bias_prev, pim), bias_prev)
            uv = _left_tracks(payload)
            still, self._quiet_from = still_in_run(cfg.zero_motion, self._quiet_from, self._imu.data(), prev.t,
                                                   payload.t, median_track_motion(prev.uv, uv), cfg.static_flow_px,
                                                   state.velocity(), self.gravity)
            if still:
                for f in zero_motion_factors(prev.k, k, cfg.zero_motion):
                    factors[self._handle()] = f
                self.zero_motion_keyframes += 1
        else:
            state, bias = init
            vsig = cfg.prior_vel_sigma_static if static else cfg.prior_vel_sigma
            bsig = np.r_[np.full(3, cfg.prior_accel_bias_sigma), self._first_gyro_bias_sigma]
            factors[self._handle()] = pose_prior(X(k), state.pose(), cfg.prior_rot_sigma, cfg.prior_pos_sigma,
                                                 cfg.prior_yaw_sigma)
            factors[self._handle()] = gtsam.PriorFactorVector(V(k), state.velocity(),
                                                              gtsam.noiseModel.Isotropic.Sigma(3, vsig))
            factors[self._handle()] = gtsam.PriorFactorConstantBias(B(k), bias, gtsam.noiseModel.Diagonal.Sigmas(bsig))
        values = gtsam.Values()
        values.insert(X(k), state.pose())
        values.insert(V(k), state.velocity())
        values.insert(B(k), bias)
        self._keyframes.append(_Keyframe(k, payload.t, payload.frame_index, _left_tracks(payload)))
        work = gtsam.Values(self._estimate)
        work.insert(values)
        self._poses = {kf.k: work.atPose3(X(kf.k)).matrix() for kf in self._keyframes}
        self._T_cw = {k: [inv_T(T @ cam.T_bc)[:3] for cam in self.cameras] for k, T in self._poses.items()}
        new_smart, remove = self._update_tracks(k, payload, work)
        factors.update(new_smart)
        self._estimate, consumed = self._solver.update(k, values, factors, remove)
        self._after_marginalisation(consumed)

    def _only_turned(self, payload: TrackedFeaturesPayload) -> bool:
        """Whether a frontend keyframe is no new view for the window: most of the last state's tracks are
        still seen, little time passed, and with the gyro's rotation since the last state removed they
        moved less than ``keyframe_min_parallax_px`` (mean over the shared tracks, left camera)."""
        cfg = self.config
        if cfg.keyframe_min_parallax_px <= 0:
            return False
        kf = self._keyframes[-1]
        if payload.t - kf.t >= cfg.keyframe_max_interval_s - STAMP_EPS_S:
            return False
        now = _left_tracks(payload)
        shared = [tid for tid in now if tid in kf.uv]
        if len(shared) < max(MIN_SHARED_TRACKS, cfg.keyframe_min_tracked_ratio * len(kf.uv)):
            return False
        cam = self.cameras[0]
        pim = preintegrate(self._imu.data(), kf.t, payload.t, self._bias(kf.k), self._params)
        R_bc = cam.T_bc[:3, :3]
        R_c0c1 = R_bc.T @ pim.deltaRij().matrix() @ R_bc  # camera at the state <- camera now
        uv_now = np.array([now[tid] for tid in shared], dtype=np.float64)
        uv_kf = np.array([kf.uv[tid] for tid in shared], dtype=np.float64)
        rays = np.c_[(uv_now[:, 0] - cam.cx) / cam.fx, (uv_now[:, 1] - cam.cy) / cam.fy, np.ones(len(shared))]
        turned = rays @ R_c0c1.T  # where the rays of now pointed in the state's camera (points at infinity)
        ahead = turned[:, 2] > 0
        if not ahead.any():
            return False
        pred = np.c_[cam.fx * turned[ahead, 0] / turned[ahead, 2] + cam.cx,
                     cam.fy * turned[ahead, 1] / turned[ahead, 2] + cam.cy]
        parallax = float(np.linalg.norm(pred - uv_kf[ahead], axis=1).mean())
        if parallax < cfg.keyframe_min_parallax_px:
            self.turn_only_keyframes += 1
            return True
        return False

    # ------------------------------------------------------------------------------ smart factors
    def _make_smart_params(self) -> gtsam.SmartProjectionParams:
        p = gtsam.SmartProjectionParams()
        p.setLinearizationMode(gtsam.LinearizationMode.HESSIAN)  # the rig factor supports only this
        p.setDegeneracyMode(gtsam.DegeneracyMode.ZERO_ON_DEGENERACY)
        p.setLandmarkDistanceThreshold(self.config.max_landmark_distance_m)
        p.setDynamicOutlierRejectionThreshold(self.config.dynamic_outlier_px)
        return p

    def _build(self, obs: dict, sigma: float) -> gtsam.NonlinearFactor:
        noise = gtsam.noiseModel.Isotropic.Sigma(2, sigma)
        if self.stereo:
            f = gtsam.SmartProjectionRigFactorPinholePoseCal3_S2(noise, self._rig, self._smart_params)
            for k, (uvl, uvr) in sorted(obs.items()):
                f.add(uvl, X(k), 0)
                if uvr is not None:
                    f.add(uvr, X(k), 1)
            return f
        f = gtsam.SmartProjectionPoseFactorCal3_S2(noise, self._cal[0], gtsam.Pose3(self.cameras[0].T_bc),
                                                   self._smart_params)
        for k, (uvl, _) in sorted(obs.items()):
            f.add(uvl, X(k))
        return f

    def _reprojection_errors(self, obs: dict, P: np.ndarray) -> dict[int, float]:
        """Worst pixel error (over the rig's cameras) per keyframe observation of world point P."""
        ks = list(obs)
        worst = np.zeros(len(ks))
        for c, cam in enumerate(self.cameras):
            idx = [i for i, k in enumerate(ks) if obs[k][c] is not None]
            if not idx:
                continue
            T = np.stack([self._T_cw[ks[i]][c] for i in idx])  # (n,3,4) camera-from-world
            uv = np.stack([obs[ks[i]][c] for i in idx])
            pc = T[:, :, :3] @ P + T[:, :, 3]
            z = pc[:, 2]
            e = np.hypot(cam.fx * pc[:, 0] / z + cam.cx - uv[:, 0], cam.fy * pc[:, 1] / z + cam.cy - uv[:, 1])
            worst[idx] = np.maximum(worst[idx], np.where(z > 0, e, np.inf))
        return dict(zip(ks, worst.tolist()))

    def _parallax_ok(self, obs: dict) -> bool:
        """Mono: the observation rays (world frame) span at least ``min_parallax_deg``."""
        if self.stereo:
            return True
        cam = self.cameras[0]
        ks = list(obs)
        uv = np.array([obs[k][0] for k in ks])
        R_wc = np.stack([self._poses[k][:3, :3] for k in ks]) @ cam.T_bc[:3, :3]
        rays = np.einsum("nij,nj->ni", R_wc, np.c_[(uv[:, 0] - cam.cx) / cam.fx, (uv[:, 1] - cam.cy) / cam.fy,
                                                   np.ones(len(ks))])
        rays /= np.linalg.norm(rays, axis=1, keepdims=True)
        c = np.clip(rays @ rays.T, -1.0, 1.0)
        return float(np.degrees(np.arccos(c.min()))) >= self.config.min_parallax_deg

    def _factor_for(self, obs: dict, values: gtsam.Values) -> tuple[gtsam.NonlinearFactor | None, dict]:
        """Gate, weight and build a smart factor from observations ``obs`` (k -> (left, right)).

        Returns the factor (None while it carries no information) and the observations kept: gated
        ones are removed; a triangulation behind a camera or beyond GTSAM's outlier threshold keeps only
        the newest observation (the track restarts).
        """
        cfg = self.config
        obs = dict(obs)
        min_views = 1 if self.stereo else 2
        for _ in range(_MAX_GATE_REMOVALS + 1):
            n_views = sum(1 + (r is not None) for _, r in obs.values())
            if len(obs) < min_views or n_views < 2 or not self._parallax_ok(obs):
                return None, obs
            f = self._build(obs, cfg.pixel_sigma)
            res = f.point(values)
            if not res.valid():
                if res.behindCamera() or res.outlier():
                    newest = max(obs)
                    obs = {newest: obs[newest]}
                return None, obs
            P = np.asarray(res.get())
            if not np.all(np.isfinite(P)):
                return None, obs
            errs = self._reprojection_errors(obs, P)
            worst = max(errs, key=errs.get)
            if errs[worst] <= cfg.outlier_px:
                rms = float(np.sqrt(np.mean(np.square(list(errs.values())))))
                thr = cfg.huber_k * cfg.pixel_sigma
                if rms > thr:  # Huber weight thr/rms as a sigma inflation
                    f = self._build(obs, cfg.pixel_sigma * np.sqrt(rms / thr))
                return f, obs
            del obs[worst]
        return None, obs

    def _update_tracks(self, k: int, payload: TrackedFeaturesPayload,
                       values: gtsam.Values) -> tuple[dict[int, gtsam.NonlinearFactor], list[int]]:
        """New smart factors (handle -> factor) and handles to remove, for keyframe k.

        Tracks observed at k are rebuilt (gated, weighted); live factors of unobserved tracks are kept
        unless their triangulation went behind a camera or out of bounds.
        """
        new: dict[int, gtsam.NonlinearFactor] = {}
        remove: list[int] = []
        touched = set()
        for tid, uvl, uvr in zip(payload.track_ids, payload.uv_left, payload.uv_right):
            tr = self._tracks.setdefault(int(tid), _Track())
            right = uvr.copy() if self.stereo and np.all(np.isfinite(uvr)) else None
            tr.obs[k] = (uvl.copy(), right)
            tr.last_seen = k
            touched.add(int(tid))
        for tid, tr in list(self._tracks.items()):
            if tid not in touched:
                if tr.handle is not None and not self._still_valid(tr, values):
                    remove.append(tr.handle)
                    tr.handle, tr.factor, tr.obs = None, None, {}
                if tr.handle is None and tr.last_seen < k - 1:
                    del self._tracks[tid]  # lost and carrying nothing
                continue
            f, tr.obs = self._factor_for(tr.obs, values)
            if tr.handle is not None:
                remove.append(tr.handle)
                tr.handle, tr.factor = None, None
            if f is not None:
                tr.handle, tr.factor = self._handle(), f
                new[tr.handle] = f
        return new, remove

    def _still_valid(self, tr: _Track, values: gtsam.Values) -> bool:
        res = tr.factor.point(values)
        return not (res.behindCamera() or res.outlier())

    def _after_marginalisation(self, consumed: list[int]) -> None:
        """Tracks whose factor went into the prior restart; observations at dropped keyframes go."""
        gone = set(consumed)
        k_min = self._keyframes[-1].k - self._solver.options.window + 1
        self._record_window()  # keyframes just marginalised keep their estimate from the previous update
        self._keyframes = [kf for kf in self._keyframes if kf.k >= k_min]
        for tr in self._tracks.values():
            if tr.handle is not None and tr.handle in gone:
                tr.handle, tr.factor = None, None
                tr.obs = {k: o for k, o in tr.obs.items() if k >= k_min} if self.config.reuse_observations else {}
            elif tr.obs and min(tr.obs) < k_min:
                tr.obs = {k: o for k, o in tr.obs.items() if k >= k_min}

    # ------------------------------------------------------------------------------ state access
    def _state(self, k: int) -> gtsam.NavState:
        return gtsam.NavState(self._estimate.atPose3(X(k)), self._estimate.atVector(V(k)))

    def _bias(self, k: int) -> gtsam.imuBias.ConstantBias:
        return self._estimate.atConstantBias(B(k))

    def _record_window(self) -> None:
        """Store the current estimates of the window keyframes."""
        for kf in self._keyframes:
            if not self._estimate.exists(X(kf.k)):
                continue
            s, b = self._state(kf.k), self._bias(kf.k)
            self._history[kf.k] = (kf.t, kf.frame_index, state_T_wb(s), s.velocity(), b.gyroscope(), b.accelerometer())
