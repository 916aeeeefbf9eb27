"""Classic backend process loop: tracked features + IMU in, trajectory (written incrementally) out."""

from __future__ import annotations

import logging
from pathlib import Path

from dvi_common.data.types import ImuNoise, PinholeCamera
from dvi_common.pipeline.lifecycle import FINISHED, Lifecycle, stage
from dvi_common.trajectory_io import TumWriter, write_keyframes
from dvi_common.transport.base import TOPIC_FEATURES, TOPIC_IMU, TOPIC_STATE

from .classic_vio import ClassicVioBackend, ClassicVioConfig

log = logging.getLogger(__name__)

PROCESS = "backend"
UPSTREAM = "frontend"
TRAJECTORY_FILE = "trajectory.tum"  # every frame, as estimated online
KEYFRAMES_FILE = "keyframes.tum"  # final keyframe estimates
TRAILING_IMU_WAIT_S = 0.5


def run_classic_backend(transport, cameras: list[PinholeCamera], imu_noise: ImuNoise, out_dir: str | Path,
                        solver: str = "isam2", sensors: str = "stereo-imu", window: int = 10,
                        idle_timeout_s: float = 60.0, config: ClassicVioConfig | None = None) -> dict:
    """Run until the frontend finished and all its feature packets are handled; returns counts."""
    out = Path(out_dir)
    backend = ClassicVioBackend(cameras, imu_noise, solver=solver, window=window, sensors=sensors, config=config)
    # status first: once producers see our data subscriptions, our status subscription already exists
    life = Lifecycle(transport, PROCESS, upstream=UPSTREAM, idle_timeout_s=idle_timeout_s)
    features = transport.subscribe(TOPIC_FEATURES)
    imu = transport.subscribe(TOPIC_IMU)
    writer = TumWriter(out / TRAJECTORY_FILE)
    handled = 0

    def emit(_returned) -> None:
        writer.write_estimates(backend.pop_new_estimates())

    def drain_imu(timeout: float = 0.0) -> bool:
        got = False
        while (batch := imu.recv(timeout=timeout)) is not None:
            got = True
            for t, g, a in zip(batch.t, batch.gyro, batch.accel):
                emit(backend.add_imu(float(t), g, a))
        return got

    with stage(life, lambda: handled, writer, features, imu):
        while not life.upstream_done(handled):  # two inputs: the IMU is drained between feature packets
            if drain_imu():
                life.touch()
            msg = features.recv(timeout=life.poll_s)
            if msg is not None:
                life.touch()
                emit([backend.add_frame(msg)])
                handled += 1
                life.report_progress(handled)
                if msg.is_keyframe and backend.initialised:
                    transport.publish(TOPIC_STATE, backend.estimate())
            else:
                life.check_alive()
        drain_imu(timeout=TRAILING_IMU_WAIT_S)
        if backend.pending_frames:
            log.warning("backend: %d final frame(s) had no IMU up to their timestamp and got no pose",
                        backend.pending_frames)
        if not backend.initialised:
            log.warning("backend: never initialised (%d frames): no poses", handled)
        keyframes = backend.keyframe_trajectory()
        write_keyframes(out, keyframes, KEYFRAMES_FILE)
        life.announce(FINISHED, handled, f"keyframes={len(keyframes)}")
    log.info("backend: %d frames handled, %d poses written, %d keyframes", handled, writer.count, len(keyframes))
    return {"frames": handled, "poses_written": writer.count, "keyframes": len(keyframes),
            "initialised_by": backend.initialised_by, "zero_motion_keyframes": backend.zero_motion_keyframes}
