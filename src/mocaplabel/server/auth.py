"""Access control of the server: the server token, session ownership, the ``Origin`` allow-list.

What it enforces (docs/security.md says what it protects and what it does not):

1. **Origin** (always): a WebSocket handshake whose ``Origin`` header (sent by every browser,
   by no other client) is not in ``allowed_origins`` is refused with HTTP 403, so a web page
   open on this machine cannot reach the server (none is allowed by default).
2. **The server token** (when the server has one): every WebSocket connection presents it,
   in an ``Authorization: Bearer TOKEN`` header or, for a browser page (which cannot set
   headers), a ``token`` query parameter of the URL. A connection without it, or with another,
   gets one ``error`` ``UNAUTHORIZED`` and is closed (code 1008) before anything it sends is
   read, so every request is made on a connection that presented the token.
3. **Ownership** (when the server has a token): the connection that opens a session owns it
   and gets the session's own token in ``opened``. Frames, ``reset`` and ``close`` of the
   session are accepted only from an owner, or with the session's token in their ``token``
   field (which makes that connection an owner too: a client that reconnects presents it).
   Anything else about a session (``subscribe``, ``describe``, ``get_stats``) needs only the
   server token. A refusal is an ``error`` ``FORBIDDEN`` and changes nothing else.
4. **UDP frames** (when the server has a token) carry the session's token; a datagram without
   it, or with another, is dropped before it reaches the session (it does not move the
   session's sequence numbers), counted, and logged at a bounded rate; it is never answered.

Without a server token (allowed on a loopback host only, or with ``insecure``) items 2-4 are
off and the server behaves as before revision 3. Tokens are compared in constant time
(:func:`hmac.compare_digest`) and never logged. Bytes and requests in, verdicts out: nothing
here holds a socket; :meth:`AccessControl.process_request` is the websockets handshake hook.
"""

from __future__ import annotations

import hmac
import http
import logging
import secrets
import weakref
from collections.abc import Iterable
from dataclasses import dataclass, field
from typing import Any
from urllib.parse import parse_qs, urlsplit

from websockets.asyncio.server import ServerConnection
from websockets.datastructures import MultipleValuesError
from websockets.http11 import Request, Response

from mocaplabel.protocol.limits import ErrorCode
from mocaplabel.protocol.messages import Error
from mocaplabel.server.config import GENERATE_TOKEN, ServerConfig, parse_origin
from mocaplabel.server.logs import RateLimitedLog

log = logging.getLogger("mocaplabel.server.auth")

#: Random bytes of a generated token (the server's, or a session's): 32 URL-safe characters.
TOKEN_BYTES = 24
#: WebSocket close code and reason of a connection refused for its token (1008: policy).
UNAUTHORIZED_CODE = 1008
UNAUTHORIZED_REASON = "unauthorized"


def generate_token() -> str:
    """A new random token (:data:`TOKEN_BYTES` bytes from :mod:`secrets`, URL-safe base64)."""
    return secrets.token_urlsafe(TOKEN_BYTES)


def tokens_equal(given: str | None, expected: str) -> bool:
    """True if ``given`` is ``expected``, compared in constant time (no timing leak)."""
    if given is None:
        return False
    return hmac.compare_digest(given.encode("utf-8", "surrogateescape"), expected.encode("utf-8"))


def presented_token(request: Request) -> str | None:
    """The token a WebSocket handshake presents: ``Authorization: Bearer TOKEN``, else the
    URL's ``token`` query parameter, else None."""
    try:
        header = request.headers.get("Authorization")
    except MultipleValuesError:
        return None
    if header is not None:
        scheme, _, value = header.strip().partition(" ")
        return value.strip() if scheme.lower() == "bearer" else None
    values = parse_qs(urlsplit(request.path).query).get("token")
    return values[0] if values else None


@dataclass
class SessionAccess:
    """Who may act on one session: its token, the connections that own it, and the refusals."""

    token: str
    owners: set[int] = field(default_factory=set)
    frames_unauthorized: int = 0
    requests_forbidden: int = 0


class AccessControl:
    """The server's access rules (the module docstring): ``token`` the server's token (None:
    access control off), ``origins`` the allowed web origins, ``error_log_interval`` seconds
    between the log lines about refusals."""

    def __init__(
        self, token: str | None, origins: Iterable[str] = (), error_log_interval: float = 5.0
    ) -> None:
        self._token = token or None
        self._origins = frozenset(parse_origin(o) for o in origins)
        self._sessions: weakref.WeakKeyDictionary[Any, SessionAccess] = weakref.WeakKeyDictionary()
        self._log = RateLimitedLog(log, error_log_interval)
        self.counters: dict[str, int] = dict.fromkeys(
            ("ws_origin_refused", "ws_unauthorized", "ws_forbidden", "udp_unauthorized"), 0
        )

    @classmethod
    def from_config(cls, config: ServerConfig) -> AccessControl:
        """The rules of ``config``; its token :data:`GENERATE_TOKEN` is replaced by a new one."""
        token = generate_token() if config.token == GENERATE_TOKEN else config.token
        return cls(token, config.allowed_origins, config.error_log_interval)

    @property
    def required(self) -> bool:
        """True when the server has a token (items 2-4 of the module docstring apply)."""
        return self._token is not None

    @property
    def token(self) -> str | None:
        """The server's token (None: none)."""
        return self._token

    # ------------------------------------------------------------------ connections ----------
    def process_request(self, connection: ServerConnection, request: Request) -> Response | None:
        """The websockets handshake hook: refuse (HTTP 403) an ``Origin`` not allowed."""
        try:
            origin = request.headers.get("Origin")
        except MultipleValuesError:
            origin = "(several Origin headers)"
        if origin is None or origin.lower() in self._origins:
            return None
        self.counters["ws_origin_refused"] += 1
        self._log.warning(
            "WebSocket handshake from %s refused: Origin %r is not an allowed origin",
            _peer(connection),
            origin[:200],
        )
        return connection.respond(
            http.HTTPStatus.FORBIDDEN,
            f"Origin {origin[:200]!r} is not allowed to connect to this mocaplabel server "
            "(its allowed_origins setting lists the web pages that may; docs/security.md)\n",
        )

    def authenticate(self, ws: ServerConnection) -> Error | None:
        """None if the connection may be served; else the ``UNAUTHORIZED`` error to send it
        (counted, logged at a bounded rate)."""
        if self._token is None:
            return None
        given = presented_token(ws.request) if ws.request is not None else None
        if tokens_equal(given, self._token):
            return None
        why = "no token was given" if given is None else "the token given is not the server's"
        self.counters["ws_unauthorized"] += 1
        self._log.warning("WebSocket connection from %s refused: %s", _peer(ws), why)
        return Error(
            ErrorCode.UNAUTHORIZED,
            f"{why}: this server requires its token, as 'Authorization: Bearer TOKEN' in the "
            "WebSocket handshake or ?token=TOKEN in the URL (the Python client and the "
            "mocaplabel commands: --token or MOCAPLABEL_TOKEN)",
        )

    # ------------------------------------------------------------------ sessions -------------
    def register(self, session: object, conn_id: int) -> None:
        """A session was opened by connection ``conn_id``: it owns it; the session gets its
        token (when access control is on)."""
        if self._token is not None:
            self._sessions[session] = SessionAccess(generate_token(), {conn_id})

    def session_token(self, session: object) -> str | None:
        """The session's token, for its ``opened`` reply (None when access control is off)."""
        access = self._sessions.get(session)
        return None if access is None else access.token

    def owners(self, session: object) -> set[int]:
        """The connections that own ``session``: its opener and those that presented its token
        (empty for a session it does not know)."""
        access = self._sessions.get(session)
        return set() if access is None else set(access.owners)

    def check_request(
        self, session: object, name: str, conn_id: int, token: str | None, what: str
    ) -> str | None:
        """None if connection ``conn_id`` may send ``what`` (a frame, a reset, a close) about
        ``session`` (named ``name``) with ``token``; else why not (for a ``FORBIDDEN`` error;
        counted). A request with the session's token makes its connection an owner."""
        access = self._sessions.get(session)
        if access is None:
            return None
        if token is not None:
            if tokens_equal(token, access.token):
                access.owners.add(conn_id)
                return None
            why = f"the token given with this {what} is not the token of session {name!r}"
        elif conn_id in access.owners:
            return None
        else:
            why = (
                f"session {name!r} belongs to the connection that opened it: a {what} from "
                "another connection needs the session's token (the 'token' of its opened "
                "reply) in its 'token' field"
            )
        access.requests_forbidden += 1
        self.counters["ws_forbidden"] += 1
        self._log.warning("connection %d: %s refused: %s", conn_id, what, why)
        return why

    def check_datagram(self, session: object, name: str, token: str | None) -> str | None:
        """None if a UDP frame for ``session`` with ``token`` may be accepted; else why not
        (the caller drops it; counted here)."""
        access = self._sessions.get(session)
        if access is None:
            return None
        if tokens_equal(token, access.token):
            return None
        access.frames_unauthorized += 1
        self.counters["udp_unauthorized"] += 1
        if token is None:
            return f"a frame for session {name!r} without the session's token: dropped"
        return f"a frame for session {name!r} with a wrong session token: dropped"

    # ------------------------------------------------------------------ stats ----------------
    def stats(self) -> dict[str, int]:
        """Server-wide counters of refusals, and ``access_control`` (1 when a token is required)."""
        return {"access_control": int(self.required), **self.counters}

    def session_stats(self, session: object) -> dict[str, int]:
        """The refusals about one session (nothing when access control is off)."""
        access = self._sessions.get(session)
        if access is None:
            return {}
        return {
            "frames_unauthorized": access.frames_unauthorized,
            "requests_forbidden": access.requests_forbidden,
        }


def _peer(ws: ServerConnection) -> str:
    """``host:port`` of the other end of a connection, for log lines."""
    try:
        host, port = ws.remote_address[:2]
    except (TypeError, ValueError):
        return "an unknown address"
    return f"{host}:{port}"
