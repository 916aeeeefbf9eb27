"""``dvi-slam run``: start player, frontend and backend processes, wait, then evaluate.

Also :func:`run_sequential`: the same modules in one process and one thread (deterministic), with frame
and feature payloads round-tripped through the wire codec, for tests and reproducible experiments.
"""

from __future__ import annotations

import json
import logging
import os
import signal
import subprocess
import sys
import time
import uuid
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from dvi_common.errors import DataError
from dvi_common.trajectory_io import STATES_FILE, TumWriter, read_states, read_tum, write_keyframes
from frontend.shipped_weights import UNTRAINED

from .processes import DEFAULT_RESOLUTION, PROCESS_REPORT
from .resolution import resolution_text

log = logging.getLogger(__name__)

PROCESS_NAMES = ("player", "frontend", "backend")
POLL_S = 0.2
SHUTDOWN_GRACE_S = 10.0
TRAJECTORY_FILE = "trajectory.tum"
KEYFRAMES_FILE = "keyframes.tum"
METRICS_FILE = "metrics.json"
GLOBAL_FILE = "global.tum"
PLOT_FILE = "trajectory.png"


class RunFailed(RuntimeError):
    """A process of the run failed; the message names it and quotes its last log lines. ``code`` is the
    failing process's exit code (2: bad input)."""

    def __init__(self, message: str, code: int = 1):
        super().__init__(message)
        self.code = code


@dataclass
class RunOptions:
    system: str = "classic"
    sensors: str = "stereo-imu"
    solver: str = "isam2"
    window: int = 10
    resolution: tuple[int, int] | None = DEFAULT_RESOLUTION
    timeout_s: float = 1800.0
    idle_timeout_s: float = 60.0
    realtime: float = 0.0
    max_frames: int | None = None
    weights: str | None = None  # dvi: network checkpoint path; None: an untrained network
    iterations: int = 4  # dvi: network + backend iterations per keyframe
    onnx: str | None = None  # dvi: onnxruntime export folder
    global_iterations: int = 0  # dvi: iterations of the global (VI-SLAM) phase after the run
    zero_motion: bool = True  # backend: zero-motion updates while the body stands still
    precision: str = "fp32"  # dvi: the network's layers, fp32 | bf16 (dvi_slam.dvi_run.resolve_precision)
    keyframe_flow: float | None = None  # dvi: motion-filter threshold (grid px); None: the frontend's default
    brightness: str = "auto"  # dvi: auto (bring the first frame into the trained brightness band) | off


def classic_config(zero_motion: bool = True):
    """The classic backend's settings of a run (sequential and processes alike)."""
    from backend.classic_vio import ClassicVioConfig
    from backend.zero_motion import ZeroMotionConfig

    return ClassicVioConfig(zero_motion=ZeroMotionConfig(enabled=zero_motion))


def _free_ports(n: int) -> list[int]:
    from dvi_common.transport import free_port

    ports: list[int] = []
    while len(ports) < n:
        p = free_port()
        if p not in ports:
            ports.append(p)
    return ports


def _tail(path: Path, n: int = 15) -> str:
    try:
        return "\n".join(path.read_text(errors="replace").splitlines()[-n:])
    except OSError:
        return ""


def process_argv(dataset: str, out: Path, opt: RunOptions, ns: str, ep: dict[str, str]) -> dict[str, list[str]]:
    """Command-line arguments of the player, frontend and backend processes of a run (``ep``: each
    process's listen endpoint by name, ``ns``: the run's zenoh namespace)."""
    base = [dataset, "--sensors", opt.sensors, "--resolution", resolution_text(opt.resolution), "--namespace", ns,
            "--out", str(out),
            "--idle-timeout", str(opt.idle_timeout_s), "--die-with-parent"]
    return {
        "backend": base + ["--listen", ep["backend"], "--solver", opt.solver, "--window", str(opt.window),
                           "--system", opt.system] + ([] if opt.zero_motion else ["--no-zero-motion"]),
        "frontend": base + ["--listen", ep["frontend"], "--connect", ep["backend"], "--system", opt.system]
        + (["--iterations", str(opt.iterations)] if opt.system == "dvi" else [])
        # always named: the frontend's own default is the shipped weights, not a run's "untrained" (None)
        + (["--weights", opt.weights or UNTRAINED] if opt.system == "dvi" else [])
        + (["--onnx", opt.onnx] if opt.onnx else [])
        + (["--precision", opt.precision, "--brightness", opt.brightness] if opt.system == "dvi" else [])
        + (["--keyframe-flow", str(opt.keyframe_flow)] if opt.system == "dvi" and opt.keyframe_flow is not None
           else [])
        + (["--global-iterations", str(opt.global_iterations)] if opt.global_iterations else []),
        "player": base + ["--listen", ep["player"], "--connect", ep["backend"], "--connect", ep["frontend"],
                          "--realtime", str(opt.realtime), "--system", opt.system]
        + ([] if opt.max_frames is None else ["--max-frames", str(opt.max_frames)]),
    }


def launch(dataset: str, out: Path, opt: RunOptions) -> dict[str, float]:
    """Start the three processes on loopback and wait for the backend to finish; returns wall time info."""
    out.mkdir(parents=True, exist_ok=True)
    ns = f"run-{uuid.uuid4().hex[:8]}"
    ports = dict(zip(PROCESS_NAMES, _free_ports(3)))
    ep = {k: f"tcp/127.0.0.1:{p}" for k, p in ports.items()}
    argv = process_argv(dataset, out, opt, ns, ep)
    procs: dict[str, subprocess.Popen] = {}
    logs = {}
    t0 = time.time()
    try:
        for name in ("backend", "frontend", "player"):  # consumers first: the player waits for them
            logs[name] = out / f"{name}.log"
            fh = open(logs[name], "w")
            procs[name] = subprocess.Popen([sys.executable, "-m", "dvi_slam.processes", name, *argv[name]],
                                           stdout=fh, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                           start_new_session=True)
            fh.close()
        while True:
            time.sleep(POLL_S)
            codes = {n: p.poll() for n, p in procs.items()}
            failed = [n for n, c in codes.items() if c not in (None, 0)]
            if failed:
                n = failed[0]
                raise RunFailed(f"{n} exited with code {codes[n]}:\n{_tail(logs[n])}", code=codes[n])
            if codes["backend"] == 0:
                break
            if time.time() - t0 > opt.timeout_s:
                tails = "\n".join(f"--- {n}:\n{_tail(logs[n], 5)}" for n in procs)
                raise RunFailed(f"run did not finish within {opt.timeout_s:.0f} s\n{tails}")
        deadline = time.time() + SHUTDOWN_GRACE_S
        for n, p in procs.items():
            try:
                p.wait(timeout=max(0.1, deadline - time.time()))
            except subprocess.TimeoutExpired:
                log.warning("%s did not exit after the backend finished; terminating it", n)
    finally:
        for p in procs.values():
            if p.poll() is None:
                os.killpg(p.pid, signal.SIGTERM)
                try:
                    p.wait(timeout=3)
                except subprocess.TimeoutExpired:
                    os.killpg(p.pid, signal.SIGKILL)
    return {"wall_s": time.time() - t0}


def run_sequential(seq, out: Path, opt: RunOptions) -> dict[str, float]:
    """Player -> frontend -> backend in one thread, payloads through encode/decode; same outputs as launch."""
    from backend.classic_vio import ClassicVioBackend
    from dvi_common.data.types import Frame
    from dvi_common.payloads import CameraFramePayload, Header
    from dvi_common.pipeline.player import TRAILING_IMU_S, frames_to_run, imu_index_after
    from dvi_common.transport import codec
    from frontend.classic import ClassicFrontend

    out.mkdir(parents=True, exist_ok=True)
    cams = seq.cameras[:2] if opt.sensors == "stereo-imu" else seq.cameras[:1]
    fe = ClassicFrontend(cams)
    be = ClassicVioBackend(cams, seq.imu_noise, solver=opt.solver, window=opt.window, sensors=opt.sensors,
                           config=classic_config(opt.zero_motion))
    t0 = time.time()
    k_imu = 0
    n = frames_to_run(seq, opt.max_frames, inertial=True)
    with TumWriter(out / TRAJECTORY_FILE) as writer:
        def emit(_returned) -> None:
            writer.write_estimates(be.pop_new_estimates())

        for i in range(n):
            t = float(seq.frame_times[i])
            k_end = imu_index_after(seq.imu, t)
            for k in range(k_imu, k_end):
                emit(be.add_imu(seq.imu.t[k], seq.imu.gyro[k], seq.imu.accel[k]))
            k_imu = k_end
            try:
                f = seq.frame(i)
            except DataError as exc:
                log.error("skipping frame %d: %s", i, exc)
                continue
            fp = codec.decode(CameraFramePayload, codec.encode(CameraFramePayload(Header("frames", i, t), i, f.images,
                                                                                 f.depth)))
            frame = Frame(i, t, fp.images, fp.depth)
            try:
                fe.check_frame(frame)
            except ValueError as exc:  # as the frontend process does: an image the tracker cannot take
                log.error("frame %d skipped: %s", i, exc)
                continue
            payload = fe.process(frame, Header("features", i, t))
            payload = codec.decode(type(payload), codec.encode(payload))
            emit([be.add_frame(payload)])
        k_end = imu_index_after(seq.imu, float(seq.frame_times[n - 1]) + TRAILING_IMU_S)
        for k in range(k_imu, k_end):
            emit(be.add_imu(seq.imu.t[k], seq.imu.gyro[k], seq.imu.accel[k]))
    if fe.totals["dropped"]:
        log.info("%d frames dropped as unusable images (tracked over, carried on the IMU)", fe.totals["dropped"])
    write_keyframes(out, be.keyframe_trajectory(), KEYFRAMES_FILE)
    return {"wall_s": time.time() - t0, "degraded_frames_set_aside": fe.totals["dropped"]}


def clear_outputs(out: Path) -> None:
    """Remove the files a run writes at its end (keyframes, states, global phase, metrics, plot) from a
    previous run in ``out``, so a run that stops early or writes fewer (no IMU states, no global phase) is
    not evaluated with another run's."""
    for name in (KEYFRAMES_FILE, STATES_FILE, GLOBAL_FILE, METRICS_FILE, PLOT_FILE):
        (out / name).unlink(missing_ok=True)


def _read_or_empty(path: Path):
    """A TUM file's trajectory; an empty one if the file has no poses (e.g. never initialised)."""
    from dvi_common.data.types import Trajectory

    if path.is_file() and any(line.strip() and not line.startswith("#") for line in path.read_text().splitlines()):
        return read_tum(path)
    return Trajectory(np.zeros(0), np.zeros((0, 4, 4)))


def evaluate_run(seq, out: Path, opt: RunOptions, timing: dict, sequential: bool) -> dict:
    """Write metrics.json and the trajectory plot for a finished run."""
    from dvi_common.evaluation import bias_errors, evaluate
    from dvi_common.pipeline.player import frames_to_run
    from dvi_common.plotting import plot_trajectories

    traj = _read_or_empty(out / TRAJECTORY_FILE)
    kfs = _read_or_empty(out / KEYFRAMES_FILE)
    duration = seq.duration()
    n_run = frames_to_run(seq, opt.max_frames, opt.sensors.endswith("imu"), warn=False)
    if 2 <= n_run < len(seq):  # the RTF of the part that was run
        duration = float(seq.frame_times[n_run - 1] - seq.frame_times[0])
    metrics = {"system": opt.system, "sensors": opt.sensors, "solver": opt.solver, "dataset": seq.name,
               "resolution": resolution_text(opt.resolution),
               **({"precision": opt.precision, "brightness": opt.brightness} if opt.system == "dvi" else {}),
               **({"keyframe_flow": opt.keyframe_flow} if opt.keyframe_flow is not None else {}),
               "window": opt.window, **({"iterations": opt.iterations} if opt.system == "dvi" else {}),
               "mode": "sequential" if sequential else "processes", "frames": len(traj),
               "keyframes": len(kfs), "wall_s": round(timing["wall_s"], 3),
               "sequence_duration_s": round(duration, 3),
               "rtf": round(timing["wall_s"] / duration, 4) if duration > 0 else None}
    rss = {}
    set_aside = timing.get("degraded_frames_set_aside")  # frames the frontend dropped / passed over as degraded
    for name in PROCESS_NAMES:
        f = out / PROCESS_REPORT.format(name)
        if f.is_file():
            report = json.loads(f.read_text())
            rss[name] = report["peak_rss_mb"]
            if name == "frontend":  # processes mode: the frontend process counted them
                set_aside = report.get("degraded_frames_set_aside", set_aside)
    if set_aside is not None:
        metrics["degraded_frames_set_aside"] = int(set_aside)
    if sequential:
        import resource

        rss["sequential"] = round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0, 1)
    metrics["peak_rss_mb"] = rss
    gt = seq.ground_truth
    metrics["ate_rmse"] = metrics["ate_scale_rmse"] = None
    if gt is not None and len(traj) >= 3:
        r_se3 = evaluate(traj, gt, align="se3")
        r_sim3 = evaluate(traj, gt, align="sim3")
        metrics.update({"ate_rmse": r_se3.ate_rmse, "ate_scale_rmse": r_sim3.ate_rmse, "sim3_scale": r_sim3.scale,
                        "rpe_trans_rmse": r_se3.rpe_trans_rmse, "rpe_rot_rmse_deg": r_se3.rpe_rot_rmse_deg,
                        "yaw_rmse_deg": r_se3.to_dict()["yaw_rmse_deg"], "n_matched": r_se3.n_matched,
                        "gt_length_m": round(r_se3.gt_matched.length(), 3),
                        "est_length_m": round(traj.length(), 3)})
        if len(kfs) >= 3:
            metrics["keyframe_ate_rmse"] = evaluate(kfs, gt, align="se3").ate_rmse
        glob = _read_or_empty(out / GLOBAL_FILE)
        if len(glob) >= 3:  # the learned system's global (VI-SLAM) phase
            metrics["global_keyframe_ate_rmse"] = evaluate(glob, gt, align="se3").ate_rmse
            metrics["global_keyframe_ate_scale_rmse"] = evaluate(glob, gt, align="sim3").ate_rmse
        states = out / STATES_FILE
        if states.is_file() and (biases := bias_errors(read_states(states), gt)) is not None:
            metrics.update(biases)
        plot_trajectories(r_se3, out / PLOT_FILE, title=f"{opt.system} {opt.sensors} {opt.solver} on {seq.name}")
    (out / METRICS_FILE).write_text(json.dumps(metrics, indent=2) + "\n")
    return metrics
