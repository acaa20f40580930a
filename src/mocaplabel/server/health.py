"""Health check of a running server (the Docker ``HEALTHCHECK``): ``python -m
mocaplabel.server.health [ws://HOST:PORT]`` asks for the server's stats over WebSocket and exits
0 if a ``stats`` reply arrives within the timeout, 1 otherwise (saying why on stderr).

Without a URL it uses ``ws://127.0.0.1:$MOCAPLABEL_WS_PORT`` (default port 7601). A server
with a token wants it: the check presents ``$MOCAPLABEL_TOKEN`` (the variable the server read
its token from, in a container); a server that answers ``UNAUTHORIZED`` (its token was
generated at start, or is another) is alive all the same, and the check says so and passes.
"""

from __future__ import annotations

import asyncio
import os
import sys
from collections.abc import Sequence

from mocaplabel.protocol import codec
from mocaplabel.protocol.limits import ErrorCode
from mocaplabel.protocol.messages import Error, GetStats, Message, Stats
from mocaplabel.server.config import GENERATE_TOKEN, ServerConfig

TIMEOUT_S = 5.0


async def check(url: str, timeout: float = TIMEOUT_S, token: str | None = None) -> Message:
    """The server's stats, or the ``UNAUTHORIZED`` error of a server that wants another
    ``token``; raises (OSError, TimeoutError, a websockets or protocol error) if the server
    does not answer properly."""
    from websockets.asyncio.client import connect

    headers = {"Authorization": f"Bearer {token}"} if token else None
    async with (
        asyncio.timeout(timeout),
        connect(url, open_timeout=timeout, additional_headers=headers) as ws,
    ):
        await ws.send(codec.encode(GetStats()))
        data = await ws.recv()
        reply = codec.decode_json(data) if isinstance(data, str) else codec.decode(data)
        if isinstance(reply, Error) and reply.code == ErrorCode.UNAUTHORIZED:
            return reply
        if not isinstance(reply, Stats):
            raise RuntimeError(f"expected stats, got {type(reply).__name__}")
        return reply


def main(argv: Sequence[str] | None = None) -> int:
    args = list(sys.argv[1:] if argv is None else argv)
    port = os.environ.get("MOCAPLABEL_WS_PORT", str(ServerConfig().ws_port))
    url = args[0] if args else f"ws://127.0.0.1:{port}"
    token = os.environ.get("MOCAPLABEL_TOKEN", "")
    try:
        reply = asyncio.run(check(url, token=None if token == GENERATE_TOKEN else token))
    except Exception as exc:  # any failure means unhealthy; say which
        sys.stderr.write(f"mocaplabel health: {url}: {type(exc).__name__}: {exc}\n")
        return 1
    if isinstance(reply, Stats):
        sessions = reply.values.get("sessions", 0)
        sys.stdout.write(f"mocaplabel health: ok, {sessions} session(s)\n")
    else:
        sys.stdout.write(
            "mocaplabel health: ok, the server answers (it wants a token this check does not "
            "have: set MOCAPLABEL_TOKEN to read its stats)\n"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
