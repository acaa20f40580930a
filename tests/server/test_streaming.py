"""Real sockets on loopback: open a session, stream a synthetic scene over WebSocket and UDP,
subscribe, and compare with the core's offline result."""

from __future__ import annotations

import asyncio
import socket

import numpy as np

from mocaplabel.protocol import codec
from mocaplabel.protocol.messages import (
    Close,
    Closed,
    Describe,
    Description,
    Error,
    GetStats,
    LabeledFrame,
    Opened,
    Stats,
    Subscribe,
    Subscribed,
    Unsubscribe,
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


async def test_lossless_websocket_stream_equals_offline_labels(scene: Scene) -> None:
    frames = range(1, 61)
    msg = open_msg(scene, "ws-lossless")
    async with running() as server, client(server) as ctl, client(server, json=True) as js:
        await ctl.send(msg)
        await ctl.send(Subscribe("ws-lossless"))  # before opened: answered after it
        await js.send(Subscribe("ws-lossless", format="json"))
        opened = await ctl.expect(Opened)
        assert (await ctl.expect(Subscribed)).session == "ws-lossless"
        await js.expect(Subscribed)
        assert [s.name for s in opened.subjects] == list(scene.subjects)
        assert sum(len(s.markers) for s in opened.subjects) == scene.n_markers
        for t in frames:
            await ctl.send(frame_msg(scene, "ws-lossless", t))
        got = [await ctl.expect(LabeledFrame) for _ in frames]
        got_json = [await js.expect(LabeledFrame) for _ in frames]
        ref = offline(scene, frames, msg)
        for frame, frame_js, r, t in zip(got, got_json, ref, frames, strict=True):
            assert frame.seq == frame_js.seq == frame.source_frame == t
            assert frame.skipped == 0
            assert frame.receive_time_us <= frame.publish_time_us
            assert_matches_offline(frame, r)
            assert_matches_offline(frame_js, r)
            np.testing.assert_array_equal(
                frame.unlabeled, scene.frame(t).astype(np.float32)[frame.unlabeled_index]
            )
        await ctl.send(Describe("ws-lossless"))
        desc = await ctl.expect(Description)
        assert desc.mode == "lossless" and desc.rate == scene.rate
        await ctl.send(GetStats("ws-lossless"))
        stats = (await ctl.expect(Stats)).values
        assert stats["frames_in"] == stats["frames_labeled"] == len(frames)
        assert stats["frames_skipped"] == 0
        assert stats["subscribers"] == 2
        assert stats["latency_p50_ms"] <= stats["latency_p99_ms"] <= stats["latency_max_ms"]
        assert 0 < stats["labeling_p50_ms"] <= stats["labeling_max_ms"]
        await js.send(Unsubscribe("ws-lossless"))
        await ctl.send(Close("ws-lossless"))
        closed = await ctl.expect(Closed)
        assert closed.session == "ws-lossless" and "closed" in closed.reason
        await ctl.send(GetStats())  # the next message is its reply: `closed` came once
        server_stats = (await ctl.expect(Stats)).values
        assert server_stats["sessions"] == 0
        assert server_stats["frames_labeled"] == len(frames)


async def test_udp_stream_reaches_subscriber_with_offline_labels(scene: Scene) -> None:
    frames = range(1, 41)
    msg = open_msg(scene, "udp")
    async with running() as server, client(server) as ctl:
        await ctl.send(msg)
        await ctl.expect(Opened)
        await ctl.send(Subscribe("udp"))
        await ctl.expect(Subscribed)
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            for t in frames:
                sock.sendto(
                    codec.encode(frame_msg(scene, "udp", t)), ("127.0.0.1", server.udp_port)
                )
                await asyncio.sleep(0.002)
            got = [await ctl.expect(LabeledFrame) for _ in frames]
        finally:
            sock.close()
        for frame, r in zip(got, offline(scene, frames, msg), strict=True):
            assert_matches_offline(frame, r)
        assert server.stats("udp")["frames_in"] == len(frames)


async def test_realtime_mode_skips_and_counts_when_frames_come_too_fast(scene: Scene) -> None:
    n = 120
    async with running() as server, client(server) as ctl:
        await ctl.send(open_msg(scene, "rt", mode="realtime"))
        await ctl.expect(Opened)
        await ctl.send(Subscribe("rt"))
        await ctl.expect(Subscribed)
        # All at once over one connection: the server reads them far faster than it labels.
        for t in range(1, n + 1):
            await ctl.send(frame_msg(scene, "rt", t))
        got: list[LabeledFrame] = []
        while not got or got[-1].seq != n:  # the newest frame always wins
            got.append(await ctl.expect(LabeledFrame))
        stats = server.stats("rt")
        assert stats["frames_in"] == n
        assert stats["frames_skipped"] > 0
        assert stats["frames_labeled"] == len(got)
        assert stats["frames_labeled"] + stats["frames_skipped"] == n
        assert sum(f.skipped for f in got) == stats["frames_skipped"]
        seqs = [f.seq for f in got]
        assert seqs == sorted(seqs)


async def test_worker_crash_is_reported_and_other_sessions_carry_on(scene: Scene) -> None:
    """Without restarts (tests/server/test_restart.py has them) a dead worker fails its session
    at once, saying how it died; the other sessions carry on."""
    import os
    import signal

    async with running(make_config(worker_restarts=0)) as server, client(server) as ctl:
        await ctl.send(open_msg(scene, "doomed"))
        await ctl.send(open_msg(scene, "fine"))
        await ctl.send(Subscribe("doomed"))
        await ctl.send(Subscribe("fine"))
        replies = [await ctl.recv() for _ in range(4)]
        assert sum(isinstance(r, Opened) for r in replies) == 2
        assert sum(isinstance(r, Subscribed) for r in replies) == 2
        pid = server.sessions["doomed"]._worker.pid
        assert pid is not None
        os.kill(pid, signal.SIGKILL)
        error = await ctl.expect(Error)
        assert error.session == "doomed" and "killed by SIGKILL" in error.message
        assert "worker_restarts is 0" in error.message
        assert (await ctl.expect(Closed)).session == "doomed"
        for t in range(1, 6):
            await ctl.send(frame_msg(scene, "fine", t))
        got = [await ctl.expect(LabeledFrame) for _ in range(5)]
        assert [f.seq for f in got] == [1, 2, 3, 4, 5]
        assert "doomed" not in server.sessions


async def test_two_servers_in_one_process_do_not_interfere(scene: Scene) -> None:
    async with running() as a, running(make_config()) as b:
        assert a.ws_port != b.ws_port and a.udp_port != b.udp_port
        async with client(a) as ca, client(b) as cb:
            await ca.send(open_msg(scene, "same"))
            await cb.send(open_msg(scene, "same"))
            await ca.expect(Opened)
            await cb.expect(Opened)
            await ca.send(Close("same"))
            await ca.expect(Closed)
            assert "same" in b.sessions and "same" not in a.sessions
