"""Each access-control attack of issue 26 item 5 against a real server on loopback.

A server (in this process) with one session, opened by its owner and watched by a subscriber;
then a web page (a foreign ``Origin``), a process without the server token, another client
(with the server token, when there is one) and stray UDP datagrams try to subscribe, inject
frames, reset, close and take the session over; last, the owner's own frames, over WebSocket
and UDP, and its close. One line per attack with what the server did; run twice, without a
token (a loopback server's default) and with one.

From the repository root: ``python -m bench access_attacks``; ``python
bench/bench_access_attacks.py [--token]`` runs one of the two, and runs against code from
before access control (``PYTHONPATH=<its src>``, without ``--token``) for a comparison.
"""

from __future__ import annotations

import asyncio
import contextlib
import socket
import sys
from typing import Any

import numpy as np
from websockets.asyncio.client import connect
from websockets.exceptions import ConnectionClosed, InvalidStatus
from websockets.typing import Origin

from mocaplabel.protocol import codec
from mocaplabel.protocol.messages import (
    Close,
    Closed,
    Error,
    Frame,
    GetStats,
    LabeledFrame,
    Open,
    Opened,
    Reset,
    Subscribe,
    Subscribed,
)
from mocaplabel.server.app import Server
from mocaplabel.server.config import ServerConfig
from mocaplabel.sim.presets import synthetic_scene

TOKEN = "the-studio-token-0123456789"

WAIT = 3.0


async def reply(ws: Any, timeout: float = WAIT) -> Any:
    try:
        data = await asyncio.wait_for(ws.recv(), timeout)
    except TimeoutError:
        return None
    except ConnectionClosed as exc:
        return f"closed {exc.rcvd.code if exc.rcvd else ''}"
    return codec.decode(data)


def verdict(msg: Any) -> str:
    if msg is None:
        return "accepted (no error)"
    if isinstance(msg, Error):
        return f"refused {msg.code.name}"
    return f"accepted ({type(msg).__name__})"


async def attacks(secure: bool) -> list[tuple[str, str]]:
    """Each attack against a fresh server (with a token if ``secure``): (attack, outcome)."""
    auth = {"Authorization": f"Bearer {TOKEN}"} if secure else None
    scene = synthetic_scene(1, n_frames=200, seed=3)
    kw: dict[str, Any] = {"token": TOKEN} if secure else {}
    server = Server(
        ServerConfig(udp_port=0, ws_port=0, stats_interval=0.0, standby_worker=False, **kw)
    )
    await server.start()
    url = f"ws://127.0.0.1:{server.ws_port}"
    rows: list[tuple[str, str]] = []
    owner = await connect(url, additional_headers=auth, max_size=None)
    watch = await connect(url, additional_headers=auth, max_size=None)
    await owner.send(
        codec.encode(
            Open(
                "take",
                scene.rate,
                mode="lossless",
                labels=scene.labels,
                first_points=scene.first_frame().astype(np.float32),
                train_frames=12,
            )
        )
    )
    opened = await reply(owner, 120)
    assert isinstance(opened, Opened), opened
    stoken = getattr(opened, "token", None)
    await watch.send(codec.encode(Subscribe("take")))
    assert isinstance(await reply(watch), Subscribed)

    # 1. a web page
    try:
        async with connect(url, origin=Origin("http://evil.example")) as ws:
            await ws.send(codec.encode(GetStats()))
            rows.append(
                ("web page (Origin http://evil.example) connects", verdict(await reply(ws)))
            )
    except InvalidStatus as exc:
        rows.append(
            (
                "web page (Origin http://evil.example) connects",
                f"refused HTTP {exc.response.status_code}",
            )
        )

    # 2. a local process without the token
    async with connect(url, max_size=None) as ws:
        with contextlib.suppress(ConnectionClosed):
            await ws.send(codec.encode(Subscribe("take")))
        rows.append(("process without token: subscribe", verdict(await reply(ws))))
    async with connect(url, max_size=None) as ws:
        with contextlib.suppress(ConnectionClosed):
            await ws.send(codec.encode(Frame("take", 500, scene.frame(5).astype(np.float32))))
        rows.append(("process without token: inject a frame", verdict(await reply(ws))))

    # 3. another client (holding the server token when there is one)
    async with connect(url, additional_headers=auth, max_size=None) as ws:
        await ws.send(codec.encode(Frame("take", 600, scene.frame(6).astype(np.float32))))
        rows.append(("other client: inject a frame", verdict(await reply(ws))))
        await ws.send(codec.encode(Reset("take", id=1)))
        rows.append(("other client: reset", verdict(await reply(ws))))
        await ws.send(codec.encode(Subscribe("take", id=2)))
        rows.append(("other client: subscribe", verdict(await reply(ws))))
    async with connect(url, additional_headers=auth, max_size=None) as ws:
        await ws.send(codec.encode(Close("take", id=3)))
        got = await reply(ws, 30)
        rows.append(("other client: close", verdict(got)))
        if isinstance(got, Closed):
            await ws.send(
                codec.encode(
                    Open(
                        "take",
                        scene.rate,
                        mode="lossless",
                        labels=scene.labels,
                        first_points=scene.first_frame().astype(np.float32),
                        train_frames=12,
                        id=4,
                    )
                )
            )
            rows.append(
                ("other client: take over (close, open own)", verdict(await reply(ws, 120)))
            )
        else:
            await ws.send(
                codec.encode(
                    Open(
                        "take",
                        scene.rate,
                        labels=scene.labels,
                        first_points=scene.first_frame().astype(np.float32),
                        id=4,
                    )
                )
            )
            rows.append(
                (
                    "other client: take over (close, open own)",
                    f"close refused; open {verdict(await reply(ws, 120))}",
                )
            )

    # 4. UDP frames
    alive = "take" in server.sessions and server.sessions["take"].state == "open"
    if alive:
        before = server.stats("take")["frames_in"]
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
            sock.sendto(
                codec.encode(Frame("take", 700, scene.frame(7).astype(np.float32))),
                ("127.0.0.1", server.udp_port),
            )
            await asyncio.sleep(1.0)
            rows.append(
                (
                    "UDP frame without the session token",
                    "labeled" if server.stats("take")["frames_in"] > before else "dropped",
                )
            )
            if secure:
                before = server.stats("take")["frames_in"]
                sock.sendto(
                    codec.encode(
                        Frame("take", 701, scene.frame(7).astype(np.float32), token="x" * 32)
                    ),
                    ("127.0.0.1", server.udp_port),
                )
                await asyncio.sleep(1.0)
                rows.append(
                    (
                        "UDP frame with a wrong session token",
                        "labeled" if server.stats("take")["frames_in"] > before else "dropped",
                    )
                )
        # 5. the owner's own use
        await owner.send(codec.encode(Frame("take", 1, scene.frame(1).astype(np.float32))))
        ok = None
        for _ in range(10):
            msg = await reply(watch, 10)
            if isinstance(msg, LabeledFrame) and msg.seq == 1:
                ok = msg
                break
        rows.append(("owner: frame over WebSocket", "labeled" if ok else "not labeled"))
        if stoken:
            with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
                sock.sendto(
                    codec.encode(Frame("take", 2, scene.frame(2).astype(np.float32), token=stoken)),
                    ("127.0.0.1", server.udp_port),
                )
            ok = None
            for _ in range(10):
                msg = await reply(watch, 10)
                if isinstance(msg, LabeledFrame) and msg.seq == 2:
                    ok = msg
                    break
            rows.append(
                ("owner: UDP frame with the session token", "labeled" if ok else "not labeled")
            )
        await owner.send(codec.encode(Close("take", id=9)))
        rows.append(("owner: close", verdict(await reply(owner, 60))))
    stats = server.stats()
    await owner.close()
    await watch.close()
    await server.stop()
    keys = ("ws_origin_refused", "ws_unauthorized", "ws_forbidden", "udp_unauthorized")
    rows.append(("refusals counted", ", ".join(f"{k} {stats.get(k)}" for k in keys)))
    return rows


def table(columns: dict[str, list[tuple[str, str]]]) -> str:
    """The attacks as rows, one column of outcomes per run."""
    names = list(columns)
    attacks = list(dict.fromkeys(a for rows in columns.values() for a, _ in rows))
    width = max(len(a) for a in attacks)
    lines = [f"{'attack':<{width}}  " + "  |  ".join(names)]
    for a in attacks:
        cells = [dict(columns[n]).get(a, "-") for n in names]
        lines.append(f"{a:<{width}}  " + "  |  ".join(cells))
    return "\n".join(lines)


def main() -> str:
    return table(
        {
            "no token": asyncio.run(attacks(False)),
            "with a token": asyncio.run(attacks(True)),
        }
    )


if __name__ == "__main__":
    secure = "--token" in sys.argv
    print(table({"with a token" if secure else "no token": asyncio.run(attacks(secure))}))
