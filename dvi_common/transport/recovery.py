"""Subscriber-side bookkeeping of lost-message recovery (the publisher side is :mod:`.history`).

A subscription that sees a jump in a stream's sequence numbers, or whose streams have been quiet for a
while, sends one resend query at a time and keeps receiving while it runs: replies travel behind the data
on the same link, so a consumer that stopped draining its queue would keep them from ever arriving.
"""

from __future__ import annotations

import threading
from dataclasses import dataclass, field
from typing import Any

RECOVER_TIMEOUT_S = 1.0  # a resend query's answer; well under the link lease (3 s), never blocks recv
QUERY_POLL_S = 0.005  # how often recv looks at a running query
TAIL_BACKOFF_MAX_S = 16.0  # a stream asked in vain is asked again after 2x the wait, up to this
RECOVERED_KEPT = 1024  # recovered seqs remembered per stream, so that their late originals are dropped
# A consumer away longer than this between recv calls was not watching its queue: the quiet period starts
# again. (A process busy in a long solve that holds the GIL also keeps zenoh's thread from queueing what has
# already arrived, so "empty for 2 s" must be 2 s of looking, not 2 s since the last look.)
OBSERVATION_GAP_S = 0.5


@dataclass
class PendingQuery:
    """One resend query in flight: ``stream``'s seqs ``first..last`` (``last`` None: everything after).

    ``trigger`` is the message whose seq revealed the gap (None for a query of a quiet stream); it is
    handed out after what the query recovers. ``replies`` and ``done`` are filled from a zenoh thread.
    """

    stream: str
    first: int
    last: int | None
    trigger: Any
    deadline: float
    replies: list = field(default_factory=list)
    done: threading.Event = field(default_factory=threading.Event)

    def wanted(self, seq: int) -> bool:
        return seq >= self.first and (self.last is None or seq <= self.last)


class RecoveredKeys:
    """Seqs recovered per stream (the most recent RECOVERED_KEPT), forgotten when the stream restarts."""

    def __init__(self, kept: int = RECOVERED_KEPT):
        self.kept = kept
        self._seqs: dict[str, set[int]] = {}

    def add(self, stream: str, seq: int) -> None:
        seqs = self._seqs.setdefault(stream, set())
        seqs.add(seq)
        if len(seqs) > self.kept:
            seqs.discard(min(seqs))

    def holds(self, stream: str, seq: int) -> bool:
        return seq in self._seqs.get(stream, ())

    def forget(self, stream: str) -> None:
        self._seqs.pop(stream, None)
