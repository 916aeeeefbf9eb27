"""Typed payloads passed between pipeline modules (Kimera-style), independent of the transport.

The in-memory transport passes these objects as they are; the zenoh transport serialises them with the
protobuf schemas in ``proto/`` (``dvi_common.transport.codec`` converts both ways). Every payload carries
``stream_id``, ``seq`` (per-stream sequence number, gaps are detected by the receiver) and ``stamp`` (s).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass
class Header:
    """Identification common to every message."""

    stream_id: str
    seq: int
    stamp: float


@dataclass
class CameraFramePayload:
    """player -> frontend: one rig frame. images: camera name -> (H,W) uint8."""

    header: Header
    frame_index: int
    images: dict[str, np.ndarray]
    depth: np.ndarray | None = None


@dataclass
class ImuBatchPayload:
    """player -> frontend/backend: IMU samples t (N,), gyro (N,3) rad/s, accel (N,3) m/s^2, body frame."""

    header: Header
    t: np.ndarray
    gyro: np.ndarray
    accel: np.ndarray


@dataclass
class TrackedFeaturesPayload:
    """classic frontend -> backend: feature tracks observed in one frame.

    Attributes:
        frame_index, t: the frame.
        is_keyframe: whether the backend should add a state for this frame.
        track_ids: (M,) int64 persistent track ids.
        uv_left: (M,2) float pixel coordinates in the (undistorted, rectified) left camera.
        uv_right: (M,2) pixel coordinates in the right camera, NaN where no stereo match.
    """

    header: Header
    frame_index: int
    t: float
    is_keyframe: bool
    track_ids: np.ndarray
    uv_left: np.ndarray
    uv_right: np.ndarray


@dataclass
class StatePayload:
    """backend -> frontend / recorder: current estimate of the keyframes in the window.

    Attributes:
        frame_indices: (K,) keyframe indices; times: (K,) s.
        T_wb: (K,4,4) poses; velocities: (K,3) world frame; gyro_bias, accel_bias: (K,3).
        depths: optional keyframe index -> (h,w) inverse depth (learned system).
    """

    header: Header
    frame_indices: np.ndarray
    times: np.ndarray
    T_wb: np.ndarray
    velocities: np.ndarray
    gyro_bias: np.ndarray
    accel_bias: np.ndarray
    depths: dict[int, np.ndarray] = field(default_factory=dict)


@dataclass
class StatusPayload:
    """Any process -> all: lifecycle and errors (``state`` in starting|running|finished|error)."""

    header: Header
    process: str
    state: str
    message: str = ""


@dataclass
class DenseFactorPacketPayload:
    """learned frontend -> backend: network output of one GRU iteration over the edges (i, j).

    Attributes:
        iteration: GRU iteration k within the current update (the backend answers with a state).
        ii, jj: (E,) int64 source / target keyframe (frame index) of each edge.
        target: (E,h,w,2) float32 target correspondences on the 1/8 grid (pixels).
        weight: (E,h,w,2) float32 re-projection confidences w^r.
        feature_weight: optional (E,h,w) or (E,h,w,1) feature-metric weights w^f.
        appearance: keyframe index -> (C,H,W) full-resolution appearance features (only keyframes the
            backend has not received yet need to be sent).
        imu_weight: optional (E,) IMU confidence w^u per edge.
        new_keyframe, new_keyframe_t, new_keyframe_depth: a keyframe (frame index, time, (h,w) initial inverse
            depth) the backend opens before applying the edges (a new keyframe's first packet has no edges).
        pose_times: optional (F,) times of the non-keyframes since the previous packet (the backend writes
            their IMU-propagated poses).
        observed_depth: optional (h,w) measured inverse depth of the new keyframe (RGB-D; 0 where none).
        jj_camera: optional (E,) camera of each edge's target keyframe (0: left / mono, 1: right of a stereo
            rig; the sources are always left images, which own the inverse depth).
        global_phase: the edges span every keyframe (temporal and spatial, VI-SLAM); the backend answers with
            a batch solution over all keyframes instead of a window step.
        new_keyframe_flow: optional mean flow (1/8-grid pixels) of the new keyframe from the previous one, as
            the frontend's motion filter measured it (the backend's zero-motion test; None for the first).
        more_parts: a global iteration too large for one message is sent in parts (:func:`split_edges`);
            True on every part but the last. The backend answers each part with an empty state and solves
            the iteration when the last one arrives (:func:`merge_edges`).
    """

    header: Header
    iteration: int
    ii: np.ndarray
    jj: np.ndarray
    target: np.ndarray
    weight: np.ndarray
    feature_weight: np.ndarray | None = None
    appearance: dict[int, np.ndarray] = field(default_factory=dict)
    imu_weight: np.ndarray | None = None
    new_keyframe: int | None = None
    new_keyframe_t: float = 0.0
    new_keyframe_depth: np.ndarray | None = None
    pose_times: np.ndarray | None = None
    observed_depth: np.ndarray | None = None
    global_phase: bool = False
    jj_camera: np.ndarray | None = None
    new_keyframe_flow: float | None = None
    more_parts: bool = False


_EDGE_FIELDS = ("ii", "jj", "target", "weight", "feature_weight", "imu_weight", "jj_camera")
"""The fields of a :class:`DenseFactorPacketPayload` with one row per edge."""


def split_edges(packet: DenseFactorPacketPayload, max_bytes: int) -> list[DenseFactorPacketPayload]:
    """A global-phase packet (edges only) as parts of whole edges, each part's edge arrays under
    ``max_bytes`` (at least one edge per part); every part but the last has ``more_parts``. A packet that
    already fits comes back as the only part."""
    if not packet.global_phase:
        raise ValueError("only a global-phase packet is sent in parts (a window packet opens keyframes)")
    extra = [name for name, value in (("appearance", packet.appearance), ("pose_times", packet.pose_times),
                                      ("new_keyframe", packet.new_keyframe), ("observed_depth", packet.observed_depth))
             if value is not None and (name != "appearance" or value)]
    if extra:
        raise ValueError(f"a packet sent in parts carries edges only, not {', '.join(extra)}")
    E = len(packet.ii)
    per_edge = sum(np.asarray(a).nbytes for a in (getattr(packet, f) for f in _EDGE_FIELDS) if a is not None)
    per_edge = per_edge / max(E, 1)
    n = max(1, int(max_bytes // max(per_edge, 1)))
    if E <= n:
        return [packet]
    parts = []
    for start in range(0, E, n):
        rows = slice(start, start + n)
        edge = {f: (None if getattr(packet, f) is None else getattr(packet, f)[rows]) for f in _EDGE_FIELDS}
        parts.append(DenseFactorPacketPayload(header=packet.header, iteration=packet.iteration, global_phase=True,
                                              more_parts=start + n < E, **edge))
    return parts


def merge_edges(parts: list[DenseFactorPacketPayload]) -> DenseFactorPacketPayload:
    """The inverse of :func:`split_edges`: one packet with every part's edges, in order (the last part's
    header and iteration)."""
    last = parts[-1]
    if len(parts) == 1:
        return last
    edge = {}
    for f in _EDGE_FIELDS:
        arrays = [getattr(p, f) for p in parts]
        present = [a is not None for a in arrays]
        if any(present) and not all(present):
            raise ValueError(f"the parts of one global iteration disagree on sending {f}")
        edge[f] = np.concatenate(arrays) if all(present) else None
    return DenseFactorPacketPayload(header=last.header, iteration=last.iteration, global_phase=True,
                                    more_parts=False, **edge)
