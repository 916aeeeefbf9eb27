"""In-process transport: deterministic, for tests, training and single-process pipelines."""

from __future__ import annotations

import collections
import queue
import threading
import time
from typing import Any

from . import codec
from .base import (
    DEFAULT_QUEUE_SIZE,
    DEFAULT_WAIT_TIMEOUT_S,
    POLL_S,
    Envelope,
    Subscription,
    Transport,
    check_topic,
    resolve_payload_type,
)
from .errors import QueueFull, TransportError


class _MemorySubscription(Subscription):
    """Bounded FIFO. Threaded: a full queue blocks the publisher. Sequential: it raises QueueFull."""

    def __init__(self, owner: InMemoryTransport, topic: str, kind: codec.MessageKind, queue_size: int):
        super().__init__(topic, kind, owner.max_message_bytes)
        self._owner = owner
        self._size = queue_size
        self._deque: collections.deque[Envelope] = collections.deque()
        self._queue: queue.Queue[Envelope] = queue.Queue(maxsize=queue_size)

    def _put(self, envelope: Envelope, timeout: float | None) -> None:
        if self._owner.sequential:
            if len(self._deque) >= self._size:
                # One thread cannot drain while it publishes: blocking would deadlock, dropping is silent.
                raise QueueFull(f"topic {self.topic!r}: subscriber queue full ({self._size}); recv() first")
            self._deque.append(envelope)
            return
        deadline = None if timeout is None else time.monotonic() + timeout
        while not self.closed:
            wait = POLL_S if deadline is None else min(POLL_S, deadline - time.monotonic())
            if wait <= 0:
                raise QueueFull(f"topic {self.topic!r}: subscriber queue stayed full for {timeout} s")
            try:
                self._queue.put(envelope, timeout=wait)
                return
            except queue.Full:
                continue

    def _get(self, timeout: float | None) -> Envelope | None:
        if self._owner.sequential:  # nothing else can publish meanwhile: never wait
            return self._deque.popleft() if self._deque else None
        return self._get_from(self._queue, timeout)

    def pending(self) -> int:
        """Messages waiting in the queue."""
        return len(self._deque) if self._owner.sequential else self._queue.qsize()

    def close(self) -> None:
        if not self.closed:
            self.closed = True
            self._owner._remove(self)


class InMemoryTransport(Transport):
    """Transport within one process, same interface as the zenoh one.

    Args:
        use_codec: pass every message through encode/decode (bytes on the queue), so tests exercise
            the wire format and the size limits; otherwise the (shallow-copied) objects pass through.
        sequential: single-thread mode for reproducible pipelines: ``recv`` never waits, and publishing
            into a full queue raises QueueFull instead of blocking (which would deadlock one thread).
        queue_size: default bound per subscription.
        publish_timeout: threaded mode: raise QueueFull after blocking this long (None: block until
            there is room or the subscription closes).
        max_message_bytes: encoded size limit (use_codec only).
    """

    def __init__(self, *, use_codec: bool = False, sequential: bool = False,
                 queue_size: int = DEFAULT_QUEUE_SIZE, publish_timeout: float | None = None,
                 max_message_bytes: int | None = codec.DEFAULT_MAX_MESSAGE_BYTES):
        super().__init__(max_message_bytes, queue_size)
        self.use_codec = use_codec
        self.sequential = sequential
        self.publish_timeout = publish_timeout
        self._subs: dict[str, list[_MemorySubscription]] = {}
        self._cond = threading.Condition()

    def publish(self, topic: str, payload: Any, *, seq: int | None = None) -> int:
        """See :meth:`Transport.publish`. Subscribers receive in publish order."""
        stamped = self._stamp(topic, payload, seq)
        kind = codec.kind_of(type(stamped))
        if self.use_codec:
            envelope = Envelope(kind.name, data=codec.encode(stamped, self.max_message_bytes))
        else:
            codec.validate(stamped)  # same checks as the wire path, so bugs surface in tests too
            envelope = Envelope(kind.name, payload=stamped)
        self._deliver(topic, envelope)
        return stamped.header.seq

    def publish_bytes(self, topic: str, data: bytes, schema: str | None = None) -> None:
        """Put raw bytes on ``topic`` as they are (replaying a recording; tests of bad input)."""
        check_topic(topic)
        self._deliver(topic, Envelope(schema, data=bytes(data)))

    def _deliver(self, topic: str, envelope: Envelope) -> None:
        if self.closed:
            raise TransportError("transport is closed")
        with self._cond:
            targets = list(self._subs.get(topic, ()))
        for sub in targets:
            sub._put(envelope, self.publish_timeout)

    def subscribe(self, topic: str, payload_type: type | str | None = None, *,
                  queue_size: int | None = None) -> Subscription:
        """See :meth:`Transport.subscribe`."""
        check_topic(topic)
        if self.closed:
            raise TransportError("transport is closed")
        kind = resolve_payload_type(topic, payload_type)
        sub = _MemorySubscription(self, topic, kind, queue_size or self.queue_size)
        with self._cond:
            self._subs.setdefault(topic, []).append(sub)
            self._cond.notify_all()
        return sub

    def _remove(self, sub: _MemorySubscription) -> None:
        with self._cond:
            subs = self._subs.get(sub.topic, [])
            if sub in subs:
                subs.remove(sub)
            self._cond.notify_all()

    def subscriber_count(self, topic: str) -> int:
        """Open subscriptions on ``topic``."""
        with self._cond:
            return len(self._subs.get(topic, ()))

    def wait_for_subscribers(self, topic: str, count: int = 1, timeout: float = DEFAULT_WAIT_TIMEOUT_S) -> bool:
        """See :meth:`Transport.wait_for_subscribers` (sequential mode: checks once, never waits)."""
        check_topic(topic)
        with self._cond:
            if self.sequential:
                return len(self._subs.get(topic, ())) >= count
            return self._cond.wait_for(lambda: len(self._subs.get(topic, ())) >= count, timeout=timeout)

    def close(self) -> None:
        """Close all subscriptions. Idempotent."""
        self.closed = True
        with self._cond:
            subs = [s for lst in self._subs.values() for s in lst]
        for sub in subs:
            sub.close()
