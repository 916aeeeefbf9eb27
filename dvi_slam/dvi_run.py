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
from dvi_common.trajectory_io import TumWriter, write_keyframes, write_tum

from .learned_options import INFERENCE_PRECISIONS

log = logging.getLogger(__name__)

FIRST_VELOCITY_SIGMA = 0.5  # m/s: the first keyframe's velocity is unknown (0 +- this)
FIRST_ROTATION_SIGMA = 0.05  # rad: levelled by the accelerometer, which also sees the motion's acceleration
FIRST_YAW_SIGMA = 1e-4  # rad: the heading is a gauge (yaw 0 by definition), so it is held, not guessed


def resolve_precision(precision: str, onnx_dir: str | None = None) -> str:
    """The precision a run's network really uses, ``fp32`` or ``bf16``, from ``--precision``
    (:data:`dvi_slam.learned_options.INFERENCE_PRECISIONS`): ``auto`` is bf16 where the CPU has native kernels, and
    fp32 under onnxruntime (float32 only), which refuses an explicit ``bf16``."""
    import torch

    from frontend.clip_solver import resolve_net_dtype

    if precision not in INFERENCE_PRECISIONS:
        raise DataError(f"precision must be one of {INFERENCE_PRECISIONS}, not {precision!r}")
    if onnx_dir:
        if precision == "bf16":
            raise DataError("--precision bf16 is for the torch network; onnxruntime runs float32 (--onnx)")
        return "fp32"
    if precision == "auto":
        return "bf16" if resolve_net_dtype("auto", torch.device("cpu")) is not None else "fp32"
    return precision


def load_network(weights: str | None, onnx_dir: str | None = None, precision: str = "fp32"):
    """(model, config dict of the training run) from a checkpoint; an untrained network without one.

    ``precision`` (see :func:`resolve_precision`): the torch network's layers in float32 (``fp32``), under
    bf16 autocast (``bf16``, as the shipped weights were trained), or bf16 where the CPU has native kernels
    (``auto``).
    """
    import torch

    from frontend.clip_solver import NetInPrecision
    from frontend.net.model import DVINet
    from frontend.train.trainer import load_model

    if weights is None and onnx_dir:
        raise DataError("--onnx needs a checkpoint for its network's configuration, not --weights untrained")
    bf16 = resolve_precision(precision, onnx_dir) == "bf16"
    if weights is None:
        log.warning("--weights untrained: running a randomly initialised network (results are meaningless)")
        torch.manual_seed(0)
        model, train_cfg = DVINet().eval(), {}
    else:
        model, ck = load_model(weights)
        train_cfg = ck.get("train_config", {})
    if onnx_dir:
        from frontend.onnx_runtime import OnnxDVINet

        return OnnxDVINet(onnx_dir, model.cfg), train_cfg
    return (NetInPrecision(model, torch.bfloat16) if bf16 else model), train_cfg


def check_sensors(seq, sensors: str, source) -> None:
    """DataError (naming ``source``) unless ``seq`` has what ``sensors`` needs: two cameras for stereo, IMU data
    and its noise parameters for the ``-imu`` setups."""
    if sensors.startswith("stereo") and len(seq.cameras) < 2:
        raise DataError(f"--sensors {sensors} needs two cameras", source)
    if sensors.endswith("imu") and (seq.imu is None or seq.imu_noise is None):
        raise DataError(f"--sensors {sensors} needs IMU data and its noise parameters", source)


def imu_rate_hz(seq) -> float:
    """Nominal IMU rate of a sequence (from the median sample interval)."""
    return 1.0 / float(np.median(np.diff(seq.imu.t)))


def backend_config(window: int = 8, zero_motion: bool = True):
    """The dense VIO settings of a run (sequential and processes alike)."""
    from backend.dense_vio import DENSE_SUSTAINED_S, DenseVioConfig
    from backend.zero_motion import ZeroMotionConfig

    return DenseVioConfig(window=window, first_velocity_sigma=FIRST_VELOCITY_SIGMA,
                          first_pose_sigma=(FIRST_ROTATION_SIGMA, 1e-3), first_yaw_sigma=FIRST_YAW_SIGMA,
                          zero_motion=ZeroMotionConfig(enabled=zero_motion, sustained_s=DENSE_SUSTAINED_S))


def frontend_config(iterations: int = 4, global_iterations: int = 0, keyframe_flow: float | None = None,
                    brightness: str = "auto", train_config: dict | None = None):
    """The learned frontend's settings of a run (sequential and processes alike); ``keyframe_flow`` None keeps
    the frontend's own motion-filter threshold; ``brightness`` auto brings the run's first frame into the
    brightness band the network (``train_config``: its checkpoint's) was trained on, off leaves the images
    as they are (:mod:`frontend.brightness`)."""
    from frontend.brightness import BRIGHTNESS_MODES, trained_brightness_band
    from frontend.dvi_frontend import DviFrontendConfig

    if brightness not in BRIGHTNESS_MODES:
        raise ValueError(f"brightness must be one of {BRIGHTNESS_MODES}, got {brightness!r}")
    optional = {} if keyframe_flow is None else {"keyframe_flow": keyframe_flow}
    band = trained_brightness_band(train_config) if brightness == "auto" else None
    return DviFrontendConfig(iterations=iterations, global_iterations=global_iterations, brightness_band=band,
                             **optional)


GLOBAL_FILE = "global.tum"  # keyframes after the global (VI-SLAM) phase


def run_dvi_sequential(seq, out: Path, weights: str | None, window: int = 8, iterations: int = 4,
                       max_frames: int | None = None, onnx_dir: str | None = None, sensors: str = "mono-imu",
                       global_iterations: int = 0, solver: str = "lm", zero_motion: bool = True,
                       precision: str = "fp32", keyframe_flow: float | None = None,
                       brightness: str = "auto") -> dict:
    """Run the learned system on an open sequence (at the network's resolution); ``sensors``: mono-imu,
    mono, stereo-imu, stereo (the sequence opened with both cameras), rgbd or rgbd-imu."""
    from backend.dense_vio import DenseVioBackend
    from dvi_common.payloads import DenseFactorPacketPayload, StatePayload
    from dvi_common.pipeline.player import frames_to_run, imu_index_after
    from dvi_common.transport import codec
    from frontend.dvi_frontend import DviFrontend, DviFrontendSession

    inertial, rgbd, stereo = sensors.endswith("imu"), sensors.startswith("rgbd"), sensors.startswith("stereo")
    check_sensors(seq, sensors, seq.name)
    right = seq.cameras[1] if stereo else None
    out.mkdir(parents=True, exist_ok=True)
    model, train_cfg = load_network(weights, onnx_dir, precision)
    cam = seq.camera
    fe = DviFrontend(model, cam, frontend_config(iterations, global_iterations, keyframe_flow, brightness, train_cfg),
                     right_camera=right)
    rate = imu_rate_hz(seq) if inertial else None
    be = DenseVioBackend(cam, seq.imu_noise if inertial else None, rate, backend_config(window, zero_motion),
                         right_camera=right, solver=solver)
    t0 = time.time()
    k_imu = 0
    n = frames_to_run(seq, max_frames, inertial)
    with TumWriter(out / "trajectory.tum") as writer:
        def exchange(packet):
            nonlocal k_imu
            packet = codec.decode(DenseFactorPacketPayload, codec.encode(packet))
            if inertial:
                k_end = imu_index_after(seq.imu, be.imu_needed(packet))
                for k in range(k_imu, k_end):  # what the player would have sent by then
                    be.add_imu(seq.imu.t[k], seq.imu.gyro[k], seq.imu.accel[k])
                k_imu = max(k_imu, k_end)
            state, poses = be.handle(packet)
            for t, T in poses:
                writer.write(t, T)
            return codec.decode(StatePayload, codec.encode(state))

        session = DviFrontendSession(fe, exchange)
        keyframes = with_depth = 0
        for i in range(n):
            t = float(seq.frame_times[i])
            try:
                f = seq.frame(i)
            except DataError as exc:
                log.error("skipping frame %d: %s", i, exc)
                continue
            if rgbd and f.depth is None:  # as the frontend process does: an unmatched frame is skipped
                log.error("skipping frame %d: no depth map matched to it (--sensors %s)", i, sensors)
                continue
            with_depth += f.depth is not None
            keyframes += session.add_frame(i, t, f.images[cam.name], f.depth if rgbd else None,
                                           f.images.get(right.name) if stereo else None)
        if rgbd and not with_depth:
            raise DataError(f"no frame has a depth map (--sensors {sensors} needs RGB-D data)", seq.name)
        session.finish()
        for t, T in be.flush():
            writer.write(t, T)
    write_keyframes(out, be.keyframe_trajectory())
    if (glob := be.global_trajectory()) is not None:
        write_tum(out / GLOBAL_FILE, glob)
    log.info("%d keyframes, %d of them at rest (zero-motion update); %d degraded frames passed over", keyframes,
             be.zero_motion_keyframes, fe.skipped_total)
    return {"wall_s": time.time() - t0, "keyframes": keyframes, "zero_motion_keyframes": be.zero_motion_keyframes,
            "degraded_frames_set_aside": fe.skipped_total}
