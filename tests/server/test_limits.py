"""Bounds: lossless backpressure on WebSocket, counted drops on UDP, session and subscriber
limits; and Reset restarting the labeler from the labeled first frame."""

from __future__ import annotations

import asyncio
import socket

from mocaplabel.protocol import codec
from mocaplabel.protocol.limits import ErrorCode
from mocaplabel.protocol.messages import (
    Error,
    GetStats,
    LabeledFrame,
    Opened,
    Reset,
    Stats,
    Subscribe,
    Subscribed,
)
from mocaplabel.sim.scene import Scene
from tests.server.conftest import (
    assert_matches_offline,
    client,
    frame_msg,
    make_config,
    offline,
    open_msg,
    running,
)


async def test_lossless_bounds_limits_and_reset(scene: Scene) -> None:
    config = make_config(lossless_queue=2, max_sessions=1, max_subscribers=1)
    msg = open_msg(scene, "bounded")
    async with running(config) as server, client(server) as c, client(server) as other:
        await c.send(msg)
        await c.expect(Opened)
        await c.send(Subscribe("bounded"))
        await c.expect(Subscribed)
        # Limits: one session, one subscriber.
        await other.send(open_msg(scene, "second"))
        assert (await other.expect(Error)).code == ErrorCode.OVERLOADED
        await other.send(Subscribe("bounded"))
        assert (await other.expect(Error)).code == ErrorCode.OVERLOADED
        # WebSocket ingest waits for room: every frame is labeled, none dropped.
        frames = range(1, 31)
        for t in frames:
            await c.send(frame_msg(scene, "bounded", t))
        got = [await c.expect(LabeledFrame) for _ in frames]
        for frame, ref in zip(got, offline(scene, frames, msg), strict=True):
            assert_matches_offline(frame, ref)
        assert server.stats("bounded")["frames_dropped"] == 0
        # Reset: the labeler starts again from the labeled first frame.
        await c.send(Reset("bounded"))
        await c.send(GetStats("bounded"))  # no reply to reset: the next reply is the stats
        assert isinstance(await c.recv(), Stats)
        again = range(1, 21)
        for t in again:
            await c.send(frame_msg(scene, "bounded", t))
        got = [await c.expect(LabeledFrame) for _ in again]
        for frame, ref in zip(got, offline(scene, again, msg), strict=True):
            assert_matches_offline(frame, ref)
        # UDP ingest cannot wait: beyond the bound, frames are dropped and counted.
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            for t in range(21, 81):
                sock.sendto(
                    codec.encode(frame_msg(scene, "bounded", t)), ("127.0.0.1", server.udp_port)
                )
        finally:
            sock.close()
        stats = server.stats("bounded")
        for _ in range(500):
            stats = server.stats("bounded")
            done = stats["frames_labeled"] + stats["frames_dropped"]
            if stats["frames_in"] == done == len(frames) + len(again) + 60:
                break
            await asyncio.sleep(0.02)
        assert stats["frames_dropped"] > 0
        assert stats["frames_in"] == stats["frames_labeled"] + stats["frames_dropped"]
        assert stats["frames_skipped"] == 0
