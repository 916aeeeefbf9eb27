"""Messaging between the DVI-SLAM processes: one interface, two implementations.

* :class:`InMemoryTransport`: same process, deterministic (``sequential=True`` for one thread).
* :class:`ZenohTransport`: eclipse-zenoh peer sessions between processes or machines.

Both carry the dataclasses of :mod:`dvi_common.payloads`; :mod:`.codec` converts them to the
protobuf schemas of ``proto/dvi.proto``. Importing this package opens nothing.
"""

from .base import TOPIC_TYPES, Subscription, Transport
from .codec import DEFAULT_MAX_MESSAGE_BYTES, decode, encode
from .errors import InvalidPayload, MalformedMessage, QueueFull, TransportError
from .memory import InMemoryTransport
from .sequence import SequenceTracker
from .zenoh_transport import ZenohConfig, ZenohTransport, free_port, loopback_endpoint

__all__ = [
    "DEFAULT_MAX_MESSAGE_BYTES", "InMemoryTransport", "InvalidPayload", "MalformedMessage", "QueueFull",
    "SequenceTracker", "Subscription", "TOPIC_TYPES", "Transport", "TransportError", "ZenohConfig",
    "ZenohTransport", "decode", "encode", "free_port", "loopback_endpoint",
]
