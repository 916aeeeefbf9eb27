"""Synthetic visual-inertial sequences and training clips.

Everything derives from one integer seed through independent ``SeedSequence`` streams (scene, trajectory,
IMU, per-frame image noise), so a sequence is reproducible bit for bit and frames can be rendered in any
order or in parallel workers.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

from ..data.types import EUROC_IMU_NOISE, ImuData, ImuNoise, PinholeCamera
from ..geometry import make_T
from .imu import simulate_imu
from .render import pixel_rays, render
from .replay import load_recording
from .scene import ROOM_MARGIN_M, Scene, random_scene
from .textures import TextureBank, build_texture_bank
from .trajectory import SmoothTrajectory

HFOV_FOCAL_RATIO = 0.61
"""fx / width: about EuRoC's 78 degree horizontal field of view."""
STEREO_BASELINE_M = 0.11  # EuRoC's baseline
R_BODY_CAM = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
"""Body (x fwd, y left, z up) from optical camera (x right, y down, z fwd)."""
T_BODY_CAM0_OFFSET = np.array([0.05, 0.03, -0.02])  # camera lever arm in body (m)
FLIGHT_RADIUS_M = 1.6
IMAGE_NOISE_STD = 1.5  # grey levels, before quantisation
START_TIME_NS = 1_000_000_000  # first timestamp, nonzero like a real recording
CLIP_MEAN_FLOW_GRID_PX = (1.0, 4.0)
"""Range of the target mean optical flow between consecutive clip frames, in 1/8-grid pixels (DROID-SLAM
samples training frames by flow in the same way): enough parallax to constrain the poses, small enough for
the correlation lookup to find from a zero-motion start."""
FLOW_GRID_STRIDE = 8  # full-resolution pixels per grid pixel of the network
MAX_CLIP_FRAME_STEP = 12  # camera frames (20 Hz) between clip frames at most (0.6 s)
FLOW_PROBE_STRIDE = 4  # every 4th pixel of the first frame's depth probes the flow of a candidate step
CLIP_BLUR_PROB = 0.5  # share of training clips with blurred images
CLIP_BLUR_SIGMA_MAX = 1.2  # pixels at the clip resolution
CLIP_EXPOSURE_JITTER_MAX = 0.08
EXPOSURE_STREAM = 1_000  # spawn key of the per-frame gain stream (camera streams use 0, 1)
FLOW_PAIR_MAX_FACTOR = 2.0  # no consecutive pair may move more than this times the target flow
FLIGHT_Z_M = (0.9, 1.9)  # the standard flight's heights (m above the floor)
MIN_FLIGHT_Z_M = 0.1  # lowest flight height: the camera hangs 2 cm below the body and must stay above the floor
MAX_CAMERA_PITCH_RAD = 1.4  # a mount pitched further would look (nearly) straight down or up
WORLD_VARIETIES = ("standard", "wide")
CLIP_BRIGHTNESS_LIMITS = (0.02, 0.95)  # a clip's target mean brightness (grey / 255) must lie inside these
"""Training-world families: ``standard`` (every committed checkpoint before session 25), ``wide`` adds low
passes over the floor, a camera mount pitched down and rooms up to about four times larger (what a MAV's
flight shows and our standard worlds do not; README, "Clips of the flight"): half-extents up to 11 m against
5 m, about 4-5x the floor area."""
WIDE_FLIGHT_LOW_M = (0.3, 1.2)  # wide worlds: lowest flight height drawn from here
WIDE_FLIGHT_SPAN_M = (0.3, 1.0)  # ... and the band of heights above it
WIDE_PITCHED_PROB = 0.5  # wide worlds: share with the camera mount pitched down
WIDE_PITCH_MAX_RAD = 0.6  # ... by up to this much (34 deg)
WIDE_ROOM_MARGIN_MAX_M = 9.0  # wide worlds: extra half-extent drawn up to this
_STREAMS = ("scene", "trajectory", "imu", "image", "exposure")
DEFAULT_DURATION_S = 30.0


@dataclass
class SynthConfig:
    """What to generate. Defaults: 20 Hz camera, 200 Hz IMU with EuRoC noise."""

    seed: int = 0
    duration: float | None = DEFAULT_DURATION_S  # seconds; None only for a replay (the whole recording)
    motion: str = "slow"
    stereo: bool = False
    width: int = 376
    height: int = 240
    camera_rate_hz: float = 20.0
    imu_rate_hz: float = 200.0
    imu_noise: ImuNoise | None = field(default_factory=lambda: EUROC_IMU_NOISE)
    image_noise_std: float = IMAGE_NOISE_STD
    texture_seed: int = 0
    blur_sigma: float = 0.0  # Gaussian blur (pixels) of the radiance before sensor noise (optics, motion)
    exposure_jitter: float = 0.0  # std of a per-frame relative gain (auto-exposure flicker)
    replay: str | None = None  # a recorded flight (ASL folder with imu0 + ground truth) instead of a random one
    replay_camera: str | None = None  # cam0 sensor.yaml of the recording's rig, when the recording has none
    # the shape of a random flight's world (a replay flies its recording in a room sized to it: unused there)
    flight_z: tuple[float, float] = FLIGHT_Z_M  # (low, high) heights of a synthetic flight, m
    camera_pitch: float = 0.0  # rad: cam0's mount pitched down about the body y axis (0: looking level)
    room_margin: tuple[float, float] = ROOM_MARGIN_M  # range of the room's extra half-extent, m


def flight_shape_problem(flight_z: tuple[float, float], camera_pitch: float,
                         room_margin: tuple[float, float] = ROOM_MARGIN_M) -> str | None:
    """What is wrong with a random flight's heights (m), camera pitch (rad) and room margin (m), or None."""
    low, high = (float(v) for v in flight_z)
    if not (MIN_FLIGHT_Z_M <= low <= high and np.isfinite(high)):
        return f"flight heights want {MIN_FLIGHT_Z_M} <= low <= high (m), got {low:g} {high:g}"
    if not abs(camera_pitch) < MAX_CAMERA_PITCH_RAD:
        return f"camera pitch must be within +-{np.degrees(MAX_CAMERA_PITCH_RAD):.0f} deg, got {np.degrees(camera_pitch):g}"
    lo, hi = room_margin
    if not (0.0 < lo <= hi and np.isfinite(hi)):
        return f"room_margin wants 0 < low <= high (m), got {tuple(room_margin)}"
    return None


def _streams(seed: int) -> dict[str, np.random.SeedSequence]:
    return dict(zip(_STREAMS, np.random.SeedSequence(seed).spawn(len(_STREAMS))))


def rig_cameras(width: int, height: int, stereo: bool, T_bc0: np.ndarray | None = None,
                pitch: float = 0.0) -> list[PinholeCamera]:
    """Ideal (undistorted, rectified) cameras of the synthetic rig; ``T_bc0`` (4,4) overrides cam0's
    body-from-camera (a replayed recording's rig); else ``pitch`` (rad) tilts the mount down about body y."""
    f = HFOV_FOCAL_RATIO * width
    cx, cy = (width - 1) / 2.0, (height - 1) / 2.0
    if T_bc0 is None:
        c, s = np.cos(pitch), np.sin(pitch)
        R_pitch = np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])  # +pitch turns body x towards -z
        T_bc0 = make_T(R_pitch @ R_BODY_CAM, T_BODY_CAM0_OFFSET)
    cams = [PinholeCamera("cam0", width, height, f, f, cx, cy, np.zeros(4), T_bc0)]
    if stereo:
        T_bc1 = T_bc0 @ make_T(np.eye(3), [STEREO_BASELINE_M, 0.0, 0.0])
        cams.append(PinholeCamera("cam1", width, height, f, f, cx, cy, np.zeros(4), T_bc1))
    return cams


class SyntheticWorld:
    """Scene + trajectory + rig for one seed; renders frames on demand.

    With ``config.replay`` the trajectory, camera times, IMU and cam0 extrinsic are those of a recorded
    flight (:mod:`.replay`) and the seed draws only the room around it.

    Attributes:
        config, scene, trajectory, cameras, bank; exposure: per-sequence gain; recording (replay only).
    """

    def __init__(self, config: SynthConfig):
        self.config = config
        s = _streams(config.seed)
        self.bank: TextureBank = build_texture_bank(config.texture_seed)
        self.recording = None
        self._t0 = START_TIME_NS * 1e-9  # trajectory time zero (absolute s)
        if config.replay:
            rec = self.recording = load_recording(config.replay, config.replay_camera, config.duration)
            self.trajectory = rec.trajectory  # already on absolute times
            self._t0 = 0.0
            self.scene: Scene = random_scene(np.random.default_rng(s["scene"]), self.bank, rec.flight_radius,
                                             rec.flight_z)
            self.cameras = rig_cameras(config.width, config.height, config.stereo, rec.T_bc)
        else:
            if config.duration is None:
                raise ValueError("a synthetic flight needs a duration (None is for a replay only)")
            problem = flight_shape_problem(config.flight_z, config.camera_pitch, config.room_margin)
            if problem:
                raise ValueError(problem)
            z = tuple(config.flight_z)
            self.trajectory = SmoothTrajectory(np.random.default_rng(s["trajectory"]), config.motion,
                                               max_radius=FLIGHT_RADIUS_M, z_range=z)
            self.scene = random_scene(np.random.default_rng(s["scene"]), self.bank, FLIGHT_RADIUS_M, z,
                                      room_margin=tuple(config.room_margin))
            self.cameras = rig_cameras(config.width, config.height, config.stereo, pitch=config.camera_pitch)
        self.exposure = float(np.random.default_rng(s["exposure"]).uniform(0.75, 1.25))
        self._image_seed = s["image"]
        self._rays = pixel_rays(config.width, config.height, self.cameras[0].K)

    def frame_times(self) -> np.ndarray:
        """(F,) camera timestamps (s), on the IMU clock grid (a replay: the recorded ones)."""
        if self.recording is not None:
            return self.recording.frame_times.copy()
        c = self.config
        n = int(np.floor(c.duration * c.camera_rate_hz + 1e-9)) + 1
        return START_TIME_NS * 1e-9 + np.arange(n) / c.camera_rate_hz

    def imu_times(self) -> np.ndarray:
        """(M,) IMU sample times (s) (a replay: the recorded ones)."""
        if self.recording is not None:
            return self.recording.imu.t.copy()
        c = self.config
        n = int(np.floor(c.duration * c.imu_rate_hz + 1e-9)) + 1
        return START_TIME_NS * 1e-9 + np.arange(n) / c.imu_rate_hz

    def local_time(self, t: np.ndarray) -> np.ndarray:
        """Seconds since the trajectory origin for absolute times ``t``."""
        return np.asarray(t) - self._t0

    def body_pose(self, t: np.ndarray) -> np.ndarray:
        """(N,4,4) ``T_wb`` at absolute times ``t``."""
        return self.trajectory.pose(self.local_time(t))

    def imu(self, noisy: bool = True) -> tuple[ImuData, np.ndarray, np.ndarray]:
        """IMU over the whole sequence and the true biases; ``noisy=False`` gives exact measurements.

        A replay returns the recorded IMU, whose biases are unknown (NaN), and cannot be exact."""
        if self.recording is not None:
            if not noisy:
                raise ValueError("a replayed recording has only its real (noisy) IMU")
            imu = self.recording.imu
            unknown = np.full((len(imu), 3), np.nan)
            return ImuData(imu.t.copy(), imu.gyro.copy(), imu.accel.copy(), list(imu.gaps)), unknown, unknown.copy()
        t = self.imu_times()
        rng = np.random.default_rng(_streams(self.config.seed)["imu"])
        data, bg, ba = simulate_imu(self.trajectory, self.local_time(t),
                                    self.config.imu_noise if noisy else None, rng)
        data.t = t
        return data, bg, ba

    def render_view(self, t: float, cam_index: int = 0) -> tuple[np.ndarray, np.ndarray]:
        """Noise-free radiance (H,W) float32 (exposure applied) and z-depth (H,W) of a camera at time t."""
        cam = self.cameras[cam_index]
        T_wc = self.body_pose(np.array([t]))[0] @ cam.T_bc
        rad, depth = render(self.scene, self.bank, T_wc, cam.K, cam.width, cam.height, self._rays)
        return rad * self.exposure, depth

    def render_frame(self, index: int, t: float) -> tuple[list[np.ndarray], np.ndarray]:
        """Grey uint8 images for every camera and cam0's z-depth (metres) for frame ``index``."""
        c = self.config
        images, depth0 = [], None
        gain = 1.0
        if c.exposure_jitter > 0:  # one gain per frame, shared by the rig's cameras
            frame_rng = np.random.default_rng(np.random.SeedSequence(
                self._image_seed.entropy, spawn_key=self._image_seed.spawn_key + (index, EXPOSURE_STREAM)))
            gain = max(0.0, 1.0 + c.exposure_jitter * frame_rng.standard_normal())
        for k in range(len(self.cameras)):
            rad, depth = self.render_view(t, k)
            if c.blur_sigma > 0:
                rad = cv2.GaussianBlur(rad, (0, 0), c.blur_sigma)
            rng = np.random.default_rng(np.random.SeedSequence(
                self._image_seed.entropy, spawn_key=self._image_seed.spawn_key + (index, k)))
            img = rad * (255.0 * gain) + rng.normal(0.0, c.image_noise_std, rad.shape)
            images.append(np.clip(np.rint(img), 0, 255).astype(np.uint8))
            if k == 0:
                depth0 = depth
        return images, depth0


@dataclass
class Clip:
    """A short training clip rendered in memory.

    Attributes:
        images: (N,H,W) float32 grey in [0,1]; depths: (N,H,W) float32 z-depth (m).
        T_wc: (N,4,4) camera poses; T_wb: (N,4,4) body poses; T_bc: (4,4).
        K: (3,3); times: (N,) s; velocities: (N,3) world-frame body velocity.
        imu: IMU samples from the first to the last frame; gyro_bias, accel_bias: (M,3) true biases.
    """

    images: np.ndarray
    depths: np.ndarray
    T_wc: np.ndarray
    T_wb: np.ndarray
    T_bc: np.ndarray
    K: np.ndarray
    times: np.ndarray
    velocities: np.ndarray
    imu: ImuData
    gyro_bias: np.ndarray
    accel_bias: np.ndarray


def probe_points(depth: np.ndarray, K: np.ndarray, T_wc: np.ndarray, stride: int = FLOW_PROBE_STRIDE) -> np.ndarray:
    """World points (3,M) behind every ``stride``-th pixel of a z-depth map (H,W) seen from ``T_wc``."""
    H, W = depth.shape
    v, u = np.mgrid[0:H:stride, 0:W:stride]
    z = depth[v, u]
    ok = np.isfinite(z) & (z > 0)
    X_c = (np.linalg.inv(K) @ np.stack([u[ok], v[ok], np.ones(ok.sum())]).astype(float)) * z[ok]
    return T_wc[:3, :3] @ X_c + T_wc[:3, 3:4]


def mean_flow_px(X_w: np.ndarray, K: np.ndarray, T_wc_a: np.ndarray, T_wc_b: np.ndarray, width: int,
                 height: int) -> float:
    """Mean image motion (full-resolution pixels) from view a to view b of the world points (3,M) that view
    a sees; inf when a sees none of them or b sees none in front (the views share nothing)."""
    def project(T_wc):
        X = T_wc[:3, :3].T @ (X_w - T_wc[:3, 3:4])
        front = X[2] > 1e-3
        x = (K @ (X / np.where(front, X[2], 1.0)))[:2]
        return x, front

    xa, fa = project(T_wc_a)
    xb, fb = project(T_wc_b)
    seen = fa & (xa[0] >= 0) & (xa[0] <= width - 1) & (xa[1] >= 0) & (xa[1] <= height - 1)
    both = seen & fb
    if not both.any():
        return float("inf")
    return float(np.hypot(*(xb[:, both] - xa[:, both])).mean())


def pick_frame_step(X_w: np.ndarray, K: np.ndarray, T_wc: np.ndarray, n_frames: int, target_px: float,
                    width: int, height: int) -> int:
    """Smallest step (camera frames) whose mean consecutive-pair flow reaches ``target_px``, stopping short
    of a step where some pair moves more than ``FLOW_PAIR_MAX_FACTOR`` x target (or the first pair loses the
    scene).

    Args:
        X_w: (3,M) probe points from the first frame; T_wc: (S,4,4) camera poses at every camera frame from
            the clip start, S > (n_frames-1) * max step.
    """
    max_step = (len(T_wc) - 1) // (n_frames - 1)
    best = 1
    for k in range(1, max_step + 1):
        flows = np.array([mean_flow_px(X_w, K, T_wc[p * k], T_wc[(p + 1) * k], width, height)
                          for p in range(n_frames - 1)])
        # later views may look away from the first frame's points (inf): judge on the pairs that see them
        seen = flows[np.isfinite(flows)]
        if not np.isfinite(flows[0]) or seen.max() > FLOW_PAIR_MAX_FACTOR * target_px:
            break
        best = k
        if seen.mean() >= target_px:
            break
    return best


def draw_world_shape(rng: np.random.Generator, variety: str) -> dict:
    """SynthConfig fields (``flight_z``, ``camera_pitch``, ``room_margin``) of one training world of the
    family ``variety`` (:data:`WORLD_VARIETIES`); ``standard`` draws nothing (its clips stay as they were)."""
    if variety not in WORLD_VARIETIES:
        raise ValueError(f"world variety must be one of {WORLD_VARIETIES}, got {variety!r}")
    if variety == "standard":
        return {}
    low = float(rng.uniform(*WIDE_FLIGHT_LOW_M))
    pitched = rng.random() < WIDE_PITCHED_PROB
    pitch = float(rng.uniform(0.0, WIDE_PITCH_MAX_RAD))  # drawn either way: one draw count per world
    return dict(flight_z=(low, low + float(rng.uniform(*WIDE_FLIGHT_SPAN_M))),
                camera_pitch=pitch if pitched else 0.0,
                room_margin=(ROOM_MARGIN_M[0], float(rng.uniform(ROOM_MARGIN_M[1], WIDE_ROOM_MARGIN_MAX_M))))


def brightness_range_problem(value) -> str | None:
    """What is wrong with a clip brightness range ``(low, high)`` (mean grey / 255), or None."""
    try:
        lo, hi = (float(v) for v in value)
    except (TypeError, ValueError):
        return f"brightness_range wants [low, high] (mean grey level / 255), got {value!r}"
    if not CLIP_BRIGHTNESS_LIMITS[0] <= lo <= hi <= CLIP_BRIGHTNESS_LIMITS[1]:
        return f"brightness_range wants {CLIP_BRIGHTNESS_LIMITS[0]} <= low <= high <= {CLIP_BRIGHTNESS_LIMITS[1]}, got {value!r}"
    return None


def random_clip(seed: int, n_frames: int = 7, width: int = 200, height: int = 128,
                motion: str | None = None, frame_step: int | None = None, noisy_imu: bool = True,
                flow_range: tuple[float, float] = CLIP_MEAN_FLOW_GRID_PX, variety: str = "standard",
                brightness_range: tuple[float, float] | None = None) -> Clip:
    """Render an ``n_frames`` clip from a fresh random world (scene, textures, motion all from ``seed``).

    Args:
        seed: world seed; training draws a new one per step, evaluation uses held-out seeds.
        motion: ``slow`` / ``fast`` or None to draw one.
        frame_step: camera frames (at 20 Hz) between clip frames, or None to pick it by optical flow: a
            target mean flow is drawn from ``flow_range`` (grid pixels) and the smallest step (up to
            ``MAX_CLIP_FRAME_STEP``) whose first-pair flow reaches it is used.
        variety: the world family (:func:`draw_world_shape`); its draws come after the standard ones, so a
            seed's standard clip is the same as before the option.
        brightness_range: None keeps the renderer's exposure (our rooms render dark: mean grey about 0.25 of
            full scale, where real cameras deliver 0.2-0.6); else a target mean brightness drawn
            log-uniformly from it sets the clip's exposure (from its first frame; bright clips saturate, as
            real ones do, and the sensor noise stays in grey levels). Drawn after everything else, so the
            rest of the clip is as without it.
    """
    rng = np.random.default_rng([seed, 7919])
    motion = motion or str(rng.choice(["slow", "fast"]))
    target_px = float(rng.uniform(*flow_range)) * FLOW_GRID_STRIDE
    max_step = frame_step or MAX_CLIP_FRAME_STEP
    noise_std, texture_seed = float(rng.uniform(0.5, 3.0)), int(rng.integers(0, 4))
    blur = float(rng.uniform(0.0, CLIP_BLUR_SIGMA_MAX)) if rng.random() < CLIP_BLUR_PROB else 0.0
    jitter = float(rng.uniform(0.0, CLIP_EXPOSURE_JITTER_MAX))
    start_frame = int(rng.integers(0, 8))
    cfg = SynthConfig(seed=seed, duration=(n_frames - 1) * max_step / 20.0 + 0.5, motion=motion, width=width,
                      height=height, image_noise_std=noise_std, texture_seed=texture_seed, blur_sigma=blur,
                      exposure_jitter=jitter, **draw_world_shape(rng, variety))
    world = SyntheticWorld(cfg)
    t_start = START_TIME_NS * 1e-9 + start_frame / cfg.camera_rate_hz
    first_images, first_depth = world.render_frame(0, t_start)
    if brightness_range is not None:
        problem = brightness_range_problem(brightness_range)
        if problem:
            raise ValueError(problem)
        target = float(np.exp(rng.uniform(*np.log(np.asarray(brightness_range, dtype=np.float64)))))
        # the exposure is linear in the radiance, so one rescale from the first frame's mean reaches the target
        world.exposure *= target / max(float(first_images[0].mean()) / 255.0, 1.0 / 255.0)
        first_images, first_depth = world.render_frame(0, t_start)
    K, T_bc = world.cameras[0].K, world.cameras[0].T_bc
    step = frame_step
    if step is None:
        T_wc = world.body_pose(t_start + np.arange((n_frames - 1) * max_step + 1) / cfg.camera_rate_hz) @ T_bc
        step = pick_frame_step(probe_points(first_depth, K, T_wc[0]), K, T_wc, n_frames, target_px, width,
                               height)
    times = t_start + np.arange(n_frames) * step / cfg.camera_rate_hz
    imgs, deps = [first_images[0].astype(np.float32) / 255.0], [first_depth]
    for i, t in enumerate(times[1:], start=1):
        images, depth = world.render_frame(i, float(t))
        imgs.append(images[0].astype(np.float32) / 255.0)
        deps.append(depth)
    T_wb = world.body_pose(times)
    imu, bg, ba = world.imu(noisy=noisy_imu)
    m = (imu.t >= times[0] - 1e-9) & (imu.t <= times[-1] + 1e-9)
    vel = world.trajectory.position(world.local_time(times), order=1)
    return Clip(np.stack(imgs), np.stack(deps), T_wb @ T_bc, T_wb, T_bc, K, times, vel,
                ImuData(imu.t[m], imu.gyro[m], imu.accel[m]), bg[m], ba[m])
