"""Shutdown keeps to one ``shutdown_timeout``, also when a subscriber never reads: what is not
done at the deadline is cut off (its connection dropped), never waited for a second time."""

from __future__ import annotations

import asyncio
import contextlib
import logging
import os
import signal
import socket
import time
from collections.abc import AsyncIterator

import numpy as np
import pytest
from websockets.asyncio.client import ClientConnection, connect
from websockets.exceptions import ConnectionClosed

from mocaplabel.protocol.messages import (
    Closed,
    Frame,
    GetStats,
    Opened,
    Stats,
    Subscribe,
    Subscribed,
)
from mocaplabel.sim.scene import Scene
from tests.server.conftest import (
    TIMEOUT,
    Client,
    client,
    frame_msg,
    make_config,
    open_msg,
    running,
    start_serve,
)

#: Far-away ghost points added to each frame: its labeled frame carries them all (unlabeled),
#: so a subscriber that never reads soon has more waiting than the sockets hold.
GHOSTS = np.random.default_rng(0).uniform(50_000, 60_000, (400, 3)).astype(np.float32)


@contextlib.asynccontextmanager
async def never_reading(url: str) -> AsyncIterator[Client]:
    """A WebSocket client that reads nothing after its `subscribed`: a small receive buffer,
    and the client library stops reading the socket once one message waits."""
    host, port = url.removeprefix("ws://").rsplit(":", 1)
    sock = socket.socket()
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
    sock.connect((host, int(port)))
    ws: ClientConnection = await connect(url, sock=sock, max_queue=1, max_size=None)
    try:
        yield Client(ws)
    finally:
        ws.transport.abort()


async def feed(c: Client, name: str, scene: Scene, n: int) -> None:
    """``n`` frames (with the ghosts) into a lossless session, then wait until all are
    labeled."""
    for t in range(1, n + 1):
        frame = frame_msg(scene, name, t)
        await c.send(Frame(name, t, np.concatenate([frame.points, GHOSTS])))
    for _ in range(int(TIMEOUT / 0.05)):
        await c.send(GetStats(name))
        if (await c.expect(Stats)).values["frames_labeled"] >= n:
            return
        await asyncio.sleep(0.05)
    raise AssertionError("the frames were not labeled")


async def test_a_subscriber_that_never_reads_is_cut_off_at_the_deadline(
    scene: Scene, caplog: pytest.LogCaptureFixture
) -> None:
    """A subscriber that stopped reading with a backlog: at the deadline its connection is
    dropped, and `stop()` returns then with every connection gone (nothing is left waiting on
    it); a subscriber that reads gets `closed` and a clean close (1001) meanwhile. The old
    shutdown waited one timeout for the subscriber, then another for its connection."""
    timeout = 3.0
    caplog.set_level(logging.WARNING, "mocaplabel.server")
    async with (
        running(make_config(shutdown_timeout=timeout)) as server,
        client(server) as feeder,
        client(server) as c,
    ):
        url = f"ws://127.0.0.1:{server.ws_port}"
        async with never_reading(url) as slow:
            await feeder.send(open_msg(scene, "s", labeler="closest-point"))
            await feeder.expect(Opened)
            await c.send(Subscribe("s"))
            await c.expect(Subscribed)
            await slow.send(Subscribe("s", format="json"))
            await slow.expect(Subscribed)
            reader = asyncio.create_task(_read_all(c.ws))
            await feed(feeder, "s", scene, 200)
            (backlog,) = [
                sub for sub in server.sessions["s"].subscribers.values() if sub.format == "json"
            ]
            assert backlog.pending > 0  # it stopped reading with frames waiting
            await server.stop()
            assert not server._connections  # every connection handler has returned
            closed, code = await asyncio.wait_for(reader, TIMEOUT)
            assert closed is not None and "shutting down" in closed.reason
            assert code == 1001  # the reading client's connection closed cleanly
    assert f"did not take its last frames within {timeout:g} s (subscriber {backlog.id}" in (
        caplog.text
    )


async def _read_all(ws: ClientConnection) -> tuple[Closed | None, int | None]:
    """Read until the connection closes: the last `closed` received, and the close code."""
    from mocaplabel.protocol import codec

    closed = None
    try:
        while True:
            msg = codec.decode(await ws.recv())  # type: ignore[arg-type]
            if isinstance(msg, Closed):
                closed = msg
    except ConnectionClosed as exc:
        return closed, None if exc.rcvd is None else exc.rcvd.code


async def test_sigterm_with_a_subscriber_that_never_reads_exits_within_the_timeout(
    scene: Scene,
) -> None:
    """`mocaplabel serve --shutdown-timeout 4` with a subscriber that never reads: SIGTERM, and
    the process exits 0, saying which connection it dropped. Before, it waited for that
    connection's close handshake (the WebSocket library's own 10 s) after its own timeout."""
    timeout = 4.0
    proc, url = await start_serve(
        "--shutdown-timeout", str(timeout), "--stats-interval", "0",
        stderr=asyncio.subprocess.PIPE,
    )  # fmt: skip
    assert proc.stderr is not None
    log_text = asyncio.create_task(proc.stderr.read())
    try:
        async with connect(url, max_size=None) as ws, never_reading(url) as slow:
            c = Client(ws)
            await c.send(open_msg(scene, "s", labeler="closest-point"))
            await c.expect(Opened)
            await slow.send(Subscribe("s", format="json"))
            await slow.expect(Subscribed)
            await feed(c, "s", scene, 200)
            started = time.monotonic()
            os.killpg(proc.pid, signal.SIGTERM)
            assert await asyncio.wait_for(proc.wait(), TIMEOUT) == 0
            elapsed = time.monotonic() - started
    finally:
        if proc.returncode is None:
            os.killpg(proc.pid, signal.SIGKILL)
            await proc.wait()
    text = (await log_text).decode()
    assert f"did not take its last frames within {timeout:g} s" in text, text
    assert "Traceback" not in text, text
    # a liveness bound, not a speed measurement: the old code waited the WebSocket library's
    # own 10 s after the timeout; the new one is done at the deadline
    assert elapsed < timeout + 8.0, (elapsed, text)
