"""Per-stream sequence numbers: assigned on publish, checked on receive."""

from __future__ import annotations

import logging
import threading
from dataclasses import dataclass

logger = logging.getLogger(__name__)


class SequenceCounter:
    """Next sequence number per (topic, stream_id), thread-safe. Streams start at 0."""

    def __init__(self) -> None:
        self._next: dict[tuple[str, str], int] = {}
        self._lock = threading.Lock()

    def take(self, topic: str, stream_id: str, seq: int | None = None) -> int:
        """Return the seq to stamp on the next message; an explicit ``seq`` also moves the counter."""
        with self._lock:
            key = (topic, stream_id)
            if seq is None:
                seq = self._next.get(key, 0)
            self._next[key] = seq + 1
            return seq


@dataclass
class StreamState:
    """What the tracker knows of one stream: ``last`` seq seen and messages received."""

    last: int
    received: int = 1


class SequenceTracker:
    """Checks the seq of each received message against the previous one of the same stream id.

    A jump forward is a gap (an error: a reliable transport lost messages, or the sender skipped);
    a repeat or step back is a duplicate (two publishers sharing a stream id, or a replay). Seq 0
    after a higher seq is a publisher restart. Messages are delivered either way: the tracker only
    counts and logs, so the caller decides what a gap means.

    Attributes:
        gaps: number of jumps; missing: messages skipped by them in total.
        duplicates: messages whose seq was not above the previous one; restarts: seq back to 0.
        late_joins: streams whose first message seen had seq > 0 (subscribed after the start).
    """

    def __init__(self, name: str):
        self.name = name
        self.streams: dict[str, StreamState] = {}
        self.gaps = 0
        self.missing = 0
        self.duplicates = 0
        self.restarts = 0
        self.late_joins = 0

    def observe(self, stream_id: str, seq: int) -> str:
        """Record one message; returns 'first', 'ok', 'gap', 'duplicate' or 'restart'."""
        state = self.streams.get(stream_id)
        if state is None:
            self.streams[stream_id] = StreamState(last=seq)
            if seq > 0:
                self.late_joins += 1
                logger.warning("%s: stream %r first seen at seq %d (joined late?)", self.name, stream_id, seq)
            return "first"
        state.received += 1
        last, state.last = state.last, seq
        if seq == last + 1:
            return "ok"
        if seq > last + 1:
            self.gaps += 1
            self.missing += seq - last - 1
            logger.error(
                "%s: stream %r jumped from seq %d to %d: %d message(s) missing",
                self.name, stream_id, last, seq, seq - last - 1,
            )
            return "gap"
        if seq == 0:
            self.restarts += 1
            logger.warning("%s: stream %r restarted at seq 0 (was %d)", self.name, stream_id, last)
            return "restart"
        self.duplicates += 1
        state.last = last  # keep the high-water mark: a stale repeat must not hide a later gap
        logger.warning("%s: stream %r repeated seq %d after %d", self.name, stream_id, seq, last)
        return "duplicate"
