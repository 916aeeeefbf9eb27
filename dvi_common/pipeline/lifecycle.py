"""Start / progress / finish / failure handling shared by the pipeline processes.

- Each process announces ``finished`` with the number of messages it produced (``frames=N``); the next
  process finishes once it has handled N of them, so a status overtaking data on another topic cannot end
  a run early.
- Application-level flow control: consumers report progress (``running``, ``frames=N``) every few
  messages, and producers keep at most ``window`` messages in flight per consumer. Queues therefore never
  fill, zenoh never has to hold a blocked link, and nothing is dropped however slow a consumer is.
- A producer exits only after its consumers have acknowledged everything (``wait_drained``): closing a
  session with messages still queued would lose them.
- An upstream ``error`` status, a peer that dies (zenoh liveliness) before finishing, or no progress for
  ``idle_timeout_s`` ends the process with a clear error instead of a hang.
- A stage busy for long without sending or handling a message (a learned keyframe's network iterations, the
  global phase) calls :meth:`Lifecycle.heartbeat`: an upstream's ``running`` status counts as input for its
  consumers' idle timer, and a consumer's as progress for its producer, so a working peer is not mistaken
  for a stalled one.
"""

from __future__ import annotations

import logging
import re
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager

from ..payloads import Header, StatusPayload
from ..transport.base import TOPIC_STATUS

log = logging.getLogger(__name__)

FINISHED = "finished"
RUNNING = "running"
ERROR = "error"
DEFAULT_POLL_S = 0.05
PROGRESS_EVERY = 4  # messages between progress reports
DEFAULT_WINDOW = 24  # messages in flight per consumer (well below the subscription queue bound)
LOST_GRACE_S = 2.0  # after a peer's token vanishes, how long its last status may still be on the way
HEARTBEAT_EVERY_S = 1.0  # at most one heartbeat status a second
_COUNT_RE = re.compile(r"frames=(\d+)")


def status_message(count: int, detail: str = "") -> str:
    return f"frames={count}" + (f"; {detail}" if detail else "")


def finished_count(msg: StatusPayload) -> int | None:
    """The ``frames=N`` count of a status message, or None."""
    m = _COUNT_RE.search(msg.message)
    return int(m.group(1)) if m else None


class UpstreamFailure(RuntimeError):
    """The process feeding this one failed, died, or went silent."""


class DownstreamFailure(RuntimeError):
    """A process this one feeds failed, died, or stopped making progress."""


class Lifecycle:
    """Tracks the upstream and downstream peers of one pipeline stage and announces its own status."""

    def __init__(self, transport, process: str, upstream: str | None = None, downstream: tuple[str, ...] = (),
                 idle_timeout_s: float = 60.0, poll_s: float = DEFAULT_POLL_S):
        self.transport = transport
        self.process = process
        self.upstream = upstream
        self.idle_timeout_s = idle_timeout_s
        self.poll_s = poll_s
        self.upstream_total: int | None = None
        self.acked = {name: 0 for name in downstream}
        self._lost: dict[str, float] = {}
        self._status = transport.subscribe(TOPIC_STATUS)
        self._last_input = time.monotonic()
        self._reported = 0
        self._last_beat = float("-inf")
        self.heard: dict[str, float] = {}  # process -> monotonic time of its last status
        if hasattr(transport, "watch_peer"):
            for name in ([upstream] if upstream else []) + list(downstream):
                transport.watch_peer(name, self._on_lost)

    def _on_lost(self, name: str) -> None:
        self._lost.setdefault(name, time.monotonic())

    def _poll(self) -> None:
        while True:
            msg = self._status.recv(timeout=0)
            if msg is None:
                return
            self.heard[msg.process] = time.monotonic()
            if msg.process == self.upstream:
                if msg.state == RUNNING:  # alive and working (progress or a heartbeat)
                    self._last_input = max(self._last_input, self.heard[msg.process])
                if msg.state == ERROR:
                    raise UpstreamFailure(f"{self.upstream} reported an error: {msg.message}")
                if msg.state == FINISHED:
                    self.upstream_total = finished_count(msg)
            elif msg.process in self.acked:
                if msg.state == ERROR:
                    raise DownstreamFailure(f"{msg.process} reported an error: {msg.message}")
                n = finished_count(msg)
                if n is not None:
                    self.acked[msg.process] = max(self.acked[msg.process], n)

    def _dead(self, name: str) -> bool:
        """Lost for longer than the grace period (its final status had time to arrive)."""
        t = self._lost.get(name)
        return t is not None and time.monotonic() - t > LOST_GRACE_S

    # ---- consumer side ---------------------------------------------------------------------------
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
        idle = time.monotonic() - self._last_input
        if self.upstream_total is not None:
            # finished upstream but messages still missing: they were lost or rejected, stop waiting
            if idle > self.idle_timeout_s:
                raise UpstreamFailure(f"{self.upstream} announced {self.upstream_total} messages, some never "
                                      f"arrived within {self.idle_timeout_s:.0f} s (lost or rejected)")
            return
        if self.upstream and self._dead(self.upstream):
            raise UpstreamFailure(f"{self.upstream} process died before finishing")
        if idle > self.idle_timeout_s:
            raise UpstreamFailure(f"no input from {self.upstream} for {idle:.0f} s")

    def report_progress(self, handled: int, force: bool = False) -> None:
        """Tell the producer how many messages are handled (every PROGRESS_EVERY, or when forced)."""
        if force or handled - self._reported >= PROGRESS_EVERY:
            self.announce(RUNNING, handled)
            self._reported = handled

    def heartbeat(self) -> None:
        """Announce that this process is alive and working (rate-limited to :data:`HEARTBEAT_EVERY_S`); call
        it during long computations that send nothing."""
        now = time.monotonic()
        if now - self._last_beat >= HEARTBEAT_EVERY_S:
            self._last_beat = now
            self.announce(RUNNING, self._reported)

    # ---- producer side ---------------------------------------------------------------------------
    def _wait(self, done, what: str) -> None:
        t_last, last = time.monotonic(), dict(self.acked)
        while True:
            self._poll()
            if done():
                return
            if self.acked != last or any(self.heard.get(n, t_last) > t_last for n in self.acked):
                t_last, last = time.monotonic(), dict(self.acked)  # progress, or a consumer's heartbeat
            for name in self.acked:
                if self._dead(name):
                    raise DownstreamFailure(f"{name} process died ({what})")
            if time.monotonic() - t_last > self.idle_timeout_s:
                raise DownstreamFailure(f"no progress from {sorted(self.acked)} for {self.idle_timeout_s:.0f} s "
                                        f"({what})")
            time.sleep(self.poll_s)

    def check_downstream(self) -> None:
        """Raise DownstreamFailure if a consumer reported an error or died (call while awaiting its answer)."""
        self._poll()
        for name in self.acked:
            if self._dead(name):
                raise DownstreamFailure(f"{name} process died")

    def wait_for_credit(self, sent: int, window: int = DEFAULT_WINDOW) -> None:
        """Block until every consumer has acknowledged at least ``sent - window`` messages."""
        if all(sent - n <= window for n in self.acked.values()):
            return
        self._wait(lambda: all(sent - n <= window for n in self.acked.values()), "waiting for credit")

    def wait_drained(self, sent: int) -> None:
        """Block until every consumer has acknowledged all ``sent`` messages."""
        self._wait(lambda: all(n >= sent for n in self.acked.values()), "waiting for the last messages")

    def announce(self, state: str, count: int, detail: str = "") -> None:
        # one stream per process: the status topic has a publisher in every process, each numbering its own
        header = Header(f"{TOPIC_STATUS}.{self.process}", 0, time.time())
        self.transport.publish(TOPIC_STATUS, StatusPayload(header, self.process, state, status_message(count, detail)))

    def close(self) -> None:
        self._status.close()


def upstream_messages(life: Lifecycle, subscription, handled: Callable[[], int]) -> Iterator:
    """Messages of ``subscription`` until upstream has finished and ``handled()`` reached its count; between
    messages the upstream's liveness and the idle timeout are checked (raising UpstreamFailure)."""
    while not life.upstream_done(handled()):
        msg = subscription.recv(timeout=life.poll_s)
        if msg is None:
            life.check_alive()
            continue
        life.touch()
        yield msg


@contextmanager
def stage(life: Lifecycle, count: Callable[[], int], *closables) -> Iterator[None]:
    """Run a pipeline stage's loop: an exception is announced as this process's ERROR status (with the count
    reached) before it propagates; subscriptions / writers in ``closables`` and the lifecycle are closed
    whatever happens."""
    try:
        yield
    except Exception as exc:
        life.announce(ERROR, count(), str(exc))
        raise
    finally:
        for c in closables:
            c.close()
        life.close()
