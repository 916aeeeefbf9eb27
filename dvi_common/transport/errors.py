"""Errors of the transport layer."""

from __future__ import annotations


class MalformedMessage(ValueError):
    """Received bytes that are not a valid message of the expected type.

    Subscriptions catch it, log it and count it (``Subscription.rejected``); it only reaches callers of
    :func:`dvi_common.transport.codec.decode` directly.

    Attributes:
        reason: what is wrong, without the message type prefix.
        kind: the expected message type (``dvi.CameraFrame``, ...), or ``None`` when unknown.
    """

    def __init__(self, reason: str, kind: str | None = None):
        self.reason = reason
        self.kind = kind
        super().__init__(f"malformed {kind or 'message'}: {reason}")


class InvalidPayload(ValueError):
    """A payload that cannot be encoded (bad dtype, inconsistent shapes, out-of-range ints, too big)."""


class TransportError(RuntimeError):
    """The transport cannot do what was asked (closed, session failed to open, ...)."""


class QueueFull(TransportError):
    """A bounded subscriber queue stayed full (sequential mode, or past ``publish_timeout``).

    Raised at the publisher rather than dropping the message silently.
    """
