"""Dense VIO backend core: real GTSAM window with dense visual factors and CombinedImuFactors, fed
oracle factor packets (ground-truth correspondences) from a synthetic world with a noisy IMU."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from backend.dense_visual import grid_intrinsics, project
from backend.dense_vio import DenseVioBackend, DenseVioConfig
from dvi_common.data.types import EUROC_IMU_NOISE
from dvi_common.errors import DataError
from dvi_common.payloads import DenseFactorPacketPayload, Header
from dvi_common.synth.generator import START_TIME_NS, SynthConfig, SyntheticWorld

KEYFRAME_GAP_S = 0.2
DISP_INIT = 0.4
RADIUS = 2


def _grid_disp(depth: np.ndarray) -> np.ndarray:
    """Mean inverse depth per 8x8 cell."""
    h, w = depth.shape[0] // 8, depth.shape[1] // 8
    return (1.0 / depth).reshape(h, 8, w, 8).mean((1, 3))


class _World:
    def __init__(self, seed=5, n=12, motion="slow", stereo=False):
        self.world = SyntheticWorld(SynthConfig(seed=seed, duration=n * KEYFRAME_GAP_S + 1.0, motion=motion,
                                                width=64, height=48, stereo=stereo))
        self.cam = self.world.cameras[0]
        self.right = self.world.cameras[1] if stereo else None
        self.times = START_TIME_NS * 1e-9 + 0.3 + KEYFRAME_GAP_S * np.arange(n)
        self.T_wb = self.world.body_pose(self.times)
        self.vel = self.world.trajectory.position(self.world.local_time(self.times), 1)
        self.disp = np.stack([_grid_disp(self.world.render_view(t)[1]) for t in self.times])
        self.imu, _, _ = self.world.imu(noisy=True)
        self.intr = grid_intrinsics(self.cam.K)
        self.T_cw = np.linalg.inv(self.T_wb @ self.cam.T_bc)

    def feed_imu(self, be: DenseVioBackend, t_until: float, start: int = 0) -> int:
        k = start
        while k < len(self.imu.t) and self.imu.t[k] <= t_until + 0.011:
            be.add_imu(self.imu.t[k], self.imu.gyro[k], self.imu.accel[k])
            k += 1
        return k

    def packet(self, frames: list[int], rng, noise=0.05, seq=0) -> DenseFactorPacketPayload:
        ii, jj = zip(*[(i, j) for i in frames for j in frames if i != j and abs(i - j) <= RADIUS])
        tgt = np.stack([project(self.T_cw[i], self.T_cw[j], self.disp[i], self.intr)[0] for i, j in zip(ii, jj)])
        tgt = tgt + noise * rng.standard_normal(tgt.shape)
        return DenseFactorPacketPayload(Header("factors", seq, float(self.times[max(frames)])), 0,
                                        np.array(ii), np.array(jj), tgt.astype(np.float32),
                                        np.ones_like(tgt, dtype=np.float32))


def _run(w: _World, window: int, iterations: int = 3, solver: str = "lm"):
    be = DenseVioBackend(w.cam, EUROC_IMU_NOISE, 200.0, DenseVioConfig(window=window), solver=solver)
    rng = np.random.default_rng(0)
    k_imu = 0
    for k, t in enumerate(w.times):
        k_imu = w.feed_imu(be, t, k_imu)
        if k == 0:
            be.add_keyframe(0, t, np.full(w.disp[0].shape, DISP_INIT), T_wb=w.T_wb[0], velocity=w.vel[0])
            continue
        be.add_keyframe(k, t, np.full(w.disp[0].shape, DISP_INIT))
        frames = [int(f) for f in be.state().frame_indices]
        for it in range(iterations):
            state = be.apply_packet(w.packet(frames, rng, seq=k * 10 + it))
    return be, state


@pytest.mark.parametrize("solver", ["lm", "isam2"])
def test_oracle_correspondences_recover_the_trajectory_through_marginalisation(solver):
    w = _World()
    be, state = _run(w, window=5, solver=solver)
    traj = be.keyframe_trajectory()
    assert len(traj.t) == len(w.times) and np.allclose(traj.t, w.times)
    err = np.linalg.norm(traj.T[:, :3, 3] - w.T_wb[:, :3, 3], axis=1)
    span = np.linalg.norm(w.T_wb[-1, :3, 3] - w.T_wb[0, :3, 3])
    assert span > 0.2  # the camera really moved
    assert err.max() < 0.025, err  # metres (the newest keyframes have had only a few iterations)
    assert len(state.frame_indices) == 5 and be.frozen_frames()  # the window slid and froze sources
    # inverse depths move from the constant start towards the truth (at 64x48 the parallax is a fraction of a
    # grid pixel, so 0.05 px of target noise limits them to ~10-20 %)
    for f in state.frame_indices:
        rel = np.median(np.abs(state.depths[int(f)] / w.disp[int(f)] - 1.0))
        rel0 = np.median(np.abs(DISP_INIT / w.disp[int(f)] - 1.0))
        assert rel < 0.6 * rel0, (f, rel, rel0)


def test_held_heading_gauge_keeps_the_window_from_turning():
    """Correspondences biased by a constant apparent rotation (0.3 grid px per frame of gap, like a network's
    systematic error): with the first heading held loosely (0.05 rad, the tilt's sigma) the window turns as a
    whole as it slides; held as a gauge it keeps the heading."""
    from dvi_common.evaluation import heading_errors_deg

    w = _World(n=16)
    heading = {}
    for yaw_sigma in (None, 1e-4):
        cfg = DenseVioConfig(window=5, first_pose_sigma=(0.05, 1e-3), first_yaw_sigma=yaw_sigma)
        be = DenseVioBackend(w.cam, EUROC_IMU_NOISE, 200.0, cfg)
        rng = np.random.default_rng(0)
        k_imu = 0
        for k, t in enumerate(w.times):
            k_imu = w.feed_imu(be, t, k_imu)
            first = dict(T_wb=w.T_wb[0], velocity=w.vel[0]) if k == 0 else {}
            be.add_keyframe(k, t, np.full(w.disp[0].shape, DISP_INIT), **first)
            if k:
                for it in range(3):
                    p = w.packet([int(f) for f in be.state().frame_indices], rng, seq=k * 10 + it)
                    p.target[..., 0] += 0.3 * (p.jj - p.ii)[:, None, None]
                    be.apply_packet(p)
        traj = be.keyframe_trajectory()
        heading[yaw_sigma] = np.abs(heading_errors_deg(traj.T[:, :3, :3], w.T_wb[:, :3, :3])).max()
    assert heading[1e-4] < 0.3 and heading[None] > 2.0 * heading[1e-4], heading  # degrees


def test_keyframes_leaving_the_window_free_their_appearance():
    """The window's keyframes keep their full-resolution appearance maps for the feature-metric factor; the
    archive (every keyframe, for the global phase) drops them, so memory does not grow with them."""
    w = _World(n=8)
    be = DenseVioBackend(w.cam, EUROC_IMU_NOISE, 200.0, DenseVioConfig(window=4))
    rng = np.random.default_rng(0)
    app = np.zeros((2, w.cam.height, w.cam.width), np.float32)
    k_imu = 0
    for k, t in enumerate(w.times):
        k_imu = w.feed_imu(be, t, k_imu)
        first = dict(T_wb=w.T_wb[0], velocity=w.vel[0]) if k == 0 else {}
        be.add_keyframe(k, t, np.full(w.disp[0].shape, DISP_INIT), appearance=app, **first)
        if k:
            be.apply_packet(w.packet([int(f) for f in be.state().frame_indices], rng, seq=k))
    window = {kf.frame for kf in be.active.values()}
    assert len(window) == 4 and len(be.archive) == 8
    for kf in be.archive.values():
        assert (kf.appearance is not None) == (kf.frame in window), kf.frame


def test_imu_alone_drifts_without_visual_factors():
    """Control: the same run without packets is much worse, so the visual factors do the work above."""
    w = _World()
    be = DenseVioBackend(w.cam, EUROC_IMU_NOISE, 200.0, DenseVioConfig(window=5))
    k_imu = 0
    for k, t in enumerate(w.times):
        k_imu = w.feed_imu(be, t, k_imu)
        be.add_keyframe(k, t, np.full(w.disp[0].shape, DISP_INIT),
                        **({"T_wb": w.T_wb[0], "velocity": w.vel[0]} if k == 0 else {}))
    traj = be.keyframe_trajectory()
    err = np.linalg.norm(traj.T[:, :3, 3] - w.T_wb[:, :3, 3], axis=1)
    assert err.max() > 0.05, err  # vs < 0.025 with the visual factors


def test_imu_weight_rebuilds_factors_and_bad_input_is_refused():
    w = _World(n=4)
    be = DenseVioBackend(w.cam, EUROC_IMU_NOISE, 200.0, DenseVioConfig(window=5))
    w.feed_imu(be, w.times[1])
    be.add_keyframe(0, w.times[0], w.disp[0], T_wb=w.T_wb[0], velocity=w.vel[0])
    be.add_keyframe(1, w.times[1], w.disp[1])
    with pytest.raises(DataError, match="not after"):
        be.add_keyframe(1, w.times[1] + 0.1, w.disp[1])
    with pytest.raises(DataError, match="finite positive"):
        be.add_keyframe(2, w.times[2], np.full_like(w.disp[2], np.nan))
    with pytest.raises(DataError, match="no IMU"):
        be.add_keyframe(2, w.times[3] + 1.0, w.disp[2])
    pk = w.packet([0, 1], np.random.default_rng(1))
    pk.imu_weight = np.array([0.5, 0.5])
    be.apply_packet(pk)
    assert be.active[1].imu_weight == 0.5
    bad = w.packet([0, 1], np.random.default_rng(1))
    bad.target = bad.target[:, :2]
    with pytest.raises(DataError, match="targets/weights"):
        be.apply_packet(bad)
    bad = w.packet([0, 1], np.random.default_rng(1))
    bad.weight[0, 0, 0, 0] = np.inf
    with pytest.raises(DataError, match="non-finite"):
        be.apply_packet(bad)
    with pytest.raises(DataError, match="not finite"):
        be.add_keyframe(2, float("nan"), w.disp[2])
    h, w_ = w.disp[0].shape
    bad = w.packet([0, 1], np.random.default_rng(1))
    bad.feature_weight = np.full((len(bad.ii), h, w_), np.nan, np.float32)
    with pytest.raises(DataError, match="non-finite"):
        be.apply_packet(bad)
    bad.feature_weight = np.ones((len(bad.ii), h + 1, w_), np.float32)
    with pytest.raises(DataError, match="feature weights must be"):
        be.apply_packet(bad)
    bad.feature_weight = None
    bad.appearance = {1: np.zeros((4, h * 8, w_ * 8 + 1), np.float32)}
    with pytest.raises(DataError, match="appearance of keyframe 1 must be"):
        be.apply_packet(bad)
    bad.appearance = {0: np.zeros((4, h * 8, w_ * 8), np.float32), 1: np.zeros((3, h * 8, w_ * 8), np.float32)}
    with pytest.raises(DataError, match="channels"):
        be.apply_packet(bad)
    bad.appearance = {1: np.full((4, h * 8, w_ * 8), np.inf, np.float32)}
    with pytest.raises(DataError, match="non-finite appearance"):
        be.apply_packet(bad)
    assert not be.add_imu(w.times[1], [np.nan, 0, 0], [0, 0, 9.8])


def test_visual_only_rgbd_window_recovers_metric_poses():
    """No IMU: measured inverse depth gives the scale, the first pose the gauge (constant-velocity starts)."""
    w = _World(seed=6, n=10)
    be = DenseVioBackend(w.cam, None, config=DenseVioConfig(window=5))
    rng = np.random.default_rng(2)
    T0 = w.T_wb[0]
    for k, t in enumerate(w.times):
        obs = w.disp[k] * rng.uniform(0.98, 1.02, w.disp[k].shape)  # a depth sensor with 2 % noise
        obs[rng.random(obs.shape) < 0.2] = 0.0  # and holes
        be.add_keyframe(k, t, np.where(obs > 0, obs, DISP_INIT), T_wb=T0 if k == 0 else None, disp_obs=obs)
        frames = [int(f) for f in be.state().frame_indices]
        if len(frames) > 1:
            for it in range(3):
                be.apply_packet(w.packet(frames, rng, seq=k * 10 + it))
    traj = be.keyframe_trajectory()
    err = np.linalg.norm(traj.T[:, :3, 3] - w.T_wb[:, :3, 3], axis=1)
    assert err.max() < 0.05, err  # metres, no scale alignment (64x48 images, 0.05 px target noise, no IMU)
    assert np.allclose(be.state().velocities, 0.0)  # no inertial states
    assert be.predict_pose(w.times[-1] + 0.1) is not None  # constant-velocity extrapolation


def test_global_phase_refines_every_keyframe_in_batch():
    w = _World()
    be, _ = _run(w, window=5)
    online = be.keyframe_trajectory()
    err_online = np.linalg.norm(online.T[:, :3, 3] - w.T_wb[:, :3, 3], axis=1)
    assert be.global_trajectory() is None
    state = be.global_state()
    assert list(state.frame_indices) == list(range(len(w.times)))  # marginalised keyframes included
    rng = np.random.default_rng(5)
    frames = list(range(len(w.times)))
    beats = []
    be.heartbeat = lambda: beats.append(1)
    for it in range(3):
        pk = w.packet(frames, rng, seq=1000 + it)
        pk.global_phase = True
        state, poses = be.handle(pk)
        assert poses == []
    assert len(beats) > 3 * len(frames)  # per source factor and per LM iteration (gtsam's iteration hook)
    glob = be.global_trajectory()
    err = np.linalg.norm(glob.T[:, :3, 3] - w.T_wb[:, :3, 3], axis=1)
    rmse = lambda e: float(np.sqrt(np.mean(e**2)))  # noqa: E731
    assert err.max() < err_online.max() and rmse(err) < rmse(err_online), (err, err_online)
    assert np.allclose(state.T_wb, glob.T)


def test_global_parts_are_held_to_the_last_and_bounded(monkeypatch):
    import backend.dense_vio as dense_vio
    from dvi_common.errors import DataError

    w = _World()
    be, _ = _run(w, window=5)
    rng = np.random.default_rng(5)
    frames = list(range(len(w.times)))
    pk = w.packet(frames, rng, seq=1000)
    pk.global_phase = pk.more_parts = True
    state, _ = be.handle(pk)
    assert len(state.frame_indices) == 0 and be.global_trajectory() is None  # held, not solved
    solved = {}
    monkeypatch.setattr(be, "apply_global", lambda packet: solved.setdefault("edges", len(packet.ii)) and be.state())
    rest = w.packet(frames[:3], rng, seq=1001)
    rest.global_phase = True
    be.handle(rest)
    assert solved["edges"] == len(pk.ii) + len(rest.ii) and be._global_parts == []  # one solve over both
    monkeypatch.undo()
    be.handle(pk)
    with pytest.raises(DataError, match="different iteration"):
        be.handle(dataclasses.replace(rest, iteration=rest.iteration + 1))
    assert be._global_parts == []
    be.handle(pk)
    monkeypatch.setattr(dense_vio, "MAX_GLOBAL_PART_BYTES", 2 * (pk.target.nbytes + pk.weight.nbytes) - 1)
    with pytest.raises(DataError, match="parts exceed"):
        be.handle(pk)
    assert be._global_parts == []  # dropped: the next iteration starts afresh
    last = w.packet(frames, rng, seq=1001)
    last.global_phase = True
    state, _ = be.handle(last)
    assert len(state.frame_indices) == len(frames) and be.global_trajectory() is not None


def test_visual_only_stereo_recovers_metric_scale():
    """No IMU, no depth sensor: stereo edges (left -> right of each keyframe, the rig's baseline) give the
    scale that a mono window cannot have."""
    w = _World(seed=7, n=10, stereo=True)
    T_cw_r = np.linalg.inv(w.T_wb @ w.right.T_bc)
    results = {}
    for stereo in (True, False):
        be = DenseVioBackend(w.cam, None, config=DenseVioConfig(window=5), right_camera=w.right if stereo else None)
        rng = np.random.default_rng(3)
        for k, t in enumerate(w.times):
            be.add_keyframe(k, t, np.full(w.disp[0].shape, DISP_INIT), T_wb=w.T_wb[0] if k == 0 else None)
            frames = [int(f) for f in be.state().frame_indices]
            for it in range(3):
                pk = w.packet(frames, rng, seq=k * 10 + it) if len(frames) > 1 else None
                if stereo:  # plus the stereo edge of every window keyframe
                    st = np.stack([project(w.T_cw[f], T_cw_r[f], w.disp[f], w.intr)[0] for f in frames])
                    st += 0.05 * rng.standard_normal(st.shape)
                    ii = np.concatenate([pk.ii, frames]) if pk else np.array(frames)
                    tg = np.concatenate([pk.target, st.astype(np.float32)]) if pk else st.astype(np.float32)
                    cams = np.concatenate([np.zeros(len(pk.ii), np.int64), np.ones(len(frames), np.int64)]) \
                        if pk else np.ones(len(frames), np.int64)
                    pk = DenseFactorPacketPayload(Header("factors", k * 10 + it, float(t)), 0, ii,
                                                  np.concatenate([pk.jj, frames]) if pk else np.array(frames), tg,
                                                  np.ones_like(tg), jj_camera=cams)
                if pk is not None:
                    be.apply_packet(pk)
        traj = be.keyframe_trajectory()
        results[stereo] = np.linalg.norm(traj.T[:, :3, 3] - w.T_wb[:, :3, 3], axis=1).max()
    assert results[True] < 0.05, results  # metres, no scale alignment
    assert results[False] > 3 * results[True], results  # mono: only a loose prior holds the scale
