"""The learned DVI system end to end in one process: network frontend -> codec -> GTSAM dense backend."""

from __future__ import annotations

import dataclasses
import json
import subprocess
import sys

import numpy as np
import pytest
import torch

from dvi_common.data.open import open_sequence
from dvi_common.errors import DataError
from dvi_common.synth.asl_writer import write_asl
from dvi_common.synth.generator import SynthConfig
from dvi_common.trajectory_io import STATES_FILE, read_states, read_tum
from dvi_slam.dvi_run import run_dvi_sequential
from frontend.dvi_frontend import DviFrontend, DviFrontendConfig
from frontend.net.config import TINY_NET as TINY
from frontend.net.model import DVINet
from frontend.train.trainer import TrainConfig, save_checkpoint


@pytest.fixture(scope="module")
def sequence(tmp_path_factory):
    root = tmp_path_factory.mktemp("dvi")
    write_asl(SynthConfig(seed=12, duration=2.0, motion="fast", width=64, height=48), root / "seq", workers=1,
              progress=False)
    torch.manual_seed(0)
    weights = root / "tiny.pt"
    save_checkpoint(weights, DVINet(TINY), None, None, 0, TINY, TrainConfig(width=64, height=48))
    return root / "seq", weights


def test_sequential_run_writes_a_pose_per_frame(sequence, tmp_path):
    seq_dir, weights = sequence
    seq = open_sequence(seq_dir, stereo=False, resolution=(64, 48))
    out = tmp_path / "run"
    res = run_dvi_sequential(seq, out, str(weights), window=5, iterations=2, max_frames=30)
    traj = read_tum(out / "trajectory.tum")
    kfs = read_tum(out / "keyframes.tum")
    assert len(traj.t) == 30 and np.allclose(traj.t, seq.frame_times[:30])  # every frame gets a pose
    assert 2 <= len(kfs.t) == res["keyframes"] <= 30
    assert np.all(np.isfinite(traj.T)) and np.allclose(traj.T[:, 3], [0, 0, 0, 1])
    # keyframes are at least every MAX_KEYFRAME_GAP_S apart in time
    assert np.diff(kfs.t).max() <= DviFrontendConfig().max_keyframe_gap_s + 0.051
    states = read_states(out / STATES_FILE)  # each keyframe's velocity and biases, at the keyframe times
    assert np.allclose(states.t, kfs.t)
    assert states.velocity.shape == states.gyro_bias.shape == states.accel_bias.shape == (len(kfs.t), 3)
    assert np.abs(states.velocity).max() > 0 and np.abs(states.gyro_bias).max() > 0  # estimated, not blank


def test_frontend_graph_edges_and_forgetting(sequence):
    seq_dir, _ = sequence
    seq = open_sequence(seq_dir, stereo=False, resolution=(64, 48))
    torch.manual_seed(0)
    fe = DviFrontend(DVINet(TINY).eval(), seq.camera, DviFrontendConfig(keyframe_flow=0.0, radius=2))
    for i in range(4):
        assert fe.add_frame(i, float(seq.frame_times[i]), seq.frame(i).images[seq.camera.name])
    assert set(fe.hidden) == {(a, b) for a in range(4) for b in range(4) if a != b and abs(a - b) <= 2}
    fe.forget([1, 2, 3], frozen=[1])
    assert [k.frame for k in fe.keyframes] == [1, 2, 3]
    assert set(fe.hidden) == {(2, 1), (2, 3), (3, 1), (3, 2)}
    with pytest.raises(ValueError, match="does not match"):
        fe.add_frame(9, 9.0, np.zeros((10, 10), np.uint8))


def test_session_skips_frames_with_bad_times_and_refuses_other_depths(sequence):
    from backend.dense_vio import DenseVioBackend
    from frontend.dvi_frontend import DviFrontendSession

    seq_dir, _ = sequence
    seq = open_sequence(seq_dir, stereo=False, resolution=(64, 48))
    torch.manual_seed(0)
    fe = DviFrontend(DVINet(TINY).eval(), seq.camera, DviFrontendConfig(keyframe_flow=0.0, iterations=1))
    be = DenseVioBackend(seq.camera, None)  # visual-only: no IMU to feed
    session = DviFrontendSession(fe, lambda packet: be.handle(packet)[0])
    image = lambda i: seq.frame(i).images[seq.camera.name]  # noqa: E731
    assert not session.add_frame(0, float("nan"), image(0))  # skipped, nothing sent
    assert session.sent == 0 and not fe.keyframes
    assert session.add_frame(1, 0.1, image(1)) and session.add_frame(2, 0.2, image(2))
    assert not session.add_frame(3, 0.2, image(3)) and not session.add_frame(4, 0.15, image(4))  # not after 0.2
    assert session.skipped == 3 and [k.frame for k in fe.keyframes] == [1, 2]
    assert session.add_frame(5, 0.3, image(5))  # the run goes on
    with pytest.raises(ValueError, match="uint8"):
        fe.add_frame(6, 0.4, image(6).astype(np.uint16) * 256)
    # images or depth the network cannot take: the session skips the frame (logged) and stays usable
    sent = session.sent
    assert not session.add_frame(6, 0.4, image(6).astype(np.uint16) * 256)
    assert not session.add_frame(7, 0.5, np.zeros((10, 10), np.uint8))
    assert not session.add_frame(8, 0.6, image(8), depth=np.ones((3, 3)))
    assert session.skipped == 6 and session.sent == sent and [k.frame for k in fe.keyframes][-1] == 5
    assert session.add_frame(9, 0.7, image(9))  # times of skipped frames were not taken: 0.4-0.6 stay free


def test_cli_refuses_what_the_dvi_system_cannot_do(sequence, tmp_path):
    seq_dir, weights = sequence
    r = subprocess.run([sys.executable, "-m", "dvi_slam.cli", "run", str(seq_dir), "--system", "dvi", "--out",
                        str(tmp_path / "x"), "--weights", str(weights), "--sequential", "--sensors", "stereo-imu"],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 2 and "needs two cameras" in r.stderr  # the fixture is a mono recording
    r = subprocess.run([sys.executable, "-m", "dvi_slam.cli", "run", str(seq_dir), "--system", "classic", "--out",
                        str(tmp_path / "y"), "--sequential", "--sensors", "rgbd"], capture_output=True, text=True,
                       timeout=300)
    assert r.returncode == 2 and "stereo-imu or mono-imu" in r.stderr
    for extra, why in ((["--resolution", "60x44"], "multiple of 8"),
                       (["--onnx", str(tmp_path / "no_such_export")], "export-onnx")):
        r = subprocess.run([sys.executable, "-m", "dvi_slam.cli", "run", str(seq_dir), "--system", "dvi", "--out",
                            str(tmp_path / "z"), "--weights", str(weights), "--sequential", *extra],
                           capture_output=True, text=True, timeout=300)
        assert r.returncode == 2 and why in r.stderr, r.stderr


def _cli_run(seq_dir, weights, out, *extra):
    return subprocess.run([sys.executable, "-m", "dvi_slam.cli", "run", str(seq_dir), "--system", "dvi", "--sensors",
                           "mono-imu", "--weights", str(weights), "--max-frames", "40", "--window", "5",
                           "--iterations", "2", "--global-iterations", "2", "--out", str(out), "--json", *extra],
                          capture_output=True, text=True, timeout=600)


def test_three_processes_over_zenoh_match_the_sequential_run(sequence, tmp_path):
    seq_dir, weights = sequence
    r_seq = _cli_run(seq_dir, weights, tmp_path / "seq", "--sequential")
    assert r_seq.returncode == 0, r_seq.stderr
    r_proc = _cli_run(seq_dir, weights, tmp_path / "proc")
    assert r_proc.returncode == 0, r_proc.stderr
    a, b = read_tum(tmp_path / "seq" / "trajectory.tum"), read_tum(tmp_path / "proc" / "trajectory.tum")
    assert len(a.t) == len(b.t) == 40
    assert np.allclose(a.t, b.t) and np.allclose(a.T, b.T, atol=1e-6)  # same packets, same answers
    ga, gb = read_tum(tmp_path / "seq" / "global.tum"), read_tum(tmp_path / "proc" / "global.tum")
    kfs = read_tum(tmp_path / "seq" / "keyframes.tum")
    assert len(ga.t) == len(kfs.t) and np.allclose(ga.T, gb.T, atol=1e-6)  # the global phase too
    assert not np.allclose(ga.T, kfs.T, atol=1e-6)  # and it moved the keyframes
    m = json.loads(r_seq.stdout.strip().splitlines()[-1])
    assert m["global_keyframe_ate_rmse"] is not None
    # the generator's ground truth carries biases: the run's keyframe biases are scored against them
    assert m["gyro_bias_rmse"] >= 0 and len(m["gyro_bias_mean_err"]) == 3 and m["accel_bias_rmse"] >= 0
    assert m["resolution"] == "128x96"  # the default: twice the checkpoint's 64x48 training size
    assert m["precision"] == "fp32"  # the default network precision
    for name in ("player", "frontend", "backend"):
        assert (tmp_path / "proc" / f"process_{name}.json").is_file()


@pytest.mark.parametrize("sensors", ["mono", "rgbd", "rgbd-imu"])
def test_other_sensor_setups_run(sequence, tmp_path, sensors):
    seq_dir, weights = sequence
    seq = open_sequence(seq_dir, stereo=False, resolution=(64, 48))
    run_dvi_sequential(seq, tmp_path / sensors, str(weights), window=4, iterations=1, max_frames=12, sensors=sensors)
    traj = read_tum(tmp_path / sensors / "trajectory.tum")
    assert len(traj.t) == 12 and np.all(np.isfinite(traj.T))
    assert (tmp_path / sensors / STATES_FILE).is_file() == sensors.endswith("imu")  # no IMU, no biases


def test_rgbd_frames_without_depth_are_skipped(sequence, tmp_path):
    seq_dir, weights = sequence
    seq = open_sequence(seq_dir, stereo=False, resolution=(64, 48))
    frame = seq.frame

    def unmatched(i, keep=frame):  # frame 3's depth map missing, as a TUM recording's unmatched frame
        f = keep(i)
        if i == 3:
            f.depth = None
        return f

    seq.frame = unmatched
    run_dvi_sequential(seq, tmp_path / "rgbd", str(weights), window=4, iterations=1, max_frames=8, sensors="rgbd")
    traj = read_tum(tmp_path / "rgbd" / "trajectory.tum")
    assert np.allclose(traj.t, np.delete(seq.frame_times[:8], 3))  # every other frame has its pose
    seq.frame = lambda i: dataclasses.replace(frame(i), depth=None)
    with pytest.raises(DataError, match="no frame has a depth map"):
        run_dvi_sequential(seq, tmp_path / "none", str(weights), window=4, iterations=1, max_frames=4,
                           sensors="rgbd")


def test_frames_after_the_imu_ends_are_left_out(sequence, tmp_path, caplog):
    seq_dir, weights = sequence
    seq = open_sequence(seq_dir, stereo=False, resolution=(64, 48))
    keep = seq.imu.t <= float(seq.frame_times[9]) + 1e-3  # a recording whose IMU stopped at frame 9
    seq.imu = dataclasses.replace(seq.imu, t=seq.imu.t[keep], gyro=seq.imu.gyro[keep], accel=seq.imu.accel[keep])
    with caplog.at_level("WARNING"):
        run_dvi_sequential(seq, tmp_path / "cut", str(weights), window=4, iterations=1, max_frames=16)
    assert "the IMU ends" in caplog.text and "the last 6 of 16 frames" in caplog.text
    traj = read_tum(tmp_path / "cut" / "trajectory.tum")
    assert np.allclose(traj.t, seq.frame_times[:10]) and np.all(np.isfinite(traj.T))


def test_onnxruntime_frontend_matches_torch(sequence, tmp_path):
    seq_dir, weights = sequence
    r = subprocess.run([sys.executable, "-m", "dvi_slam.cli", "export-onnx", "--weights", str(weights), "--out",
                        str(tmp_path / "onnx")], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    seq = open_sequence(seq_dir, stereo=False, resolution=(64, 48))
    run_dvi_sequential(seq, tmp_path / "torch", str(weights), window=4, iterations=2, max_frames=12)
    run_dvi_sequential(seq, tmp_path / "ort", str(weights), window=4, iterations=2, max_frames=12,
                       onnx_dir=str(tmp_path / "onnx"))
    a, b = read_tum(tmp_path / "torch" / "trajectory.tum"), read_tum(tmp_path / "ort" / "trajectory.tum")
    assert len(a.t) == len(b.t) == 12
    assert np.abs(a.T[:, :3, 3] - b.T[:, :3, 3]).max() < 1e-3  # network outputs agree to ~1e-4


def test_dead_backend_stops_the_frontend(sequence, tmp_path):
    import os
    import signal
    import time

    from dvi_common.transport import free_port

    seq_dir, weights = sequence
    ns = f"dvikill-{os.getpid()}"
    ep = [f"tcp/127.0.0.1:{free_port()}" for _ in range(3)]
    common = [str(seq_dir), "--namespace", ns, "--out", str(tmp_path), "--idle-timeout", "20", "--system", "dvi",
              "--sensors", "mono-imu", "--resolution", "64x48"]
    mod = [sys.executable, "-m", "dvi_slam.processes"]
    be = subprocess.Popen(mod + ["backend", *common, "--listen", ep[0]], stdout=subprocess.DEVNULL,
                          stderr=subprocess.DEVNULL)
    fe = subprocess.Popen(mod + ["frontend", *common, "--listen", ep[1], "--connect", ep[0], "--weights", str(weights)],
                          stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    pl = subprocess.Popen(mod + ["player", *common, "--listen", ep[2], "--connect", ep[0], "--connect", ep[1],
                                 "--realtime", "0.2"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        traj_file = tmp_path / "trajectory.tum"
        deadline = time.time() + 120
        while time.time() < deadline and (not traj_file.is_file() or traj_file.read_text().count("\n") < 3):
            time.sleep(0.2)
        assert traj_file.is_file(), "backend wrote no trajectory"
        be.send_signal(signal.SIGKILL)
        t_kill = time.time()
        assert pl.poll() is None, "the run ended before the kill: the test would prove nothing"
        code = fe.wait(timeout=60)
        noticed = time.time() - t_kill
        assert code != 0 and noticed < 15.0
        assert "backend process died" in fe.stdout.read()
        assert len(read_tum(traj_file).t) >= 2  # what was written stays valid
    finally:
        for p in (be, fe, pl):
            if p.poll() is None:
                p.kill()
            p.wait(timeout=10)


def test_global_graph_links_revisited_places(sequence):
    from dvi_common.payloads import Header, StatePayload

    seq_dir, _ = sequence
    seq = open_sequence(seq_dir, stereo=False, resolution=(64, 48))
    torch.manual_seed(0)
    fe = DviFrontend(DVINet(TINY).eval(), seq.camera, DviFrontendConfig(keyframe_flow=0.0, radius=1,
                                                                         global_iterations=1))
    vio_only = DviFrontend(fe.model, seq.camera, DviFrontendConfig(keyframe_flow=0.0, radius=1))
    for i in range(6):
        fe.add_frame(i, float(seq.frame_times[i]), seq.frame(i).images[seq.camera.name])
        vio_only.add_frame(i, float(seq.frame_times[i]), seq.frame(i).images[seq.camera.name])
    assert sorted(fe.archive) == list(range(6)) and not vio_only.archive  # VIO alone keeps only its window
    # out and back along x: keyframe 5 returns to keyframe 0's place, keyframes 2-3 are 3 m away
    xs = [0.0, 1.5, 3.0, 3.0, 1.5, 0.0]
    T = np.stack([np.eye(4)] * 6)
    T[:, 1, 3] = xs  # body y = camera -x: sideways motion, the view shifts out of the image far away
    state = StatePayload(Header("state", 0, 0.0), np.arange(6), np.arange(6) * 0.1, T, np.zeros((6, 3)),
                         np.zeros((6, 3)), np.zeros((6, 3)), {i: np.full((6, 8), 0.5, np.float32) for i in range(6)})
    edges = set(fe.global_edges(state))
    assert {(i, i + 1) for i in range(5)} <= edges and {(i + 1, i) for i in range(5)} <= edges
    assert (0, 5) in edges and (5, 0) in edges  # the revisit
    assert (0, 3) not in edges and (2, 5) not in edges  # far apart: no spatial edge
    packet = fe.iterate_global(state, sorted(edges))
    assert packet.global_phase and len(packet.ii) == len(edges) and packet.imu_weight is None


def test_global_iteration_in_parts_solves_as_one_packet(sequence, tmp_path, monkeypatch):
    """A global iteration too large for one message goes in parts (here one edge each); the backend, answering
    each part with an empty state, solves the same problem as from one packet."""
    import frontend.dvi_frontend as dvi_frontend
    from dvi_common import payloads

    seq_dir, weights = sequence
    seq = open_sequence(seq_dir, stereo=False, resolution=(64, 48))
    sizes = []

    def spy(packet, max_bytes):
        parts = payloads.split_edges(packet, max_bytes)
        sizes.append(len(parts))
        return parts

    monkeypatch.setattr(dvi_frontend, "split_edges", spy)
    run_dvi_sequential(seq, tmp_path / "whole", str(weights), window=4, iterations=1, max_frames=30,
                       global_iterations=2)
    monkeypatch.setattr(dvi_frontend, "GLOBAL_PART_BYTES", 1)
    run_dvi_sequential(seq, tmp_path / "parts", str(weights), window=4, iterations=1, max_frames=30,
                       global_iterations=2)
    assert sizes[:2] == [1, 1] and len(sizes) == 4 and sizes[2] == sizes[3] > 2, sizes  # one edge per part
    a, b = read_tum(tmp_path / "whole" / "global.tum"), read_tum(tmp_path / "parts" / "global.tum")
    assert len(a.t) == len(b.t) > 2 and np.allclose(a.T, b.T, atol=1e-9)


def _five_keyframe_problem(sequence, axis: int, span: float):
    """(64x48 sequence, untrained TINY network, backend state of 5 keyframes moving ``span`` m along
    ``axis``, inverse depth 0.5) for frontend checks at a fixed state."""
    from dvi_common.payloads import Header, StatePayload

    seq_dir, _ = sequence
    seq = open_sequence(seq_dir, stereo=False, resolution=(64, 48))
    torch.manual_seed(0)
    model = DVINet(TINY).eval()
    T = np.stack([np.eye(4)] * 5)
    T[:, axis, 3] = np.linspace(0.0, span, 5)
    state = StatePayload(Header("state", 0, 0.0), np.arange(5), np.arange(5) * 0.1, T, np.zeros((5, 3)),
                         np.zeros((5, 3)), np.zeros((5, 3)), {i: np.full((6, 8), 0.5, np.float32) for i in range(5)})
    return seq, model, state


def _frontend_with_five_keyframes(model, seq) -> DviFrontend:
    """A frontend (radius 2) whose first five frames are all keyframes: 14 edges."""
    fe = DviFrontend(model, seq.camera, DviFrontendConfig(keyframe_flow=0.0, radius=2))
    for i in range(5):
        fe.add_frame(i, float(seq.frame_times[i]), seq.frame(i).images[seq.camera.name])
    return fe


def test_edges_in_chunks_give_what_one_pass_gives(sequence, monkeypatch):
    """The update operator runs over the edges in chunks (memory); the packets and the GRU states carried
    to the next iteration are those of one pass over every edge."""
    import frontend.dvi_frontend as dvi_frontend

    seq, model, state = _five_keyframe_problem(sequence, axis=1, span=0.4)
    runs = {}
    for chunk in (1000, 3):
        monkeypatch.setattr(dvi_frontend, "EDGE_CHUNK", chunk)
        fe = _frontend_with_five_keyframes(model, seq)
        runs[chunk] = [fe.iterate(state, it) for it in range(2)], fe
    (one, fe1), (chunked, fe3) = runs[1000], runs[3]
    assert len(one[0].ii) == 14 > 3  # 14 edges: five chunks of at most 3
    for a, b in zip(one, chunked):
        assert np.array_equal(a.ii, b.ii) and np.array_equal(a.jj, b.jj)
        for x, y in ((a.target, b.target), (a.weight, b.weight), (a.feature_weight, b.feature_weight),
                     (a.imu_weight, b.imu_weight)):
            np.testing.assert_allclose(x, y, atol=1e-5)
    assert set(fe1.hidden) == set(fe3.hidden)
    for e in fe1.hidden:
        torch.testing.assert_close(fe1.hidden[e].net, fe3.hidden[e].net, atol=1e-5, rtol=0)


def test_kept_correlation_pyramids_give_what_rebuilding_gives(sequence, monkeypatch):
    """Each edge's correlation pyramid is built once and kept within the graph's budget; the packets are the
    same whether every pyramid, some or none are kept (then rebuilt each iteration)."""
    import frontend.dvi_frontend as dvi_frontend

    seq, model, state = _five_keyframe_problem(sequence, axis=0, span=0.3)
    edge_bytes = 4 * 48 * (48 + 12)  # float32: (h*w) maps of 8x6 and 4x3 at TINY's two levels
    runs = {}
    for budget in (2**30, 5 * edge_bytes, 0):
        monkeypatch.setattr(dvi_frontend, "CORR_CACHE_BYTES", budget)
        fe = _frontend_with_five_keyframes(model, seq)
        runs[budget] = [fe.iterate(state, it) for it in range(3)], fe
    kept = {b: [st.corr for st in fe.hidden.values() if st.corr is not None] for b, (_, fe) in runs.items()}
    assert len(kept[2**30]) == len(runs[0][1].hidden) == 14 and len(kept[5 * edge_bytes]) == 5 and not kept[0]
    assert all(p.nbytes == edge_bytes for p in kept[2**30])
    fe = runs[2**30][1]
    fe.release_pyramids(fe.hidden)  # as the global phase does with the window's
    assert all(st.corr is None for st in fe.hidden.values())
    runs[2**30][0].append(fe.iterate(state, 3))
    runs[0][0].append(runs[0][1].iterate(state, 3))
    for packets, _ in runs.values():
        for a, b in zip(runs[0][0], packets):
            assert np.array_equal(a.ii, b.ii) and np.array_equal(a.jj, b.jj)
            for x, y in ((a.target, b.target), (a.weight, b.weight), (a.feature_weight, b.feature_weight)):
                np.testing.assert_allclose(x, y, atol=1e-5)


@pytest.fixture(scope="module")
def stereo_sequence(tmp_path_factory):
    root = tmp_path_factory.mktemp("dvi_stereo")
    write_asl(SynthConfig(seed=13, duration=1.5, motion="fast", width=64, height=48, stereo=True), root / "seq",
              workers=1, progress=False)
    return root / "seq"


@pytest.mark.parametrize("sensors", ["stereo", "stereo-imu"])
def test_stereo_runs_with_stereo_edges(sequence, stereo_sequence, tmp_path, sensors):
    _, weights = sequence
    seq = open_sequence(stereo_sequence, stereo=True, resolution=(64, 48))
    out = tmp_path / sensors
    run_dvi_sequential(seq, out, str(weights), window=4, iterations=1, max_frames=12, sensors=sensors,
                       global_iterations=1)
    traj = read_tum(out / "trajectory.tum")
    assert len(traj.t) == 12 and np.all(np.isfinite(traj.T))
    torch.manual_seed(0)
    fe = DviFrontend(DVINet(TINY).eval(), seq.camera, DviFrontendConfig(keyframe_flow=0.0),
                     right_camera=seq.cameras[1])
    f = seq.frame(0)
    fe.add_frame(0, float(seq.frame_times[0]), f.images[seq.camera.name], f.images[seq.cameras[1].name])
    assert (0, 0) in fe.hidden  # the left -> right edge of the keyframe


def test_frontend_feeds_each_edge_its_previous_targets_as_the_residual(sequence):
    from dvi_common.payloads import Header, StatePayload

    seq_dir, _ = sequence
    seq = open_sequence(seq_dir, stereo=False, resolution=(64, 48))
    torch.manual_seed(0)
    model = DVINet(TINY).eval()
    seen = []
    fe = DviFrontend(model, seq.camera, DviFrontendConfig(keyframe_flow=0.0, radius=1))
    for i in range(2):
        fe.add_frame(i, float(seq.frame_times[i]), seq.frame(i).images[seq.camera.name])
    model.update.register_forward_pre_hook(lambda mod, args: seen.append(args[3].clone()))  # the motion input
    K = 2
    T_wb = np.stack([np.eye(4)] * K)
    T_wb[1, 0, 3] = 0.05
    state = StatePayload(Header("state", 0, 0.0), np.arange(K), seq.frame_times[:K], T_wb, np.zeros((K, 3)),
                         np.zeros((K, 3)), np.zeros((K, 3)), {k: fe.initial_depth() for k in range(K)})
    fe.iterate(state)
    first = fe.hidden[(0, 1)].target.clone()
    fe.iterate(state)  # the same estimate: the residual is exactly the first iteration's revision
    assert torch.equal(seen[0][:, 2:], torch.zeros_like(seen[0][:, 2:]))
    k = list(fe.hidden).index((0, 1))  # the frontend's edge order
    flow = seen[1][k, :2].permute(1, 2, 0)
    coords0 = torch.stack(torch.meshgrid(torch.arange(fe.h), torch.arange(fe.w), indexing="ij")[::-1], -1)
    assert torch.allclose(seen[1][k, 2:].permute(1, 2, 0), first - (coords0 + flow), atol=1e-5)
    assert not torch.equal(fe.hidden[(0, 1)].target, first)  # the targets move on


def test_bf16_network_gives_float32_outputs_close_to_float32(sequence, tmp_path):
    """``--precision bf16`` wraps the network in autocast: the frontend still gets float32 tensors, near the
    float32 network's, and a run goes through; onnxruntime (float32 only) refuses it."""
    from dvi_common.errors import DataError
    from dvi_slam.dvi_run import load_network, resolve_precision
    from frontend.clip_solver import NetInPrecision

    seq_dir, weights = sequence
    m32, _ = load_network(str(weights))
    m16, _ = load_network(str(weights), precision="bf16")
    assert isinstance(m16, NetInPrecision) and m16.cfg == m32.cfg
    img = torch.rand(2, 1, 48, 64, generator=torch.Generator().manual_seed(3))
    e32, e16 = m32.encode(img), m16.encode(img)
    assert not torch.equal(e32.fmap, e16.fmap)  # it did run in bf16
    for a, b in ((e32.fmap, e16.fmap), (e32.inp, e16.inp), (e32.app, e16.app)):
        assert b.dtype == torch.float32 and torch.allclose(a, b, atol=0.05 * float(a.abs().max()))
    ii, jj = torch.tensor([0]), torch.tensor([1])
    corr = m32.correlation(e32, ii, jj)(torch.rand(1, 6, 8, 2) * 6)
    args = (e32.net0[ii], e32.inp[ii], corr, torch.zeros(1, 4, 6, 8))
    out32, out16 = m32.update(*args), m16.update(*args, m16.update.static_terms(e32.inp[ii]))
    for a, b in zip(out32, out16):
        assert b.dtype == torch.float32 and torch.allclose(a, b, atol=0.05 * float(a.abs().max()) + 1e-3)
    seq = open_sequence(seq_dir, stereo=False, resolution=(64, 48))
    run_dvi_sequential(seq, tmp_path / "bf16", str(weights), window=4, iterations=1, max_frames=12, precision="bf16")
    traj = read_tum(tmp_path / "bf16" / "trajectory.tum")
    assert len(traj.t) == 12 and np.all(np.isfinite(traj.T))
    with pytest.raises(DataError, match="onnxruntime runs float32"):
        load_network(str(weights), onnx_dir=str(tmp_path), precision="bf16")
    assert resolve_precision("auto", onnx_dir=str(tmp_path)) == "fp32"
    assert resolve_precision("auto") in ("fp32", "bf16") and resolve_precision("bf16") == "bf16"
    with pytest.raises(DataError, match="precision must be one of"):
        load_network(str(weights), precision="fp16")


_ENDPOINTS = {name: f"tcp/127.0.0.1:{port}" for name, port in (("backend", 1), ("frontend", 2), ("player", 3))}


def _frontend_process(argv: list[str]) -> subprocess.CompletedProcess:
    """The frontend process's entry point run on ``argv`` in a child interpreter."""
    code = "import sys; from dvi_slam.processes import main_frontend; sys.exit(main_frontend(sys.argv[1:]))"
    return subprocess.run([sys.executable, "-c", code, *argv], capture_output=True, text=True, timeout=120)


def test_precision_reaches_the_frontend_process(tmp_path):
    """``run --precision`` in process mode: the frontend's argv carries it and its parser takes it (the child
    gets as far as opening the dataset, which is missing here: a dataset error, not an argument error)."""
    from dvi_slam.run import RunOptions, process_argv

    opt = RunOptions(system="dvi", sensors="mono-imu", solver="lm", precision="bf16", weights="w.pt")
    argv = process_argv(str(tmp_path / "missing"), tmp_path / "out", opt, "ns", _ENDPOINTS)["frontend"]
    assert argv[argv.index("--precision") + 1] == "bf16"
    r = _frontend_process(argv)
    assert r.returncode == 2 and "not a folder" in r.stderr, r.stderr
    bad = argv[:argv.index("--precision") + 1] + ["fp16"]
    r = _frontend_process(bad)
    assert r.returncode == 2 and "invalid choice" in r.stderr, r.stderr


def test_keyframe_flow_reaches_the_frontend_process(tmp_path):
    """``run --keyframe-flow`` in process mode: left out of the frontend's argv by default, carried when set,
    and a negative threshold is a usage error of the frontend's parser (exit 2 before any dataset is read)."""
    from dvi_slam.run import RunOptions, process_argv

    default = process_argv(str(tmp_path / "missing"), tmp_path / "out", RunOptions(system="dvi"), "ns", _ENDPOINTS)
    assert "--keyframe-flow" not in default["frontend"]
    opt = RunOptions(system="dvi", sensors="mono-imu", keyframe_flow=2.5)
    argv = process_argv(str(tmp_path / "missing"), tmp_path / "out", opt, "ns", _ENDPOINTS)["frontend"]
    assert float(argv[argv.index("--keyframe-flow") + 1]) == 2.5
    r = _frontend_process(argv)
    assert r.returncode == 2 and "not a folder" in r.stderr, r.stderr
    bad = argv[:argv.index("--keyframe-flow") + 1] + ["-1"] + argv[argv.index("--keyframe-flow") + 2:]
    r = _frontend_process(bad)
    assert r.returncode == 2 and "finite number >= 0" in r.stderr, r.stderr


def test_brightness_reaches_the_frontend_process(tmp_path):
    """``run --brightness`` in process mode: the frontend's argv carries it (auto by default) and its parser
    takes it; another word is a usage error."""
    from dvi_slam.run import RunOptions, process_argv

    default = process_argv(str(tmp_path / "missing"), tmp_path / "out", RunOptions(system="dvi"), "ns", _ENDPOINTS)
    assert default["frontend"][default["frontend"].index("--brightness") + 1] == "auto"
    opt = RunOptions(system="dvi", sensors="mono-imu", brightness="off")
    argv = process_argv(str(tmp_path / "missing"), tmp_path / "out", opt, "ns", _ENDPOINTS)["frontend"]
    assert argv[argv.index("--brightness") + 1] == "off"
    r = _frontend_process(argv)
    assert r.returncode == 2 and "not a folder" in r.stderr, r.stderr
    bad = argv[:argv.index("--brightness") + 1] + ["dim"] + argv[argv.index("--brightness") + 2:]
    r = _frontend_process(bad)
    assert r.returncode == 2 and "invalid choice" in r.stderr, r.stderr
    classic = process_argv(str(tmp_path / "missing"), tmp_path / "out", RunOptions(), "ns", _ENDPOINTS)
    assert "--brightness" not in classic["frontend"]


def _state(seq: int):
    from dvi_common.payloads import Header, StatePayload

    return StatePayload(Header("state", seq, 0.0), np.arange(1), np.zeros(1), np.eye(4)[None], np.zeros((1, 3)),
                        np.zeros((1, 3)), np.zeros((1, 3)))


@pytest.mark.parametrize("case", ["heartbeats_then_answer", "stale_then_answer", "silent", "error"])
def test_frontend_state_wait(case, monkeypatch):
    """The frontend's wait for the backend's answer to a packet: a backend that heartbeats through a solve
    longer than the timeout is waited for, stale answers are dropped, a silent or failed backend ends the
    wait with DownstreamFailure (threaded in-memory transport, the backend a thread)."""
    import threading
    import time

    from dvi_common.pipeline import lifecycle
    from dvi_common.pipeline.lifecycle import ERROR, DownstreamFailure, Lifecycle
    from dvi_common.transport import InMemoryTransport
    from dvi_common.transport.base import TOPIC_STATE
    from frontend.dvi_node import await_state

    monkeypatch.setattr(lifecycle, "HEARTBEAT_EVERY_S", 0.0)
    timeout_s = 0.3
    t = InMemoryTransport()
    frontend = Lifecycle(t, "frontend", downstream=("backend",))
    backend = Lifecycle(t, "backend", upstream="frontend")
    states = t.subscribe(TOPIC_STATE)

    def backend_work():
        if case == "heartbeats_then_answer":
            t_end = time.monotonic() + 3 * timeout_s  # a solve three timeouts long, announced as it goes
            while time.monotonic() < t_end:
                backend.heartbeat()
                time.sleep(0.05)
            t.publish(TOPIC_STATE, _state(7), seq=7)
        elif case == "stale_then_answer":
            t.publish(TOPIC_STATE, _state(6), seq=6)
            t.publish(TOPIC_STATE, _state(7), seq=7)
        elif case == "error":
            backend.announce(ERROR, 0, "solver failed")

    worker = threading.Thread(target=backend_work)
    worker.start()
    t0 = time.monotonic()
    try:
        if case in ("silent", "error"):
            with pytest.raises(DownstreamFailure, match="no state" if case == "silent" else "solver failed"):
                await_state(states, frontend, 7, timeout_s)
            if case == "silent":
                assert time.monotonic() - t0 >= timeout_s
        else:
            assert await_state(states, frontend, 7, timeout_s).header.seq == 7
            if case == "heartbeats_then_answer":
                assert time.monotonic() - t0 >= 3 * timeout_s
    finally:
        worker.join()
