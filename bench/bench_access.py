"""What access control costs (docs/security.md): per UDP datagram, and per WebSocket connection.

1. **Per datagram**, the work the server does on a UDP frame before the session takes it:
   decoding it (``codec.decode``) and, on a server with a token, checking its session token
   (:meth:`~mocaplabel.server.auth.AccessControl.check_datagram`: a lookup and a constant-time
   comparison). A frame of 5 people (41 markers each) and 5 ghosts, without a token (a server
   without one), with the right token, and with a wrong one (what an attacker's datagram costs
   before it is dropped). Median and p99 of ``REPEATS`` calls, microseconds.
2. **Per connection**, against a real server on loopback (in this process): connect, send
   ``get_stats``, receive ``stats``, close; without a token, with the token in the handshake,
   and the refusal of a connection without it (connect until its ``UNAUTHORIZED`` error).
   Median and p99 of ``CONNECTIONS`` connections, milliseconds.

From the repository root: ``python -m bench access`` or ``python bench/bench_access.py``.
"""

from __future__ import annotations

import asyncio
import functools
import time
from collections.abc import Awaitable, Callable
from typing import Any

import numpy as np

REPEATS = 20_000
CONNECTIONS = 200
TOKEN = "bench-server-token-0123456789abcdef"


def _frame_bytes(token: str | None) -> bytes:
    from mocaplabel.protocol import codec
    from mocaplabel.protocol.messages import Frame

    rng = np.random.default_rng(0)
    points = rng.uniform(-2000, 2000, (5 * 41 + 5, 3)).astype(np.float32)
    return codec.encode(Frame("take1", 1234, points, 1234, 10_283_333, token=token))


def _percentiles(samples: list[float]) -> tuple[float, float]:
    p50, p99 = np.percentile(samples, [50, 99])
    return float(p50), float(p99)


def per_datagram() -> list[tuple[str, int, float, float]]:
    """(case, bytes, median µs, p99 µs) of decode + token check."""
    from mocaplabel.protocol import codec
    from mocaplabel.server.auth import AccessControl

    class _Session:  # what AccessControl keys its records by (any object)
        pass

    open_rules, secured = AccessControl(None), AccessControl(TOKEN)
    session = _Session()
    open_rules.register(session, 1)
    secured.register(session, 1)
    token = secured.session_token(session)
    cases: list[tuple[str, AccessControl, bytes]] = [
        ("no token (server without one)", open_rules, _frame_bytes(None)),
        ("the session's token", secured, _frame_bytes(token)),
        ("a wrong token (dropped)", secured, _frame_bytes("x" * 32)),
    ]
    rows = []
    for name, rules, data in cases:
        samples = []
        for _ in range(REPEATS):
            t0 = time.perf_counter()
            msg = codec.decode(data)
            rules.check_datagram(session, "take1", msg.token)  # type: ignore[union-attr]
            samples.append((time.perf_counter() - t0) * 1e6)
        rows.append((name, len(data), *_percentiles(samples)))
    return rows


async def _time_connections(
    connect_once: Callable[[], Awaitable[None]],
) -> tuple[float, float]:
    samples = []
    for _ in range(CONNECTIONS):
        t0 = time.perf_counter()
        await connect_once()
        samples.append((time.perf_counter() - t0) * 1e3)
    return _percentiles(samples)


async def per_connection() -> list[tuple[str, float, float]]:
    """(case, median ms, p99 ms) of one connection's life."""
    from websockets.asyncio.client import connect

    from mocaplabel.protocol import codec
    from mocaplabel.protocol.messages import Error, GetStats, Stats
    from mocaplabel.server.app import Server
    from mocaplabel.server.config import ServerConfig

    def config(**kw: Any) -> ServerConfig:
        return ServerConfig(udp_port=0, ws_port=0, stats_interval=0.0, standby_worker=False, **kw)

    async def round_trip(url: str, headers: dict[str, str] | None, reply: type) -> None:
        async with connect(url, additional_headers=headers, compression=None) as ws:
            if reply is Stats:
                await ws.send(codec.encode(GetStats()))
            data = await ws.recv()
            assert isinstance(codec.decode(data), reply)  # type: ignore[arg-type]

    rows = []
    for name, kw, headers, reply in (
        ("no token (server without one)", {}, None, Stats),
        ("with the token", {"token": TOKEN}, {"Authorization": f"Bearer {TOKEN}"}, Stats),
        ("without it: refused", {"token": TOKEN}, None, Error),
    ):
        server = Server(config(**kw))
        await server.start()
        url = f"ws://127.0.0.1:{server.ws_port}"
        try:
            once = functools.partial(round_trip, url, headers, reply)
            rows.append((name, *await _time_connections(once)))
        finally:
            await server.stop()
    return rows


def main() -> str:
    import logging

    logging.getLogger("mocaplabel").setLevel(logging.ERROR)  # the refusals are logged
    lines = [
        f"per UDP datagram: decode + session token check, {REPEATS} calls, one thread",
        f"  {'datagram':<32} {'bytes':>6} {'p50 µs':>8} {'p99 µs':>8}",
    ]
    for name, size, p50, p99 in per_datagram():
        lines.append(f"  {name:<32} {size:>6} {p50:>8.1f} {p99:>8.1f}")
    lines += [
        "",
        f"per WebSocket connection on loopback: connect, get_stats, stats, close "
        f"({CONNECTIONS} each)",
        f"  {'connection':<32} {'p50 ms':>8} {'p99 ms':>8}",
    ]
    for name, p50, p99 in asyncio.run(per_connection()):
        lines.append(f"  {name:<32} {p50:>8.2f} {p99:>8.2f}")
    return "\n".join(lines)


if __name__ == "__main__":
    print(main())
