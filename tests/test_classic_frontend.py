"""Classic frontend: tracking and stereo accuracy against synthetic ground truth, outlier rejection,
keyframe rules, determinism, and a smoke run on the real EuRoC excerpt."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import cv2
import numpy as np
import pytest

from dvi_common.data.types import Frame
from dvi_common.geometry import inv_T
from dvi_common.payloads import Header
from dvi_common.synth.generator import SynthConfig, SyntheticWorld
from frontend.classic import ClassicFrontend, ClassicFrontendConfig
from frontend.classic.detection import detect_features
from frontend.classic.stereo import match_stereo
from frontend.classic.tracker import epipolar_inliers, forward_backward_error, klt_track

W, H = 376, 240
N_FRAMES = 10
EUROC_EXCERPT = Path(__file__).resolve().parents[2] / "shared" / "data" / "euroc_V1_01_excerpt"
DEPTH_SMOOTH_RATIO = 1.03  # GT is defined only where depth is smooth around the feature (no occlusion edge)
VISIBLE_REL_TOL = 0.02  # a warped point is visible when the target depth agrees to 2 %


# ---------------------------------------------------------------------------- synthetic data helpers
def _render(seed: int, motion: str, stereo: bool, n: int = N_FRAMES):
    """Frames (with cam0 depth), the world and the cam0 poses T_wc (n,4,4)."""
    world = SyntheticWorld(SynthConfig(seed=seed, motion=motion, stereo=stereo, width=W, height=H, duration=2.0))
    times = world.frame_times()[:n]
    frames = []
    for i, t in enumerate(times):
        images, depth = world.render_frame(i, float(t))
        frames.append(Frame(i, float(t), {c.name: im for c, im in zip(world.cameras, images)}, depth))
    return frames, world, world.body_pose(times) @ world.cameras[0].T_bc


def _run(cameras, frames, config=None):
    fe = ClassicFrontend(cameras, config)
    payloads, stats = [], []
    for f in frames:
        payloads.append(fe.process(f))
        stats.append(fe.last_stats)
    return payloads, stats, fe


def _sample(img: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Bilinear samples of img at uv (N,2)."""
    m = uv.astype(np.float32).reshape(-1, 1, 2)
    return cv2.remap(img.astype(np.float32), m[..., 0], m[..., 1], cv2.INTER_LINEAR).ravel()


def _depth_smooth(depth: np.ndarray, uv: np.ndarray, r: int = 2) -> np.ndarray:
    u, v = np.rint(uv).astype(int).T
    out = np.zeros(len(uv), bool)
    for i, (a, b) in enumerate(zip(u, v)):
        p = depth[max(b - r, 0):b + r + 1, max(a - r, 0):a + r + 1]
        out[i] = p.min() > 0 and p.max() / p.min() < DEPTH_SMOOTH_RATIO
    return out


def _warp(uv: np.ndarray, depth: np.ndarray, K: np.ndarray, T_wa: np.ndarray, T_wb: np.ndarray):
    """GT positions in camera b of pixels uv (N,2) of camera a with depth map ``depth`` of a; and z in b."""
    z = _sample(depth, uv)
    X = np.c_[(uv - K[:2, 2]) / np.diag(K)[:2], np.ones(len(uv))] * z[:, None]
    T = inv_T(T_wb) @ T_wa
    Y = X @ T[:3, :3].T + T[:3, 3]
    return Y[:, :2] / Y[:, 2:3] * np.diag(K)[:2] + K[:2, 2], Y[:, 2]


def _tracking_errors(payloads, frames, T_wc, K) -> np.ndarray:
    """Error (px) of every tracked observation against the GT warp of the track's first observation."""
    first: dict[int, tuple[int, np.ndarray]] = {}
    errs = []
    for k, p in enumerate(payloads):
        for tid, uv in zip(p.track_ids.tolist(), p.uv_left):
            first.setdefault(tid, (k, uv))
        k0s = np.array([first[t][0] for t in p.track_ids.tolist()])
        uv0 = np.array([first[t][1] for t in p.track_ids.tolist()]).reshape(-1, 2)
        for k0 in np.unique(k0s[k0s < k]):
            sel = np.flatnonzero(k0s == k0)
            gt, z = _warp(uv0[sel], frames[k0].depth, K, T_wc[k0], T_wc[k])
            inside = (gt[:, 0] > 1) & (gt[:, 0] < W - 2) & (gt[:, 1] > 1) & (gt[:, 1] < H - 2)
            seen = np.abs(_sample(frames[k].depth, np.clip(gt, 0, [W - 1, H - 1])) - z) < VISIBLE_REL_TOL * z
            ok = inside & seen & _depth_smooth(frames[k0].depth, uv0[sel])
            errs.append(np.linalg.norm(p.uv_left[sel[ok]] - gt[ok], axis=1))
    return np.concatenate(errs)


@pytest.fixture(scope="module")
def stereo_seq():
    return _render(seed=3, motion="slow", stereo=True)


@pytest.fixture(scope="module")
def stereo_run(stereo_seq):
    frames, world, _ = stereo_seq
    return _run(world.cameras, frames)


# ---------------------------------------------------------------------------- accuracy
def test_tracks_follow_ground_truth_slow(stereo_seq, stereo_run):
    frames, world, T_wc = stereo_seq
    payloads, stats, _ = stereo_run
    err = _tracking_errors(payloads, frames, T_wc, world.cameras[0].K)
    assert len(err) > 500
    assert np.median(err) < 0.5, np.median(err)
    assert np.percentile(err, 95) < 1.5, np.percentile(err, 95)
    assert all(s.total > 100 for s in stats)  # enough features survive and get replenished


def test_tracks_follow_ground_truth_fast():
    frames, world, T_wc = _render(seed=7, motion="fast", stereo=False)
    payloads, stats, _ = _run(world.cameras, frames)
    err = _tracking_errors(payloads, frames, T_wc, world.cameras[0].K)
    assert len(err) > 500
    assert np.median(err) < 0.5, np.median(err)
    assert np.percentile(err, 95) < 1.5, np.percentile(err, 95)


def test_stereo_disparity_matches_depth(stereo_seq, stereo_run):
    frames, world, _ = stereo_seq
    payloads, stats, _ = stereo_run
    c0, c1 = world.cameras
    fb = c0.fx * np.linalg.norm((inv_T(c1.T_bc) @ c0.T_bc)[:3, 3])
    errs, n_all, n_matched = [], 0, 0
    for p, f in zip(payloads, frames):
        m = np.isfinite(p.uv_right[:, 0])
        n_all += len(m)
        n_matched += int(m.sum())
        uv_l, uv_r = p.uv_left[m], p.uv_right[m]
        assert np.all(np.abs(uv_r[:, 1] - uv_l[:, 1]) <= 1.0)
        assert np.all(uv_l[:, 0] - uv_r[:, 0] > 0)
        ok = _depth_smooth(f.depth, uv_l)
        errs.append(np.abs((uv_l[:, 0] - uv_r[:, 0]) - fb / _sample(f.depth, uv_l))[ok])
    err = np.concatenate(errs)
    assert n_matched > 0.8 * n_all
    assert np.median(err) < 0.5, np.median(err)
    assert np.percentile(err, 95) < 1.0, np.percentile(err, 95)


# ---------------------------------------------------------------------------- outlier rejection
@pytest.fixture(scope="module")
def true_matches(stereo_seq):
    """Correct correspondences between frames 0 and 4 (KLT, kept where it agrees with GT to 0.5 px).

    Four frames apart, so the epipolar geometry is well conditioned (7 cm of translation)."""
    frames, world, T_wc = stereo_seq
    cfg = ClassicFrontendConfig()
    cam = world.cameras[0]
    a, b = frames[0].images["cam0"], frames[4].images["cam0"]
    uv_a = detect_features(a, np.zeros((0, 2)), cfg.max_features, cfg)
    uv_b, ok = klt_track(a, b, uv_a, cfg)
    gt, _ = _warp(uv_a, frames[0].depth, cam.K, T_wc[0], T_wc[4])
    ok &= np.linalg.norm(uv_b - gt, axis=1) < 0.5
    return a, b, uv_a[ok], uv_b[ok], gt[ok], cam, cfg


def test_forward_backward_rejects_injected_matches(true_matches):
    a, b, uv_a, uv_b, _, _, cfg = true_matches
    rng = np.random.default_rng(0)
    bad = rng.random(len(uv_a)) < 0.3
    wrong = uv_b.copy()
    offset = rng.uniform(3.0, 12.0, bad.sum())[:, None] * _unit(rng.normal(size=(bad.sum(), 2)))
    wrong[bad] += offset
    err = forward_backward_error(a, b, uv_a, wrong, cfg)
    rejected = err > cfg.fb_threshold_px
    assert rejected[bad].mean() > 0.9
    assert rejected[~bad].mean() < 0.05


def test_epipolar_check_rejects_injected_matches(true_matches):
    _, _, uv_a, uv_b, gt, cam, cfg = true_matches
    rng = np.random.default_rng(1)
    bad = rng.random(len(uv_a)) < 0.2
    # push the wrong matches off their epipolar lines (an error along the line is undetectable)
    E, _ = cv2.findEssentialMat(uv_a.astype(np.float64), gt, cam.K, cv2.RANSAC, 0.999, 0.3)
    F = np.linalg.inv(cam.K).T @ E[:3] @ np.linalg.inv(cam.K)
    lines = np.c_[uv_a, np.ones(len(uv_a))] @ F.T
    normal = _unit(lines[:, :2])
    wrong = uv_b.copy()
    wrong[bad] += normal[bad] * rng.uniform(4.0, 15.0, bad.sum())[:, None] * rng.choice([-1, 1], (bad.sum(), 1))
    inl = epipolar_inliers(uv_a, wrong, cam.K, cfg)
    assert (~inl[bad]).mean() > 0.9
    assert (~inl[~bad]).mean() < 0.05
    assert epipolar_inliers(uv_a, wrong, cam.K, dataclasses.replace(cfg, geometric_check="none")).all()


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v, axis=1, keepdims=True)


def test_unrelated_frame_kills_tracks(stereo_seq):
    """A frame from another world: almost every track is rejected, new ones replace them, keyframe."""
    frames, world, _ = stereo_seq
    other, _, _ = _render(seed=11, motion="slow", stereo=True, n=1)
    fe = ClassicFrontend(world.cameras)
    fe.process(frames[0])
    n0 = fe.last_stats.total
    p = fe.process(dataclasses.replace(other[0], index=1, t=frames[1].t))
    s = fe.last_stats
    assert s.alive < 0.2 * n0
    assert s.lost_klt + s.rejected_fb + s.rejected_geometry == n0 - s.alive
    assert p.is_keyframe and s.keyframe_reason == "tracked_ratio"
    assert s.total > 100


def test_stereo_checks_reject_bad_pairs(stereo_seq):
    frames, _, _ = stereo_seq
    cfg = ClassicFrontendConfig()
    left, right = frames[0].images["cam0"], frames[0].images["cam1"]
    uv = detect_features(left, np.zeros((0, 2)), cfg.max_features, cfg)
    good = match_stereo(left, right, uv, cfg)
    assert good.matched > 0.8 * len(uv)
    # the right image moved down 4 rows: the rectification is broken, every match leaves its row
    shifted = match_stereo(left, np.roll(right, 4, axis=0), uv, cfg)
    assert shifted.matched < 0.05 * len(uv)
    assert shifted.rejected_row > 0.7 * len(uv)
    # the left image itself moved 6 px right as "right image": disparity -6 px, never valid
    neg = match_stereo(left, np.roll(left, 6, axis=1), uv, cfg)
    assert neg.matched == 0
    assert neg.rejected_disparity > 0.7 * len(uv)


# ---------------------------------------------------------------------------- keyframes
def _keyframes(seed: int, motion: str, n: int = 20) -> list[str]:
    frames, world, _ = _render(seed, motion, stereo=False, n=n)
    _, stats, _ = _run(world.cameras, frames)
    return [s.keyframe_reason for s in stats if s.is_keyframe]


def test_fast_motion_gives_more_keyframes():
    slow, fast = _keyframes(3, "slow"), _keyframes(3, "fast")
    assert len(slow) >= 2  # something happens in slow motion too
    assert len(fast) > 2 * len(slow), (slow, fast)


def test_static_camera_keyframes_only_by_interval():
    world = SyntheticWorld(SynthConfig(seed=3, width=W, height=H, duration=2.0))
    t0 = float(world.frame_times()[0])
    cfg = ClassicFrontendConfig(keyframe_max_interval_s=0.5)
    fe = ClassicFrontend(world.cameras, cfg)
    reasons, first = [], None
    for i in range(21):  # same pose, fresh image noise every frame
        images, _ = world.render_frame(i, t0)
        p = fe.process(Frame(i, t0 + i / 20.0, {"cam0": images[0]}))
        first = p.track_ids if first is None else first
        reasons.append(fe.last_stats.keyframe_reason)
        assert fe.last_stats.mean_parallax_px < 0.2
    assert [i for i, r in enumerate(reasons) if r] == [0, 10, 20]
    assert reasons[0] == "first" and reasons[10] == reasons[20] == "interval"
    assert len(np.intersect1d(first, p.track_ids)) > 0.85 * len(first)


def test_featureless_frames(stereo_seq):
    """A blank view gives no features and no keyframe flood; once texture is back and tracked, the
    next frame is a keyframe (the decision looks at tracks, which exist from the frame after detection)."""
    frames, world, _ = stereo_seq
    fe = ClassicFrontend(world.cameras)
    blank = np.full((H, W), 128, np.uint8)
    for i in range(3):
        p = fe.process(Frame(i, frames[i].t, {"cam0": blank, "cam1": blank}))
        assert len(p.track_ids) == 0 and p.uv_left.shape == (0, 2) and p.is_keyframe == (i == 0)
    p = fe.process(frames[3])
    assert len(p.track_ids) > 100 and not p.is_keyframe
    p = fe.process(frames[4])
    assert p.is_keyframe and fe.last_stats.keyframe_reason == "tracked_ratio"


# ---------------------------------------------------------------------------- API, determinism
def test_deterministic(stereo_seq, stereo_run):
    frames, world, _ = stereo_seq
    again, _, _ = _run(world.cameras, frames[:6])
    for p, q in zip(stereo_run[0], again):
        assert p.is_keyframe == q.is_keyframe
        assert np.array_equal(p.track_ids, q.track_ids)
        assert np.array_equal(p.uv_left, q.uv_left)
        assert np.array_equal(p.uv_right, q.uv_right, equal_nan=True)


def test_payload_layout(stereo_seq, stereo_run):
    frames, _, _ = stereo_seq
    payloads, stats, fe = stereo_run
    for i, (p, s) in enumerate(zip(payloads, stats)):
        assert p.header.seq == i and p.header.stamp == frames[i].t and p.frame_index == i
        assert p.track_ids.dtype == np.int64 and np.all(np.diff(p.track_ids) > 0)
        assert p.uv_left.shape == p.uv_right.shape == (len(p.track_ids), 2)
        assert np.isfinite(p.uv_left).all()
        assert np.array_equal(np.isnan(p.uv_right[:, 0]), np.isnan(p.uv_right[:, 1]))
        assert s.total == len(p.track_ids) == s.alive + s.new
        assert s.tracked_in == s.alive + s.lost_klt + s.rejected_fb + s.rejected_geometry
    assert payloads[0].is_keyframe and fe.totals["frames"] == len(payloads)
    # ids persist: a track seen in consecutive frames keeps its id
    assert len(np.intersect1d(payloads[0].track_ids, payloads[1].track_ids)) > 0.8 * len(payloads[0].track_ids)


def test_header_mono_and_bad_input(stereo_seq):
    frames, world, _ = stereo_seq
    fe = ClassicFrontend(world.cameras[:1])
    p = fe.process(frames[0], Header("cam", 41, 1.5))
    assert p.header == Header("cam", 41, 1.5)
    p = fe.process(frames[1])
    assert p.header.seq == 42 and np.isnan(p.uv_right).all()
    p = fe.process(frames[2], 7)
    assert p.header.seq == 7 and p.header.stream_id == ClassicFrontendConfig().stream_id
    with pytest.raises(ValueError):
        fe.process(Frame(3, 1.0, {"cam0": np.zeros((10, 10), np.uint8)}))
    with pytest.raises(ValueError):
        fe.process(Frame(3, 1.0, {"other": frames[0].images["cam0"]}))
    with pytest.raises(ValueError):
        ClassicFrontend(world.cameras, ClassicFrontendConfig(geometric_check="homography"))


# ---------------------------------------------------------------------------- real data
def test_euroc_static_start_tracks_persist():
    if not (EUROC_EXCERPT / "mav0").is_dir():
        pytest.skip(f"real EuRoC excerpt not found at {EUROC_EXCERPT} (see shared/data/README.md)")
    from dvi_common.data.euroc import EurocOptions, EurocSequence

    seq = EurocSequence(EUROC_EXCERPT, EurocOptions(resolution=(W, H)))
    fe = ClassicFrontend(seq.cameras)
    first, p, flows = None, None, []
    for f in seq.frames():
        p = fe.process(f)
        first = first or dict(zip(p.track_ids.tolist(), p.uv_left))
        flows.append(fe.last_stats.mean_parallax_px)
        assert fe.last_stats.keyframe_reason in ("first", "interval", "")
    assert len(seq) == 95
    alive = [i for i, t in enumerate(p.track_ids.tolist()) if t in first]
    assert len(alive) > 0.8 * len(first)
    # the MAV stands still (GT: 0.15 deg, 2 mm over the excerpt, about 0.6 px at this resolution)
    drift = np.linalg.norm(p.uv_left[alive] - np.array([first[t] for t in p.track_ids[alive].tolist()]), axis=1)
    assert np.median(drift) < 1.5
    assert fe.totals["keyframes"] == 10  # the first frame and every 0.5 s
    assert fe.totals["stereo_matched"] > 0.3 * fe.totals["total"]


def test_frontend_process_skips_a_frame_it_cannot_take_and_goes_on():
    """A frame with a wrong-size right image, in the frontend process loop (threaded in-memory transport,
    a player and a backend stand-in): the frame is skipped with a logged error before it touches the tracker,
    the backend is told the number of packets actually sent, and the run finishes."""
    import threading

    from dvi_common.payloads import CameraFramePayload
    from dvi_common.pipeline.lifecycle import FINISHED, Lifecycle
    from dvi_common.transport import InMemoryTransport
    from dvi_common.transport.base import TOPIC_FEATURES, TOPIC_FRAMES
    from frontend.classic_node import run_classic_frontend

    frames, world, _ = _render(0, "slow", stereo=True, n=6)
    bad = frames[2].images[world.cameras[1].name]
    frames[2].images[world.cameras[1].name] = bad[: H // 2]
    fe = ClassicFrontend(world.cameras)
    with pytest.raises(ValueError, match="camera is 376x240"):
        fe.process(frames[2])
    assert fe.totals["frames"] == 0 and fe.last_stats is None  # refused before any state changed

    t = InMemoryTransport()
    backend = Lifecycle(t, "backend", upstream="frontend", idle_timeout_s=10.0)
    features = t.subscribe(TOPIC_FEATURES)
    player = Lifecycle(t, "player", downstream=("frontend",), idle_timeout_s=10.0)
    got, result = [], {}

    def run_frontend():
        result["frames"] = run_classic_frontend(t, world.cameras, idle_timeout_s=10.0, wait_subscribers_s=5.0)

    worker = threading.Thread(target=run_frontend)
    worker.start()
    assert t.wait_for_subscribers(TOPIC_FRAMES, 1, timeout=5.0)
    for f in frames:
        t.publish(TOPIC_FRAMES, CameraFramePayload(Header(TOPIC_FRAMES, 0, f.t), f.index, f.images))
    player.announce(FINISHED, len(frames))
    while not backend.upstream_done(len(got)):
        msg = features.recv(timeout=0.05)
        if msg is not None:
            got.append(msg.frame_index)
            backend.report_progress(len(got), force=True)
        else:
            backend.check_alive()
    player.wait_drained(len(frames))  # the player hears that all six frames were handled
    worker.join(10.0)
    assert not worker.is_alive() and result["frames"] == 6
    assert got == [0, 1, 3, 4, 5] and backend.upstream_total == 5


# ---------------------------------------------------------------------------- unusable frames
def _degraded(frame: Frame, mode: str, seed: int = 0) -> Frame:
    from dvi_common.synth.image_faults import degrade

    rng = np.random.default_rng(seed)
    images = {name: np.round(degrade(im.astype(np.float32) / 255.0, mode, rng) * 255).astype(np.uint8)
              for name, im in frame.images.items()}
    return dataclasses.replace(frame, images=images)


@pytest.mark.parametrize("mode", ["blur", "dark", "bright"])
def test_a_degraded_frame_is_dropped_and_the_tracks_go_on_past_it(stereo_seq, mode):
    frames, world, _ = stereo_seq
    fe = ClassicFrontend(world.cameras)
    for f in frames[:3]:
        before = fe.process(f)
    p = fe.process(_degraded(frames[3], mode))
    s = fe.last_stats
    assert s.dropped and not p.is_keyframe and len(p.track_ids) == 0 and p.uv_right.shape == (0, 2)
    assert s.alive < 0.5 * s.tracked_in  # the attempt lost most tracks
    after = fe.process(frames[4])  # tracked from frame 2's image, two intervals back
    assert not fe.last_stats.dropped
    kept = np.intersect1d(before.track_ids, after.track_ids)
    assert len(kept) > 0.8 * len(before.track_ids)
    assert fe.totals["dropped"] == 1 and fe.totals["frames"] == 5


def test_a_change_of_view_is_not_dropped_and_bad_frames_are_dropped_two_at_most(stereo_seq):
    frames, world, _ = stereo_seq
    other, _, _ = _render(seed=11, motion="slow", stereo=True, n=1)
    fe = ClassicFrontend(world.cameras)
    fe.process(frames[0])
    fe.process(dataclasses.replace(other[0], index=1, t=frames[1].t))  # tracks die, the image is fine
    assert not fe.last_stats.dropped and fe.last_stats.is_keyframe
    fe = ClassicFrontend(world.cameras)
    fe.process(frames[0])
    dropped = []
    for i in (1, 2, 3):
        fe.process(_degraded(frames[i], "dark", i))
        dropped.append(fe.last_stats.dropped)
    assert dropped == [True, True, False]  # max_dropped_frames = 2: the third is taken as it is
    assert fe.last_stats.is_keyframe  # ... and, its tracks lost, starts over
    fe.process(frames[4])  # lit again: sound against the lit reference, so taken though its tracks die
    assert not fe.last_stats.dropped and fe.last_stats.is_keyframe
    off = ClassicFrontend(world.cameras, ClassicFrontendConfig(drop_survival=0.0))
    off.process(frames[0])
    off.process(_degraded(frames[1], "dark"))
    assert not off.last_stats.dropped
    for bad in (dict(drop_survival=1.5), dict(drop_brightness_ratio=1.0), dict(drop_sharpness_ratio=0.0),
                dict(max_dropped_frames=-1)):
        with pytest.raises(ValueError):
            ClassicFrontendConfig(**bad).validate()


def test_after_a_dropped_frame_tracks_are_predicted_over_two_intervals():
    frames, world, _ = _render(seed=3, motion="fast", stereo=False, n=6)
    fe = ClassicFrontend(world.cameras[:1])
    for f in frames[:3]:
        fe.process(f)
    uv, flow = fe._uv.copy(), fe._flow.copy()
    known = np.isfinite(flow[:, 0])
    assert known.sum() > 50
    one = fe._predict()
    fe.process(_degraded(frames[3], "bright"))
    assert fe.last_stats.dropped and np.array_equal(fe._uv, uv)
    two = fe._predict()  # two frame intervals from the last usable image
    assert np.allclose(two[known], uv[known] + 2 * flow[known], atol=1e-4)
    assert np.allclose(one[known], uv[known] + flow[known], atol=1e-4)
    fe.process(frames[4])  # tracked over two intervals of fast motion
    assert not fe.last_stats.dropped and fe.last_stats.alive > 0.6 * fe.last_stats.tracked_in
    kept = np.isfinite(fe._flow[:, 0])
    fe_ref = ClassicFrontend(world.cameras[:1])  # the same frames without the bad one
    for f in frames[:3] + frames[4:5]:
        fe_ref.process(f)
    common, a, b = np.intersect1d(fe._ids[kept], fe_ref._ids, return_indices=True)
    # the flow kept is per interval again (half the two-interval displacement), as the reference's over frames 2-4
    assert len(common) > 30
    assert np.median(np.linalg.norm(fe._flow[kept][a] - fe_ref._flow[b] / 2, axis=1)) < 0.5
