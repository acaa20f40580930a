"""The one exception tree of mocaplabel.

Every public API raises only these (chained with ``from`` to the underlying cause), so callers
can catch :class:`MocapLabelError` and know the error came from us with a readable message.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from mocaplabel.protocol.limits import ErrorCode


class MocapLabelError(Exception):
    """Base class of every error mocaplabel raises on purpose."""


class FileFormatError(MocapLabelError):
    """A recording or model file is damaged, unsupported or inconsistent.

    The message always names the file and what is wrong with it.
    """

    def __init__(self, path: object, problem: str) -> None:
        self.path = str(path)
        self.problem = problem
        super().__init__(f"{self.path}: {problem}")


class InputError(MocapLabelError):
    """A caller passed data of the wrong shape, type or range (the caller's fault)."""


class ConfigError(MocapLabelError):
    """A configuration value or command-line option is invalid."""


class ModelError(MocapLabelError):
    """A subject model (or its dictionary form) is inconsistent; the message names the field."""


class TrainingError(MocapLabelError):
    """The training window cannot produce usable subject models (e.g. a bad clustering)."""


class LabelingError(MocapLabelError):
    """The labeler was used out of order (e.g. labeling before it was started)."""


class ProtocolError(MocapLabelError):
    """A protocol message could not be decoded, validated or encoded.

    ``code`` is the :class:`mocaplabel.protocol.limits.ErrorCode` sent back to the client,
    ``message`` says what was wrong, ``seq`` is the offending frame's sequence number if known.
    ``session`` and ``request_id`` are the offending message's ``session`` and ``id`` when the
    decoder could read them (so the error reply can say whose request it answers).
    """

    def __init__(
        self,
        code: ErrorCode,
        message: str,
        seq: int | None = None,
        *,
        session: str | None = None,
        request_id: int | None = None,
    ) -> None:
        self.code = code
        self.message = message
        self.seq = seq
        self.session = session
        self.request_id = request_id
        where = "" if seq is None else f" (seq {seq})"
        super().__init__(f"{code.name}: {message}{where}")


class ClientError(MocapLabelError):
    """Base class of the errors :mod:`mocaplabel.client` raises (and replay, record, demo)."""


class ConnectionRefused(ClientError):
    """The server could not be reached: nothing listens there (closed port), a bad URL, or the
    WebSocket handshake failed. The message names the address."""


class ConnectionLost(ClientError):
    """The connection to the server closed (server stopped, network gone) while in use."""


class ServerError(ClientError):
    """The server answered a request with an ``error`` message.

    ``code`` is its :class:`~mocaplabel.protocol.limits.ErrorCode`, ``message`` the server's
    text, ``session`` and ``seq`` what it concerned when known.
    """

    def __init__(
        self,
        code: ErrorCode,
        message: str,
        *,
        session: str | None = None,
        seq: int | None = None,
    ) -> None:
        self.code = code
        self.message = message
        self.session = session
        self.seq = seq
        where = "" if session is None else f" (session {session!r})"
        super().__init__(f"server error {code.name}: {message}{where}")


class OpenRefused(ServerError):
    """The server refused to open a session (it answered ``open`` with an ``error``)."""


class AccessDenied(ServerError):
    """The server refused access (revision 3): ``UNAUTHORIZED``, the connection did not present
    the server's token (or another one); ``FORBIDDEN``, a frame, reset or close of a session
    this connection does not own, without the session's token (or with another one)."""


class SourceError(MocapLabelError):
    """A capture-system source (:mod:`mocaplabel.sources`: QTM, ...) failed; the message names
    the source's address and what went wrong."""


class SourceUnreachable(SourceError):
    """The capture system could not be reached (nothing listens, no answer in time, the
    connection closed during the handshake)."""


class SourceVersionError(SourceError):
    """The capture system speaks none of the protocol versions the adapter speaks; the message
    names both."""
