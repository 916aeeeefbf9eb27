"""Payload dataclasses (``dvi_common.payloads``) <-> protobuf bytes (``proto/dvi.proto``).

``encode(payload) -> bytes`` and ``decode(kind, data) -> payload``. Arrays round-trip exactly (dtype,
shape, values, NaN included). ``decode`` never raises anything but :class:`MalformedMessage` for bad
input: size limit, protobuf parse errors, unknown dtypes, byte-length / shape mismatches, negative
dims, missing fields and inconsistent shapes between the fields of one message are all reported as
such.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
from google.protobuf.message import Message

from dvi_common.payloads import (
    CameraFramePayload,
    DenseFactorPacketPayload,
    Header,
    ImuBatchPayload,
    StatePayload,
    StatusPayload,
    TrackedFeaturesPayload,
)
from proto import dvi_pb2

from .arrays import array_from_proto, array_to_proto
from .errors import InvalidPayload, MalformedMessage

DEFAULT_MAX_MESSAGE_BYTES = 64 * 1024 * 1024
_UINT64_MAX = 2**64 - 1

Payload = Any  # one of the dataclasses in dvi_common.payloads


@dataclass(frozen=True)
class MessageKind:
    """How one payload type maps to its protobuf message.

    Attributes:
        name: protobuf full name, e.g. ``dvi.CameraFrame`` (also the zenoh encoding schema).
        payload_type: the dataclass; message_type: the generated protobuf class.
    """

    name: str
    payload_type: type
    message_type: type[Message]
    to_proto: Callable[[Any, Any], None]
    from_proto: Callable[[Any], Any]


# ---------------------------------------------------------------------------------------------------
# Shape checks shared by encode and decode. A spec is a tuple of ints (fixed size) and strings
# (symbols that must agree across the fields of one message, e.g. N for the IMU sample count).


def _check_shapes(fields: dict[str, tuple[np.ndarray | None, tuple]]) -> None:
    """Raise MalformedMessage unless every present array matches its spec with consistent symbols."""
    bound: dict[str, tuple[int, str]] = {}
    for name, (a, spec) in fields.items():
        if a is None:
            continue
        a = np.asarray(a)
        if a.ndim != len(spec):
            raise MalformedMessage(f"{name}: expected {len(spec)} dims {spec}, got shape {a.shape}")
        for dim, want in zip(a.shape, spec):
            if isinstance(want, int):
                if dim != want:
                    raise MalformedMessage(f"{name}: expected shape {spec}, got {a.shape}")
            elif want in bound and bound[want][0] != dim:
                first = bound[want][1]
                raise MalformedMessage(
                    f"{name}: {want}={dim} disagrees with {first} ({want}={bound[want][0]})"
                )
            else:
                bound.setdefault(want, (dim, name))


def _check_ndim(name: str, a: np.ndarray, allowed: tuple[int, ...]) -> None:
    a = np.asarray(a)
    if a.ndim not in allowed:
        raise MalformedMessage(f"{name}: expected {' or '.join(map(str, allowed))} dims, got shape {a.shape}")


def _check_integer(name: str, a: np.ndarray) -> None:
    a = np.asarray(a)
    if a.dtype.kind not in "iu":
        raise MalformedMessage(f"{name}: expected an integer dtype, got {a.dtype.name}")


# ---------------------------------------------------------------------------------------------------
# Field helpers.


def _header_to_proto(h: Header, out: dvi_pb2.Header) -> None:
    seq = int(h.seq)
    if not 0 <= seq <= _UINT64_MAX:
        raise InvalidPayload(f"header.seq {seq} is outside uint64")
    out.stream_id = h.stream_id
    out.seq = seq
    out.stamp = float(h.stamp)


def _header_from_proto(msg: Message) -> Header:
    if not msg.HasField("header"):
        raise MalformedMessage("missing header")
    h = msg.header
    return Header(stream_id=h.stream_id, seq=int(h.seq), stamp=float(h.stamp))


def _required(msg: Message, field: str) -> np.ndarray:
    if not msg.HasField(field):
        raise MalformedMessage(f"missing array field {field}")
    return array_from_proto(getattr(msg, field), field)


def _optional(msg: Message, field: str) -> np.ndarray | None:
    return array_from_proto(getattr(msg, field), field) if msg.HasField(field) else None


def _array_map_from_proto(entries, field: str) -> dict:
    return {k: array_from_proto(v, f"{field}[{k!r}]") for k, v in entries.items()}


# ---------------------------------------------------------------------------------------------------
# Per message type. to_*: fill a fresh protobuf message; from_*: build and validate the payload.


def _camera_to(p: CameraFramePayload, m: dvi_pb2.CameraFrame) -> None:
    _header_to_proto(p.header, m.header)
    m.frame_index = int(p.frame_index)
    for name, image in p.images.items():
        array_to_proto(image, m.images[name])
    if p.depth is not None:
        array_to_proto(p.depth, m.depth)


def _camera_check(p: CameraFramePayload) -> None:
    if not p.images:
        raise MalformedMessage("camera frame without images")
    for name, image in p.images.items():
        _check_ndim(f"images[{name!r}]", np.asarray(image), (2, 3))
    if p.depth is not None:
        _check_ndim("depth", np.asarray(p.depth), (2,))


def _camera_from(m: dvi_pb2.CameraFrame) -> CameraFramePayload:
    p = CameraFramePayload(
        header=_header_from_proto(m),
        frame_index=int(m.frame_index),
        images=_array_map_from_proto(m.images, "images"),
        depth=_optional(m, "depth"),
    )
    _camera_check(p)
    return p


def _imu_to(p: ImuBatchPayload, m: dvi_pb2.ImuBatch) -> None:
    _header_to_proto(p.header, m.header)
    array_to_proto(p.t, m.t)
    array_to_proto(p.gyro, m.gyro)
    array_to_proto(p.accel, m.accel)


def _imu_check(p: ImuBatchPayload) -> None:
    _check_shapes({"t": (p.t, ("N",)), "gyro": (p.gyro, ("N", 3)), "accel": (p.accel, ("N", 3))})


def _imu_from(m: dvi_pb2.ImuBatch) -> ImuBatchPayload:
    p = ImuBatchPayload(
        header=_header_from_proto(m), t=_required(m, "t"), gyro=_required(m, "gyro"),
        accel=_required(m, "accel"),
    )
    _imu_check(p)
    return p


def _features_to(p: TrackedFeaturesPayload, m: dvi_pb2.TrackedFeatures) -> None:
    _header_to_proto(p.header, m.header)
    m.frame_index = int(p.frame_index)
    m.t = float(p.t)
    m.is_keyframe = bool(p.is_keyframe)
    array_to_proto(p.track_ids, m.track_ids)
    array_to_proto(p.uv_left, m.uv_left)
    array_to_proto(p.uv_right, m.uv_right)


def _features_check(p: TrackedFeaturesPayload) -> None:
    _check_shapes({
        "track_ids": (p.track_ids, ("M",)),
        "uv_left": (p.uv_left, ("M", 2)),
        "uv_right": (p.uv_right, ("M", 2)),
    })
    _check_integer("track_ids", p.track_ids)


def _features_from(m: dvi_pb2.TrackedFeatures) -> TrackedFeaturesPayload:
    p = TrackedFeaturesPayload(
        header=_header_from_proto(m),
        frame_index=int(m.frame_index),
        t=float(m.t),
        is_keyframe=bool(m.is_keyframe),
        track_ids=_required(m, "track_ids"),
        uv_left=_required(m, "uv_left"),
        uv_right=_required(m, "uv_right"),
    )
    _features_check(p)
    return p


def _factors_to(p: DenseFactorPacketPayload, m: dvi_pb2.DenseFactorPacket) -> None:
    _header_to_proto(p.header, m.header)
    m.iteration = int(p.iteration)
    for name in ("ii", "jj", "target", "weight"):
        array_to_proto(getattr(p, name), getattr(m, name))
    if p.feature_weight is not None:
        array_to_proto(p.feature_weight, m.feature_weight)
    if p.imu_weight is not None:
        array_to_proto(p.imu_weight, m.imu_weight)
    for k, a in p.appearance.items():
        array_to_proto(a, m.appearance[int(k)])
    if p.new_keyframe is not None:
        m.new_keyframe = int(p.new_keyframe)
        m.new_keyframe_t = float(p.new_keyframe_t)
    if p.new_keyframe_depth is not None:
        array_to_proto(p.new_keyframe_depth, m.new_keyframe_depth)
    if p.pose_times is not None:
        array_to_proto(p.pose_times, m.pose_times)
    if p.observed_depth is not None:
        array_to_proto(p.observed_depth, m.observed_depth)
    m.global_phase = bool(p.global_phase)
    if p.jj_camera is not None:
        array_to_proto(p.jj_camera, m.jj_camera)
    if p.new_keyframe_flow is not None:
        m.new_keyframe_flow = float(p.new_keyframe_flow)
    m.more_parts = bool(p.more_parts)


def _factors_check(p: DenseFactorPacketPayload) -> None:
    fw = p.feature_weight
    fw_spec = ("E", "h", "w", 1) if fw is not None and np.ndim(fw) == 4 else ("E", "h", "w")
    _check_shapes({
        "ii": (p.ii, ("E",)), "jj": (p.jj, ("E",)),
        "target": (p.target, ("E", "h", "w", 2)), "weight": (p.weight, ("E", "h", "w", 2)),
        "feature_weight": (fw, fw_spec), "imu_weight": (p.imu_weight, ("E",)),
        "new_keyframe_depth": (p.new_keyframe_depth, ("h", "w")), "pose_times": (p.pose_times, ("F",)),
        "observed_depth": (p.observed_depth, ("h", "w")), "jj_camera": (p.jj_camera, ("E",)),
    })
    if p.more_parts and not p.global_phase:
        raise InvalidPayload("more_parts belongs to the global phase")
    if p.observed_depth is not None and p.new_keyframe is None:
        raise InvalidPayload("observed_depth belongs to a new keyframe")
    if (p.new_keyframe is None) != (p.new_keyframe_depth is None):
        raise InvalidPayload("new_keyframe and new_keyframe_depth come together")
    if p.new_keyframe_flow is not None:
        if p.new_keyframe is None:
            raise InvalidPayload("new_keyframe_flow belongs to a new keyframe")
        if not (np.isfinite(np.float32(p.new_keyframe_flow)) and p.new_keyframe_flow >= 0):  # the wire's float32
            raise InvalidPayload(f"new_keyframe_flow must be finite and >= 0 (got {p.new_keyframe_flow})")
    _check_integer("ii", p.ii)
    _check_integer("jj", p.jj)
    if p.jj_camera is not None:
        _check_integer("jj_camera", p.jj_camera)
    for k, a in p.appearance.items():
        _check_ndim(f"appearance[{k}]", np.asarray(a), (3,))


def _factors_from(m: dvi_pb2.DenseFactorPacket) -> DenseFactorPacketPayload:
    p = DenseFactorPacketPayload(
        header=_header_from_proto(m),
        iteration=int(m.iteration),
        ii=_required(m, "ii"),
        jj=_required(m, "jj"),
        target=_required(m, "target"),
        weight=_required(m, "weight"),
        feature_weight=_optional(m, "feature_weight"),
        appearance=_array_map_from_proto(m.appearance, "appearance"),
        imu_weight=_optional(m, "imu_weight"),
        new_keyframe=int(m.new_keyframe) if m.HasField("new_keyframe") else None,
        new_keyframe_t=float(m.new_keyframe_t),
        new_keyframe_depth=_optional(m, "new_keyframe_depth"),
        pose_times=_optional(m, "pose_times"),
        observed_depth=_optional(m, "observed_depth"),
        global_phase=bool(m.global_phase),
        jj_camera=_optional(m, "jj_camera"),
        new_keyframe_flow=float(m.new_keyframe_flow) if m.HasField("new_keyframe_flow") else None,
        more_parts=bool(m.more_parts),
    )
    _factors_check(p)
    return p


_STATE_ARRAYS = ("frame_indices", "times", "T_wb", "velocities", "gyro_bias", "accel_bias")


def _state_to(p: StatePayload, m: dvi_pb2.State) -> None:
    _header_to_proto(p.header, m.header)
    for name in _STATE_ARRAYS:
        array_to_proto(getattr(p, name), getattr(m, name))
    for k, d in p.depths.items():
        array_to_proto(d, m.depths[int(k)])


def _state_check(p: StatePayload) -> None:
    _check_shapes({
        "frame_indices": (p.frame_indices, ("K",)), "times": (p.times, ("K",)), "T_wb": (p.T_wb, ("K", 4, 4)),
        "velocities": (p.velocities, ("K", 3)), "gyro_bias": (p.gyro_bias, ("K", 3)),
        "accel_bias": (p.accel_bias, ("K", 3)),
    })
    _check_integer("frame_indices", p.frame_indices)
    for k, d in p.depths.items():
        _check_ndim(f"depths[{k}]", np.asarray(d), (2,))


def _state_from(m: dvi_pb2.State) -> StatePayload:
    p = StatePayload(
        header=_header_from_proto(m),
        **{name: _required(m, name) for name in _STATE_ARRAYS},
        depths=_array_map_from_proto(m.depths, "depths"),
    )
    _state_check(p)
    return p


def _status_to(p: StatusPayload, m: dvi_pb2.Status) -> None:
    _header_to_proto(p.header, m.header)
    m.process = p.process
    m.state = p.state
    m.message = p.message


def _status_from(m: dvi_pb2.Status) -> StatusPayload:
    return StatusPayload(header=_header_from_proto(m), process=m.process, state=m.state, message=m.message)


# Encode-side validation: the same checks as decode, on the arrays as the caller gave them.
_ENCODE_CHECKS: dict[type, Callable[[Any], None]] = {
    CameraFramePayload: _camera_check,
    ImuBatchPayload: _imu_check,
    TrackedFeaturesPayload: _features_check,
    DenseFactorPacketPayload: _factors_check,
    StatePayload: _state_check,
}

KINDS: tuple[MessageKind, ...] = (
    MessageKind("dvi.CameraFrame", CameraFramePayload, dvi_pb2.CameraFrame, _camera_to, _camera_from),
    MessageKind("dvi.ImuBatch", ImuBatchPayload, dvi_pb2.ImuBatch, _imu_to, _imu_from),
    MessageKind("dvi.TrackedFeatures", TrackedFeaturesPayload, dvi_pb2.TrackedFeatures,
                _features_to, _features_from),
    MessageKind("dvi.DenseFactorPacket", DenseFactorPacketPayload, dvi_pb2.DenseFactorPacket,
                _factors_to, _factors_from),
    MessageKind("dvi.State", StatePayload, dvi_pb2.State, _state_to, _state_from),
    MessageKind("dvi.Status", StatusPayload, dvi_pb2.Status, _status_to, _status_from),
)
_BY_KEY: dict[Any, MessageKind] = {}
for _k in KINDS:
    _BY_KEY.update({_k.name: _k, _k.name.removeprefix("dvi."): _k, _k.payload_type: _k, _k.message_type: _k})


def kind_of(key: Any) -> MessageKind:
    """MessageKind for a payload instance or type, a protobuf class, or a name ('dvi.State' / 'State')."""
    if isinstance(key, MessageKind):
        return key
    try:
        kind = _BY_KEY.get(key)
    except TypeError:  # unhashable: a payload instance
        kind = None
    kind = kind or _BY_KEY.get(type(key))
    if kind is None:
        raise TypeError(f"no wire schema for {key!r}; known: {', '.join(k.name for k in KINDS)}")
    return kind


def validate(payload: Payload) -> None:
    """Raise InvalidPayload if ``payload``'s arrays have inconsistent shapes (what decode would reject)."""
    kind = kind_of(type(payload))
    check = _ENCODE_CHECKS.get(kind.payload_type)
    try:
        if check is not None:
            check(payload)
    except MalformedMessage as e:
        raise InvalidPayload(f"{kind.name}: {e.reason}") from None


def encode(payload: Payload, max_message_bytes: int | None = DEFAULT_MAX_MESSAGE_BYTES) -> bytes:
    """Serialise a payload dataclass to protobuf bytes (deterministic: map entries sorted by key).

    Raises InvalidPayload for arrays without a wire dtype, inconsistent shapes, out-of-range integers,
    or a result longer than ``max_message_bytes`` (``None``: no limit), so bad data fails at the sender.
    """
    validate(payload)
    kind = kind_of(type(payload))
    try:
        msg = kind.message_type()
        kind.to_proto(payload, msg)
    except (TypeError, ValueError, OverflowError) as e:
        if isinstance(e, InvalidPayload):
            raise InvalidPayload(f"{kind.name}: {e}") from None
        raise InvalidPayload(f"{kind.name}: {type(e).__name__}: {e}") from e
    data = msg.SerializeToString(deterministic=True)
    if max_message_bytes is not None and len(data) > max_message_bytes:
        raise InvalidPayload(f"{kind.name} of {len(data)} bytes exceeds max_message_bytes={max_message_bytes}")
    return data


def decode(kind: Any, data: bytes, max_message_bytes: int | None = DEFAULT_MAX_MESSAGE_BYTES) -> Payload:
    """Parse and validate protobuf bytes into the payload dataclass of ``kind`` (see :func:`kind_of`).

    Raises MalformedMessage (a ValueError) for anything that is not a valid message; nothing else.
    """
    k = kind_of(kind)
    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise MalformedMessage(f"expected bytes, got {type(data).__name__}", k.name)
    size = len(data)
    if max_message_bytes is not None and size > max_message_bytes:
        raise MalformedMessage(f"{size} bytes exceed max_message_bytes={max_message_bytes}", k.name)
    try:
        msg = k.message_type()
        msg.ParseFromString(bytes(data))
        return k.from_proto(msg)
    except MalformedMessage as e:
        raise MalformedMessage(e.reason, k.name) from None
    except Exception as e:  # noqa: BLE001 - garbage may trip anything in the parser; report, never crash
        raise MalformedMessage(f"{type(e).__name__}: {e}", k.name) from None
