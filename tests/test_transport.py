"""Transports: in-memory semantics, and real zenoh sessions on loopback (in-process and a second process).

Every wait is bounded in time; only 127.0.0.1 endpoints; each test uses its own namespace and ports.
"""

from __future__ import annotations

import json
import logging
import os
import signal
import subprocess
import sys
import threading
import time
import uuid

import numpy as np
import pytest
import zenoh

from dvi_common.payloads import CameraFramePayload, Header, ImuBatchPayload, StatusPayload
from dvi_common.transport import (
    InMemoryTransport,
    InvalidPayload,
    QueueFull,
    SequenceTracker,
    TransportError,
    ZenohConfig,
    ZenohTransport,
    codec,
    free_port,
    loopback_endpoint,
)
from dvi_common.transport.base import check_topic

from test_proto import assert_payload_equal, sample_payloads

RECV_TIMEOUT_S = 5.0
BURST_FRAMES = 1000
FRAME_SHAPE = (250, 400)  # 100 KB of uint8
STALL_S = 0.5
PEER_LOST_WITHIN_S = {"kill": 3.0, "stop": 7.0}  # stop: a hung host or process, found by the 3 s lease


def status(seq: int = 0, msg: str = "") -> StatusPayload:
    return StatusPayload(Header("", seq, 0.0), "test", "running", msg)


def frame(i: int, shape=FRAME_SHAPE) -> CameraFramePayload:
    return CameraFramePayload(Header("cam", 0, i * 0.05), i, {"cam0": np.full(shape, i % 251, np.uint8)})


# ---------------------------------------------------------------------------------------------------
# Sequence tracking


def test_sequence_tracker_counts_gaps_duplicates_restarts(caplog):
    t = SequenceTracker("t")
    with caplog.at_level(logging.WARNING):
        events = [t.observe("a", s) for s in (0, 1, 2, 5, 5, 3, 6, 0, 1)]
    assert events == ["first", "ok", "ok", "gap", "duplicate", "duplicate", "ok", "restart", "ok"]
    assert (t.gaps, t.missing, t.duplicates, t.restarts) == (1, 2, 2, 1)
    assert any(r.levelno == logging.ERROR and "2 message(s) missing" in r.message for r in caplog.records)
    assert t.observe("b", 7) == "first" and t.late_joins == 1  # streams are independent


def test_topic_names_are_checked():
    assert check_topic("cam/left_0") == "cam/left_0"
    for bad in ("", "a/*", "a//b", "**", "@x", "a?b", "a b"):
        with pytest.raises(ValueError):
            check_topic(bad)


# ---------------------------------------------------------------------------------------------------
# In-memory transport


@pytest.mark.parametrize("use_codec", [False, True])
def test_memory_order_seq_stamping_and_no_mutation(use_codec):
    with InMemoryTransport(use_codec=use_codec) as t:
        sub = t.subscribe("status")
        original = status(seq=99)
        assert [t.publish("status", original) for _ in range(5)] == [0, 1, 2, 3, 4]
        assert original.header.seq == 99 and original.header.stream_id == ""  # caller's object untouched
        got = [sub.recv(1.0) for _ in range(5)]
        assert [g.header.seq for g in got] == [0, 1, 2, 3, 4]
        assert all(g.header.stream_id == "status" for g in got)  # empty stream id -> topic
        assert sub.recv(0.01) is None and sub.gaps == 0


def test_memory_round_trips_every_payload_type_through_codec():
    payloads = sample_payloads(np.random.default_rng(3))
    with InMemoryTransport(use_codec=True) as t:
        subs = [t.subscribe(f"t{i}", type(p)) for i, p in enumerate(payloads)]
        for i, p in enumerate(payloads):
            t.publish(f"t{i}", p, seq=p.header.seq)
        for p, sub in zip(payloads, subs):
            assert_payload_equal(p, sub.recv(1.0))


def test_memory_full_queue_blocks_publisher_until_drained():
    with InMemoryTransport(queue_size=2) as t:
        sub = t.subscribe("status")
        done = threading.Event()

        def produce():
            for i in range(5):
                t.publish("status", status(msg=str(i)))
            done.set()

        th = threading.Thread(target=produce, daemon=True)
        th.start()
        assert not done.wait(0.2)  # blocked on the third message: nothing was dropped
        got = [sub.recv(RECV_TIMEOUT_S).message for _ in range(5)]
        assert got == ["0", "1", "2", "3", "4"] and done.wait(RECV_TIMEOUT_S)
        th.join(RECV_TIMEOUT_S)


def test_memory_publish_timeout_raises_instead_of_dropping():
    with InMemoryTransport(queue_size=1, publish_timeout=0.05) as t:
        t.subscribe("status")
        t.publish("status", status())
        with pytest.raises(QueueFull, match="stayed full"):
            t.publish("status", status())


def test_memory_sequential_mode_is_deterministic_and_never_blocks():
    with InMemoryTransport(sequential=True, queue_size=3, use_codec=True) as t:
        a, b = t.subscribe("status"), t.subscribe("status")
        assert t.wait_for_subscribers("status", 2, timeout=0)
        assert not t.wait_for_subscribers("status", 3, timeout=5)  # returns at once
        start = time.monotonic()
        assert a.recv(5.0) is None and time.monotonic() - start < 0.5  # nothing else can publish: no wait
        for i in range(3):
            t.publish("status", status(msg=str(i)))
        with pytest.raises(QueueFull, match="recv\\(\\) first"):
            t.publish("status", status())
        assert [a.recv(0).message for _ in range(3)] == ["0", "1", "2"]
        assert b.recv(0).message == "0"


def test_memory_rejects_malformed_and_wrong_type_and_keeps_going(caplog):
    with InMemoryTransport(use_codec=True, max_message_bytes=10_000) as t:
        sub = t.subscribe("status")
        with caplog.at_level(logging.ERROR):
            t.publish_bytes("status", b"\x0a\xff\xff garbage")
            t.publish_bytes("status", codec.encode(status()), schema="dvi.ImuBatch")  # wrong type
            t.publish_bytes("status", b"\x00" * 20_000)  # oversized
            t.publish("status", status(msg="valid"))
            assert sub.recv(1.0).message == "valid"
        assert sub.rejected == 3
        assert sum("rejected message" in r.message for r in caplog.records) == 3
    with InMemoryTransport() as t:  # object mode: a payload of the wrong type is rejected too
        sub = t.subscribe("imu")
        t.publish("imu", status())
        assert sub.recv(0.05) is None and sub.rejected == 1


def test_memory_wait_for_subscribers_and_close():
    t = InMemoryTransport()
    assert not t.wait_for_subscribers("status", 1, timeout=0.05)
    threading.Timer(0.05, lambda: t.subscribe("status")).start()
    assert t.wait_for_subscribers("status", 1, timeout=RECV_TIMEOUT_S)
    with pytest.raises(InvalidPayload):
        t.publish("imu", ImuBatchPayload(Header("", 0, 0), np.zeros(2), np.zeros((3, 3)), np.zeros((2, 3))))
    with pytest.raises(ValueError, match="payload_type"):
        t.subscribe("unknown_topic")
    t.close()
    with pytest.raises(TransportError):
        t.publish("status", status())


# ---------------------------------------------------------------------------------------------------
# Zenoh: real sessions on loopback


@pytest.fixture
def namespace():
    return f"test{uuid.uuid4().hex[:10]}"


def open_pair(namespace, b_max_bytes=codec.DEFAULT_MAX_MESSAGE_BYTES):
    """Two sessions like two processes on one host: each listens on its own port, b connects to a."""
    pa, pb = free_port(), free_port()
    a = ZenohTransport(ZenohConfig(process="a", namespace=namespace, listen=[loopback_endpoint(pa)]))
    b = ZenohTransport(ZenohConfig(process="b", namespace=namespace, listen=[loopback_endpoint(pb)],
                                   connect=[loopback_endpoint(pa)], max_message_bytes=b_max_bytes))
    assert a.wait_for_peer("b", RECV_TIMEOUT_S) and b.wait_for_peer("a", RECV_TIMEOUT_S)
    return a, b, pb


@pytest.fixture
def pair(namespace):
    a, b, _ = open_pair(namespace)
    yield a, b
    b.close()
    a.close()


def test_zenoh_config_defaults_file_and_security_overrides(tmp_path):
    cfg = ZenohConfig().to_zenoh()
    assert json.loads(cfg.get_json("mode")) == "peer"
    assert json.loads(cfg.get_json("scouting/multicast/enabled")) is False
    assert json.loads(cfg.get_json("listen/endpoints")) == ["tcp/127.0.0.1:7447"]
    block_key = "transport/link/tx/queue/congestion_control/block/wait_before_close"
    assert json.loads(cfg.get_json(block_key)) == 30_000_000
    path = tmp_path / "zenoh.json5"
    path.write_text('{ mode: "peer", listen: { endpoints: ["tcp/127.0.0.1:17447"] }, // a comment\n'
                    '  transport: { link: { tx: { lease: 5000 } } } }')
    security = {  # the documented TLS and user/password keys are real zenoh config paths
        "transport/link/tls/root_ca_certificate": "/etc/dvi/ca.pem",
        "transport/link/tls/enable_mtls": True,
        "transport/auth/usrpwd/user": "robot",
        "transport/auth/usrpwd/password": "secret",
    }
    cfg = ZenohConfig(config_file=path, connect=["tls/127.0.0.1:7448"], overrides=security).to_zenoh()
    assert json.loads(cfg.get_json("listen/endpoints")) == ["tcp/127.0.0.1:17447"]  # the file's
    assert json.loads(cfg.get_json("transport/link/tx/lease")) == 5000                # the file's
    assert json.loads(cfg.get_json("scouting/multicast/enabled")) is False            # ours (file silent)
    assert json.loads(cfg.get_json("connect/endpoints")) == ["tls/127.0.0.1:7448"]    # explicit
    assert json.loads(cfg.get_json("transport/auth/usrpwd/user")) == "robot"
    with pytest.raises(ValueError):
        ZenohConfig(namespace="a/b").to_zenoh()


def test_zenoh_port_in_use_is_a_clear_error(namespace):
    endpoint = loopback_endpoint(free_port())
    with ZenohTransport(ZenohConfig(process="a", namespace=namespace, listen=[endpoint])):
        with pytest.raises(TransportError, match="Address already in use"):
            ZenohTransport(ZenohConfig(process="b", namespace=namespace, listen=[endpoint]))


def test_zenoh_round_trip_every_payload_type_and_namespace_isolation(pair, namespace):
    a, b = pair
    payloads = sample_payloads(np.random.default_rng(5))
    subs = [b.subscribe(f"t{i}", type(p)) for i, p in enumerate(payloads)]
    other = ZenohTransport(ZenohConfig(process="other", namespace=namespace + "x", listen=[],
                                       connect=a.config.listen))  # same network, other run
    try:
        stray = other.subscribe("t0", type(payloads[0]))
        for i, p in enumerate(payloads):
            assert a.wait_for_subscribers(f"t{i}", 1, RECV_TIMEOUT_S)
            a.publish(f"t{i}", p, seq=p.header.seq)
        for p, sub in zip(payloads, subs):
            assert_payload_equal(p, sub.recv(RECV_TIMEOUT_S))
        assert stray.recv(0.2) is None
    finally:
        other.close()


def test_zenoh_burst_of_1000_frames_arrives_complete_and_in_order(pair):
    a, b = pair
    sub = b.subscribe("frames", queue_size=16)  # small queue: the publisher must be held back, not drop
    assert a.wait_for_subscribers("frames", 1, RECV_TIMEOUT_S)
    errors, sent = [], [0]

    def produce():
        try:
            for i in range(BURST_FRAMES):
                a.publish("frames", frame(i))
                sent[0] += 1
        except Exception as e:  # noqa: BLE001 - reported by the main thread
            errors.append(e)

    th = threading.Thread(target=produce, daemon=True)
    start = time.monotonic()
    th.start()
    time.sleep(STALL_S)  # a stalled consumer: the publisher must wait (BLOCK), not drop
    # Kernel socket buffers still absorb some (here ~300 frames with a 32 MB tcp_rmem), not 100 MB.
    assert sent[0] < BURST_FRAMES, "publisher not held back while nobody read"
    indices = []
    for _ in range(BURST_FRAMES):
        f = sub.recv(RECV_TIMEOUT_S)
        assert f is not None, f"timed out after {len(indices)} frames"
        assert f.images["cam0"].shape == FRAME_SHAPE and f.images["cam0"][-1, -1] == f.frame_index % 251
        indices.append(f.frame_index)
    th.join(RECV_TIMEOUT_S)
    assert not errors and indices == list(range(BURST_FRAMES))
    assert sub.gaps == 0 and sub.rejected == 0 and sub.recv(0.05) is None
    assert time.monotonic() - start < 20


def test_zenoh_wait_for_subscribers_counts(pair):
    a, b = pair
    assert not a.wait_for_subscribers("status", 1, timeout=0.2)
    first = b.subscribe("status")
    assert a.wait_for_subscribers("status", 1, RECV_TIMEOUT_S)
    assert not a.wait_for_subscribers("status", 2, timeout=0.2)
    second = a.subscribe("status")  # a local subscriber counts as well
    assert a.wait_for_subscribers("status", 2, RECV_TIMEOUT_S)
    first.close()
    # the remote undeclaration reaches ``a`` after a network round trip: poll until the count drops
    deadline = time.monotonic() + RECV_TIMEOUT_S
    while a.wait_for_subscribers("status", 2, timeout=0.05) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert not a.wait_for_subscribers("status", 2, timeout=0.3)
    second.close()


def test_zenoh_rejects_garbage_and_oversized_then_delivers_next(namespace, caplog):
    a, b, pb = open_pair(namespace, b_max_bytes=1_000_000)
    raw_cfg = ZenohConfig(process="raw", namespace=namespace, listen=[], connect=[loopback_endpoint(pb)])
    raw = zenoh.open(raw_cfg.to_zenoh())  # a foreign publisher putting bytes directly on the key
    try:
        sub = b.subscribe("frames")
        raw_pub = raw.declare_publisher(b.key("frames"), congestion_control=zenoh.CongestionControl.BLOCK)
        deadline = time.monotonic() + RECV_TIMEOUT_S
        while not raw_pub.matching_status and time.monotonic() < deadline:
            time.sleep(0.01)
        assert a.wait_for_subscribers("frames", 1, RECV_TIMEOUT_S)
        with caplog.at_level(logging.ERROR):
            raw_pub.put(np.random.default_rng(0).bytes(1000))
            raw_pub.put(b"")
            wrong_type = zenoh.Encoding.APPLICATION_PROTOBUF.with_schema("dvi.Status")
            raw_pub.put(codec.encode(status()), encoding=wrong_type)
            time.sleep(0.2)  # the raw session's data is on another link: let it arrive first
            a.publish("frames", frame(0, shape=(1000, 1500)))  # 1.5 MB > b's 1 MB limit
            a.publish("frames", frame(1, shape=(10, 10)))
            got = sub.recv(RECV_TIMEOUT_S)
        assert got is not None and got.frame_index == 1
        assert sub.rejected == 4
        reasons = [r.message for r in caplog.records if "rejected message" in r.message]
        assert len(reasons) == 4 and any("exceed max_message_bytes=1000000" in m for m in reasons)
        assert any("carries 'dvi.Status'" in m for m in reasons)
    finally:
        raw.close()
        b.close()
        a.close()


def test_zenoh_sequence_gap_detected(pair, caplog):
    a, b = pair
    sub = b.subscribe("status")
    assert a.wait_for_subscribers("status", 1, RECV_TIMEOUT_S)
    with caplog.at_level(logging.ERROR):
        for seq in (0, 1, 5, 6):
            a.publish("status", status(), seq=seq)
        got = [sub.recv(RECV_TIMEOUT_S).header.seq for _ in range(4)]
    assert got == [0, 1, 5, 6]
    assert sub.gaps == 1 and sub.tracker.missing == 3
    assert any("jumped from seq 1 to 5" in r.message for r in caplog.records)


def test_zenoh_publisher_limit_and_closed_transport(pair):
    a, b = pair
    a.max_message_bytes = 1000
    with pytest.raises(InvalidPayload, match="max_message_bytes"):
        a.publish("frames", frame(0))
    sub = b.subscribe("status")
    b.close()
    assert sub.recv(0.01) is None
    with pytest.raises(TransportError):
        b.publish("status", status())


CHILD = r"""
import sys, time, numpy as np
from dvi_common.payloads import Header, ImuBatchPayload
from dvi_common.transport import ZenohConfig, ZenohTransport
ns, listen, connect, n = sys.argv[1], sys.argv[2], sys.argv[3], int(sys.argv[4])
t = ZenohTransport(ZenohConfig(process="child", namespace=ns, listen=[listen], connect=[connect]))
assert t.wait_for_subscribers("imu", 1, 10.0), "no subscriber"
for i in range(n):
    imu = ImuBatchPayload(Header("imu0", 0, float(i)), np.full(10, float(i)), np.zeros((10, 3)), np.ones((10, 3)))
    t.publish("imu", imu)
print("published", flush=True)
time.sleep(60)  # until killed
"""


@pytest.mark.parametrize("how", ["kill", "stop"])
def test_zenoh_second_process_streams_and_its_loss_is_noticed(namespace, how):
    """A real second process streams to us; then SIGKILL (link closes at once) or SIGSTOP (the link
    stays open but goes silent, like a frozen host: the lease expires)."""
    port = free_port()
    parent = ZenohTransport(ZenohConfig(process="parent", namespace=namespace,
                                        listen=[loopback_endpoint(port)]))
    lost = threading.Event()
    parent.watch_peer("child", lambda name: lost.set())
    sub = parent.subscribe("imu")
    n = 50
    child = subprocess.Popen(
        [sys.executable, "-c", CHILD, namespace, loopback_endpoint(free_port()), loopback_endpoint(port),
         str(n)],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )
    try:
        assert parent.wait_for_peer("child", 15.0), "child never came up"
        got = []
        for _ in range(n):
            m = sub.recv(10.0)
            if m is None:
                child.kill()
                pytest.fail(f"timed out after {len(got)} messages; child stderr: {child.communicate()[1]}")
            got.append(m.header.seq)
        assert got == list(range(n)) and sub.gaps == 0
        assert child.stdout.readline().strip() == "published"
        assert parent.peer_alive("child") and not lost.is_set()
        killed = time.monotonic()
        os.kill(child.pid, signal.SIGKILL if how == "kill" else signal.SIGSTOP)
        assert lost.wait(PEER_LOST_WITHIN_S[how]), "peer loss not noticed"
        print(f"{how}: peer loss noticed after {time.monotonic() - killed:.3f} s")
        assert not parent.peer_alive("child")
        assert sub.recv(0.1) is None  # no hang after the peer is gone
    finally:
        if child.poll() is None:
            child.kill()
        child.wait(RECV_TIMEOUT_S)
        child.stdout.close()
        child.stderr.close()
        parent.close()


def test_heartbeats_keep_a_busy_upstream_from_looking_stalled(monkeypatch):
    """A consumer's idle timer counts its upstream's ``running`` statuses (heartbeats during long work that
    sends nothing) as input; once they stop, the idle timeout fires as before."""
    from dvi_common.pipeline import lifecycle
    from dvi_common.pipeline.lifecycle import Lifecycle, UpstreamFailure

    monkeypatch.setattr(lifecycle, "HEARTBEAT_EVERY_S", 0.0)
    t = InMemoryTransport()
    busy = Lifecycle(t, "frontend", downstream=("backend",))
    waiting = Lifecycle(t, "backend", upstream="frontend", idle_timeout_s=0.3)
    t_end = time.monotonic() + 1.0  # three idle timeouts long, no data at all
    while time.monotonic() < t_end:
        busy.heartbeat()
        waiting.check_alive()
        time.sleep(0.05)
    assert "frontend" in waiting.heard
    time.sleep(0.4)
    with pytest.raises(UpstreamFailure, match="no input from frontend"):
        waiting.check_alive()


def test_each_process_numbers_its_own_status_stream(pair, caplog):
    """Every process publishes on the status topic with its own numbering; each is its own stream, so a
    listener sees no gaps or repeats when their statuses interleave (two zenoh sessions, two processes)."""
    from dvi_common.pipeline.lifecycle import RUNNING, Lifecycle

    ta, tb = pair
    listener = ta.subscribe("status")
    assert tb.wait_for_subscribers("status", 1, timeout=RECV_TIMEOUT_S)
    a, b = Lifecycle(ta, "frontend"), Lifecycle(tb, "backend")
    with caplog.at_level("WARNING"):
        for k in range(3):
            a.announce(RUNNING, k)
            b.announce(RUNNING, k)
            b.announce(RUNNING, k)
        got = [listener.recv(timeout=RECV_TIMEOUT_S) for _ in range(9)]
    assert all(m is not None for m in got)
    assert {m.header.stream_id for m in got} == {"status.frontend", "status.backend"}
    assert "jumped" not in caplog.text and "repeated" not in caplog.text and "restarted" not in caplog.text


def test_a_consumers_heartbeats_count_as_progress_for_its_producer(monkeypatch):
    import threading

    from dvi_common.pipeline import lifecycle
    from dvi_common.pipeline.lifecycle import Lifecycle

    monkeypatch.setattr(lifecycle, "HEARTBEAT_EVERY_S", 0.0)
    t = InMemoryTransport()
    producer = Lifecycle(t, "player", downstream=("frontend",), idle_timeout_s=0.3)
    consumer = Lifecycle(t, "frontend", upstream="player")

    def busy_then_done():  # a second of work with heartbeats only, then the acknowledgement
        t_end = time.monotonic() + 1.0
        while time.monotonic() < t_end:
            consumer.heartbeat()
            time.sleep(0.05)
        consumer.report_progress(1, force=True)

    worker = threading.Thread(target=busy_then_done)
    worker.start()
    producer.wait_drained(1)  # no DownstreamFailure: the heartbeats were progress
    worker.join()
    assert producer.acked["frontend"] == 1
