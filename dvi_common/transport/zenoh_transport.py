"""Transport over eclipse-zenoh (peer mode): the processes of one run talk through it.

Key expressions are ``dvi/<namespace>/<topic>``, so two runs on one machine with different
namespaces never see each other's data. Every session also declares liveliness tokens:

* ``dvi/<namespace>/alive/<process>``: the process is up. Peers see the token vanish (liveliness
  DELETE) as soon as the TCP link breaks (process killed) or, if the host vanishes, after the link
  lease (``lease_ms``, 3 s by default).
* ``dvi/<namespace>/sub/<topic>/<id>``: one per open subscription, so that
  :meth:`ZenohTransport.wait_for_subscribers` can count subscribers (zenoh's matching status only
  says whether there is at least one).

Multi-machine use is a config change: ``listen`` / ``connect`` endpoints such as
``tcp/192.168.1.10:7447`` or ``tls/robot.local:7447``, plus zenoh's own security settings, either in
a zenoh JSON5 file (``config_file``) or as ``overrides`` (zenoh config path -> JSON value):

* TLS: ``transport/link/tls/root_ca_certificate``, ``listen_certificate``, ``listen_private_key``,
  ``connect_certificate``, ``connect_private_key``, ``enable_mtls``; endpoints ``tls/host:port``.
* user / password: ``transport/auth/usrpwd/user``, ``password``, ``dictionary_file`` (the
  listening side's ``user:password`` lines).
"""

from __future__ import annotations

import itertools
import json
import logging
import queue
import socket
import threading
import time
import urllib.parse
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import zenoh

from . import codec
from .history import HISTORY_BYTES, HISTORY_MESSAGES, SentHistory
from .recovery import RECOVER_TIMEOUT_S, PendingQuery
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
from .errors import TransportError

logger = logging.getLogger(__name__)

KEY_ROOT = "dvi"
DEFAULT_PORT = 7447                # zenoh's customary port; one process per port and host
DEFAULT_NAMESPACE = "default"
DEFAULT_LEASE_MS = 3000            # zenoh's default is 10 s; a dead host is noticed after one lease
DEFAULT_BLOCK_TIMEOUT_S = 30.0     # zenoh's default closes a link blocked for 5 s, losing data
RX_LIMIT_FACTOR = 2                # zenoh's own receive limit, as a multiple of max_message_bytes
ENCODING = zenoh.Encoding.APPLICATION_PROTOBUF
RESEND_CHUNK = "@resend"           # verbatim key chunk: no wildcard of a topic's subscriber can match it
DEFAULT_RECOVER_IDLE_S = 2.0       # a stream quiet this long is asked for messages after its last one


def free_port(host: str = "127.0.0.1") -> int:
    """A TCP port that is free on ``host`` right now (the OS picks it; tiny race until it is bound)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        return s.getsockname()[1]


def loopback_endpoint(port: int) -> str:
    """Zenoh endpoint string for TCP on 127.0.0.1:``port``."""
    return f"tcp/127.0.0.1:{port}"


@dataclass
class ZenohConfig:
    """Settings of one zenoh session. ``None`` fields take the value of ``config_file`` if one is given,
    else our default; explicitly set fields always win over the file; ``overrides`` win over all.

    Attributes:
        process: this process's name (liveliness token ``dvi/<namespace>/alive/<process>``).
        namespace: the run's name; key expressions are ``dvi/<namespace>/<topic>``.
        listen: endpoints to listen on (default ``[tcp/127.0.0.1:7447]``; ``[]``: connect only).
        connect: endpoints of peers to connect to (default none).
        config_file: a zenoh JSON5 configuration file used as the base.
        overrides: zenoh config path -> JSON-able value, applied last (TLS, user/password, ...).
        lease_ms: link lease; a peer whose host vanished is declared dead after about this long.
        block_timeout_s: how long a publisher may stay blocked by a full receiver before zenoh closes
            the link (a real failure then: the peer is reported lost).
        max_message_bytes: encoded message limit for publish and receive.
        queue_size: default bound of each subscription's queue.
        history_messages, history_bytes: how much of each sent stream is kept for resend requests.
        recover_idle_s: a subscription whose streams are quiet this long asks their publishers for
            anything after the last message it has (None: recover only on a visible gap).
    """

    process: str = "dvi"
    namespace: str = DEFAULT_NAMESPACE
    listen: list[str] | None = None
    connect: list[str] = field(default_factory=list)
    config_file: str | Path | None = None
    overrides: dict[str, Any] = field(default_factory=dict)
    lease_ms: int | None = None
    block_timeout_s: float | None = None
    max_message_bytes: int = codec.DEFAULT_MAX_MESSAGE_BYTES
    queue_size: int = DEFAULT_QUEUE_SIZE
    history_messages: int = HISTORY_MESSAGES
    history_bytes: int = HISTORY_BYTES
    recover_idle_s: float | None = DEFAULT_RECOVER_IDLE_S

    def __post_init__(self):
        if self.recover_idle_s is not None and not self.recover_idle_s > 0:
            raise ValueError(f"recover_idle_s must be > 0 s or None, got {self.recover_idle_s}")

    def to_zenoh(self) -> zenoh.Config:
        """The zenoh.Config this describes (peer mode, multicast scouting off unless the file says)."""
        check_topic(self.namespace)
        check_topic(self.process)
        if "/" in self.namespace or "/" in self.process:
            raise ValueError("namespace and process must be single key chunks (no '/')")
        base = self.config_file is None
        cfg = zenoh.Config.from_file(str(self.config_file)) if not base else zenoh.Config()

        def put(key: str, value: Any) -> None:
            cfg.insert_json5(key, json.dumps(value))

        def unset(key: str) -> bool:
            return json.loads(cfg.get_json(key)) is None

        if unset("mode"):
            put("mode", "peer")
        if unset("scouting/multicast/enabled"):
            put("scouting/multicast/enabled", False)  # no discovery beyond the configured endpoints
        if self.listen is not None or base:
            listen = self.listen if self.listen is not None else [loopback_endpoint(DEFAULT_PORT)]
            put("listen/endpoints", listen)
        if self.connect:
            put("connect/endpoints", list(self.connect))
        if self.lease_ms is not None or base:
            put("transport/link/tx/lease", int(self.lease_ms or DEFAULT_LEASE_MS))
        if self.block_timeout_s is not None or base:
            timeout_us = int((self.block_timeout_s or DEFAULT_BLOCK_TIMEOUT_S) * 1e6)
            put("transport/link/tx/queue/congestion_control/block/wait_before_close", timeout_us)
        # zenoh's hard bound above ours: oversize messages up to it still reach our check and are
        # counted as rejected; beyond it zenoh refuses them itself.
        put("transport/link/rx/max_message_size", int(self.max_message_bytes * RX_LIMIT_FACTOR))
        for key, value in self.overrides.items():
            put(key, value)
        return cfg


class _ZenohSubscription(Subscription):
    """Zenoh subscriber feeding a bounded queue. The zenoh callback blocks while it is full, which
    blocks the link and thereby, with congestion control BLOCK, the remote publisher."""

    def __init__(self, owner: ZenohTransport, topic: str, kind: codec.MessageKind, queue_size: int):
        super().__init__(topic, kind, owner.max_message_bytes)
        self._owner = owner
        self._queue: queue.Queue[Envelope] = queue.Queue(maxsize=queue_size)
        session = owner._session
        self._subscriber = session.declare_subscriber(owner.key(topic), self._on_sample)
        # Declared after the subscriber: a peer that sees the token already routes data to us.
        self._token = session.liveliness().declare_token(owner._sub_token_key(topic))

    def _on_sample(self, sample: zenoh.Sample) -> None:
        if sample.kind != zenoh.SampleKind.PUT:
            return
        envelope = Envelope(_schema_of(sample.encoding), data=sample.payload.to_bytes())
        while not self.closed:
            try:
                self._queue.put(envelope, timeout=POLL_S)
                return
            except queue.Full:
                continue  # backpressure: keep the zenoh thread here until there is room

    def _get(self, timeout: float | None) -> Envelope | None:
        return self._get_from(self._queue, timeout)

    recovers = True

    def _query(self, query: PendingQuery) -> bool:
        """Send a resend query to this topic's publishers; their replies land in ``query`` (zenoh thread)."""
        if self._owner.closed:
            return False
        params = ";".join(f"{k}={urllib.parse.quote(str(v), safe='')}"  # zenoh separates parameters by ';'
                          for k, v in (("stream", query.stream), ("from", query.first),
                                       ("to", "" if query.last is None else query.last)))

        def on_reply(reply: zenoh.Reply) -> None:
            if reply.ok is not None:
                query.replies.append(Envelope(_schema_of(reply.ok.encoding), data=reply.ok.payload.to_bytes()))

        try:
            self._owner._session.get(f"{self._owner._resend_key(self.topic)}?{params}",
                                     zenoh.handlers.Callback(on_reply, query.done.set),
                                     target=zenoh.QueryTarget.ALL, consolidation=zenoh.ConsolidationMode.NONE,
                                     timeout=RECOVER_TIMEOUT_S,
                                     # the replies take the query's QoS: never dropped, and ahead of bulk data
                                     congestion_control=zenoh.CongestionControl.BLOCK,
                                     priority=zenoh.Priority.INTERACTIVE_HIGH)
        except zenoh.ZError as e:
            logger.warning("topic %r: resend query for %r failed: %s", self.topic, query.stream, e)
            return False
        return True

    def close(self) -> None:
        if self.closed:
            return
        self.closed = True  # first: releases a callback blocked on the full queue
        for entity in (self._token, self._subscriber):
            try:
                entity.undeclare()
            except zenoh.ZError:
                pass  # session already closed
        self._owner._forget(self)


def _schema_of(encoding: zenoh.Encoding) -> str | None:
    """Schema of an ``application/protobuf;<schema>`` encoding, None for any other encoding."""
    text = str(encoding)
    prefix = str(ENCODING) + ";"
    return text[len(prefix):] if text.startswith(prefix) else None


class ZenohTransport(Transport):
    """Transport over a zenoh peer session; opening it connects, ``close`` leaves.

    Publishers are declared with reliability RELIABLE and congestion control BLOCK, so a slow receiver
    slows the sender instead of losing messages. Call :meth:`wait_for_subscribers` before streaming.
    """

    def __init__(self, config: ZenohConfig | None = None):
        self.config = config or ZenohConfig()
        super().__init__(self.config.max_message_bytes, self.config.queue_size)
        zconfig = self.config.to_zenoh()
        try:
            self._session = zenoh.open(zconfig)
        except zenoh.ZError as e:
            raise TransportError(f"cannot open zenoh session (listen={self.config.listen}, "
                                 f"connect={self.config.connect}): {e}") from e
        # _lock guards liveness state and is taken by zenoh callbacks; _entities guards publishers and
        # subscriptions. We never call into zenoh while holding _lock, so callbacks cannot deadlock.
        self._lock = threading.Condition()
        self._entities = threading.Lock()
        self._publishers: dict[str, zenoh.Publisher] = {}
        self._resend_queryables: dict[str, zenoh.Queryable] = {}
        self._history = SentHistory(self.config.history_messages, self.config.history_bytes)
        self._subs: list[_ZenohSubscription] = []
        self._ids = itertools.count()
        self._alive: set[str] = set()
        self._watchers: dict[str, list[Callable[[str], None]]] = {}
        self._alive_sub = self._session.liveliness().declare_subscriber(
            self._alive_key("*"), self._on_alive, history=True)
        self._token = self._session.liveliness().declare_token(self._alive_key(self.config.process))

    # ---- keys -------------------------------------------------------------------------------------

    def key(self, topic: str) -> str:
        """Zenoh key expression of ``topic``: ``dvi/<namespace>/<topic>``."""
        return f"{KEY_ROOT}/{self.config.namespace}/{check_topic(topic)}"

    def _alive_key(self, process: str) -> str:
        return f"{KEY_ROOT}/{self.config.namespace}/alive/{process}"

    def _resend_key(self, topic: str) -> str:
        return f"{KEY_ROOT}/{self.config.namespace}/{RESEND_CHUNK}/{topic}"

    def _sub_token_key(self, topic: str) -> str:
        return f"{KEY_ROOT}/{self.config.namespace}/sub/{topic}/{self._session.zid()}-{next(self._ids)}"

    # ---- publish / subscribe ----------------------------------------------------------------------

    def _publisher(self, topic: str) -> zenoh.Publisher:
        with self._entities:
            if self.closed:
                raise TransportError("transport is closed")
            pub = self._publishers.get(topic)
            if pub is None:
                pub = self._session.declare_publisher(
                    self.key(topic),
                    encoding=ENCODING,
                    congestion_control=zenoh.CongestionControl.BLOCK,  # never drop: wait for room
                    reliability=zenoh.Reliability.RELIABLE,
                )
                self._publishers[topic] = pub
                # answers subscribers that lost some of this topic's messages (see history.py)
                self._resend_queryables[topic] = self._session.declare_queryable(
                    self._resend_key(topic), lambda query, t=topic: self._on_resend_query(t, query))
            return pub

    def _on_resend_query(self, topic: str, query: zenoh.Query) -> None:
        """Reply with the kept messages of the asked stream and seq range (zenoh thread: quick, never raises)."""
        try:
            params = query.parameters
            stream = params.get("stream")
            if stream is None:
                return
            stream = urllib.parse.unquote(stream)
            first = int(params.get("from") or 0)
            last_text = params.get("to") or ""
            last = int(last_text) if last_text else None
            for msg in self._history.between(topic, stream, first, last):
                query.reply(query.key_expr, msg.data, encoding=ENCODING.with_schema(msg.schema))
        except (ValueError, zenoh.ZError) as e:
            logger.warning("topic %r: bad resend query %r: %s", topic, str(query.selector)[:200], e)

    def _put(self, topic: str, data: bytes, schema: str) -> None:
        """Hand one encoded message to zenoh (a seam for tests that simulate a lost message)."""
        self._publisher(topic).put(data, encoding=ENCODING.with_schema(schema))

    def publish(self, topic: str, payload: Any, *, seq: int | None = None) -> int:
        """See :meth:`Transport.publish`. Raises InvalidPayload if it exceeds max_message_bytes. The message
        is also kept in a bounded history, so a subscriber that lost it can ask for it again."""
        stamped = self._stamp(topic, payload, seq)
        kind = codec.kind_of(type(stamped))
        data = codec.encode(stamped, self.max_message_bytes)
        self._publisher(topic)  # declares the resend queryable before the first message can be asked for
        self._history.add(topic, stamped.header.stream_id, stamped.header.seq, data, kind.name)
        self._put(topic, data, kind.name)
        return stamped.header.seq

    def publish_bytes(self, topic: str, data: bytes, schema: str | None = None) -> None:
        """Put raw bytes on ``topic`` (replaying a recording; tests of bad input)."""
        encoding = ENCODING.with_schema(schema) if schema else ENCODING
        self._publisher(topic).put(bytes(data), encoding=encoding)

    def subscribe(self, topic: str, payload_type: type | str | None = None, *,
                  queue_size: int | None = None) -> Subscription:
        """See :meth:`Transport.subscribe`."""
        kind = resolve_payload_type(check_topic(topic), payload_type)
        with self._entities:
            if self.closed:
                raise TransportError("transport is closed")
            sub = _ZenohSubscription(self, topic, kind, queue_size or self.queue_size)
            sub.recover_idle_s = self.config.recover_idle_s
            self._subs.append(sub)
        return sub

    def _forget(self, sub: _ZenohSubscription) -> None:
        with self._entities:
            if sub in self._subs:
                self._subs.remove(sub)

    def wait_for_subscribers(self, topic: str, count: int = 1, timeout: float = DEFAULT_WAIT_TIMEOUT_S) -> bool:
        """True once ``count`` subscriptions (any process, this one included) are on ``topic`` and this
        process's publisher has matched them (zenoh matching status); False after ``timeout`` s."""
        pub = self._publisher(topic)
        tokens: set[str] = set()
        cond = threading.Condition()

        def on_token(sample: zenoh.Sample) -> None:
            with cond:
                if sample.kind == zenoh.SampleKind.PUT:
                    tokens.add(str(sample.key_expr))
                else:
                    tokens.discard(str(sample.key_expr))
                cond.notify_all()

        def on_matching(_status: zenoh.MatchingStatus) -> None:
            with cond:
                cond.notify_all()

        liveliness = self._session.liveliness()
        token_sub = liveliness.declare_subscriber(
            f"{KEY_ROOT}/{self.config.namespace}/sub/{topic}/*", on_token, history=True)
        listener = pub.declare_matching_listener(on_matching)
        try:
            with cond:
                # The predicate polls matching_status too, so a change between declaring the listener
                # and waiting cannot be missed; POLL_S bounds the staleness either way.
                deadline = time.monotonic() + timeout
                while True:
                    if len(tokens) >= count and pub.matching_status.matching:
                        return True
                    remaining = deadline - time.monotonic()
                    if remaining <= 0:
                        return False
                    cond.wait(min(POLL_S, remaining))
        finally:
            listener.undeclare()
            token_sub.undeclare()

    # ---- peer liveness ----------------------------------------------------------------------------

    def _on_alive(self, sample: zenoh.Sample) -> None:
        name = str(sample.key_expr).rsplit("/", 1)[-1]
        with self._lock:
            if sample.kind == zenoh.SampleKind.PUT:
                self._alive.add(name)
                self._lock.notify_all()
                return
            was_alive = name in self._alive
            self._alive.discard(name)
            watchers = list(self._watchers.get(name, ())) if was_alive else []
            self._lock.notify_all()
        if was_alive:
            logger.warning("peer %r lost (liveliness token gone)", name)
        for on_lost in watchers:
            try:
                on_lost(name)
            except Exception:  # noqa: BLE001 - a faulty callback must not kill zenoh's thread
                logger.exception("watch_peer callback for %r failed", name)

    def peers(self) -> set[str]:
        """Names of the processes alive in this namespace (this one included)."""
        with self._lock:
            return set(self._alive)

    def peer_alive(self, name: str) -> bool:
        """Whether process ``name`` currently holds its liveliness token."""
        with self._lock:
            return name in self._alive

    def wait_for_peer(self, name: str, timeout: float = DEFAULT_WAIT_TIMEOUT_S) -> bool:
        """Wait until process ``name`` is alive; False after ``timeout`` s."""
        with self._lock:
            return self._lock.wait_for(lambda: name in self._alive, timeout=timeout)

    def watch_peer(self, name: str, on_lost: Callable[[str], None]) -> None:
        """Call ``on_lost(name)`` (from a zenoh thread: keep it short) each time peer ``name`` goes from
        alive to lost: process exit, crash or kill (link closed), or host loss (after the lease)."""
        with self._lock:
            self._watchers.setdefault(name, []).append(on_lost)

    # ---- lifecycle --------------------------------------------------------------------------------

    def close(self) -> None:
        """Close subscriptions, withdraw the liveliness token and close the session. Idempotent."""
        with self._entities:
            if self.closed:
                return
            self.closed = True
            subs = list(self._subs)
        for sub in subs:
            sub.close()
        try:
            self._session.close()  # undeclares publishers, tokens and the liveliness subscriber
        except zenoh.ZError as e:
            logger.warning("closing zenoh session: %s", e)
