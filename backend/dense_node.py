"""Dense VIO backend process loop: factor packets + IMU in; a state per packet out; trajectory written."""

from __future__ import annotations

import logging
import time
from dataclasses import replace
from pathlib import Path

from dvi_common.data.types import ImuNoise, PinholeCamera
from dvi_common.payloads import Header
from dvi_common.pipeline.lifecycle import FINISHED, Lifecycle, stage
from dvi_common.trajectory_io import TumWriter, write_keyframes, write_tum
from dvi_common.transport.base import TOPIC_FACTORS, TOPIC_IMU, TOPIC_STATE

from .dense_vio import DenseVioBackend, DenseVioConfig

log = logging.getLogger(__name__)

PROCESS = "backend"
UPSTREAM = "frontend"
TRAJECTORY_FILE = "trajectory.tum"
KEYFRAMES_FILE = "keyframes.tum"
GLOBAL_FILE = "global.tum"  # keyframes after the global (VI-SLAM) phase
IMU_WAIT_S = 10.0  # how long a packet waits for the IMU samples it needs (the player sends them first)


def run_dvi_backend(transport, camera: PinholeCamera, imu_noise: ImuNoise, imu_rate_hz: float, out_dir: str | Path,
                    config: DenseVioConfig | None = None, idle_timeout_s: float = 60.0,
                    right_camera: PinholeCamera | None = None, solver: str = "lm") -> dict:
    """Run until the frontend finished and all its packets are handled; returns counts."""
    out = Path(out_dir)
    be = DenseVioBackend(camera, imu_noise, imu_rate_hz, config, right_camera=right_camera, solver=solver)
    life = Lifecycle(transport, PROCESS, upstream=UPSTREAM, idle_timeout_s=idle_timeout_s)
    be.heartbeat = life.heartbeat  # a long global solve keeps the frontend's wait for its answer alive
    factors = transport.subscribe(TOPIC_FACTORS)
    imu = transport.subscribe(TOPIC_IMU)
    writer = TumWriter(out / TRAJECTORY_FILE)
    handled = 0

    def drain_imu(timeout: float = 0.0) -> bool:
        got = False
        while (batch := imu.recv(timeout=timeout)) is not None:
            got = True
            for t, g, a in zip(batch.t, batch.gyro, batch.accel):
                be.add_imu(float(t), g, a)
            timeout = 0.0
        return got

    def wait_imu(t_needed: float) -> None:
        t_end = time.monotonic() + IMU_WAIT_S
        while be.imu.t_last < t_needed and time.monotonic() < t_end:
            drain_imu(timeout=life.poll_s)

    with stage(life, lambda: handled, writer, factors, imu):
        while not life.upstream_done(handled):  # two inputs: the IMU is drained between factor packets
            drain_imu()
            msg = factors.recv(timeout=life.poll_s)
            if msg is None:
                life.check_alive()
                continue
            life.touch()
            wait_imu(be.imu_needed(msg))
            state, poses = be.handle(msg)
            for t, T in poses:
                writer.write(t, T)
            # the answer carries the packet's sequence number: the frontend matches request and reply
            transport.publish(TOPIC_STATE, replace(state, header=Header(TOPIC_STATE, msg.header.seq, msg.header.stamp)),
                              seq=msg.header.seq)
            life.touch()  # a long solve (the global phase) was work, not idleness: the idle clock starts now
            handled += 1
            life.report_progress(handled)
        for t, T in be.flush():
            writer.write(t, T)
        keyframes = be.keyframe_trajectory() if be.archive else None
        if keyframes is not None:
            write_keyframes(out, keyframes, KEYFRAMES_FILE)
        if (glob := be.global_trajectory()) is not None:
            write_tum(out / GLOBAL_FILE, glob)
        life.announce(FINISHED, handled)
    n_kf = 0 if keyframes is None else len(keyframes.t)
    log.info("backend: %d packets handled, %d poses written, %d keyframes (%d at rest)", handled, writer.count, n_kf,
             be.zero_motion_keyframes)
    return {"packets": handled, "poses_written": writer.count, "keyframes": n_kf,
            "zero_motion_keyframes": be.zero_motion_keyframes}
