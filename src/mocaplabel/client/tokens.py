"""The server token a client presents (docs/security.md): given, or from ``$MOCAPLABEL_TOKEN``."""

from __future__ import annotations

import os

from mocaplabel.errors import InputError
from mocaplabel.protocol.limits import MAX_TOKEN_BYTES

#: Environment variable holding the server's token (the server reads the same one).
ENV_TOKEN = "MOCAPLABEL_TOKEN"
#: The server's setting that makes a token at start: no client can present it.
_GENERATE = "generate"


def resolve_token(token: str | None) -> str | None:
    """The server token a client presents: ``token``, else ``$MOCAPLABEL_TOKEN``, else none
    (``""`` also means none). :class:`InputError` for one no server can have (the message
    never quotes it)."""
    source = "the token"
    if token is None:
        token = os.environ.get(ENV_TOKEN, "")
        source = ENV_TOKEN
    if not token:
        return None
    if token == _GENERATE:
        raise InputError(
            f"{source} is {_GENERATE!r}, which tells a server to make a token: give the "
            "clients the token the server printed at start"
        )
    if len(token) > MAX_TOKEN_BYTES or not all("!" <= ch <= "~" for ch in token):
        raise InputError(
            f"{source} must be 1..{MAX_TOKEN_BYTES} printable ASCII characters without spaces"
        )
    return token
