"""Zero-motion updates (backend.zero_motion): the stillness test, the factors, and both backends on the real
EuRoC excerpt, where the MAV stands on the ground for its 4.7 s, and on a moving synthetic body."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import gtsam
import numpy as np
import pytest
from gtsam.symbol_shorthand import B, V, X

from backend.dense_vio import DenseVioBackend, DenseVioConfig
from backend.zero_motion import ZeroMotionConfig, is_quiet, is_still, quiet_since, zero_motion_factors
from dvi_common.data.euroc import EurocSequence
from dvi_common.data.types import EUROC_IMU_NOISE, ImuData, PinholeCamera
from dvi_common.geometry import GRAVITY_MAGNITUDE
from dvi_common.synth.generator import START_TIME_NS, SynthConfig, SyntheticWorld

V101 = Path(__file__).resolve().parents[2] / "shared" / "data" / "euroc_V1_01_excerpt"
needs_excerpt = pytest.mark.skipif(not (V101 / "mav0").is_dir(), reason=f"real EuRoC excerpt not found at {V101}")

STILL_FLOW = 0.1  # grid px: what the network's motion filter reads between still frames (0.12 on the excerpt)
KEYFRAME_GAP_S = 0.5
GRID = (12, 20)  # (h, w) of a 160x96 image's 1/8 grid


def _imu(rng, n: int, accel_wave: float = 0.0) -> ImuData:
    """200 Hz samples of a body at rest (gyro bias + noise, gravity), plus an optional 2 Hz acceleration."""
    t = np.arange(n) / 200.0
    gyro = np.array([0.002, 0.02, 0.078]) + 0.003 * rng.standard_normal((n, 3))
    accel = np.array([0.0, 0.0, GRAVITY_MAGNITUDE]) + 0.05 * rng.standard_normal((n, 3))
    accel[:, 0] += accel_wave * np.sin(2 * np.pi * 2.0 * t)
    return ImuData(t, gyro, accel)


def test_stillness_needs_image_imu_and_speed_to_agree():
    rng = np.random.default_rng(0)
    cfg = ZeroMotionConfig()
    rest, shaken = _imu(rng, 100), _imu(rng, 100, accel_wave=1.0)
    zero = np.zeros(3)
    assert is_still(cfg, rest, 0.0, 0.5, STILL_FLOW, 0.25, zero)
    assert not is_still(cfg, rest, 0.0, 0.5, 0.3, 0.25, zero)  # the image moved
    assert not is_still(cfg, rest, 0.0, 0.5, None, 0.25, zero)  # not measured
    assert not is_still(cfg, rest, 0.0, 0.5, float("nan"), 0.25, zero)
    assert not is_still(cfg, rest, 0.0, 0.5, STILL_FLOW, 0.25, np.array([0.15, 0.0, 0.0]))  # the window says moving
    assert not is_still(cfg, rest, 0.0, 0.5, STILL_FLOW, 0.25, np.array([np.nan, 0.0, 0.0]))
    assert not is_still(cfg, shaken, 0.0, 0.5, STILL_FLOW, 0.25, zero)  # the IMU says moving
    assert not is_still(cfg, rest, 0.0, 0.1, STILL_FLOW, 0.25, zero)  # too few samples to tell
    assert not is_still(ZeroMotionConfig(enabled=False), rest, 0.0, 0.5, STILL_FLOW, 0.25, zero)


def test_zero_motion_factors_vanish_at_rest_and_weigh_motion_by_their_sigmas():
    cfg = ZeroMotionConfig()
    between, vel = zero_motion_factors(3, 4, cfg)
    assert set(between.keys()) == {X(3), X(4)} and set(vel.keys()) == {V(4)}
    values = gtsam.Values()
    T = gtsam.Pose3(gtsam.Rot3.Rz(0.3), np.array([1.0, 2.0, 0.5]))
    values.insert(X(3), T)
    values.insert(X(4), T)
    values.insert(V(4), np.zeros(3))
    assert between.error(values) == pytest.approx(0.0, abs=1e-12)
    assert vel.error(values) == pytest.approx(0.0, abs=1e-12)
    step = 0.01  # m along the first body axis, and m/s
    values.update(X(4), T.compose(gtsam.Pose3(gtsam.Rot3(), np.array([step, 0.0, 0.0]))))
    values.update(V(4), np.array([0.0, step, 0.0]))
    assert between.error(values) == pytest.approx(0.5 * (step / cfg.pos_sigma) ** 2, rel=1e-6)
    assert vel.error(values) == pytest.approx(0.5 * (step / cfg.vel_sigma) ** 2, rel=1e-6)


def _dense_backend(scale: int = 1) -> DenseVioBackend:
    """The dense backend for a 160x96 camera, or ``scale`` times that size (the same field of view)."""
    cam = PinholeCamera("cam0", 160 * scale, 96 * scale, 80.0 * scale, 80.0 * scale, 80.0 * scale - 0.5,
                        48.0 * scale - 0.5)
    return DenseVioBackend(cam, EUROC_IMU_NOISE, 200.0, DenseVioConfig(window=6), solver="lm")


def _run_dense_on_imu(be: DenseVioBackend, imu: ImuData, times: np.ndarray, T_wb0, v0, image_motion,
                      grid: tuple[int, int] = GRID) -> np.ndarray:
    """Keyframes at ``times`` with no visual edges: the IMU factors and whatever zero-motion updates the
    backend makes; ``T_wb0`` None levels the first keyframe by the accelerometer; ``grid`` (h, w) the
    backend camera's 1/8 grid. Returns (K,3) estimated positions."""
    k = 0
    for n, t in enumerate(times):
        while k < len(imu.t) and imu.t[k] <= t + 0.3:  # the first keyframe looks 0.25 s ahead
            be.add_imu(imu.t[k], imu.gyro[k], imu.accel[k])
            k += 1
        disp = np.full(grid, 0.4)
        if n == 0:
            be.add_keyframe(0, t, disp, T_wb=be.levelled_pose(t) if T_wb0 is None else T_wb0, velocity=v0)
        else:
            be.add_keyframe(n, t, disp, image_motion=image_motion)
    return np.stack([be.all_values().atPose3(X(n)).translation() for n in range(len(times))])


@needs_excerpt
def test_dense_backend_holds_a_standing_mav_on_real_imu():
    imu = EurocSequence(V101).imu
    times = imu.t[0] + 0.2 + KEYFRAME_GAP_S * np.arange(9)
    be = _dense_backend()
    still = _run_dense_on_imu(be, imu, times, None, np.zeros(3), STILL_FLOW)
    be_blind = _dense_backend()
    blind = _run_dense_on_imu(be_blind, imu, times, None, np.zeros(3), None)
    drift_still = np.linalg.norm(still - still[0], axis=1).max()
    drift_blind = np.linalg.norm(blind - blind[0], axis=1).max()
    print(f"standing MAV, IMU only: {drift_blind * 100:.1f} cm drift; with zero-motion updates "
          f"({be.zero_motion_keyframes} keyframes): {drift_still * 100:.2f} cm")
    assert be.zero_motion_keyframes == len(times) - 1 and be_blind.zero_motion_keyframes == 0
    assert drift_still < 0.01
    assert drift_blind > 5 * drift_still
    # the start at rest also told the gyro bias (EuRoC's ground truth: 0.077 rad/s about z); the blind run's
    # prior keeps it near zero
    true_bg = np.array([-0.0022, 0.0215, 0.0770])
    assert np.abs(be.all_values().atConstantBias(B(0)).gyroscope() - true_bg).max() < 0.005
    assert np.abs(be_blind.all_values().atConstantBias(B(0)).gyroscope()[2]) < 0.04


@needs_excerpt
def test_dense_image_test_is_an_angle_not_grid_pixels():
    """The motion-filter flow limit follows the grid focal length: the same still scene reads twice the grid
    pixels at twice the resolution, and 0.3 grid px is still at 320x192 but motion at 160x96."""
    imu = EurocSequence(V101).imu
    times = imu.t[0] + 0.2 + KEYFRAME_GAP_S * np.arange(3)
    small, large = _dense_backend(), _dense_backend(scale=2)
    assert large._still_flow_grid_px() == pytest.approx(2 * small._still_flow_grid_px())
    for be, factor in ((small, 1), (large, 2)):
        _run_dense_on_imu(be, imu, times, None, np.zeros(3), 0.3, (GRID[0] * factor, GRID[1] * factor))
    assert small.zero_motion_keyframes == 0 and large.zero_motion_keyframes == len(times) - 1


def test_dense_backend_does_not_stop_a_body_in_uniform_motion():
    """Uniform motion reads like rest on the IMU and, before a far scene, on the image: only the speed the
    window predicts from the first keyframe's velocity tells them apart, until image and IMU have read
    still for ``sustained_s`` (the scene would have to be very far), when the speed test is waived."""
    from dataclasses import replace

    imu = _imu(np.random.default_rng(1), 1200)
    imu.t = imu.t + 100.0
    times = 100.2 + KEYFRAME_GAP_S * np.arange(9)
    sustained_pairs = int(round(ZeroMotionConfig().sustained_s / KEYFRAME_GAP_S))
    cases = ((np.array([0.3, 0.0, 0.0]), 1.0, len(times) - sustained_pairs),  # the first pairs: speed says moving
             (np.array([0.3, 0.0, 0.0]), 0.0, 0),  # sustained_s 0: the speed test always holds
             (np.zeros(3), 1.0, len(times) - 1))
    for v0, sustained, expected in cases:
        be = _dense_backend()
        be.cfg = replace(be.cfg, zero_motion=replace(be.cfg.zero_motion, sustained_s=sustained))
        _run_dense_on_imu(be, imu, times, np.eye(4), v0, STILL_FLOW)
        assert be.zero_motion_keyframes == expected, (v0, sustained)


def test_sustained_stillness_stops_an_estimate_that_drifted_before_the_rest():
    """The speed test alone would never stop a window whose velocity drifted before the body stood still."""
    cfg = ZeroMotionConfig()
    imu = _imu(np.random.default_rng(2), 600)
    still, fast = 0.1, np.array([0.8, 0.0, 0.0])
    t = imu.t[0] + 0.2
    assert is_quiet(cfg, imu, t, t + 0.5, still, 0.25)
    assert not is_still(cfg, imu, t, t + 0.5, still, 0.25, fast)  # one quiet pair: the speed test holds
    since = quiet_since(cfg, quiet_since(cfg, None, True, t), True, t + 0.5)
    assert since == t
    assert is_still(cfg, imu, t + 0.5, t + 1.0, still, 0.25, fast, quiet_from=since)  # a quiet second
    assert not is_still(cfg, imu, t + 0.5, t + 1.0, 0.3, 0.25, fast, quiet_from=since)  # the image moved
    assert quiet_since(cfg, since, False, t + 1.0) is None  # a moving pair ends the run


def test_dense_backend_does_not_stop_a_moving_body_that_the_image_calls_still():
    world = SyntheticWorld(SynthConfig(seed=3, duration=6.0, motion="slow", width=64, height=48))
    imu, _, _ = world.imu(noisy=True)
    times = START_TIME_NS * 1e-9 + 0.3 + KEYFRAME_GAP_S * np.arange(9)
    be = _dense_backend()
    T_wb0 = world.body_pose(times[:1])[0]
    v0 = world.trajectory.position(world.local_time(times[:1]), 1)[0]
    _run_dense_on_imu(be, imu, times, T_wb0, v0, STILL_FLOW)  # a false "the image did not move"
    assert be.zero_motion_keyframes == 0


@needs_excerpt
@pytest.mark.parametrize("mode, zero_motion", [("sequential", True), ("sequential", False), ("processes", False)])
def test_classic_mono_vio_stays_put_on_the_real_standing_excerpt(tmp_path, mode, zero_motion):
    """End to end (KLT frontend, smart factors, LM window) on real images: without the zero-motion updates
    (``--no-zero-motion``, also through the backend process) the estimate wanders 0.42 m while the MAV moves
    17 mm (ATE 0.118 m)."""
    cmd = [sys.executable, "-m", "dvi_slam.cli", "run", str(V101), "--system", "classic", "--sensors", "mono-imu",
           "--solver", "lm", "--out", str(tmp_path), "--json"]
    cmd += ["--sequential"] if mode == "sequential" else []
    cmd += [] if zero_motion else ["--no-zero-motion"]
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    m = json.loads(r.stdout.strip().splitlines()[-1])
    print(f"classic mono-imu {mode}, zero motion {zero_motion}: ATE {m['ate_rmse'] * 100:.2f} cm, "
          f"path {m['est_length_m']:.3f} m")
    if zero_motion:
        assert m["ate_rmse"] < 0.02 and m["est_length_m"] < 0.1
    else:
        assert m["ate_rmse"] > 0.05 and m["est_length_m"] > 0.2
