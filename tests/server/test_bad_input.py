"""Every kind of bad input gets a clear error (WebSocket) or is counted (UDP), while a healthy
session keeps streaming correctly at the same time."""

from __future__ import annotations

import asyncio
import socket
from typing import Any

import msgpack
import numpy as np

from mocaplabel.protocol import codec
from mocaplabel.protocol.limits import ErrorCode
from mocaplabel.protocol.messages import (
    Error,
    Frame,
    LabeledFrame,
    Open,
    Opened,
    Subscribe,
    Subscribed,
)
from mocaplabel.server.app import Server
from mocaplabel.sim.scene import Scene
from tests.server.conftest import (
    Client,
    assert_matches_offline,
    client,
    frame_msg,
    make_config,
    offline,
    open_msg,
    running,
)

MAX_MESSAGE = 64 * 1024
MAX_DATAGRAM = 16 * 1024


def raw(**fields: Any) -> bytes:
    return msgpack.packb({"v": 1, **fields}, use_bin_type=True)


def nan_frame(session: str, value: float) -> bytes:
    pts = np.array([[value, 0.0, 0.0], [1.0, 2.0, 3.0]], dtype="<f4").tobytes()
    return raw(type="frame", session=session, seq=7, points=pts)


async def expect_error(c: Client, data: bytes | str, code: ErrorCode) -> Error:
    await c.ws.send(data)
    error = await c.expect(Error)
    assert error.code == code, error
    assert error.message
    return error


async def bad_websocket_inputs(server: Server, scene: Scene) -> None:
    async with client(server) as c:
        await expect_error(c, b"\xc1\xc1 not msgpack", ErrorCode.BAD_MESSAGE)
        await expect_error(c, "{not json", ErrorCode.BAD_MESSAGE)
        await expect_error(c, msgpack.packb([1, 2, 3]), ErrorCode.BAD_MESSAGE)
        await expect_error(c, raw(type="no_such_type"), ErrorCode.BAD_MESSAGE)
        wrong = raw(type="frame", session="healthy", seq="one", points=b"")
        error = await expect_error(c, wrong, ErrorCode.BAD_FIELD)
        assert "seq" in error.message
        await expect_error(
            c,
            '{"v": 1, "type": "frame", "session": "healthy", "seq": 1, "points": "x"}',
            ErrorCode.BAD_FIELD,
        )
        await expect_error(c, b"\x80" * (MAX_MESSAGE + 1), ErrorCode.TOO_LARGE)
        await expect_error(
            c,
            raw(type="frame", session="x", seq=1, points=b"\0" * 12, v=99),
            ErrorCode.UNSUPPORTED_VERSION,
        )
        for value in (np.nan, np.inf, -np.inf):
            error = await expect_error(c, nan_frame("healthy", value), ErrorCode.BAD_POINTS)
            assert error.seq == 7
        pts = scene.frame(1).astype(np.float32)
        error = await expect_error(
            c, codec.encode(Frame("nosuch", 3, pts)), ErrorCode.UNKNOWN_SESSION
        )
        assert error.session == "nosuch" and error.seq == 3
        await expect_error(c, codec.encode(open_msg(scene, "healthy")), ErrorCode.SESSION_EXISTS)
        await expect_error(c, codec.encode(Opened("healthy", ())), ErrorCode.NOT_ALLOWED)
        await expect_error(c, codec.encode(Open("m", 120.0, models=("{}",))), ErrorCode.BAD_OPEN)
        await expect_error(
            c, codec.encode(open_msg(scene, "x", labeler="nope")), ErrorCode.BAD_OPEN
        )
        # A first frame the labeler cannot start from.
        nan_first = open_msg(scene, "nanfirst")
        bad_open = Open(
            "nanfirst",
            120.0,
            labels=nan_first.labels,
            first_points=np.full((len(nan_first.labels), 3), np.nan, np.float32),
        )
        error = await expect_error(c, codec.encode(bad_open), ErrorCode.BAD_OPEN)
        assert "visible" in error.message
        # Options the labeler refuses when its worker starts.
        error = await expect_error(
            c, codec.encode(open_msg(scene, "train1", train_frames=1)), ErrorCode.BAD_OPEN
        )
        assert "train_frames" in error.message
        assert "nanfirst" not in server.sessions and "train1" not in server.sessions
        # The connection still works after all that.
        await c.send(Subscribe("healthy"))
        await c.expect(Subscribed)


async def bad_udp_inputs(server: Server, scene: Scene) -> int:
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    address = ("127.0.0.1", server.udp_port)
    pts = scene.frame(1).astype(np.float32)
    bad = [
        b"\xc1 not msgpack",
        raw(type="frame", session="healthy", seq="one", points=b""),
        b"\x80" * (MAX_DATAGRAM + 1),
        nan_frame("healthy", np.nan),
        nan_frame("healthy", np.inf),
        codec.encode(Frame("nosuch", 1, pts)),
        codec.encode(open_msg(scene, "via-udp")),  # only frames over UDP
    ]
    try:
        for data in bad:
            sock.sendto(data, address)
            await asyncio.sleep(0.01)
    finally:
        sock.close()
    return len(bad)


async def test_bad_input_is_answered_and_costs_the_healthy_session_nothing(scene: Scene) -> None:
    frames = range(1, 81)
    msg = open_msg(scene, "healthy")
    config = make_config(max_message_bytes=MAX_MESSAGE, max_datagram_bytes=MAX_DATAGRAM)
    async with running(config) as server, client(server) as feed, client(server) as sub:
        await feed.send(msg)
        await feed.expect(Opened)
        await sub.send(Subscribe("healthy"))
        await sub.expect(Subscribed)

        async def stream() -> None:
            for t in frames:
                await feed.send(frame_msg(scene, "healthy", t))
                await asyncio.sleep(0.01)

        async def collect() -> list[LabeledFrame]:
            return [await sub.expect(LabeledFrame) for _ in frames]

        got, _, n_udp, _ = await asyncio.gather(
            collect(), stream(), bad_udp_inputs(server, scene), bad_websocket_inputs(server, scene)
        )
        for frame, ref in zip(got, offline(scene, frames, msg), strict=True):
            assert_matches_offline(frame, ref)
        stats = server.stats()
        for _ in range(500):  # the last datagrams may still be on their way
            if server.stats()["udp_datagrams"] == n_udp:
                break
            await asyncio.sleep(0.01)
        stats = server.stats()
        assert stats["udp_rejected"] == stats["udp_datagrams"] == n_udp
        assert server.stats("healthy")["frames_labeled"] == len(frames)
        assert server.stats("healthy")["frames_rejected"] == 0
