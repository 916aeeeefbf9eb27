"""Recovery of lost messages: the publisher's bounded history and the subscriber's resend queries, over real
zenoh sessions on loopback. A loss is simulated at the one seam between our publish and zenoh's put."""

from __future__ import annotations

import logging
import uuid

import pytest

from dvi_common.payloads import Header, StatusPayload
from dvi_common.transport import ZenohConfig, ZenohTransport, free_port, loopback_endpoint
from dvi_common.transport.history import SentHistory

RECV_TIMEOUT_S = 5.0
TAIL_IDLE_S = 0.3


def status(i: int, stream: str = "") -> StatusPayload:
    return StatusPayload(Header(stream, 0, float(i)), "a", "running", f"frames={i}")


def test_history_keeps_the_newest_within_count_and_byte_bounds():
    h = SentHistory(max_messages=3, max_bytes=10)
    for seq in range(5):
        h.add("t", "s", seq, b"ab", "x")
    assert [m.seq for m in h.between("t", "s", 0)] == [2, 3, 4]  # count bound
    h.add("t", "s", 5, b"0123456789", "x")  # 10 bytes: only it fits
    assert [m.seq for m in h.between("t", "s", 0)] == [5]
    h.add("t", "s", 6, b"x" * 50, "x")  # larger than the bound: the newest is kept anyway
    assert [m.seq for m in h.between("t", "s", 0)] == [6] and h.stream_bytes("t", "s") == 50
    h.add("t", "s", 6, b"yz", "x")  # a re-sent seq replaces its copy
    assert h.between("t", "s", 6, 6)[0].data == b"yz" and h.stream_bytes("t", "s") == 2
    assert h.between("t", "other", 0) == [] and h.between("t", "s", 7) == []
    h.add("t", "s", 7, b"a", "x")
    h.add("t", "s", 8, b"b", "x")
    assert [m.seq for m in h.between("t", "s", 7, 7)] == [7]
    h.add("t", "s", 0, b"c", "x")  # the stream restarted: its old seqs must not answer for the new ones
    assert [m.seq for m in h.between("t", "s", 0)] == [0] and h.stream_bytes("t", "s") == 1
    with pytest.raises(ValueError, match="history bounds"):
        SentHistory(max_messages=0)


@pytest.fixture
def pair():
    ns = f"test{uuid.uuid4().hex[:10]}"
    pa, pb = free_port(), free_port()
    a = ZenohTransport(ZenohConfig(process="a", namespace=ns, listen=[loopback_endpoint(pa)], history_messages=4))
    b = ZenohTransport(ZenohConfig(process="b", namespace=ns, listen=[loopback_endpoint(pb)],
                                   connect=[loopback_endpoint(pa)], recover_idle_s=TAIL_IDLE_S))
    assert a.wait_for_peer("b", RECV_TIMEOUT_S) and b.wait_for_peer("a", RECV_TIMEOUT_S)
    yield a, b
    b.close()
    a.close()


def lose(transport, seqs: set[int], monkeypatch) -> list[tuple]:
    """Make ``transport`` drop the messages with these seqs between history and zenoh; returns the dropped."""
    dropped = []
    put = transport._put
    count = iter(range(10**6))

    def lossy_put(topic, data, schema):
        if next(count) in seqs:
            dropped.append((topic, data, schema))
            return
        put(topic, data, schema)

    monkeypatch.setattr(transport, "_put", lossy_put)
    return dropped


@pytest.mark.parametrize("stream", ["", "cam/left;x=1&y?"])  # default (the topic) and one needing quoting
def test_a_lost_message_is_fetched_again_and_handed_out_in_order(pair, monkeypatch, caplog, stream):
    a, b = pair
    sub = b.subscribe("status")
    assert a.wait_for_subscribers("status", 1, RECV_TIMEOUT_S)
    dropped = lose(a, {3}, monkeypatch)
    with caplog.at_level(logging.WARNING):
        for i in range(7):
            a.publish("status", status(i, stream))
        got = [sub.recv(RECV_TIMEOUT_S).header.seq for _ in range(7)]
    assert len(dropped) == 1
    assert got == list(range(7))
    assert sub.recovered == 1 and sub.gaps == 0 and sub.tracker.missing == 0
    assert any("recovered 1 of 1 lost message(s)" in r.message for r in caplog.records)


def test_a_lost_last_message_is_fetched_after_the_stream_goes_quiet(pair, monkeypatch):
    a, b = pair
    sub = b.subscribe("status")
    assert a.wait_for_subscribers("status", 1, RECV_TIMEOUT_S)
    lose(a, {2}, monkeypatch)
    for i in range(3):
        a.publish("status", status(i))
    got = [sub.recv(RECV_TIMEOUT_S) for _ in range(3)]
    assert [m.header.seq if m else None for m in got] == [0, 1, 2]  # no later message reveals the gap
    assert sub.recovered == 1 and sub.gaps == 0


def test_the_late_original_of_a_recovered_message_is_dropped(pair, monkeypatch):
    a, b = pair
    sub = b.subscribe("status")
    assert a.wait_for_subscribers("status", 1, RECV_TIMEOUT_S)
    real_put = a._put
    dropped = lose(a, {1}, monkeypatch)
    for i in range(3):
        a.publish("status", status(i))
    assert [sub.recv(RECV_TIMEOUT_S).header.seq for _ in range(3)] == [0, 1, 2]
    real_put(*dropped[0])  # the "lost" message turns up after all
    a.publish("status", status(3))
    assert sub.recv(RECV_TIMEOUT_S).header.seq == 3
    assert sub.recv(TAIL_IDLE_S) is None
    assert sub.duplicates == 0 and sub.received == 4
    assert sub.recovered == 1 and sub.late_originals == 1


def test_a_message_evicted_from_the_history_stays_a_reported_gap(pair, monkeypatch, caplog):
    a, b = pair  # a keeps 4 messages per stream
    sub = b.subscribe("status")
    assert a.wait_for_subscribers("status", 1, RECV_TIMEOUT_S)
    lose(a, {1, 2, 3, 4, 5}, monkeypatch)
    with caplog.at_level(logging.ERROR):
        for i in range(7):
            a.publish("status", status(i))
        got = [sub.recv(RECV_TIMEOUT_S).header.seq for _ in range(5)]
    assert got == [0, 3, 4, 5, 6]  # 1 and 2 were evicted when 6 was sent
    assert sub.recovered == 3 and sub.gaps == 1 and sub.tracker.missing == 2
    assert any("recovered 3 of 5 lost message(s)" in r.message for r in caplog.records)
    assert any("jumped from seq 0 to 3" in r.message for r in caplog.records)


def test_recovery_while_the_queue_is_full_neither_stalls_nor_loses_the_link(monkeypatch):
    """The resend answer travels behind queued data on the same link: the subscription keeps draining while
    its query runs, so a consumer that starts late on a full queue still gets everything, in order."""
    import threading
    import time

    ns = f"test{uuid.uuid4().hex[:10]}"
    pa, pb = free_port(), free_port()
    # zenoh's own buffers let the sender run far ahead of an 8-message queue: a history above that (the
    # pipeline's credit window keeps real producers within 24 messages of their consumers)
    a = ZenohTransport(ZenohConfig(process="a", namespace=ns, listen=[loopback_endpoint(pa)], history_messages=1000))
    b = ZenohTransport(ZenohConfig(process="b", namespace=ns, listen=[loopback_endpoint(pb)],
                                   connect=[loopback_endpoint(pa)], queue_size=8))
    try:
        assert a.wait_for_peer("b", RECV_TIMEOUT_S)
        sub = b.subscribe("status")
        assert a.wait_for_subscribers("status", 1, RECV_TIMEOUT_S)
        lose(a, {3}, monkeypatch)
        n = 300
        sender = threading.Thread(target=lambda: [a.publish("status", status(i)) for i in range(n)])
        sender.start()
        time.sleep(1.0)  # the queue fills and zenoh's backpressure holds the sender
        got = [sub.recv(RECV_TIMEOUT_S) for _ in range(n)]
        sender.join(RECV_TIMEOUT_S)
        assert [m.header.seq if m else None for m in got] == list(range(n))
        assert sub.recovered == 1 and sub.gaps == 0 and b.peer_alive("a") and a.peer_alive("b")
    finally:
        b.close()
        a.close()


def test_a_slow_resend_answer_never_blocks_a_zero_timeout_recv(pair, monkeypatch):
    import time

    a, b = pair
    sub = b.subscribe("status")
    assert a.wait_for_subscribers("status", 1, RECV_TIMEOUT_S)
    answer = a._on_resend_query

    def slow_answer(topic, query):
        time.sleep(0.5)
        answer(topic, query)

    monkeypatch.setattr(a, "_on_resend_query", slow_answer)
    lose(a, {1}, monkeypatch)
    for i in range(3):
        a.publish("status", status(i))
    assert sub.recv(RECV_TIMEOUT_S).header.seq == 0
    longest, got = 0.0, []
    t_end = time.monotonic() + RECV_TIMEOUT_S
    while len(got) < 2 and time.monotonic() < t_end:  # how Lifecycle polls its status subscription
        t0 = time.monotonic()
        m = sub.recv(timeout=0)
        longest = max(longest, time.monotonic() - t0)
        if m is not None:
            got.append(m.header.seq)
        time.sleep(0.01)
    assert got == [1, 2] and longest < 0.1


def test_recv_state_machine_drains_during_a_query_and_counts_only_real_losses(monkeypatch):
    """The subscription's side alone, deterministic: an in-memory subscription with a fake resend query the
    test answers by hand."""
    import time

    from dvi_common.transport import InMemoryTransport
    from dvi_common.transport.base import Envelope

    t = InMemoryTransport()
    sub = t.subscribe("status")
    queries = []
    monkeypatch.setattr(sub, "recovers", True)
    monkeypatch.setattr(sub, "_query", lambda q: queries.append(q) or True)
    sub.recover_idle_s = 0.2

    def stamped(seq):
        return StatusPayload(Header("status", seq, 0.0), "a", "running", "")

    t.publish("status", status(0), seq=0)
    assert sub.recv(0).header.seq == 0
    t.publish("status", status(2), seq=2)  # 1 lost
    assert sub.recv(0) is None and len(queries) == 1 and (queries[0].first, queries[0].last) == (1, 1)
    t.publish("status", status(3), seq=3)
    t.publish("status", status(4), seq=4)
    assert sub.recv(0) is None and sub.pending() == 0  # drained while the query runs, nothing handed out early
    queries[0].replies.append(Envelope(None, payload=stamped(1)))
    queries[0].done.set()
    assert [sub.recv(0).header.seq for _ in range(4)] == [1, 2, 3, 4]
    assert sub.recovered == 1 and sub.gaps == 0 and sub.received == 5

    t0 = time.monotonic()
    while len(queries) < 2 and time.monotonic() - t0 < RECV_TIMEOUT_S:  # quiet: a tail query goes out
        assert sub.recv(0.05) is None
    assert (queries[1].first, queries[1].last) == (5, None) and time.monotonic() - t0 >= sub.recover_idle_s
    t.publish("status", status(5), seq=5)  # arrives while the tail query runs ...
    assert sub.recv(0) is None
    queries[1].replies.append(Envelope(None, payload=stamped(5)))  # ... and is in its answer too
    queries[1].done.set()
    assert sub.recv(0).header.seq == 5 and sub.recv(0) is None
    assert sub.recovered == 1 and sub.duplicates == 0 and sub.received == 6  # not counted as lost


def test_quiet_counts_only_while_the_caller_keeps_looking(monkeypatch):
    """A consumer busy for longer than the idle time between two polls (a long solve) has not watched its
    queue: its first poll after the work must not ask for 'lost' messages that are merely late."""
    import time

    from dvi_common.transport import InMemoryTransport
    from dvi_common.transport.recovery import OBSERVATION_GAP_S

    t = InMemoryTransport()
    sub = t.subscribe("status")
    queries = []
    monkeypatch.setattr(sub, "recovers", True)
    monkeypatch.setattr(sub, "_query", lambda q: queries.append(q) or True)
    sub.recover_idle_s = 0.2
    t.publish("status", status(0))
    assert sub.recv(0).header.seq == 0 and sub.recv(0) is None  # queue seen empty
    time.sleep(max(3 * sub.recover_idle_s, 2 * OBSERVATION_GAP_S))  # away, busy elsewhere
    assert sub.recv(0) is None and not queries
    t0 = time.monotonic()
    while not queries and time.monotonic() - t0 < RECV_TIMEOUT_S:  # now looking: quiet for real
        sub.recv(0.02)
    assert queries and time.monotonic() - t0 >= sub.recover_idle_s
