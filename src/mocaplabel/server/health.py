"""Health check of a running server (the Docker ``HEALTHCHECK``): ``python -m
mocaplabel.server.health [ws://HOST:PORT]`` asks for the server's stats over WebSocket and exits
0 if a ``stats`` reply arrives within the timeout, 1 otherwise (saying why on stderr).

Without a URL it uses ``ws://127.0.0.1:$MOCAPLABEL_WS_PORT`` (default port 7601).
"""

from __future__ import annotations

import asyncio
import os
import sys
from collections.abc import Sequence

from mocaplabel.protocol import codec
from mocaplabel.protocol.messages import GetStats, Stats
from mocaplabel.server.config import ServerConfig

TIMEOUT_S = 5.0


async def check(url: str, timeout: float = TIMEOUT_S) -> Stats:
    """The server's stats; raises (OSError, TimeoutError, a websockets or protocol error) if
    the server does not answer properly."""
    from websockets.asyncio.client import connect

    async with asyncio.timeout(timeout), connect(url, open_timeout=timeout) as ws:
        await ws.send(codec.encode(GetStats()))
        data = await ws.recv()
        reply = codec.decode_json(data) if isinstance(data, str) else codec.decode(data)
        if not isinstance(reply, Stats):
            raise RuntimeError(f"expected stats, got {type(reply).__name__}")
        return reply


def main(argv: Sequence[str] | None = None) -> int:
    args = list(sys.argv[1:] if argv is None else argv)
    port = os.environ.get("MOCAPLABEL_WS_PORT", str(ServerConfig().ws_port))
    url = args[0] if args else f"ws://127.0.0.1:{port}"
    try:
        stats = asyncio.run(check(url))
    except Exception as exc:  # any failure means unhealthy; say which
        sys.stderr.write(f"mocaplabel health: {url}: {type(exc).__name__}: {exc}\n")
        return 1
    sys.stdout.write(f"mocaplabel health: ok, {stats.values.get('sessions', 0)} session(s)\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
