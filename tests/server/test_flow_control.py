"""Lossless flow control as docs/protocol.md §1.2 specifies it: over WebSocket a full queue
stops the server reading the connection (nothing is dropped), over UDP the frames beyond it are
dropped and counted where the sender can ask; OSC sends a backlog frame after frame."""

from __future__ import annotations

import asyncio
import socket

from mocaplabel.protocol import codec
from mocaplabel.protocol.messages import (
    GetStats,
    LabeledFrame,
    Opened,
    Stats,
    Subscribe,
    Subscribed,
)
from mocaplabel.sim.scene import Scene
from tests.server.conftest import (
    TIMEOUT,
    client,
    frame_msg,
    make_config,
    open_msg,
    paused,
    running,
    until,
)


async def test_websocket_lossless_frames_wait_behind_a_full_queue_and_none_is_dropped(
    scene: Scene,
) -> None:
    """With the labeler stalled, a queue of 2 takes three frames (one in the labeler); the
    server reads nothing more from the sender, so its later get_stats is answered only after
    all six frames were taken; all six are labeled."""
    config = make_config(lossless_queue=2)
    async with running(config) as server, client(server) as feed, client(server) as observer:
        await feed.send(open_msg(scene, "bp"))
        await feed.expect(Opened)
        await feed.send(Subscribe("bp"))
        await feed.expect(Subscribed)
        with paused(server, "bp"):
            for t in range(1, 7):
                await feed.send(frame_msg(scene, "bp", t))
            await feed.send(GetStats("bp", id=1))
            await until(lambda: server.stats("bp")["frames_in"] == 3, "the queue is full")
            await observer.send(GetStats("bp", id=2))  # another connection is answered at once
            seen = await observer.expect(Stats)
            assert seen.id == 2
            assert (seen.values["frames_in"], seen.values["queued"]) == (3, 2)
            assert seen.values["frames_dropped"] == 0
        got = [await feed.recv() for _ in range(7)]
        (stats,) = [m for m in got if isinstance(m, Stats)]
        assert stats.id == 1 and stats.values["frames_in"] == 6  # read after the six frames
        assert [m.seq for m in got if isinstance(m, LabeledFrame)] == [1, 2, 3, 4, 5, 6]
        assert server.stats("bp")["frames_dropped"] == 0


async def test_udp_lossless_frames_beyond_the_queue_are_dropped_and_counted(scene: Scene) -> None:
    """With the labeler stalled, 20 UDP frames meet a queue of 4: one goes to the labeler, four
    wait, fifteen are dropped; get_stats says so, and the labeled frames show the gap."""
    config = make_config(lossless_queue=4)
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    async with running(config) as server, client(server) as c:
        await c.send(open_msg(scene, "udp-full"))
        await c.expect(Opened)
        await c.send(Subscribe("udp-full"))
        await c.expect(Subscribed)
        try:
            with paused(server, "udp-full"):
                for t in range(1, 21):
                    data = codec.encode(frame_msg(scene, "udp-full", t))
                    sock.sendto(data, ("127.0.0.1", server.udp_port))
                await until(lambda: server.stats("udp-full")["frames_in"] == 20, "all arrived")
                await c.send(GetStats("udp-full", id=3))  # where a UDP sender can ask
                stats = await c.expect(Stats)
                assert stats.id == 3
                assert (stats.values["frames_dropped"], stats.values["queued"]) == (15, 4)
            got = [await c.expect(LabeledFrame) for _ in range(5)]
        finally:
            sock.close()
        assert [f.seq for f in got] == [1, 2, 3, 4, 5]  # 6..20 were dropped: a gap in seq
        await c.send(GetStats(id=4))
        server_stats = (await c.expect(Stats)).values
        assert server_stats["frames_dropped"] == 15 and server_stats["frames_labeled"] == 5


async def test_a_lossless_backlog_goes_out_over_osc_frame_after_frame(scene: Scene) -> None:
    """Thirty frames wait while the labeler is stalled; once it runs, every one of them is
    labeled and sent over OSC, unpaced, each frame's datagrams ending with frame/end."""
    n = 30
    receiver = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    receiver.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4 * 1024 * 1024)  # as §1.2 asks
    receiver.bind(("127.0.0.1", 0))
    receiver.setblocking(False)
    port = receiver.getsockname()[1]
    config = make_config(osc_targets=(f"127.0.0.1:{port}",))
    loop = asyncio.get_running_loop()
    try:
        async with running(config) as server, client(server) as c:
            await c.send(open_msg(scene, "osc-backlog"))
            await c.expect(Opened)
            with paused(server, "osc-backlog"):
                for t in range(1, n + 1):
                    await c.send(frame_msg(scene, "osc-backlog", t))
                await until(lambda: server.stats("osc-backlog")["queued"] == n - 1, "queued")
            ends: list[bytes] = []
            datagrams = 0
            while len(ends) < n:
                data = await asyncio.wait_for(loop.sock_recv(receiver, 65536), TIMEOUT)
                datagrams += 1
                if b"/mocap/osc-backlog/frame/end" in data:
                    ends.append(data)
            assert server.stats()["osc_datagrams"] == datagrams
            assert server.stats("osc-backlog")["frames_labeled"] == n
    finally:
        receiver.close()
    frame_numbers = [int.from_bytes(end[-4:], "big") for end in ends]  # frame/end's argument
    assert frame_numbers == list(range(1, n + 1))
