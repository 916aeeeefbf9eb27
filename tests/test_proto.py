"""Wire schemas (proto/dvi.proto) and the codec: exact round trips, validation, garbage input."""

from __future__ import annotations

import dataclasses
import hashlib
import importlib.util
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from google.protobuf import runtime_version

from dvi_common.payloads import (
    CameraFramePayload,
    DenseFactorPacketPayload,
    Header,
    ImuBatchPayload,
    StatePayload,
    StatusPayload,
    TrackedFeaturesPayload,
    merge_edges,
    split_edges,
)
from dvi_common.transport import codec
from dvi_common.transport.arrays import WIRE_DTYPES
from dvi_common.transport.errors import InvalidPayload, MalformedMessage
from proto import dvi_pb2

REPO = Path(__file__).resolve().parents[1]
FUZZ_CASES = 300  # random byte strings per message type


def _header(stream="s", seq=3, stamp=12.5):
    return Header(stream_id=stream, seq=seq, stamp=stamp)


def sample_payloads(rng: np.random.Generator) -> list:
    """One payload of every type, with NaNs and varied dtypes where the fields allow them."""
    E, h, w = 3, 4, 5
    uv_right = rng.normal(size=(6, 2)).astype(np.float32)
    uv_right[2] = np.nan
    return [
        CameraFramePayload(
            _header("frames"), 17,
            {name: rng.integers(0, 255, (6, 8), dtype=np.uint8) for name in ("cam0", "cam1")},
            depth=np.where(rng.random((6, 8)) < 0.2, np.nan, rng.random((6, 8))).astype(np.float32),
        ),
        CameraFramePayload(_header("frames"), 18, {"cam0": np.zeros((2, 3, 3), np.uint8)}),  # no depth
        ImuBatchPayload(_header("imu"), np.linspace(0, 1, 11), rng.normal(size=(11, 3)),
                        rng.normal(size=(11, 3))),
        ImuBatchPayload(_header("imu"), np.zeros(0), np.zeros((0, 3)), np.zeros((0, 3))),  # empty batch
        TrackedFeaturesPayload(_header("features"), 5, 0.25, True, np.arange(6, dtype=np.int64),
                               rng.normal(size=(6, 2)).astype(np.float32), uv_right),
        DenseFactorPacketPayload(
            _header("factors"), 7, np.array([0, 1, 2]), np.array([1, 2, 0]),
            rng.normal(size=(E, h, w, 2)).astype(np.float32), rng.random((E, h, w, 2)).astype(np.float32),
            feature_weight=rng.random((E, h, w)).astype(np.float16),
            appearance={0: rng.normal(size=(4, 8, 10)).astype(np.float32), 2: np.zeros((4, 8, 10), np.float32)},
            imu_weight=np.array([0.5, np.nan, 1.0], np.float32),
        ),
        DenseFactorPacketPayload(_header("factors"), 0, np.zeros(0, np.int64), np.zeros(0, np.int64),
                                 np.zeros((0, h, w, 2), np.float32), np.zeros((0, h, w, 2), np.float32)),
        DenseFactorPacketPayload(_header("factors"), 0, np.zeros(0, np.int64), np.zeros(0, np.int64),
                                 np.zeros((0, h, w, 2), np.float32), np.zeros((0, h, w, 2), np.float32),
                                 new_keyframe=42, new_keyframe_t=3.25, new_keyframe_flow=0.375,
                                 new_keyframe_depth=rng.random((h, w)).astype(np.float32),
                                 pose_times=np.array([3.1, 3.15, 3.2]),
                                 observed_depth=np.where(rng.random((h, w)) < 0.5, 0.0, 0.4).astype(np.float32)),
        DenseFactorPacketPayload(_header("factors"), 2, np.array([0, 5]), np.array([5, 0]),
                                 rng.normal(size=(2, h, w, 2)).astype(np.float32),
                                 rng.random((2, h, w, 2)).astype(np.float32), global_phase=True,
                                 jj_camera=np.array([1, 0], np.int64), more_parts=True),
        StatePayload(_header("state"), np.array([3, 4], np.int64), np.array([0.1, 0.2]),
                     np.stack([np.eye(4), np.eye(4)]), rng.normal(size=(2, 3)), rng.normal(size=(2, 3)),
                     rng.normal(size=(2, 3)), depths={3: rng.random((4, 5)), -1: np.full((4, 5), np.nan)}),
        StatePayload(_header("state"), np.zeros(0, np.int64), np.zeros(0), np.zeros((0, 4, 4)), np.zeros((0, 3)),
                     np.zeros((0, 3)), np.zeros((0, 3))),  # the answer to a part of a global iteration
        StatusPayload(_header("status", seq=2**64 - 1), "backend", "error", "solver diverged: ü"),
    ]


def assert_payload_equal(a, b) -> None:
    """Field-by-field equality: same type, arrays with identical dtype, shape and values (NaN == NaN)."""
    assert type(a) is type(b)
    for f in dataclasses.fields(a):
        x, y = getattr(a, f.name), getattr(b, f.name)
        if isinstance(x, dict):
            assert x.keys() == y.keys(), f.name
            for k in x:
                _assert_array_equal(x[k], y[k], f"{f.name}[{k}]")
        elif isinstance(x, np.ndarray):
            _assert_array_equal(x, y, f.name)
        else:
            assert x == y, f.name


def _assert_array_equal(x, y, name) -> None:
    assert isinstance(y, np.ndarray), name
    assert y.dtype == x.dtype and y.shape == x.shape, name
    np.testing.assert_array_equal(x, y, err_msg=name)  # treats NaN at the same place as equal


def test_generated_module_imports_as_package_and_matches_runtime():
    assert dvi_pb2.DESCRIPTOR.package == "dvi"
    names = set(dvi_pb2.DESCRIPTOR.message_types_by_name)
    assert {"Array", "Header", "CameraFrame", "ImuBatch", "TrackedFeatures", "DenseFactorPacket", "State",
            "Status"} <= names
    gencode = (REPO / "proto" / "dvi_pb2.py").read_text()
    assert "Protobuf Python Version: 7.35.1" in gencode  # the floor of protobuf in pyproject.toml
    assert (runtime_version.MAJOR, runtime_version.MINOR) >= (7, 35)


def test_gencode_was_regenerated_after_the_last_schema_edit():
    """proto/generate.sh records the schema's hash; a mismatch means dvi_pb2.py is stale (no protoc needed)."""
    digest = hashlib.sha256((REPO / "proto" / "dvi.proto").read_bytes()).hexdigest()
    assert (REPO / "proto" / "dvi.proto.sha256").read_text().strip() == digest, "run: bash proto/generate.sh"


@pytest.mark.skipif(importlib.util.find_spec("grpc_tools") is None,
                    reason="needs the 'proto' extra (grpcio-tools)")
def test_committed_gencode_is_up_to_date(tmp_path):
    """Regenerating from proto/dvi.proto with the pinned protoc reproduces the committed files."""
    work = tmp_path / "repo"
    (work / "proto").mkdir(parents=True)
    shutil.copy(REPO / "proto" / "dvi.proto", work / "proto" / "dvi.proto")
    shutil.copy(REPO / "proto" / "generate.sh", work / "proto" / "generate.sh")
    subprocess.run(["bash", str(work / "proto" / "generate.sh"), sys.executable],
                   check=True, capture_output=True, timeout=60)
    for name in ("dvi_pb2.py", "dvi_pb2.pyi", "dvi.proto.sha256"):
        assert (work / "proto" / name).read_bytes() == (REPO / "proto" / name).read_bytes(), name


def test_every_payload_type_has_a_schema():
    import dvi_common.payloads as payloads
    types = {v for k, v in vars(payloads).items() if k.endswith("Payload") and dataclasses.is_dataclass(v)}
    assert types == {k.payload_type for k in codec.KINDS}


@pytest.mark.parametrize("index", range(11))
def test_round_trip_every_payload_type(index):
    payload = sample_payloads(np.random.default_rng(index))[index]
    data = codec.encode(payload)
    back = codec.decode(type(payload), data)
    assert_payload_equal(payload, back)
    assert codec.encode(back) == data  # deterministic bytes
    for key in (codec.kind_of(payload).name, codec.kind_of(payload).message_type):
        assert_payload_equal(payload, codec.decode(key, data))


@pytest.mark.parametrize("dtype", sorted(WIRE_DTYPES))
def test_array_round_trip_every_dtype_exactly(dtype):
    rng = np.random.default_rng(0)
    a = (rng.random((3, 2, 2)) * 100).astype(dtype)
    if np.dtype(dtype).kind in "fc":
        a.flat[0] = np.nan
        a.flat[1] = np.inf
    p = CameraFramePayload(_header(), 0, {"cam0": a[:, :, 0], "x": a})
    back = codec.decode(CameraFramePayload, codec.encode(p))
    for k in p.images:
        _assert_array_equal(p.images[k], back.images[k], k)
        assert back.images[k].flags.writeable


def test_noncontiguous_big_endian_and_scalar_arrays():
    big = np.arange(24, dtype=">f8").reshape(4, 6)[:, ::2]  # big-endian, strided
    p = CameraFramePayload(_header(), 0, {"cam0": big})
    back = codec.decode(CameraFramePayload, codec.encode(p))
    np.testing.assert_array_equal(back.images["cam0"], big)
    assert back.images["cam0"].dtype == np.float64
    msg = dvi_pb2.Array()
    from dvi_common.transport.arrays import array_from_proto, array_to_proto
    array_to_proto(np.float32(2.5), msg)
    assert array_from_proto(msg, "x").shape == () and array_from_proto(msg, "x") == 2.5


@pytest.mark.parametrize("bad, reason", [
    (lambda p: p.__setattr__("gyro", np.zeros((4, 3))), "disagrees"),
    (lambda p: p.__setattr__("accel", np.zeros((5, 2))), "expected shape"),
    (lambda p: p.__setattr__("t", np.array(["a"] * 5, dtype=object)), "no wire form"),
    (lambda p: p.header.__setattr__("seq", -1), "uint64"),
])
def test_encode_rejects_inconsistent_payloads(bad, reason):
    p = ImuBatchPayload(_header(), np.zeros(5), np.zeros((5, 3)), np.zeros((5, 3)))
    bad(p)
    with pytest.raises(InvalidPayload, match=reason):
        codec.encode(p)


def test_new_keyframe_needs_its_depth():
    h, w = 3, 4
    p = DenseFactorPacketPayload(_header("factors"), 0, np.zeros(0, np.int64), np.zeros(0, np.int64),
                                 np.zeros((0, h, w, 2), np.float32), np.zeros((0, h, w, 2), np.float32), new_keyframe=3)
    with pytest.raises(InvalidPayload, match="come together"):
        codec.encode(p)
    p.new_keyframe_depth = np.ones((h + 1, w), np.float32)  # disagrees with the targets' grid
    with pytest.raises(InvalidPayload, match="disagrees"):
        codec.encode(p)


@pytest.mark.parametrize("flow, keyframe, reason", [(float("nan"), 3, "finite"), (-0.5, 3, "finite"), (1e39, 3, "finite"),
                                                    (0.5, None, "belongs to a new keyframe")])
def test_new_keyframe_flow_is_checked(flow, keyframe, reason):
    h, w = 3, 4
    p = DenseFactorPacketPayload(_header("factors"), 0, np.zeros(0, np.int64), np.zeros(0, np.int64),
                                 np.zeros((0, h, w, 2), np.float32), np.zeros((0, h, w, 2), np.float32),
                                 new_keyframe=keyframe, new_keyframe_flow=flow,
                                 new_keyframe_depth=None if keyframe is None else np.ones((h, w), np.float32))
    with pytest.raises(InvalidPayload, match=reason):
        codec.encode(p)


def test_global_packet_splits_into_parts_that_fit_and_merge_back():
    rng = np.random.default_rng(5)
    E, h, w = 7, 4, 5
    p = DenseFactorPacketPayload(_header("factors"), 3, np.arange(E), np.arange(E)[::-1].copy(),
                                 rng.normal(size=(E, h, w, 2)).astype(np.float32),
                                 rng.random((E, h, w, 2)).astype(np.float32), global_phase=True,
                                 jj_camera=rng.integers(0, 2, E))
    per_edge = 8 + 8 + 8 + 2 * h * w * 2 * 4  # ii, jj, jj_camera, target, weight
    parts = split_edges(p, int(2.5 * per_edge))  # two edges a part
    assert [len(q.ii) for q in parts] == [2, 2, 2, 1]
    assert [q.more_parts for q in parts] == [True, True, True, False]
    decoded = [codec.decode(DenseFactorPacketPayload, codec.encode(q)) for q in parts]  # each part is a valid message on its own
    whole = merge_edges(decoded)
    assert not whole.more_parts and whole.global_phase and whole.iteration == 3
    for name in ("ii", "jj", "target", "weight", "jj_camera"):
        np.testing.assert_array_equal(getattr(whole, name), getattr(p, name))
    assert whole.feature_weight is None and whole.imu_weight is None
    assert split_edges(p, 10 ** 9) == [p]  # fits: sent as it is
    assert [len(q.ii) for q in split_edges(p, 1)] == [1] * E  # at least one edge a part
    with pytest.raises(ValueError, match="global-phase"):
        split_edges(dataclasses.replace(p, global_phase=False), per_edge)
    for extra in ({"appearance": {2: np.ones((4, 8, 10), np.float32)}}, {"pose_times": np.array([0.5])},
                  {"new_keyframe": 0, "new_keyframe_depth": np.ones((h, w), np.float32)}):
        with pytest.raises(ValueError, match="edges only"):  # nothing the backend must act on goes missing
            split_edges(dataclasses.replace(p, **extra), per_edge)
    with pytest.raises(InvalidPayload, match="more_parts belongs to the global phase"):
        codec.encode(dataclasses.replace(p, global_phase=False, more_parts=True))


def test_encode_rejects_oversized_and_unknown_types():
    p = CameraFramePayload(_header(), 0, {"cam0": np.zeros((100, 100), np.uint8)})
    with pytest.raises(InvalidPayload, match="max_message_bytes"):
        codec.encode(p, max_message_bytes=1000)
    with pytest.raises(TypeError, match="no wire schema"):
        codec.encode(object())


def _imu_msg() -> dvi_pb2.ImuBatch:
    return dvi_pb2.ImuBatch.FromString(
        codec.encode(ImuBatchPayload(_header(), np.zeros(4), np.zeros((4, 3)), np.zeros((4, 3)))))


def _mutated(edit) -> bytes:
    m = _imu_msg()
    edit(m)
    return m.SerializeToString()


@pytest.mark.parametrize("data, reason", [
    (_mutated(lambda m: setattr(m.gyro, "dtype", "object")), "unknown dtype"),
    (_mutated(lambda m: setattr(m.gyro, "dtype", "float32")), "needs 48 bytes, got 96"),
    (_mutated(lambda m: m.gyro.shape.__setitem__(0, -4)), "negative dimension"),
    (_mutated(lambda m: m.gyro.shape.extend([2**40] * 2)), "needs"),  # huge shape, no huge allocation
    (_mutated(lambda m: m.gyro.shape.extend([1] * 40)), "dimensions exceed"),
    (_mutated(lambda m: m.ClearField("accel")), "missing array field accel"),
    (_mutated(lambda m: m.ClearField("header")), "missing header"),
    (_mutated(lambda m: setattr(m.t, "data", m.t.data[:-8]) or m.t.shape.__setitem__(0, 3)), "disagrees"),
    (b"\xff" * 20, "DecodeError"),
    ("not bytes", "expected bytes"),
])
def test_decode_rejects_malformed(data, reason):
    with pytest.raises(MalformedMessage, match=reason) as info:
        codec.decode(ImuBatchPayload, data)
    assert isinstance(info.value, ValueError) and info.value.kind == "dvi.ImuBatch"


def test_decode_rejects_oversized_before_parsing():
    data = codec.encode(CameraFramePayload(_header(), 0, {"cam0": np.zeros((100, 100), np.uint8)}))
    with pytest.raises(MalformedMessage, match="exceed max_message_bytes=1000"):
        codec.decode(CameraFramePayload, data, max_message_bytes=1000)
    assert codec.decode(CameraFramePayload, data, max_message_bytes=None).images["cam0"].shape == (100, 100)


def test_decode_rejects_bad_bool_bytes_and_wrong_ndim():
    m = dvi_pb2.CameraFrame()
    m.header.stream_id = "x"
    m.images["cam0"].dtype = "bool"
    m.images["cam0"].shape.extend([2, 2])
    m.images["cam0"].data = b"\x00\x01\x02\x00"
    with pytest.raises(MalformedMessage, match="bool"):
        codec.decode(CameraFramePayload, m.SerializeToString())
    m.images["cam0"].shape[:] = [4]
    m.images["cam0"].data = b"\x00\x01\x01\x00"
    with pytest.raises(MalformedMessage, match="expected 2 or 3 dims"):
        codec.decode(CameraFramePayload, m.SerializeToString())
    with pytest.raises(MalformedMessage, match="without images"):
        codec.decode(CameraFramePayload, dvi_pb2.CameraFrame(header=dvi_pb2.Header()).SerializeToString())


@pytest.mark.parametrize("kind", [k.name for k in codec.KINDS])
def test_garbage_and_truncations_never_crash(kind):
    """Random bytes and every truncation of a valid message: a payload or MalformedMessage, nothing else."""
    rng = np.random.default_rng(1)
    valid = [codec.encode(p) for p in sample_payloads(rng) if codec.kind_of(p).name == kind][0]
    cases = [rng.bytes(int(n)) for n in rng.integers(0, 300, FUZZ_CASES)]
    cases += [valid[:n] for n in range(0, len(valid), max(1, len(valid) // 200))]
    flipped = bytearray(valid)
    for i in rng.integers(0, len(valid), 50):  # single-byte corruptions
        flipped[i] ^= 0xFF
        cases.append(bytes(flipped))
    outcomes = {"ok": 0, "rejected": 0}
    for data in cases:
        try:
            codec.decode(kind, data)
            outcomes["ok"] += 1
        except MalformedMessage:
            outcomes["rejected"] += 1
    assert outcomes["rejected"] > 0
