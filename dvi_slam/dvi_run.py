"""The learned DVI system in one process (sequential, deterministic): frames -> network frontend ->
factor packets -> GTSAM dense VIO backend -> state -> next network iteration.

Payloads cross the wire codec both ways, exactly as between the processes, so a packet the backend
cannot decode or accept fails here too.
"""

from __future__ import annotations

import logging
import time
from pathlib import Path

import numpy as np

from dvi_common.errors import DataError
from dvi_common.trajectory_io import TumWriter, write_tum

log = logging.getLogger(__name__)

ATTITUDE_WINDOW_S = 0.1  # accelerometer average (around the first keyframe) that levels the first pose
FIRST_VELOCITY_SIGMA = 0.5  # m/s: the first keyframe's velocity is unknown (0 +- this)
FIRST_ROTATION_SIGMA = 0.05  # rad: levelled by the accelerometer, which also sees the motion's acceleration


def load_network(weights: str | None, onnx_dir: str | None = None):
    """(model, config dict of the training run) from a checkpoint; an untrained network without one."""
    import torch

    from frontend.net.model import DVINet
    from frontend.train.trainer import load_model

    if weights is None:
        log.warning("no --weights: running an untrained network (results are meaningless)")
        torch.manual_seed(0)
        return DVINet().eval(), {}
    model, ck = load_model(weights)
    if onnx_dir:
        from frontend.onnx_runtime import OnnxDVINet

        model = OnnxDVINet(onnx_dir, model.cfg)
    return model, ck.get("train_config", {})


def levelled_pose(imu, t: float) -> np.ndarray:
    """(4,4) T_wb at the origin whose roll and pitch put the mean specific force around ``t`` along +z."""
    from backend.vi_init import gravity_aligned_rotation

    m = (imu.t >= t - ATTITUDE_WINDOW_S) & (imu.t <= t + ATTITUDE_WINDOW_S)
    if m.sum() < 3:
        raise DataError(f"no IMU samples around the first keyframe (t={t:.3f})")
    g_b = -imu.accel[m].mean(0)  # gravity direction in the body frame
    T = np.eye(4)
    T[:3, :3] = gravity_aligned_rotation(g_b, np.eye(3))
    return T


def run_dvi_sequential(seq, out: Path, weights: str | None, window: int = 8, iterations: int = 4,
                       max_frames: int | None = None, onnx_dir: str | None = None) -> dict:
    """Run the learned system on an open mono+IMU sequence (at the network's resolution)."""
    from backend.dense_vio import DenseVioBackend, DenseVioConfig
    from dvi_common.payloads import DenseFactorPacketPayload, StatePayload
    from dvi_common.pipeline.player import imu_index_after
    from dvi_common.transport import codec
    from frontend.dvi_frontend import DviFrontend, DviFrontendConfig

    if seq.imu is None or seq.imu_noise is None:
        raise DataError("the DVI system needs IMU data and its noise parameters", seq.name)
    out.mkdir(parents=True, exist_ok=True)
    model, _ = load_network(weights, onnx_dir)
    cam = seq.camera
    fe = DviFrontend(model, cam, DviFrontendConfig(iterations=iterations))
    rate = 1.0 / float(np.median(np.diff(seq.imu.t)))
    cfg = DenseVioConfig(window=window, first_velocity_sigma=FIRST_VELOCITY_SIGMA,
                         first_pose_sigma=(FIRST_ROTATION_SIGMA, 1e-3))
    be = DenseVioBackend(cam, seq.imu_noise, rate, cfg)
    t0 = time.time()
    k_imu = 0
    n = len(seq) if max_frames is None else min(max_frames, len(seq))
    keyframes = 0
    with TumWriter(out / "trajectory.tum") as writer:
        for i in range(n):
            t = float(seq.frame_times[i])
            k_end = imu_index_after(seq.imu, t)
            for k in range(k_imu, k_end):
                be.add_imu(seq.imu.t[k], seq.imu.gyro[k], seq.imu.accel[k])
            k_imu = k_end
            try:
                image = seq.frame(i).images[cam.name]
            except DataError as exc:
                log.error("skipping frame %d: %s", i, exc)
                continue
            if not fe.add_frame(i, t, image):
                T = be.predict_pose(t)
                if T is not None:
                    writer.write(t, T)
                continue
            keyframes += 1
            if keyframes == 1:
                be.add_keyframe(i, t, fe.initial_depth(), T_wb=levelled_pose(seq.imu, t), velocity=np.zeros(3))
            else:
                last = be.state()
                disp0 = np.full(fe.initial_depth().shape, float(np.median(last.depths[int(last.frame_indices[-1])])))
                be.add_keyframe(i, t, disp0)
            state = be.state(t)
            for it in range(iterations):
                packet = fe.iterate(state, it)
                if packet is None:
                    break
                packet = codec.decode(DenseFactorPacketPayload, codec.encode(packet))
                state = codec.decode(StatePayload, codec.encode(be.apply_packet(packet)))
            fe.forget(list(state.frame_indices), be.frozen_frames())
            writer.write(t, state.T_wb[-1])
    write_tum(out / "keyframes.tum", be.keyframe_trajectory())
    return {"wall_s": time.time() - t0, "keyframes": keyframes}
