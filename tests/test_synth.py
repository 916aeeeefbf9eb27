"""Synthetic generator: geometric consistency of images/depth/poses, exact IMU, determinism, ASL output."""

from __future__ import annotations

import numpy as np
import pytest

from dvi_common.data.euroc import EurocSequence
from dvi_common.geometry import inv_T
from dvi_common.synth.asl_writer import write_asl
from dvi_common.synth.generator import (CLIP_MEAN_FLOW_GRID_PX, MAX_CLIP_FRAME_STEP, SynthConfig, SyntheticWorld,
                                       mean_flow_px, probe_points, random_clip)
from dvi_common.synth.imu import GRAVITY_W
from scipy.spatial.transform import Rotation

SMALL = dict(width=160, height=100)


@pytest.fixture(scope="module")
def asl_seq(tmp_path_factory):
    out = tmp_path_factory.mktemp("synth")
    write_asl(SynthConfig(seed=5, duration=2.0, stereo=True, motion="fast", **SMALL), out, workers=2,
              progress=False)
    return EurocSequence(out)


def _warp(depth_i, K, T_ji):
    """Pixel coordinates in j of every pixel of i, and the z in j."""
    h, w = depth_i.shape
    u, v = np.meshgrid(np.arange(w), np.arange(h))
    rays = np.linalg.inv(K) @ np.stack([u.ravel(), v.ravel(), np.ones(u.size)])
    X = rays * depth_i.ravel()
    Xj = T_ji[:3, :3] @ X + T_ji[:3, 3:4]
    uv = (K @ (Xj / Xj[2]))[:2]
    return uv[0].reshape(h, w), uv[1].reshape(h, w), Xj[2].reshape(h, w)


def _bilinear(img, x, y):
    import cv2

    return cv2.remap(img.astype(np.float32), x.astype(np.float32), y.astype(np.float32), cv2.INTER_LINEAR)


def test_frames_consistent_with_depth_and_poses(asl_seq):
    seq = asl_seq
    cam = seq.camera
    gt = seq.ground_truth
    errs_warp, errs_rand = [], []
    rng = np.random.default_rng(0)
    for k in range(0, len(seq) - 1, 8):
        fi, fj = seq.frame(k), seq.frame(k + 1)
        Ti = gt.T[np.argmin(np.abs(gt.t - fi.t))] @ cam.T_bc
        Tj = gt.T[np.argmin(np.abs(gt.t - fj.t))] @ cam.T_bc
        x, y, zj = _warp(fi.depth, cam.K, inv_T(Tj) @ Ti)
        # keep pixels that land inside j and are not occluded there (depth agrees)
        inside = (x > 1) & (x < cam.width - 2) & (y > 1) & (y < cam.height - 2)
        dj = _bilinear(fj.depth, x, y)
        visible = inside & (np.abs(dj - zj) < 0.02 * zj)
        assert visible.mean() > 0.3
        Ii = fi.images["cam0"].astype(np.float32)
        Ij_w = _bilinear(fj.images["cam0"], x, y)
        errs_warp.append(np.abs(Ij_w - Ii)[visible])
        perm = rng.permutation(visible.sum())
        errs_rand.append(np.abs(Ij_w[visible][perm] - Ii[visible]))
    e_w = np.concatenate(errs_warp).mean()
    e_r = np.concatenate(errs_rand).mean()
    assert e_w < 0.25 * e_r, (e_w, e_r)
    assert e_w < 6.0  # grey levels: noise (1.5) plus interpolation at texture edges


def test_stereo_pair_consistent(asl_seq):
    seq = asl_seq
    c0, c1 = seq.cameras
    f = seq.frame(3)
    x, y, _ = _warp(f.depth, c0.K, inv_T(c1.T_bc) @ c0.T_bc)
    assert np.allclose(y, np.mgrid[0:c0.height, 0:c0.width][0], atol=1e-6)  # rectified: same rows
    inside = (x > 1) & (x < c0.width - 2)
    I1 = _bilinear(f.images["cam1"], x, y)
    err = np.abs(I1 - f.images["cam0"].astype(np.float32))[inside]
    assert np.median(err) < 4.0


def test_noise_free_imu_integrates_to_ground_truth():
    """gtsam preintegration of the exact IMU reproduces the GT pose within 1 cm over 2 s."""
    import gtsam

    world = SyntheticWorld(SynthConfig(seed=11, duration=3.0, motion="fast", **SMALL))
    imu, _, _ = world.imu(noisy=False)
    params = gtsam.PreintegrationParams.MakeSharedU(-GRAVITY_W[2])
    params.setAccelerometerCovariance(np.eye(3) * 1e-8)
    params.setGyroscopeCovariance(np.eye(3) * 1e-8)
    params.setIntegrationCovariance(np.eye(3) * 1e-8)
    t0, t1 = imu.t[40], imu.t[40 + 400]  # 2 s
    pim = gtsam.PreintegratedImuMeasurements(params, gtsam.imuBias.ConstantBias())
    for k in range(40, 440):
        dt = imu.t[k + 1] - imu.t[k]
        # midpoint samples: gtsam holds each measurement constant over its interval
        pim.integrateMeasurement(0.5 * (imu.accel[k] + imu.accel[k + 1]), 0.5 * (imu.gyro[k] + imu.gyro[k + 1]), dt)
    T0 = world.body_pose(np.array([t0]))[0]
    v0 = world.trajectory.position(world.local_time(np.array([t0])), order=1)[0]
    state = gtsam.NavState(gtsam.Rot3(T0[:3, :3]), T0[:3, 3], v0)
    pred = pim.predict(state, gtsam.imuBias.ConstantBias())
    T1 = world.body_pose(np.array([t1]))[0]
    moved = np.linalg.norm(T1[:3, 3] - T0[:3, 3])
    assert moved > 0.5  # the test means something only if the body really moved
    assert np.linalg.norm(pred.pose().translation() - T1[:3, 3]) < 0.01
    dR = pred.pose().rotation().matrix().T @ T1[:3, :3]
    assert np.linalg.norm(Rotation.from_matrix(dR).as_rotvec()) < 1e-3


def test_angular_velocity_matches_numerical_derivative():
    world = SyntheticWorld(SynthConfig(seed=2, motion="fast", **SMALL))
    tr = world.trajectory
    t = np.linspace(0.5, 20.0, 50)
    h = 1e-5
    R0, R1 = tr.rotation(t - h), tr.rotation(t + h)
    num = np.stack([Rotation.from_matrix(a.T @ b).as_rotvec() / (2 * h) for a, b in zip(R0, R1)])
    assert np.allclose(tr.angular_velocity_body(t), num, atol=1e-6)
    acc_num = (tr.position(t + h, 1) - tr.position(t - h, 1)) / (2 * h)
    assert np.allclose(tr.position(t, 2), acc_num, atol=1e-5)


def test_trajectory_stays_in_free_space():
    for seed in range(6):
        for motion in ("slow", "fast"):
            world = SyntheticWorld(SynthConfig(seed=seed, motion=motion, **SMALL))
            ts = world.frame_times()[::10]
            p = world.body_pose(ts)[:, :3, 3]
            assert np.hypot(p[:, 0], p[:, 1]).max() <= world.scene.flight_radius
            _, depth = world.render_view(float(ts[len(ts) // 2]))
            assert depth.min() > 0.2 and np.isfinite(depth).all()


def test_noisy_imu_statistics():
    world = SyntheticWorld(SynthConfig(seed=4, duration=20.0, **SMALL))
    clean, _, _ = world.imu(noisy=False)
    noisy, bg, ba = world.imu(noisy=True)
    n = world.config.imu_noise
    resid = noisy.gyro - clean.gyro - bg
    expected = n.gyro_noise_density * np.sqrt(world.config.imu_rate_hz)
    assert abs(resid.std() / expected - 1.0) < 0.05
    resid_a = noisy.accel - clean.accel - ba
    assert abs(resid_a.std() / (n.accel_noise_density * np.sqrt(world.config.imu_rate_hz)) - 1.0) < 0.05
    # specific force of a hovering-ish body is about g
    assert abs(np.linalg.norm(clean.accel, axis=1).mean() - 9.81) < 1.0


def test_deterministic_by_seed_and_independent_of_workers(tmp_path):
    cfg = SynthConfig(seed=9, duration=0.5, **SMALL)
    a = write_asl(cfg, tmp_path / "a", workers=1, progress=False)
    b = write_asl(cfg, tmp_path / "b", workers=2, progress=False)
    for sub in ("cam0/data", "depth0/data"):
        fa = sorted((a / sub).iterdir())
        fb = sorted((b / sub).iterdir())
        assert [f.name for f in fa] == [f.name for f in fb]
        assert all(x.read_bytes() == y.read_bytes() for x, y in zip(fa, fb))
    for table in ("imu0/data.csv", "state_groundtruth_estimate0/data.csv"):
        assert (a / table).read_text() == (b / table).read_text()
    c = write_asl(SynthConfig(seed=10, duration=0.5, **SMALL), tmp_path / "c", workers=1, progress=False)
    assert (a / "imu0/data.csv").read_text() != (c / "imu0/data.csv").read_text()


def test_asl_output_reads_back(asl_seq):
    seq = asl_seq
    info = seq.info()
    assert info["cameras"] == {"cam0": 41, "cam1": 41}
    assert info["imu_samples"] == 401 and info["has_ground_truth"] and info["has_depth"]
    assert info["resolution"] == [SMALL["width"], SMALL["height"]]
    assert np.all(np.diff(seq.frame_times) > 0)
    gt = seq.ground_truth
    assert gt.velocity is not None and np.allclose(np.diff(gt.positions, axis=0) / np.diff(gt.t)[:, None],
                                                   0.5 * (gt.velocity[1:] + gt.velocity[:-1]), atol=2e-3)


def test_random_clip_shapes_and_variety():
    c1 = random_clip(100, n_frames=7, width=96, height=64)
    c2 = random_clip(101, n_frames=7, width=96, height=64)
    assert c1.images.shape == (7, 64, 96) and c1.depths.shape == (7, 64, 96)
    assert c1.T_wc.shape == (7, 4, 4) and np.allclose(c1.T_wc, c1.T_wb @ c1.T_bc)
    assert 0.0 <= c1.images.min() and c1.images.max() <= 1.0
    assert not np.allclose(c1.images, c2.images)
    assert len(c1.imu) >= 6 * 10
    assert np.array_equal(random_clip(100, n_frames=7, width=96, height=64).images, c1.images)


def test_mean_flow_of_a_pure_translation_is_exact():
    K = np.array([[100.0, 0, 49.5], [0, 100.0, 31.5], [0, 0, 1]])
    depth = np.full((64, 100), 2.0)
    T_a = np.eye(4)
    X_w = probe_points(depth, K, T_a)
    T_b = np.eye(4)
    T_b[0, 3] = 0.1  # camera moves 0.1 m right: every point at 2 m shifts 100 * 0.1 / 2 = 5 px left
    assert mean_flow_px(X_w, K, T_a, T_b, 100, 64) == pytest.approx(5.0, rel=1e-9)
    T_c = np.eye(4)
    T_c[:3, :3] = np.diag([-1.0, 1.0, -1.0])  # turned around: nothing in front
    assert mean_flow_px(X_w, K, T_a, T_c, 100, 64) == float("inf")


def test_clip_frame_step_follows_the_flow_target():
    """The picked spacing makes the mean consecutive flow reach the drawn target (grid pixels)."""
    lo, hi = CLIP_MEAN_FLOW_GRID_PX
    for seed in (3, 8, 11):
        c = random_clip(seed, n_frames=7, width=160, height=96)
        flows = []
        for a in range(6):
            X_w = probe_points(c.depths[a], c.K, c.T_wc[a])
            flows.append(mean_flow_px(X_w, c.K, c.T_wc[a], c.T_wc[a + 1], 160, 96) / 8.0)
        step = round((c.times[1] - c.times[0]) * 20.0)
        assert 1 <= step <= MAX_CLIP_FRAME_STEP
        # the step is chosen on frame-0 probe points, so check loosely against the per-frame depth
        assert np.mean(flows) > 0.5 * lo or step == MAX_CLIP_FRAME_STEP
        assert max(flows) < 3.0 * hi
    def spacing(seed, flow):
        c = random_clip(seed, n_frames=7, width=160, height=96, flow_range=(flow, flow))
        return c.times[1] - c.times[0]

    small = [spacing(s, 0.2) for s in (1, 8, 10)]
    large = [spacing(s, 4.0) for s in (1, 8, 10)]
    assert all(a <= b for a, b in zip(small, large)) and sum(small) < sum(large)


def test_blur_and_exposure_jitter():
    def frames(**kw):
        w = SyntheticWorld(SynthConfig(seed=4, duration=1.0, width=96, height=64, image_noise_std=0.0, **kw))
        return [w.render_frame(i, 1.0 + 0.05 * 3)[0][0].astype(float) for i in (0, 1)]  # same view twice

    sharp, sharp2 = frames()
    blurred, _ = frames(blur_sigma=1.5)
    grad = lambda im: np.abs(np.diff(im, axis=1)).mean()  # noqa: E731
    assert grad(blurred) < 0.8 * grad(sharp)
    assert np.array_equal(sharp, sharp2)  # no jitter: the same view renders identically
    a, b = frames(exposure_jitter=0.1)
    assert abs(a.mean() / b.mean() - 1.0) > 1e-3  # a per-frame gain changed the brightness
