"""The transport interface shared by the in-memory and the zenoh implementation.

A :class:`Transport` publishes payload dataclasses on named topics and hands out
:class:`Subscription`\\ s with a bounded queue. Nothing is dropped silently: a full queue blocks the
publisher (zenoh: reliable + congestion control BLOCK). The transport stamps a per-stream sequence
number on every published message; each subscription checks them (:class:`SequenceTracker`) and
rejects malformed messages with a logged error and a count, never an exception in ``recv``.
"""

from __future__ import annotations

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
        tracker: the SequenceTracker (``gaps``, ``duplicates`` are shortcuts to it).
    """

    def __init__(self, topic: str, kind: codec.MessageKind, max_message_bytes: int | None):
        self.topic = topic
        self.kind = kind
        self.max_message_bytes = max_message_bytes
        self.received = 0
        self.rejected = 0
        self.tracker = SequenceTracker(f"subscription {topic!r}")
        self.closed = False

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

    def recv(self, timeout: float | None) -> Any | None:
        """Next valid payload, or None if none arrived within ``timeout`` s (None: wait until closed).

        Malformed messages are logged, counted in ``rejected`` and skipped within the same timeout.
        """
        deadline = None if timeout is None else time.monotonic() + max(0.0, timeout)
        while not self.closed:
            remaining = None if deadline is None else max(0.0, deadline - time.monotonic())
            envelope = self._get(remaining)
            if envelope is None:
                return None
            payload = self._accept(envelope)
            if payload is not None:
                return payload
            if deadline is not None and time.monotonic() >= deadline:
                return None
        return None

    def _accept(self, envelope: Envelope) -> Any | None:
        """Decode and sequence-check one envelope; None (logged, counted) if it is rejected."""
        try:
            if envelope.schema is not None and envelope.schema != self.kind.name:
                raise MalformedMessage(f"carries {envelope.schema[:60]!r}", self.kind.name)
            if envelope.data is not None:
                payload = codec.decode(self.kind, envelope.data, self.max_message_bytes)
            elif isinstance(envelope.payload, self.kind.payload_type):
                payload = envelope.payload
            else:
                raise MalformedMessage(f"got a {type(envelope.payload).__name__}", self.kind.name)
        except MalformedMessage as e:
            self.rejected += 1
            if self.rejected <= LOG_FIRST_REJECTIONS or self.rejected % LOG_EVERY_REJECTION == 0:
                logger.error("topic %r: rejected message #%d: %s", self.topic, self.rejected, e)
            return None
        self.tracker.observe(payload.header.stream_id, payload.header.seq)
        self.received += 1
        return payload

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
