"""The client against a real server on loopback: sessions, frames over WebSocket and UDP, typed
labeled frames equal to the offline labels, the blocking twin, and every error it raises."""

from __future__ import annotations

import asyncio
import contextlib
import socket
import threading
from collections.abc import Iterator
from typing import Any

import numpy as np
import pytest

from mocaplabel.client import (
    AsyncClient,
    Client,
    ClientError,
    ConnectionLost,
    ConnectionRefused,
    OpenRefused,
    ServerError,
)
from mocaplabel.errors import MocapLabelError
from mocaplabel.protocol.limits import ErrorCode
from mocaplabel.protocol.messages import FLAG_MEASURED
from mocaplabel.server.app import Server
from mocaplabel.sim.scene import Scene
from tests.server.conftest import TRAIN, assert_matches_offline, make_config, offline, open_msg
from tests.server.conftest import running as running_server

FRAMES = range(1, 41)


def _free_port(kind: int = socket.SOCK_STREAM) -> int:
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _url(server: Server) -> str:
    return f"ws://127.0.0.1:{server.ws_port}"


async def _open(client: AsyncClient, scene: Scene, name: str, mode: str = "lossless") -> None:
    await client.open(
        name,
        rate=scene.rate,
        labels=scene.labels,
        first_points=scene.first_frame(),
        mode=mode,  # type: ignore[arg-type]
        train_frames=TRAIN,
    )


async def test_closed_port_is_connection_refused() -> None:
    port = _free_port()
    with pytest.raises(ConnectionRefused, match=f"127.0.0.1:{port}") as info:
        await AsyncClient.connect(f"ws://127.0.0.1:{port}", open_timeout=5)
    assert isinstance(info.value, ClientError) and isinstance(info.value, MocapLabelError)
    with pytest.raises(ConnectionRefused, match="not a WebSocket URL"):
        await AsyncClient.connect("http://127.0.0.1:1")


async def test_lossless_websocket_and_udp_equal_offline_labels(scene: Scene) -> None:
    """Two sessions, one fed over WebSocket, one over UDP: typed results equal the offline run."""
    ref = offline(scene, FRAMES, open_msg(scene, "x"))
    async with running_server() as server:
        udp = f"127.0.0.1:{server.udp_port}"
        async with await AsyncClient.connect(_url(server), udp=udp, transport="ws") as client:
            opened = await client.open(
                "cl-ws",
                rate=scene.rate,
                labels=scene.labels,
                first_points=scene.first_frame(),
                mode="lossless",
                train_frames=TRAIN,
            )
            assert [s.name for s in opened.subjects] == list(scene.subjects)
            sub = await client.subscribe("cl-ws")
            await _open(client, scene, "cl-udp")
            sub_udp = await client.subscribe("cl-udp", "json")
            for t in FRAMES:  # 40 frames fit the lossless queue (256): UDP drops none
                pts = scene.frame(t)
                assert await client.send(pts, session="cl-ws", source_frame=t) == t - 1
                await client.send(pts, session="cl-udp", seq=t, transport="udp")
            got = [await sub.next(timeout=60) for _ in FRAMES]
            got_udp = [await sub_udp.next(timeout=60) for _ in FRAMES]
            for res, r, t in zip(got, ref, FRAMES, strict=True):
                assert (res.seq, res.source_frame, res.skipped) == (t - 1, t, 0)
                assert_matches_offline(res.message, r)
                np.testing.assert_array_equal(res.point_index, r[0])
                np.testing.assert_array_equal(res.positions, r[1])
                assert res.labels == scene.labels
                assert res.latency_ms >= res.server_latency_ms >= 0
                a = res.subjects[0]
                assert a.markers == tuple(x.split(":")[1] for x in a.labels)
                m = int(np.flatnonzero(a.measured)[0])
                np.testing.assert_array_equal(a.position(a.markers[m]), a.positions[m])
                assert np.all(a.flags[a.measured] & FLAG_MEASURED)
            for res, r, t in zip(got_udp, ref, FRAMES, strict=True):
                assert res.seq == t
                assert_matches_offline(res.message, r)
            stats = await client.stats("cl-udp")
            assert stats["frames_in"] == len(FRAMES) and stats["frames_dropped"] == 0
            assert (await client.stats())["sessions"] == 2
            desc = await client.describe("cl-ws")
            assert desc.mode == "lossless"
            closed = await client.close_session("cl-ws")
            assert closed.session == "cl-ws"
            with pytest.raises(StopAsyncIteration):
                await sub.__anext__()
            assert sub.closed_reason is not None and "closed" in sub.closed_reason


async def test_refused_open_and_server_errors(scene: Scene) -> None:
    async with running_server() as server, await AsyncClient.connect(_url(server)) as client:
        nan = np.full((scene.n_markers, 3), np.nan)
        with pytest.raises(OpenRefused) as info:
            await client.open("bad", rate=120.0, labels=scene.labels, first_points=nan)
        assert info.value.code == ErrorCode.BAD_OPEN and "no visible marker" in info.value.message
        with pytest.raises(OpenRefused, match="unknown labeler"):
            await client.open(
                "bad2",
                rate=120.0,
                labels=scene.labels,
                first_points=scene.first_frame(),
                labeler="nope",
            )
        await _open(client, scene, "good")
        with pytest.raises(OpenRefused) as info:
            await _open(client, scene, "good")
        assert info.value.code == ErrorCode.SESSION_EXISTS
        with pytest.raises(ServerError) as err:
            await client.describe("nobody")
        assert err.value.code == ErrorCode.UNKNOWN_SESSION and err.value.session == "nobody"
        with pytest.raises(ServerError, match="UNKNOWN_SESSION"):
            await client.subscribe("nobody")
        # A frame error comes back asynchronously: the next send raises it.
        await client.send(scene.frame(1), session="nobody", seq=5)
        with pytest.raises(ServerError) as err:
            for _ in range(200):
                await asyncio.sleep(0.01)
                await client.send(scene.frame(1), session="nobody", seq=6)
        assert err.value.seq == 5 and err.value.code == ErrorCode.UNKNOWN_SESSION
        with pytest.raises(MocapLabelError, match="NaN"):
            await client.send(np.full((2, 3), np.nan), session="good")
        assert client.connected  # errors cost nothing else
        assert (await client.stats("good"))["frames_in"] == 0


async def test_connection_lost_when_the_server_stops(scene: Scene) -> None:
    server = Server(make_config())
    await server.start()
    try:
        client = await AsyncClient.connect(_url(server))
        await _open(client, scene, "gone")
        sub = await client.subscribe()
        await client.send(scene.frame(1))
        await sub.next(timeout=60)
    finally:
        await server.stop()
    with pytest.raises(StopAsyncIteration):  # the server said goodbye: a clean end
        await sub.__anext__()
    assert sub.closed_reason == "server shutting down"
    for _ in range(100):
        if not client.connected:
            break
        await asyncio.sleep(0.02)
    with pytest.raises(ConnectionLost, match="server shutting down"):
        await client.send(scene.frame(2))
    with pytest.raises(ConnectionLost):
        await client.stats()
    await client.close()


async def test_pending_request_fails_with_connection_lost() -> None:
    """A server that accepts the connection and closes it without answering."""
    from websockets.asyncio.server import ServerConnection, serve

    async def handler(ws: ServerConnection) -> None:
        await ws.recv()
        await ws.close(1011, "boom")

    async with serve(handler, "127.0.0.1", 0) as ws_server:
        port = next(iter(ws_server.sockets)).getsockname()[1]
        async with await AsyncClient.connect(f"ws://127.0.0.1:{port}") as client:
            with pytest.raises(ConnectionLost, match="boom"):
                await client.stats()
            assert not client.connected


async def test_request_timeout_is_a_client_error() -> None:
    from websockets.asyncio.server import ServerConnection, serve

    async def silent(ws: ServerConnection) -> None:
        async for _ in ws:
            pass

    async with serve(silent, "127.0.0.1", 0) as ws_server:
        port = next(iter(ws_server.sockets)).getsockname()[1]
        client = await AsyncClient.connect(f"ws://127.0.0.1:{port}", timeout=0.2)
        async with client:
            with pytest.raises(ClientError, match="no reply to getstats"):
                await client.stats()
            with pytest.raises(MocapLabelError, match="open one first"):
                await client.send([[0.0, 0.0, 0.0]])
            with pytest.raises(MocapLabelError, match="no UDP target"):
                await client.send([[0.0, 0.0, 0.0]], session="s", transport="udp")


# ------------------------------------------------------------------ the blocking client --------
@contextlib.contextmanager
def server_in_thread(**config: Any) -> Iterator[Server]:
    """A server (``config``: settings of :func:`make_config`) on its own event loop in a
    thread (the test's thread stays blocking)."""
    loop = asyncio.new_event_loop()
    thread = threading.Thread(target=loop.run_forever, daemon=True)
    thread.start()
    server = Server(make_config(**config))
    asyncio.run_coroutine_threadsafe(server.start(), loop).result(30)
    try:
        yield server
    finally:
        asyncio.run_coroutine_threadsafe(server.stop(), loop).result(60)
        loop.call_soon_threadsafe(loop.stop)
        thread.join(10)
        loop.close()


def test_blocking_client(scene: Scene) -> None:
    port = _free_port()
    with pytest.raises(ConnectionRefused):
        Client.connect(f"ws://127.0.0.1:{port}", open_timeout=5)
    ref = offline(scene, range(1, 11), open_msg(scene, "x"))
    with server_in_thread() as server, Client.connect(_url(server)) as client:
        client.open(
            "blk",
            rate=scene.rate,
            labels=scene.labels,
            first_points=scene.first_frame(),
            mode="lossless",
            train_frames=TRAIN,
        )
        frames = client.subscribe()
        for t in range(1, 11):
            client.send(scene.frame(t), source_frame=t)
        got = [next(frames) for _ in range(10)]
        for res, r in zip(got, ref, strict=True):
            assert_matches_offline(res.message, r)
        with pytest.raises(OpenRefused):
            client.open(
                "blk", rate=scene.rate, labels=scene.labels, first_points=scene.first_frame()
            )
        assert client.stats("blk")["frames_labeled"] == 10
        client.close_session("blk")
        assert list(frames) == []
        assert frames.closed_reason is not None
    assert not client.connected
    client.close()  # idempotent
