"""End-to-end classic pipeline: sequential mode, three zenoh processes, and a peer that dies mid-run."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from dvi_common.data.euroc import EurocSequence
from dvi_common.synth.asl_writer import write_asl
from dvi_common.synth.generator import SynthConfig
from dvi_common.trajectory_io import read_tum
from dvi_common.transport import free_port
from dvi_slam.run import RunOptions, evaluate_run, run_sequential

REQUIRED_METRICS = ("system", "sensors", "solver", "window", "ate_rmse", "ate_scale_rmse", "rpe_rot_rmse_deg",
                    "yaw_rmse_deg", "frames", "keyframes", "wall_s", "rtf", "peak_rss_mb")


@pytest.fixture(scope="module")
def synth_seq(tmp_path_factory):
    out = tmp_path_factory.mktemp("pipe") / "seq"
    write_asl(SynthConfig(seed=2, duration=10.0, stereo=True, motion="slow"), out, workers=2, progress=False)
    return out


def test_sequential_stereo_run(synth_seq, tmp_path):
    seq = EurocSequence(synth_seq)
    opt = RunOptions(sensors="stereo-imu", solver="isam2")
    timing = run_sequential(seq, tmp_path, opt)
    m = evaluate_run(seq, tmp_path, opt, timing, sequential=True)
    assert all(k in m for k in REQUIRED_METRICS)
    assert m["window"] == opt.window and m["yaw_rmse_deg"] is not None and 0.0 <= m["yaw_rmse_deg"] < 180.0
    assert m["frames"] > 0.4 * len(seq)  # frames before the visual-inertial initialisation have no pose
    assert m["ate_rmse"] < 0.1, m
    assert m["degraded_frames_set_aside"] == 0  # a clean render: no frame dropped


def test_degraded_frames_are_dropped_and_counted(synth_seq, tmp_path):
    from dvi_common.synth.image_faults import fault_asl_frames

    faults = fault_asl_frames(synth_seq, tmp_path / "faulted", 0.1, seed=1, spared_start_s=2.0)
    seq = EurocSequence(tmp_path / "faulted")
    opt = RunOptions(sensors="mono-imu", solver="lm")
    m = evaluate_run(seq, tmp_path / "run", opt, run_sequential(seq, tmp_path / "run", opt), sequential=True)
    assert len(faults) == 20 and 0.7 * len(faults) <= m["degraded_frames_set_aside"] <= len(faults)
    assert m["ate_rmse"] < 0.1, m


def test_three_processes_over_zenoh(synth_seq, tmp_path):
    out = tmp_path / "run"
    r = subprocess.run([sys.executable, "-m", "dvi_slam.cli", "run", str(synth_seq), "--out", str(out), "--json",
                        "--timeout", "300"], capture_output=True, text=True, timeout=400)
    assert r.returncode == 0, r.stderr[-3000:]
    m = json.loads(r.stdout.strip().splitlines()[-1])
    assert m["mode"] == "processes" and set(m["peak_rss_mb"]) == {"player", "frontend", "backend"}
    assert m["degraded_frames_set_aside"] == 0  # read from the frontend process's report
    assert m["ate_rmse"] < 0.1, m
    traj = read_tum(out / "trajectory.tum")
    assert np.all(np.diff(traj.t) > 0)
    assert (out / "trajectory.png").is_file() and (out / "metrics.json").is_file()


def test_dead_frontend_stops_backend_and_keeps_trajectory(synth_seq, tmp_path):
    ns = f"kill-{os.getpid()}"
    ports = [free_port() for _ in range(3)]
    ep = [f"tcp/127.0.0.1:{p}" for p in ports]
    common = [str(synth_seq), "--namespace", ns, "--out", str(tmp_path), "--idle-timeout", "20"]
    mod = [sys.executable, "-m", "dvi_slam.processes"]
    be = subprocess.Popen(mod + ["backend", *common, "--listen", ep[0]], stdout=subprocess.PIPE,
                          stderr=subprocess.STDOUT, text=True)
    fe = subprocess.Popen(mod + ["frontend", *common, "--listen", ep[1], "--connect", ep[0]],
                          stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    pl = subprocess.Popen(mod + ["player", *common, "--listen", ep[2], "--connect", ep[0], "--connect", ep[1],
                                 "--realtime", "0.5"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        traj_file = tmp_path / "trajectory.tum"
        deadline = time.time() + 120
        while time.time() < deadline and (not traj_file.is_file() or traj_file.read_text().count("\n") < 5):
            time.sleep(0.2)
        assert traj_file.is_file(), "backend wrote no trajectory"
        fe.send_signal(signal.SIGKILL)
        t_kill = time.time()
        assert pl.poll() is None, "the run ended before the kill: the test would prove nothing"
        code = be.wait(timeout=30)
        noticed = time.time() - t_kill
        assert code != 0 and noticed < 10.0
        assert "frontend process died" in be.stdout.read()
        traj = read_tum(traj_file)  # every line written so far is valid
        assert len(traj) >= 4
    finally:
        for p in (be, fe, pl):
            if p.poll() is None:
                p.kill()
            p.wait(timeout=10)


def test_frames_within_imu_counts_the_frames_up_to_the_last_sample(caplog):
    from types import SimpleNamespace

    from dvi_common.pipeline.player import frames_within_imu

    seq = SimpleNamespace(frame_times=np.arange(10) * 0.05, imu=SimpleNamespace(t=np.linspace(0.0, 0.31, 63)))
    with caplog.at_level("WARNING"):
        assert frames_within_imu(seq, 10) == 7  # frames at 0.00 .. 0.30 s, the IMU to 0.31 s
    assert "the last 3 of 10 frames" in caplog.text
    assert frames_within_imu(seq, 5) == 5  # all within
    assert frames_within_imu(SimpleNamespace(frame_times=seq.frame_times, imu=None), 10) == 10  # no IMU: all
