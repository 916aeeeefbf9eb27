"""What a publisher keeps of its recent messages, so that a subscriber that lost some can fetch them again.

TCP and zenoh's reliable channel should never lose a message, but a reliable transport is only as good as
the links under it: a link that is closed and reopened (a lease expiring under load, a concurrent reconnect)
loses what was in flight. Each stream's last messages are therefore kept, bounded by count and by bytes,
and answered on request (:mod:`.zenoh_transport`'s resend queryable). A message evicted before it was
asked for stays lost, and the subscriber reports the gap as before.
"""

from __future__ import annotations

import threading
from collections import OrderedDict
from dataclasses import dataclass

HISTORY_MESSAGES = 64  # per stream: above the pipeline's credit window (24) plus a subscription queue's worth
HISTORY_BYTES = 64 * 1024 * 1024  # per stream (a few learned factor packets); the newest is kept even when larger


@dataclass(frozen=True)
class SentMessage:
    """One published message as it went on the wire: its seq, encoded bytes and schema name."""

    seq: int
    data: bytes
    schema: str


class SentHistory:
    """The last messages of each (topic, stream id), bounded per stream by count and total bytes. Thread-safe."""

    def __init__(self, max_messages: int = HISTORY_MESSAGES, max_bytes: int = HISTORY_BYTES):
        if max_messages < 1 or max_bytes < 1:
            raise ValueError(f"history bounds must be >= 1 (got {max_messages} messages, {max_bytes} bytes)")
        self.max_messages = max_messages
        self.max_bytes = max_bytes
        self._streams: dict[tuple[str, str], OrderedDict[int, SentMessage]] = {}
        self._bytes: dict[tuple[str, str], int] = {}
        self._lock = threading.Lock()

    def add(self, topic: str, stream_id: str, seq: int, data: bytes, schema: str) -> None:
        """Remember one sent message, evicting the oldest of its stream beyond the bounds. A seq not above the
        newest kept one starts the stream's history afresh (a restart at 0, a replay rewinding)."""
        key = (topic, stream_id)
        with self._lock:
            msgs = self._streams.setdefault(key, OrderedDict())
            if msgs and seq <= next(reversed(msgs)):
                msgs.clear()  # the stream restarted (or rewound): older copies must not answer for its new seqs
                self._bytes[key] = 0
            size = self._bytes.get(key, 0)
            msgs[seq] = SentMessage(seq, data, schema)
            size += len(data)
            while len(msgs) > 1 and (len(msgs) > self.max_messages or size > self.max_bytes):
                _, dropped = msgs.popitem(last=False)
                size -= len(dropped.data)
            self._bytes[key] = size

    def between(self, topic: str, stream_id: str, first: int, last: int | None = None) -> list[SentMessage]:
        """The kept messages of a stream with ``first <= seq <= last`` (``last`` None: no upper end), by seq."""
        with self._lock:
            msgs = self._streams.get((topic, stream_id))
            if not msgs:
                return []
            found = [m for s, m in msgs.items() if s >= first and (last is None or s <= last)]
        return sorted(found, key=lambda m: m.seq)

    def stream_bytes(self, topic: str, stream_id: str) -> int:
        """Bytes held for one stream."""
        with self._lock:
            return self._bytes.get((topic, stream_id), 0)
