"""Classic GTSAM VIO backend on ideal feature tracks of a synthetic world (smart factors + IMU).

Tracks come from projecting random landmarks on the room's walls, floor and ceiling with the ground-truth
trajectory (0.5 px noise, a few gross outliers), the IMU from the generator with EuRoC noise. No images
are rendered: this tests the estimator, not the frontend.

Measured over 20 s (slow motion, seeds 0, 3, 5, 11): ATE 0.55-0.73 cm stereo with either solver, 1.0-3.3 cm
mono with LM, 1.3-2.3 cm mono with iSAM2 except seed 11 (24 cm: a weak-parallax start after which iSAM2
lets the scale drift; LM recovers it). A mono static start with iSAM2 drifts as well (not tested here);
stereo static starts with either solver and mono with LM are fine.
"""

from __future__ import annotations

import numpy as np
import pytest

from dvi_common.data.types import EUROC_IMU_NOISE, Trajectory
from dvi_common.evaluation import evaluate
from dvi_common.geometry import inv_T, make_T
from dvi_common.payloads import Header, TrackedFeaturesPayload
from dvi_common.synth.generator import START_TIME_NS, SynthConfig, SyntheticWorld

from backend.classic_vio import ClassicVioBackend

PIXEL_NOISE = 0.5
OUTLIER_RATIO = 0.01  # of the observations per frame, moved by 8..40 px
N_LANDMARKS = 1500
MAX_FEATURES = 100  # per frame, like a corner tracker's budget
FRAME_RATE = 20.0
KEYFRAME_EVERY = 2  # 10 Hz keyframes
BORDER_PX = 4.0
MIN_DEPTH_M = 0.3
WINDOW = 10
RUN_S = 20.0
ATE_SEED = 5  # seeds 0, 3, 5, 9 give 1-2 cm for all four; see the module docstring for seed 11
SHORT_RUN_S = 8.0
STREAM_ORDER_RUN_S = SHORT_RUN_S  # long enough to initialise and slide the window
IMU_LEAD_S = 0.05  # ten samples at 200 Hz
INIT_BIAS_ERROR = np.array([0.0, 0.03, -0.04])  # rad/s, 0.05 in all
INIT_BIAS_STD = 0.03  # rad/s, what the alignment would report for it
INIT_BIAS_RECOVERED = 0.01  # rad/s
ATE_STEREO_M = 0.05
ATE_MONO_M = 0.10
START_S = START_TIME_NS * 1e-9
GAP_AT_S, GAP_S = 6.03, 0.1  # 100 ms without IMU samples, in the middle of a keyframe interval
GAP_ATE_M = 0.10
STILL_S, RAMP_S = 2.0, 1.5
STATIC_TILT_DEG = 1.0


def room_landmarks(world: SyntheticWorld, n: int, rng: np.random.Generator) -> np.ndarray:
    """(n,3) points on the inside of the room box (walls, floor, ceiling), area-uniform."""
    c, h = world.scene.center[0], world.scene.half[0]
    faces = [(a, s) for a in range(3) for s in (-1.0, 1.0)]
    areas = np.array([np.prod([2 * h[b] for b in range(3) if b != a]) for a, _ in faces])
    pick = rng.choice(len(faces), n, p=areas / areas.sum())
    P = rng.uniform(-1.0, 1.0, (n, 3)) * h
    for f, (a, s) in enumerate(faces):
        P[pick == f, a] = s * h[a] * 0.999
    return P @ world.scene.R[0].T + c


def simulate_tracks(world: SyntheticWorld, times: np.ndarray, stereo: bool, seed: int,
                    pixel_noise: float = PIXEL_NOISE, outlier_ratio: float = OUTLIER_RATIO):
    """Yield one TrackedFeaturesPayload per time; track id = landmark id."""
    rng = np.random.default_rng(seed)
    P = room_landmarks(world, N_LANDMARKS, rng)
    priority = rng.permutation(N_LANDMARKS)  # a fixed budget order keeps tracks persistent
    cams = world.cameras
    T_wb_all = world.body_pose(times)
    for i, (t, T_wb) in enumerate(zip(times, T_wb_all)):
        uv, ok = [], []
        for cam in cams[: 2 if stereo else 1]:
            T_cw = inv_T(T_wb @ cam.T_bc)
            pc = P @ T_cw[:3, :3].T + T_cw[:3, 3]
            z = pc[:, 2]
            u = cam.fx * pc[:, 0] / z + cam.cx
            v = cam.fy * pc[:, 1] / z + cam.cy
            ok.append((z > MIN_DEPTH_M) & (u > BORDER_PX) & (u < cam.width - BORDER_PX)
                      & (v > BORDER_PX) & (v < cam.height - BORDER_PX))
            uv.append(np.stack([u, v], 1) + rng.normal(0.0, pixel_noise, (N_LANDMARKS, 2)))
        vis = np.nonzero(ok[0])[0]
        vis = vis[np.argsort(priority[vis])][:MAX_FEATURES]
        left = uv[0][vis]
        bad = rng.random(len(vis)) < outlier_ratio
        left[bad] += rng.uniform(8.0, 40.0, (bad.sum(), 2)) * rng.choice([-1.0, 1.0], (bad.sum(), 2))
        right = np.full_like(left, np.nan)
        if stereo:
            has = ok[1][vis]
            right[has] = uv[1][vis][has]
            right[has, 1] = left[has, 1] + rng.normal(0.0, 0.1 * pixel_noise, has.sum())  # rectified rows
        yield TrackedFeaturesPayload(Header("sim", i, float(t)), i, float(t), i % KEYFRAME_EVERY == 0,
                                     vis.astype(np.int64), left, right)


class StillThenMove:
    """A trajectory that stands still for ``t_still`` s, then speeds up smoothly into ``traj``.

    Time warp phi(t): 0 before t_still, a quintic-smoothstep ramp of phi' over ``ramp`` s, then
    phi' = 1; position, velocity, acceleration and body rate follow by the chain rule, so the
    generator's exact IMU synthesis applies unchanged.
    """

    def __init__(self, traj, t_still: float, ramp: float):
        self.traj, self.t0, self.ramp = traj, t_still, ramp

    def _phi(self, t):
        t = np.asarray(t, float)
        u = np.clip((t - self.t0) / self.ramp, 0.0, 1.0)
        after = t > self.t0 + self.ramp
        phi = np.where(after, 0.5 * self.ramp + (t - self.t0 - self.ramp),
                       self.ramp * (2.5 * u**4 - 3 * u**5 + u**6))
        d1 = np.where(after, 1.0, 10 * u**3 - 15 * u**4 + 6 * u**5)
        d2 = np.where(after, 0.0, (30 * u**2 - 60 * u**3 + 30 * u**4) / self.ramp)
        return phi, d1, d2

    def position(self, t, order=0):
        phi, d1, d2 = self._phi(t)
        if order == 0:
            return self.traj.position(phi)
        if order == 1:
            return self.traj.position(phi, 1) * d1[..., None]
        return self.traj.position(phi, 2) * (d1**2)[..., None] + self.traj.position(phi, 1) * d2[..., None]

    def rotation(self, t):
        return self.traj.rotation(self._phi(t)[0])

    def pose(self, t):
        return make_T(self.rotation(t), self.position(t))

    def angular_velocity_body(self, t):
        phi, d1, _ = self._phi(t)
        return self.traj.angular_velocity_body(phi) * d1[..., None]


def run_backend(world: SyntheticWorld, sensors: str, solver: str, seed: int, imu_drop=None,
                imu_lead_s: float = 0.0):
    """Feed IMU and simulated tracks in time order (the IMU ``imu_lead_s`` ahead of each frame, as a
    process that receives it before the frame's tracks); returns the backend and the ground truth."""
    imu, _, _ = world.imu()
    keep = np.ones(len(imu), bool) if imu_drop is None else ~imu_drop(imu.t)
    t_imu, gyro, acc = imu.t[keep], imu.gyro[keep], imu.accel[keep]
    times = world.frame_times()
    be = ClassicVioBackend(world.cameras, EUROC_IMU_NOISE, solver=solver, window=WINDOW, sensors=sensors)
    j = 0
    for p in simulate_tracks(world, times, sensors == "stereo-imu", seed):
        while j < len(t_imu) and t_imu[j] <= p.t + imu_lead_s:
            be.add_imu(t_imu[j], gyro[j], acc[j])
            j += 1
        be.add_frame(p)
    return be, Trajectory(times, world.body_pose(times))


def _world(seed: int, duration: float) -> SyntheticWorld:
    return SyntheticWorld(SynthConfig(seed=seed, duration=duration, stereo=True))


@pytest.mark.parametrize("sensors,solver,limit", [
    ("stereo-imu", "isam2", ATE_STEREO_M), ("stereo-imu", "lm", ATE_STEREO_M),
    ("mono-imu", "isam2", ATE_MONO_M), ("mono-imu", "lm", ATE_MONO_M)])
def test_ate_on_ideal_tracks(sensors, solver, limit):
    seed = ATE_SEED
    be, gt = run_backend(_world(seed, RUN_S), sensors, solver, seed)
    traj = be.trajectory()
    res = evaluate(traj, gt)
    print(f"{sensors} {solver}: ATE {res.ate_rmse * 100:.2f} cm over {len(traj)} frames, "
          f"keyframes {evaluate(be.keyframe_trajectory(), gt).ate_rmse * 100:.2f} cm")
    assert be.initialised_by == "alignment"
    assert traj.t[-1] == pytest.approx(gt.t[-1])  # every frame after initialisation has an output
    assert len(traj) > 0.85 * len(gt)
    assert res.ate_rmse < limit
    st = be.estimate()
    assert st.T_wb.shape == (WINDOW, 4, 4) and st.velocities.shape == (WINDOW, 3)
    assert np.all(np.diff(st.frame_indices) > 0)


def test_estimates_do_not_depend_on_how_far_ahead_the_imu_arrived():
    """Processes mode hands the backend IMU samples past a frame before its tracks; sequential mode does
    not. Both must give the same estimates (they once differed by centimetres on a fast sequence)."""
    seed = ATE_SEED
    world = _world(seed, STREAM_ORDER_RUN_S)
    ahead, _ = run_backend(world, "mono-imu", "lm", seed, imu_lead_s=IMU_LEAD_S)
    in_step, _ = run_backend(world, "mono-imu", "lm", seed)
    a, b = ahead.keyframe_trajectory(), in_step.keyframe_trajectory()
    assert len(a) > 0 and np.array_equal(a.t, b.t)
    assert np.array_equal(a.T, b.T)


def test_a_poorly_determined_initial_gyro_bias_is_corrected(monkeypatch):
    """The alignment's gyro bias comes with its standard deviation, and the first state's bias prior is no
    tighter than that. An estimate 0.05 rad/s off (as a noisy mono SfM gave on a fast start) that reports
    its 0.03 rad/s uncertainty is then corrected by the window instead of being held for the whole run."""
    import backend.vi_init as vi_init

    seed = ATE_SEED
    world = _world(seed, SHORT_RUN_S)
    _, bg_true, _ = world.imu()
    honest = vi_init.estimate_gyro_bias

    def off(*args, **kwargs):
        bg, _ = honest(*args, **kwargs)
        return bg + INIT_BIAS_ERROR, np.full(3, INIT_BIAS_STD)

    monkeypatch.setattr(vi_init, "estimate_gyro_bias", off)
    be, _ = run_backend(world, "mono-imu", "lm", seed)
    assert be.initialised_by == "alignment"
    kf = be.keyframe_trajectory()
    err_first = np.linalg.norm(kf.gyro_bias[0] - bg_true[0])
    err_last = np.linalg.norm(kf.gyro_bias[-1] - bg_true[-1])
    print(f"gyro bias error: {err_first:.4f} rad/s at the first keyframe, {err_last:.4f} at the last")
    assert err_last < INIT_BIAS_RECOVERED


@pytest.mark.parametrize("sensors,solver", [("stereo-imu", "isam2"), ("mono-imu", "lm")])
def test_imu_gap_does_not_diverge(sensors, solver, caplog):
    seed = 12
    t_gap = START_S + GAP_AT_S

    def drop(t):
        return (t > t_gap) & (t < t_gap + GAP_S)

    with caplog.at_level("WARNING"):
        be, gt = run_backend(_world(seed, SHORT_RUN_S), sensors, solver, seed, imu_drop=drop)
    assert any("IMU gap" in r.message for r in caplog.records)
    res = evaluate(be.trajectory(), gt)
    err = np.linalg.norm(res.est_aligned.positions - res.gt_matched.positions, axis=1)
    print(f"{sensors} {solver} with a {GAP_S * 1e3:.0f} ms IMU gap: ATE {res.ate_rmse * 100:.2f} cm, "
          f"max {err.max() * 100:.2f} cm")
    assert res.ate_rmse < GAP_ATE_M


@pytest.mark.parametrize("sensors,solver", [("stereo-imu", "isam2"), ("stereo-imu", "lm"), ("mono-imu", "lm")])
def test_static_start_initialises(sensors, solver):
    seed = 13
    world = _world(seed, SHORT_RUN_S)
    world.trajectory = StillThenMove(world.trajectory, STILL_S, RAMP_S)
    be, gt = run_backend(world, sensors, solver, seed)
    traj = be.trajectory()
    assert be.initialised_by == "static"
    assert traj.t[0] < START_S + STILL_S  # initialised while standing
    up_est = traj.T[0][:3, :3].T @ [0.0, 0.0, 1.0]
    up_gt = gt.T[0][:3, :3].T @ [0.0, 0.0, 1.0]
    tilt = np.degrees(np.arccos(np.clip(up_est @ up_gt, -1.0, 1.0)))
    res = evaluate(traj, gt)
    print(f"{sensors} {solver} static start: tilt error {tilt:.2f} deg, ATE {res.ate_rmse * 100:.2f} cm")
    assert tilt < STATIC_TILT_DEG
    assert np.linalg.norm(traj.velocity[0]) < 0.02
    assert res.ate_rmse < ATE_MONO_M


def test_keyframes_that_only_turn_the_camera_stay_plain_frames():
    """The frontend marks keyframes by raw parallax (it has no IMU); the backend takes the gyro's rotation
    out and keeps a frontend keyframe as a plain frame when what is left is small, unless tracks were lost
    or time passed."""
    import gtsam
    from gtsam.symbol_shorthand import B

    from backend.classic_vio import _Keyframe
    from dvi_common.synth.generator import rig_cameras

    cam = rig_cameras(376, 240, False)[0]
    be = ClassicVioBackend([cam], EUROC_IMU_NOISE, solver="lm", window=WINDOW, sensors="mono-imu")
    rate = np.array([0.0, 0.0, 0.8])  # rad/s about body z (the camera's -y): a fast pan
    t0 = 1.0
    for t in np.arange(t0 - 0.05, t0 + 1.0, 0.005):
        be.add_imu(float(t), rate, np.array([0.0, 0.0, 9.81]))
    rng = np.random.default_rng(0)
    uv_kf = np.c_[rng.uniform(20, 356, 60), rng.uniform(20, 220, 60)]
    be._keyframes = [_Keyframe(0, t0, 0, {i: uv for i, uv in enumerate(uv_kf)})]
    be._estimate = gtsam.Values()
    be._estimate.insert(B(0), gtsam.imuBias.ConstantBias())

    def payload(t, uv, ids=None):
        ids = np.arange(len(uv)) if ids is None else ids
        return TrackedFeaturesPayload(Header("features", 1, t), 1, t, True, ids.astype(np.int64), uv,
                                      np.full_like(uv, np.nan))

    def turned(dt):
        """Pixels of the keyframe's points at infinity after turning for dt seconds at ``rate``."""
        R_bc = cam.T_bc[:3, :3]
        R_b = gtsam.Rot3.Expmap(rate * dt).matrix()  # body at t0 <- body now
        R_c0c1 = R_bc.T @ R_b @ R_bc
        rays = np.c_[(uv_kf - [cam.cx, cam.cy]) / [cam.fx, cam.fy], np.ones(len(uv_kf))] @ R_c0c1  # R^T r
        return np.c_[cam.fx * rays[:, 0] / rays[:, 2] + cam.cx, cam.fy * rays[:, 1] / rays[:, 2] + cam.cy]

    dt = 0.15
    moved = turned(dt)
    assert np.linalg.norm(moved - uv_kf, axis=1).mean() > 25.0  # raw parallax: the frontend's keyframe
    assert be._only_turned(payload(t0 + dt, moved))  # but the turn explains it
    assert be.turn_only_keyframes == 1
    assert not be._only_turned(payload(t0 + dt, moved + [20.0, 0.0]))  # parallax the turn does not explain
    assert not be._only_turned(payload(t0 + 0.6, turned(0.6)))  # too long since the last state
    few = np.arange(20)
    assert not be._only_turned(payload(t0 + dt, moved[few], few))  # most of the state's tracks are gone
