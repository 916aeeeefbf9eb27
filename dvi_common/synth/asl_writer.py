"""Write a :class:`SyntheticWorld` to disk in EuRoC ASL layout plus ground-truth depth (``depth0``).

Frames are rendered by a pool of worker processes (each rebuilds the world from the seed, so the output
does not depend on the number of workers). The CSV/YAML tables are written by the parent.
"""

from __future__ import annotations

import logging
import multiprocessing as mp
import os
from dataclasses import asdict
from pathlib import Path

import cv2
import numpy as np
import yaml
from tqdm import tqdm

from ..data.types import Trajectory
from ..geometry import R_to_quat
from ..trajectory_io import write_tum
from .generator import SynthConfig, SyntheticWorld

log = logging.getLogger(__name__)

DEPTH_SCALE = 1000.0
"""depth0 PNG value per metre (16-bit, so depths up to 65.5 m)."""
PNG_COMPRESSION = 1  # fast; the images are small anyway
FRAMES_PER_TASK = 8
SYNTH_IMU_FORMAT = ".12g"
RECORDED_IMU_FORMAT = ".17g"  # a replay writes the recorded IMU values back exactly (float64 round trip)
GT_TABLE, GT_TUM = "data.csv", "groundtruth_tum.txt"  # ground-truth files: synthetic, replayed


def _ns(t: float) -> int:
    return int(round(t * 1e9))


def _T_BS_yaml(T: np.ndarray) -> dict:
    return {"cols": 4, "rows": 4, "data": [float(v) for v in T.ravel()]}


def _write_yaml(path: Path, data: dict) -> None:
    path.write_text("%YAML:1.0\n" + yaml.safe_dump(data, sort_keys=False, default_flow_style=None))


_worker_world: SyntheticWorld | None = None


def _init_worker(config: SynthConfig) -> None:
    global _worker_world
    _worker_world = SyntheticWorld(config)


def _render_task(args: tuple[list[int], list[float], str]) -> int:
    indices, times, mav0 = args
    world = _worker_world
    root = Path(mav0)
    flags = [cv2.IMWRITE_PNG_COMPRESSION, PNG_COMPRESSION]
    for i, t in zip(indices, times):
        images, depth = world.render_frame(i, t)
        name = f"{_ns(t)}.png"
        for k, img in enumerate(images):
            if not cv2.imwrite(str(root / f"cam{k}" / "data" / name), img, flags):
                raise OSError(f"cannot write {root / f'cam{k}' / 'data' / name}")
        d16 = np.clip(np.rint(depth * DEPTH_SCALE), 0, 65535).astype(np.uint16)
        if not cv2.imwrite(str(root / "depth0" / "data" / name), d16, flags):
            raise OSError(f"cannot write {root / 'depth0' / 'data' / name}")
    return len(indices)


def write_asl(config: SynthConfig, out: str | Path, workers: int | None = None, progress: bool = True) -> Path:
    """Generate the sequence described by ``config`` into ``out/mav0``; returns the ``mav0`` path.

    Args:
        workers: render processes (default: number of CPUs); 1 renders in this process.
    """
    out = Path(out)
    mav0 = out / "mav0"
    world = SyntheticWorld(config)
    cams = world.cameras
    for k in range(len(cams)):
        (mav0 / f"cam{k}" / "data").mkdir(parents=True, exist_ok=True)
    for sub in ("depth0/data", "imu0", "state_groundtruth_estimate0"):
        (mav0 / sub).mkdir(parents=True, exist_ok=True)

    ft = world.frame_times()
    for k, cam in enumerate(cams):
        d = mav0 / f"cam{k}"
        with open(d / "data.csv", "w") as fh:
            fh.write("#timestamp [ns],filename\n")
            fh.writelines(f"{_ns(t)},{_ns(t)}.png\n" for t in ft)
        _write_yaml(d / "sensor.yaml", {
            "sensor_type": "camera", "comment": f"dvi-slam synthetic {cam.name}",
            "T_BS": _T_BS_yaml(cam.T_bc), "rate_hz": config.camera_rate_hz,
            "resolution": [cam.width, cam.height], "camera_model": "pinhole",
            "intrinsics": [float(v) for v in cam.intrinsics], "distortion_model": "radial-tangential",
            "distortion_coefficients": [0.0, 0.0, 0.0, 0.0]})
    with open(mav0 / "depth0" / "data.csv", "w") as fh:
        fh.write("#timestamp [ns],filename\n")
        fh.writelines(f"{_ns(t)},{_ns(t)}.png\n" for t in ft)
    _write_yaml(mav0 / "depth0" / "sensor.yaml", {
        "sensor_type": "depth", "comment": "z-depth of cam0 in metres = value / depth_scale; 0 = unknown",
        "camera": "cam0", "depth_scale": DEPTH_SCALE})

    imu, bg, ba = world.imu(noisy=True)
    rec = world.recording
    fmt = SYNTH_IMU_FORMAT if rec is None else RECORDED_IMU_FORMAT
    with open(mav0 / "imu0" / "data.csv", "w") as fh:
        fh.write("#timestamp [ns],w_RS_S_x [rad s^-1],w_RS_S_y [rad s^-1],w_RS_S_z [rad s^-1],"
                 "a_RS_S_x [m s^-2],a_RS_S_y [m s^-2],a_RS_S_z [m s^-2]\n")
        for t, g, a in zip(imu.t, imu.gyro, imu.accel):
            fh.write(f"{_ns(t)}," + ",".join(format(float(v), fmt) for v in (*g, *a)) + "\n")
    noise = config.imu_noise if rec is None else rec.imu_noise
    rate = config.imu_rate_hz if rec is None or rec.imu_noise is None else rec.imu_noise.rate_hz
    imu_yaml = {"sensor_type": "imu", "comment": "dvi-slam synthetic IMU (body frame)" if rec is None else
                f"recorded IMU of {config.replay} (body frame)",
                "T_BS": _T_BS_yaml(np.eye(4)), "rate_hz": rate}
    if noise is not None:
        imu_yaml.update({"gyroscope_noise_density": noise.gyro_noise_density,
                         "gyroscope_random_walk": noise.gyro_random_walk,
                         "accelerometer_noise_density": noise.accel_noise_density,
                         "accelerometer_random_walk": noise.accel_random_walk})
    _write_yaml(mav0 / "imu0" / "sensor.yaml", imu_yaml)

    gt_dir = mav0 / "state_groundtruth_estimate0"
    for stale in (GT_TABLE, GT_TUM):  # the reader prefers the table: an old one must not outlive a rewrite
        (gt_dir / stale).unlink(missing_ok=True)
    if rec is not None:
        _write_replayed_ground_truth(world, gt_dir)
    else:
        _write_ground_truth(world, imu.t, bg, ba, gt_dir)
    (mav0 / "body.yaml").write_text("%YAML:1.0\ncomment: dvi-slam synthetic rig, body = IMU\n")
    cfg = asdict(config)
    cfg["imu_noise"] = None if noise is None else asdict(noise)
    (out / "synth.yaml").write_text(yaml.safe_dump({"generator": "dvi-slam synth", **cfg}, sort_keys=False))

    tasks = [(list(range(s, min(s + FRAMES_PER_TASK, len(ft)))), [float(t) for t in ft[s:s + FRAMES_PER_TASK]],
              str(mav0)) for s in range(0, len(ft), FRAMES_PER_TASK)]
    workers = workers or os.cpu_count() or 1
    bar = tqdm(total=len(ft), desc="render", unit="frame", disable=not progress)
    if workers <= 1:
        _init_worker(config)
        for task in tasks:
            bar.update(_render_task(task))
    else:
        ctx = mp.get_context("fork" if "fork" in mp.get_all_start_methods() else "spawn")
        with ctx.Pool(workers, initializer=_init_worker, initargs=(config,)) as pool:
            for n in pool.imap_unordered(_render_task, tasks):
                bar.update(n)
    bar.close()
    log.info("wrote %d frames to %s", len(ft), mav0)
    return mav0


def _write_ground_truth(world: SyntheticWorld, t: np.ndarray, bg: np.ndarray, ba: np.ndarray, d: Path) -> None:
    """EuRoC ground-truth table (pose, velocity, biases) of the synthetic body at times ``t`` (N,)."""
    T_wb = world.body_pose(t)
    vel = world.trajectory.position(world.local_time(t), order=1)
    q = R_to_quat(T_wb[:, :3, :3])
    with open(d / GT_TABLE, "w") as fh:
        fh.write("#timestamp, p_RS_R_x [m], p_RS_R_y [m], p_RS_R_z [m], q_RS_w [], q_RS_x [], q_RS_y [], "
                 "q_RS_z [], v_RS_R_x [m s^-1], v_RS_R_y [m s^-1], v_RS_R_z [m s^-1], b_w_RS_S_x [rad s^-1], "
                 "b_w_RS_S_y [rad s^-1], b_w_RS_S_z [rad s^-1], b_a_RS_S_x [m s^-2], b_a_RS_S_y [m s^-2], "
                 "b_a_RS_S_z [m s^-2]\n")
        for i, ti in enumerate(t):
            row = [*T_wb[i, :3, 3], q[i, 3], q[i, 0], q[i, 1], q[i, 2], *vel[i], *bg[i], *ba[i]]
            fh.write(f"{_ns(ti)}," + ",".join(f"{v:.12g}" for v in row) + "\n")
    _write_yaml(d / "sensor.yaml", {"sensor_type": "visual-inertial", "comment": "exact synthetic body (IMU) state",
                                    "T_BS": _T_BS_yaml(np.eye(4))})


def _write_replayed_ground_truth(world: SyntheticWorld, d: Path) -> None:
    """A replay's ground truth: the recorded body poses (TUM format, their own sample times) in the room
    frame; velocities and biases are left out (the recording's biases are unknown)."""
    traj = world.trajectory
    write_tum(d / GT_TUM, Trajectory(traj.t.copy(), traj.pose(traj.t)))
    shift = ", ".join(f"{-v:.6f}" for v in world.recording.offset)
    _write_yaml(d / "sensor.yaml", {"sensor_type": "visual-inertial", "T_BS": _T_BS_yaml(np.eye(4)),
                                    "comment": f"recorded body pose of {world.config.replay}, moved into the room "
                                               f"frame by [{shift}] m"})
