"""Start / finish / failure handling shared by the pipeline processes.

Each process announces ``finished`` with the number of messages it produced (``frames=N``); the next
process finishes once it has handled N of them, so a status overtaking data on another topic cannot end
a run early. An upstream ``error`` status, an upstream process that dies (zenoh liveliness) before
finishing, or no input for ``idle_timeout_s`` ends the process with a clear error instead of a hang.
"""

from __future__ import annotations

import logging
import re
import time

from ..payloads import Header, StatusPayload
from ..transport.base import TOPIC_STATUS

log = logging.getLogger(__name__)

FINISHED = "finished"
ERROR = "error"
DEFAULT_POLL_S = 0.05
_COUNT_RE = re.compile(r"frames=(\d+)")


def status_message(count: int, detail: str = "") -> str:
    return f"frames={count}" + (f"; {detail}" if detail else "")


def finished_count(msg: StatusPayload) -> int | None:
    """The ``frames=N`` count of a status message, or None."""
    m = _COUNT_RE.search(msg.message)
    return int(m.group(1)) if m else None


class UpstreamFailure(RuntimeError):
    """The process feeding this one failed, died, or went silent."""


class Lifecycle:
    """Tracks the upstream process of one pipeline stage and announces this stage's own status."""

    def __init__(self, transport, process: str, upstream: str, idle_timeout_s: float = 60.0,
                 poll_s: float = DEFAULT_POLL_S):
        self.transport = transport
        self.process = process
        self.upstream = upstream
        self.idle_timeout_s = idle_timeout_s
        self.poll_s = poll_s
        self.upstream_total: int | None = None
        self._lost = False
        self._status = transport.subscribe(TOPIC_STATUS)
        self._last_input = time.monotonic()
        if hasattr(transport, "watch_peer"):
            transport.watch_peer(upstream, self._on_lost)

    def _on_lost(self, name: str) -> None:
        self._lost = True

    def _poll(self) -> None:
        while True:
            msg = self._status.recv(timeout=0)
            if msg is None:
                return
            if msg.process != self.upstream:
                continue
            if msg.state == ERROR:
                raise UpstreamFailure(f"{self.upstream} reported an error: {msg.message}")
            if msg.state == FINISHED:
                self.upstream_total = finished_count(msg)

    def touch(self) -> None:
        """Record that input arrived (resets the idle timer)."""
        self._last_input = time.monotonic()

    def upstream_done(self, handled: int) -> bool:
        """True once upstream finished and ``handled`` reached its count."""
        self._poll()
        return self.upstream_total is not None and handled >= self.upstream_total

    def check_alive(self) -> None:
        """Raise UpstreamFailure if upstream died before finishing or input stalled too long."""
        self._poll()
        if self.upstream_total is not None:
            return
        if self._lost:
            raise UpstreamFailure(f"{self.upstream} process died before finishing")
        idle = time.monotonic() - self._last_input
        if idle > self.idle_timeout_s:
            raise UpstreamFailure(f"no input from {self.upstream} for {idle:.0f} s")

    def announce(self, state: str, count: int, detail: str = "") -> None:
        self.transport.publish(TOPIC_STATUS, StatusPayload(Header(TOPIC_STATUS, 0, time.time()), self.process,
                                                           state, status_message(count, detail)))

    def close(self) -> None:
        self._status.close()
