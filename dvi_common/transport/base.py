"""The transport interface shared by the in-memory and the zenoh implementation.

A :class:`Transport` publishes payload dataclasses on named topics and hands out
:class:`Subscription`\\ s with a bounded queue. Nothing is dropped silently: a full queue blocks the
publisher (zenoh: reliable + congestion control BLOCK). The transport stamps a per-stream sequence
number on every published message; each subscription checks them (:class:`SequenceTracker`) and
rejects malformed messages with a logged error and a count, never an exception in ``recv``. Where the
transport can (zenoh: the publisher's bounded history, see :mod:`.history`), a subscription that sees a gap
fetches the missing messages again before handing out the next one.
"""

from __future__ import annotations

import collections
import dataclasses
import logging
import queue
import re
import time
from abc import ABC, abstractmethod
from dataclasses import dataclass
from typing import Any

from dvi_common.payloads import (
    CameraFramePayload,
    DenseFactorPacketPayload,
    ImuBatchPayload,
    StatePayload,
    StatusPayload,
    TrackedFeaturesPayload,
)

from . import codec
from .errors import MalformedMessage, TransportError
from .recovery import (
    OBSERVATION_GAP_S,
    QUERY_POLL_S,
    RECOVER_TIMEOUT_S,
    TAIL_BACKOFF_MAX_S,
    PendingQuery,
    RecoveredKeys,
)
from .sequence import SequenceCounter, SequenceTracker

logger = logging.getLogger(__name__)

DEFAULT_QUEUE_SIZE = 64          # per subscription; ~6 MB of 100 KB frames
DEFAULT_WAIT_TIMEOUT_S = 10.0
LOG_FIRST_REJECTIONS = 10        # then every LOG_EVERY_REJECTION-th, so a flood of garbage cannot flood logs
LOG_EVERY_REJECTION = 1000
POLL_S = 0.05                    # how often blocked queue operations re-check whether they were closed

# Conventional topics of the pipeline and what they carry; subscribe() looks the type up here when
# none is given. Other topics are fine but need an explicit payload type.
TOPIC_FRAMES = "frames"
TOPIC_IMU = "imu"
TOPIC_FEATURES = "features"
TOPIC_FACTORS = "factors"
TOPIC_STATE = "state"
TOPIC_STATUS = "status"
TOPIC_TYPES: dict[str, type] = {
    TOPIC_FRAMES: CameraFramePayload,
    TOPIC_IMU: ImuBatchPayload,
    TOPIC_FEATURES: TrackedFeaturesPayload,
    TOPIC_FACTORS: DenseFactorPacketPayload,
    TOPIC_STATE: StatePayload,
    TOPIC_STATUS: StatusPayload,
}

# One or more '/'-separated chunks of [A-Za-z0-9_.-]: no zenoh wildcards (*, **, $*), no '@', '?', '#'.
_TOPIC_RE = re.compile(r"[A-Za-z0-9_.\-]+(/[A-Za-z0-9_.\-]+)*")


def check_topic(topic: str) -> str:
    """Return ``topic`` if it is a valid topic name ('imu', 'cam/left'), else raise ValueError."""
    if not isinstance(topic, str) or not _TOPIC_RE.fullmatch(topic):
        raise ValueError(f"invalid topic {topic!r}: use '/'-separated chunks of letters, digits, '_', '.', '-'")
    return topic


def resolve_payload_type(topic: str, payload_type: type | str | None) -> codec.MessageKind:
    """The MessageKind a subscription on ``topic`` expects (explicit, else from TOPIC_TYPES)."""
    if payload_type is None:
        payload_type = TOPIC_TYPES.get(topic)
        if payload_type is None:
            raise ValueError(f"topic {topic!r} is not in TOPIC_TYPES: pass payload_type to subscribe()")
    return codec.kind_of(payload_type)


@dataclass
class Envelope:
    """What travels through a subscription queue: encoded bytes, or the payload object itself.

    ``schema`` is the sender's message type name (``dvi.State``) when known, ``None`` otherwise.
    """

    schema: str | None
    data: bytes | None = None
    payload: Any = None


class Subscription(ABC):
    """Receiving end of one topic. Use ``recv(timeout)`` in a loop; close when done.

    Attributes:
        topic: the topic; kind: the expected MessageKind.
        received: payloads handed out; rejected: malformed / wrong-type messages dropped with an error.
        recovered: messages fetched again from their publisher; late_originals: originals of recovered
        messages that turned up afterwards (dropped; a repeated copy counts again), so those messages were
        late, not lost.
        tracker: the SequenceTracker (``gaps``, ``duplicates`` are shortcuts to it).
    """

    def __init__(self, topic: str, kind: codec.MessageKind, max_message_bytes: int | None):
        self.topic = topic
        self.kind = kind
        self.max_message_bytes = max_message_bytes
        self.received = 0
        self.rejected = 0
        self.recovered = 0
        self.late_originals = 0
        self.tracker = SequenceTracker(f"subscription {topic!r}")
        self.closed = False
        self.recover_idle_s: float | None = None  # ask quiet streams for later messages after this long
        self._ready: collections.deque = collections.deque()  # checked payloads, next to hand out
        self._backlog: collections.deque = collections.deque()  # decoded, arrived while a query ran
        self._pending: PendingQuery | None = None
        self._recovered_keys = RecoveredKeys()
        self._empty_since: float | None = None  # when the queue was first seen empty (reset by an arrival)
        self._last_exit = float("-inf")  # when recv last returned
        self._tail_next: dict[str, float] = {}  # stream -> earliest time of its next quiet-stream query
        self._tail_wait: dict[str, float] = {}  # stream -> current wait between quiet-stream queries

    @property
    def gaps(self) -> int:
        """Number of sequence jumps seen so far."""
        return self.tracker.gaps

    @property
    def duplicates(self) -> int:
        """Number of repeated / stale sequence numbers seen so far."""
        return self.tracker.duplicates

    @abstractmethod
    def _get(self, timeout: float | None) -> Envelope | None:
        """Next envelope from the queue, or None after ``timeout`` s (None: wait until closed)."""

    @abstractmethod
    def close(self) -> None:
        """Stop receiving; pending messages are discarded. Idempotent."""

    def _get_from(self, q: queue.Queue, timeout: float | None) -> Envelope | None:
        """Helper for ``_get``: ``q.get`` that gives up after ``timeout`` or once the subscription closes."""
        deadline = None if timeout is None else time.monotonic() + timeout
        while not self.closed:
            wait = POLL_S if deadline is None else min(POLL_S, deadline - time.monotonic())
            try:
                return q.get(timeout=max(0.0, wait))
            except queue.Empty:
                if deadline is not None and time.monotonic() >= deadline:
                    return None
        return None

    recovers = False  # whether _query can ask a publisher for messages again (the zenoh transport)

    def _query(self, query: PendingQuery) -> bool:
        """Start a resend query without waiting: append the envelopes that come back to ``query.replies`` and
        set ``query.done`` when it is over. False where the transport cannot (it never loses messages)."""
        return False

    def recv(self, timeout: float | None) -> Any | None:
        """Next valid payload, or None if none arrived within ``timeout`` s (None: wait until closed).

        Malformed messages are logged, counted in ``rejected`` and skipped within the same timeout. Where the
        transport can recover lost messages (``recovers``), a jump in a stream's sequence numbers sends a
        resend query for the missing ones, and a stream quiet for ``recover_idle_s`` (when set) is asked for
        anything after its last message (a lost last message shows no jump). Queries never block: messages
        that arrive meanwhile wait, and everything is handed out in sequence order once the query is over
        (at most RECOVER_TIMEOUT_S). The late original of a recovered message is dropped. The quiet period
        counts only while the caller keeps looking (recv calls at most OBSERVATION_GAP_S apart).
        """
        if time.monotonic() - self._last_exit > OBSERVATION_GAP_S:
            self._empty_since = None  # the caller was away: the queue was not watched meanwhile
        try:
            return self._recv(timeout)
        finally:
            self._last_exit = time.monotonic()

    def _recv(self, timeout: float | None) -> Any | None:
        deadline = None if timeout is None else time.monotonic() + max(0.0, timeout)
        tail = self.recovers and self.recover_idle_s is not None
        while not self.closed:
            if self._ready:
                self.received += 1
                return self._ready.popleft()
            now = time.monotonic()
            if self._pending is not None:
                if self._pending.done.is_set() or now >= self._pending.deadline:
                    self._finish_query()
                    continue
            elif self._backlog:
                self._admit(self._backlog.popleft())
                continue
            if self._pending is not None and self._drain_into_backlog():
                continue  # everything queued moved on: the query's answer is behind it on the link
            remaining = None if deadline is None else max(0.0, deadline - now)
            wait = remaining
            cap = QUERY_POLL_S if self._pending is not None else self.recover_idle_s if tail else None
            if cap is not None:
                wait = cap if remaining is None else min(cap, remaining)
            envelope = self._get(wait)
            if envelope is None:
                if self._empty_since is None:
                    self._empty_since = now  # empty since before this wait
                if tail and self._pending is None:
                    self._maybe_query_tail()
                if cap is None or (deadline is not None and time.monotonic() >= deadline):
                    return None  # without a cap, _get waited the whole timeout
                continue
            self._empty_since = None
            payload = self._decode(envelope)
            if payload is not None:
                if self._pending is not None:
                    self._backlog.append(payload)  # drained anyway: the query's answer is behind it on the link
                else:
                    self._admit(payload)
            if not self._ready and deadline is not None and time.monotonic() >= deadline:
                return None
        return None

    def _drain_into_backlog(self) -> bool:
        """Move whatever is queued into the backlog without waiting; True if anything was."""
        moved = False
        while (envelope := self._get(0.0)) is not None:
            moved = True
            self._empty_since = None
            payload = self._decode(envelope)
            if payload is not None:
                self._backlog.append(payload)
        return moved

    def _decode(self, envelope: Envelope) -> Any | None:
        """The payload of one envelope; None (logged, counted in ``rejected``) if it is malformed."""
        try:
            if envelope.schema is not None and envelope.schema != self.kind.name:
                raise MalformedMessage(f"carries {envelope.schema[:60]!r}", self.kind.name)
            if envelope.data is not None:
                return codec.decode(self.kind, envelope.data, self.max_message_bytes)
            if isinstance(envelope.payload, self.kind.payload_type):
                return envelope.payload
            raise MalformedMessage(f"got a {type(envelope.payload).__name__}", self.kind.name)
        except MalformedMessage as e:
            self.rejected += 1
            if self.rejected <= LOG_FIRST_REJECTIONS or self.rejected % LOG_EVERY_REJECTION == 0:
                logger.error("topic %r: rejected message #%d: %s", self.topic, self.rejected, e)
            return None

    def _deliver(self, payload: Any) -> None:
        stream = payload.header.stream_id
        if self.tracker.observe(stream, payload.header.seq) == "restart":
            self._recovered_keys.forget(stream)
        self._tail_next.pop(stream, None)
        self._tail_wait.pop(stream, None)
        self._ready.append(payload)

    def _admit(self, payload: Any) -> None:
        """Sequence-check one payload: queue it, drop it (late original), or hold it behind a resend query."""
        stream, seq = payload.header.stream_id, payload.header.seq
        if self._recovered_keys.holds(stream, seq):
            self.late_originals += 1
            logger.info("topic %r: the original of recovered message %s/%d arrived after all (late, not lost); "
                        "dropped", self.topic, stream, seq)
            return
        state = self.tracker.streams.get(stream)
        if self.recovers and state is not None and seq > state.last + 1 and \
                self._start_query(stream, state.last + 1, seq - 1, trigger=payload):
            return
        self._deliver(payload)

    def _start_query(self, stream: str, first: int, last: int | None, trigger: Any) -> bool:
        query = PendingQuery(stream, first, last, trigger, time.monotonic() + RECOVER_TIMEOUT_S)
        if not self._query(query):
            return False
        self._pending = query
        return True

    def _finish_query(self) -> None:
        """Queue what the query recovered, in order, then the message that revealed the gap."""
        query, self._pending = self._pending, None
        self._empty_since = None  # the next quiet-stream query waits a full idle period again
        arrived = {p.header.seq for p in self._backlog if p.header.stream_id == query.stream}  # not lost after all
        found: dict[int, Any] = {}
        for envelope in list(query.replies):
            payload = self._decode(envelope)
            seq = None if payload is None else payload.header.seq
            if payload is not None and payload.header.stream_id == query.stream and query.wanted(seq) \
                    and seq not in arrived:
                found[seq] = payload
        if query.last is not None:
            asked = query.last - query.first + 1
            logger.log(logging.WARNING if len(found) == asked else logging.ERROR,
                       "topic %r: stream %r: recovered %d of %d lost message(s) (seq %d-%d) from the publisher",
                       self.topic, query.stream, len(found), asked, query.first, query.last)
        elif found:
            logger.warning("topic %r: stream %r: recovered %d lost message(s) after seq %d from the publisher",
                           self.topic, query.stream, len(found), query.first - 1)
        for seq in sorted(found):
            self._recovered_keys.add(query.stream, seq)
            self.recovered += 1
            self._deliver(found[seq])
        if query.trigger is not None:
            self._deliver(query.trigger)  # a part not recovered stays a gap, logged by the tracker
        elif not found:  # asked in vain: ask this stream less often until it sends again
            idle = self.recover_idle_s or 0.0
            wait = max(idle, min(2.0 * self._tail_wait.get(query.stream, idle), TAIL_BACKOFF_MAX_S))
            self._tail_wait[query.stream] = wait
            self._tail_next[query.stream] = time.monotonic() + wait

    def _maybe_query_tail(self) -> None:
        """Once the queue has been empty for ``recover_idle_s``, ask a known stream for later messages."""
        now = time.monotonic()
        if self._empty_since is None or now - self._empty_since < self.recover_idle_s:
            return
        for stream, state in self.tracker.streams.items():
            if now >= self._tail_next.get(stream, 0.0):
                self._tail_next[stream] = now + self.recover_idle_s
                self._start_query(stream, state.last + 1, None, trigger=None)
                return

    def __enter__(self) -> Subscription:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class Transport(ABC):
    """Publish / subscribe of payload dataclasses on topics.

    Attributes:
        max_message_bytes: limit for encoded messages, both when sending and when receiving.
        queue_size: default bound of each subscription's queue.
    """

    def __init__(self, max_message_bytes: int | None, queue_size: int):
        if queue_size < 1:
            raise ValueError(f"queue_size must be >= 1, got {queue_size}")
        self.max_message_bytes = max_message_bytes
        self.queue_size = queue_size
        self._seq = SequenceCounter()
        self.closed = False

    def _stamp(self, topic: str, payload: Any, seq: int | None) -> Any:
        """Copy of ``payload`` (shallow) with the stream's next seq (or ``seq``) in its header.

        An empty ``stream_id`` becomes the topic name. The caller's object is not modified.
        """
        check_topic(topic)
        if self.closed:
            raise TransportError("transport is closed")
        codec.kind_of(type(payload))  # a clear TypeError for non-payloads before anything is sent
        header = payload.header
        stream_id = header.stream_id or topic
        seq = self._seq.take(topic, stream_id, seq)
        return dataclasses.replace(payload, header=dataclasses.replace(header, stream_id=stream_id, seq=seq))

    @abstractmethod
    def publish(self, topic: str, payload: Any, *, seq: int | None = None) -> int:
        """Send ``payload`` to every subscription of ``topic``; returns the seq it was stamped with.

        ``seq`` overrides the automatic per-stream numbering (replays, tests). Blocks while a
        subscriber queue is full. Raises InvalidPayload for payloads that cannot be encoded.
        """

    @abstractmethod
    def subscribe(self, topic: str, payload_type: type | str | None = None, *,
                  queue_size: int | None = None) -> Subscription:
        """Subscription to ``topic``; ``payload_type`` defaults to TOPIC_TYPES[topic]."""

    @abstractmethod
    def wait_for_subscribers(self, topic: str, count: int = 1, timeout: float = DEFAULT_WAIT_TIMEOUT_S) -> bool:
        """Wait until ``topic`` has at least ``count`` subscriptions; False after ``timeout`` s."""

    @abstractmethod
    def close(self) -> None:
        """Close every subscription and release resources. Idempotent."""

    def __enter__(self) -> Transport:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
