"""Protocol version, size limits and error codes of the mocaplabel wire protocol.

Everything here is part of the public contract documented in ``docs/protocol.md``.
"""

from __future__ import annotations

from enum import IntEnum

PROTOCOL_VERSION = 1
"""Major protocol version carried in every message's ``v`` field."""

PROTOCOL_REVISION = 7
"""Revision of version 1 this code speaks (docs/protocol.md §5): 0 = the first text,
1 = request ``id`` fields, 2 = session events (``restarted``) for who asks (``events``),
3 = access control (the server token, session tokens, ``UNAUTHORIZED`` and ``FORBIDDEN``),
4 = ``subscribe`` with ``wait`` (a session not open yet), 5 = ``open`` with ``up`` (the
capture's up axis, for the OSC presets), 6 = ``list_sessions`` answered by ``sessions``,
7 = ``open`` with ``source`` (the server pulls the frames from a capture system). A server
reports it in its ``stats`` (``protocol_revision``)."""

MAX_POINTS_PER_FRAME = 4096
"""Most points one ``frame`` (or the unlabeled part of a ``labeled_frame``) may carry."""

MAX_DATAGRAM_BYTES = 65507
"""Largest UDP payload (IPv4): one UDP datagram carries one whole message."""

MAX_MESSAGE_BYTES = 4 * 1024 * 1024
"""Largest encoded message (one WebSocket message), in bytes."""

MAX_NAME_LENGTH = 64
"""Longest session, subject or marker name, in UTF-8 bytes."""

FORBIDDEN_NAME_CHARACTERS = frozenset("/#*,?[]{}")
"""Characters names may not contain (they become OSC address parts); nor may whitespace."""

MAX_SESSIONS_LISTED = 4096
"""Most sessions one ``sessions`` reply names (a server holds at most this many at once)."""

MAX_SUBJECTS = 64
"""Most subjects in one session."""

MAX_MARKERS = 4096
"""Most labels (``Subject:Marker``) in one session."""

MAX_MODEL_BYTES = 1024 * 1024
"""Largest model-file JSON text carried by ``open``, in UTF-8 bytes."""

MAX_TEXT_BYTES = 4096
"""Largest free-text string (error messages, close reasons, labeler names), in UTF-8 bytes."""

MAX_STATS_VALUES = 4096
"""Most entries in one ``stats`` message."""

MAX_TOKEN_BYTES = 128
"""Longest token (the server's, or a session's ``token`` field), in bytes: printable ASCII
without spaces, so it travels unchanged in an HTTP header."""

MAX_SOURCE_BYTES = 512
"""Longest ``source`` URL of an ``open`` (revision 7), in bytes."""


class ErrorCode(IntEnum):
    """Error codes carried by ``error`` messages and :class:`mocaplabel.errors.ProtocolError`."""

    BAD_MESSAGE = 1
    """Not msgpack/JSON, not a map, or an unknown message type."""
    BAD_FIELD = 2
    """A missing, extra or wrong-typed field, or an array of the wrong shape."""
    TOO_LARGE = 3
    """A message, array, string or count over its limit."""
    BAD_POINTS = 4
    """Points that are NaN or infinite where finite values are required."""
    UNSUPPORTED_VERSION = 5
    """A ``v`` field with a major version this peer does not speak."""
    UNKNOWN_SESSION = 6
    """The named session does not exist."""
    SESSION_EXISTS = 7
    """``open`` named a session that is already open."""
    BAD_OPEN = 8
    """The labels, first frame or models of an ``open`` are unusable."""
    NOT_ALLOWED = 9
    """A message this client may not send here (e.g. a frame on a closed session)."""
    OVERLOADED = 10
    """Too many sessions or subscribers."""
    INTERNAL = 11
    """An unexpected server error."""
    UNAUTHORIZED = 12
    """The connection did not present the server's token (missing or wrong; revision 3)."""
    FORBIDDEN = 13
    """A frame, ``reset`` or ``close`` for a session this connection does not own, without
    the session's token or with a wrong one (revision 3)."""
