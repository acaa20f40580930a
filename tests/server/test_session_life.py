"""A session's life as docs/protocol.md §1.1 tells it: requests before ``opened`` wait and are
answered in order, frames before it are queued, ``close`` labels what was accepted and answers
``closed`` once, every reply and error repeats the request's ``id`` and names the session."""

from __future__ import annotations

import socket

import msgpack
import numpy as np

from mocaplabel.protocol import codec
from mocaplabel.protocol.limits import ErrorCode
from mocaplabel.protocol.messages import (
    Close,
    Closed,
    Describe,
    Description,
    Error,
    Frame,
    GetStats,
    LabeledFrame,
    Opened,
    Reset,
    Stats,
    Subscribe,
    Subscribed,
    Unsubscribe,
)
from mocaplabel.sim.scene import Scene
from tests.server.conftest import (
    Client,
    assert_matches_offline,
    client,
    frame_msg,
    offline,
    open_msg,
    paused,
    running,
    until,
)


async def error_of(c: Client, code: ErrorCode) -> Error:
    error = await c.expect(Error)
    assert error.code == code, error
    return error


async def test_requests_sent_before_opened_wait_and_are_answered_in_order(scene: Scene) -> None:
    """open, subscribe, describe, ten frames and get_stats sent at once: `opened` comes first,
    then the replies in request order with their ids, and every frame is labeled (none is
    refused for being early)."""
    frames = range(1, 11)
    msg = open_msg(scene, "early", id=1)
    async with running() as server, client(server) as c:
        await c.send(msg)
        await c.send(Subscribe("early", id=2))
        await c.send(Describe("early", id=3))
        for t in frames:
            await c.send(frame_msg(scene, "early", t))
        await c.send(GetStats("early", id=4))
        opened = await c.expect(Opened)
        assert opened.id == 1 and [s.name for s in opened.subjects] == list(scene.subjects)
        assert (await c.expect(Subscribed)).id == 2
        desc = await c.expect(Description)
        assert desc.id == 3 and desc.subjects == opened.subjects
        rest = [await c.recv() for _ in range(len(frames) + 1)]  # stats and labeled frames
        (stats,) = [m for m in rest if isinstance(m, Stats)]
        assert stats.id == 4 and stats.session == "early"
        assert stats.values["frames_in"] == len(frames)  # read before the stats request
        assert stats.values["frames_rejected"] == 0
        got = [m for m in rest if isinstance(m, LabeledFrame)]
        assert [f.seq for f in got] == list(frames)
        for frame, ref in zip(got, offline(scene, frames, msg), strict=True):
            assert_matches_offline(frame, ref)


async def test_udp_frames_sent_while_a_session_opens_are_queued_and_labeled(scene: Scene) -> None:
    """UDP frames that arrive while the session's worker still starts wait, and are labeled."""
    frames = range(1, 6)
    msg = open_msg(scene, "udp-early")
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    async with running() as server, client(server) as c:
        try:
            await c.send(msg)
            await c.send(Subscribe("udp-early"))
            await until(lambda: "udp-early" in server.sessions, "the open is read")
            assert server.sessions["udp-early"].state == "opening"
            for t in frames:
                data = codec.encode(frame_msg(scene, "udp-early", t))
                sock.sendto(data, ("127.0.0.1", server.udp_port))
            await until(lambda: server.stats("udp-early")["frames_in"] == len(frames), "arrived")
            assert server.sessions["udp-early"].state == "opening"  # queued, not refused
            await c.expect(Opened)
            await c.expect(Subscribed)
            got = [await c.expect(LabeledFrame) for _ in frames]
        finally:
            sock.close()
    for frame, ref in zip(got, offline(scene, frames, msg), strict=True):
        assert_matches_offline(frame, ref)


async def test_a_failed_open_answers_the_requests_that_waited_for_it(scene: Scene) -> None:
    """The open's error comes first (with its id); each request that waited gets
    UNKNOWN_SESSION saying the session could not open; the frame that waited is discarded."""
    async with running() as server, client(server) as c:
        await c.send(open_msg(scene, "doomed", train_frames=1, id=1))  # the worker refuses it
        await c.send(frame_msg(scene, "doomed", 1))
        await c.send(Subscribe("doomed", id=2))
        await c.send(Describe("doomed", id=3))
        refused = await error_of(c, ErrorCode.BAD_OPEN)
        assert (refused.id, refused.session) == (1, "doomed") and "train_frames" in refused.message
        for request_id in (2, 3):
            error = await error_of(c, ErrorCode.UNKNOWN_SESSION)
            assert (error.id, error.session) == (request_id, "doomed")
            assert "could not open" in error.message
        stats = server.stats()
        assert stats["frames_in"] == 1 and stats["frames_labeled"] == 0
        assert stats["frames_rejected"] - stats["ws_rejected"] - stats["udp_rejected"] == 1
        assert stats["sessions"] == 0 and stats["sessions_failed"] == 1


async def test_lossless_close_labels_the_queue_then_answers_closed_once(scene: Scene) -> None:
    """100 frames then close at once: every frame is labeled and published first; the closing
    connection (also a subscriber) gets `closed` once, with its id; another subscriber gets
    the same frames and one `closed` notice without id."""
    frames = range(1, 101)
    msg = open_msg(scene, "drain")
    async with running() as server, client(server) as c, client(server, json=True) as other:
        await c.send(msg)
        await c.expect(Opened)
        await c.send(Subscribe("drain"))
        await c.expect(Subscribed)
        await other.send(Subscribe("drain", format="json"))
        await other.expect(Subscribed)
        for t in frames:
            await c.send(frame_msg(scene, "drain", t))
        await c.send(Close("drain", id=9))
        got = [await c.expect(LabeledFrame) for _ in frames]
        closed = await c.expect(Closed)
        assert closed.id == 9 and closed.session == "drain" and "closed by" in closed.reason
        await c.send(GetStats(id=10))  # the next message is its reply: `closed` came once
        assert (await c.expect(Stats)).values["frames_labeled"] == len(frames)
        theirs = [await other.expect(LabeledFrame) for _ in frames]
        notice = await other.expect(Closed)
        assert notice.id is None and notice.reason == closed.reason
        assert [f.seq for f in got] == [f.seq for f in theirs] == list(frames)
        for frame, ref in zip(got, offline(scene, frames, msg), strict=True):
            assert_matches_offline(frame, ref)


async def test_realtime_close_labels_the_newest_frame_before_closed(scene: Scene) -> None:
    """Frames far faster than labeling, then close: the last frame sent is labeled (the
    newest wins) before `closed`."""
    n = 60
    async with running() as server, client(server) as c:
        await c.send(open_msg(scene, "rt-close", mode="realtime"))
        await c.expect(Opened)
        await c.send(Subscribe("rt-close"))
        await c.expect(Subscribed)
        for t in range(1, n + 1):
            await c.send(frame_msg(scene, "rt-close", t))
        await c.send(Close("rt-close", id=1))
        got: list[LabeledFrame] = []
        while not isinstance(msg := await c.recv(), Closed):
            assert isinstance(msg, LabeledFrame)
            got.append(msg)
        assert msg.id == 1
        assert got[-1].seq == n
        assert len(got) + sum(f.skipped for f in got) == n
        assert "rt-close" not in server.sessions


async def test_frames_while_closing_are_not_allowed_then_the_session_is_unknown(
    scene: Scene,
) -> None:
    """Between close and closed a frame gets NOT_ALLOWED (so does a second close); once closed,
    a frame or an unsubscribe naming the session gets UNKNOWN_SESSION saying it was closed."""
    async with running() as server, client(server) as a, client(server) as b:
        await a.send(open_msg(scene, "slow"))
        await a.expect(Opened)
        with paused(server, "slow"):
            for t in range(1, 4):
                await a.send(frame_msg(scene, "slow", t))
            await until(lambda: server.stats("slow")["frames_in"] == 3, "the frames are read")
            await a.send(Close("slow", id=1))
            await until(lambda: server.sessions["slow"].state == "closing", "the close began")
            await b.send(frame_msg(scene, "slow", 4))
            error = await error_of(b, ErrorCode.NOT_ALLOWED)
            assert (error.session, error.seq) == ("slow", 4) and "closing" in error.message
            await b.send(Close("slow", id=2))
            again = await error_of(b, ErrorCode.NOT_ALLOWED)
            assert again.id == 2 and "already closing" in again.message
        closed = await a.expect(Closed)
        assert closed.id == 1
        assert server.stats()["frames_labeled"] == 3  # the three accepted before the close
        await b.send(frame_msg(scene, "slow", 5))
        gone = await error_of(b, ErrorCode.UNKNOWN_SESSION)
        assert (gone.session, gone.seq) == ("slow", 5) and "closed" in gone.message
        await b.send(Unsubscribe("slow", id=3))
        gone = await error_of(b, ErrorCode.UNKNOWN_SESSION)
        assert (gone.session, gone.id) == ("slow", 3) and "closed" in gone.message
        await b.send(Unsubscribe("never-opened", id=4))
        unknown = await error_of(b, ErrorCode.UNKNOWN_SESSION)
        assert unknown.id == 4 and "open it first" in unknown.message


async def test_every_reply_and_error_repeats_the_request_id_and_session(scene: Scene) -> None:
    """Replies carry the request's id; errors carry it too, and name the session whenever the
    request had one, also for validation errors (codes 2, 3, 4)."""
    async with running() as server, client(server) as c, client(server, json=True) as js:
        await c.send(open_msg(scene, "ids", id=100))
        assert (await c.expect(Opened)).id == 100
        await js.send(Subscribe("ids", format="json", id=101))
        assert (await js.expect(Subscribed)).id == 101
        await js.send(Subscribe("ids", format="json", id=102))  # again: changes nothing
        assert (await js.expect(Subscribed)).id == 102
        await c.send(Describe("ids", id=103))
        assert (await c.expect(Description)).id == 103
        await c.send(GetStats("ids", id=104))
        assert (await c.expect(Stats)).id == 104
        await c.send(GetStats(None, id=105))
        server_stats = await c.expect(Stats)
        assert server_stats.id == 105 and server_stats.session is None
        await c.send(Reset("ids", id=106))  # no reply: the next one is the stats'
        await c.send(GetStats(None, id=107))
        assert (await c.expect(Stats)).id == 107
        await js.send(Unsubscribe("ids", id=108))  # no reply either
        await js.send(Unsubscribe("ids", id=109))  # not subscribed any more
        not_subscribed = await error_of(js, ErrorCode.NOT_ALLOWED)
        assert (not_subscribed.id, not_subscribed.session) == (109, "ids")
        await c.send(Describe("nosuch", id=110))
        unknown = await error_of(c, ErrorCode.UNKNOWN_SESSION)
        assert (unknown.id, unknown.session) == (110, "nosuch")
        # Validation errors name the session too (and the frame's seq, the request's id).
        await c.ws.send(msgpack.packb({"v": 1, "type": "describe", "session": "ids", "id": 111,
                                       "format": "json"}))  # fmt: skip
        bad_field = await error_of(c, ErrorCode.BAD_FIELD)
        assert (bad_field.id, bad_field.session) == (111, "ids") and "format" in bad_field.message
        await js.ws.send('{"v":1,"type":"subscribe","session":"ids","format":"xml","id":112}')
        bad_format = await error_of(js, ErrorCode.BAD_FIELD)
        assert (bad_format.id, bad_format.session) == (112, "ids")
        too_many = np.zeros((4097, 3), "<f4").tobytes()
        await c.ws.send(msgpack.packb({"v": 1, "type": "frame", "session": "ids", "seq": 8,
                                       "points": too_many}))  # fmt: skip
        too_large = await error_of(c, ErrorCode.TOO_LARGE)
        assert (too_large.session, too_large.seq) == ("ids", 8)
        nan = np.array([[np.nan, 0, 0]], "<f4").tobytes()
        await c.ws.send(msgpack.packb({"v": 1, "type": "frame", "session": "ids", "seq": 7,
                                       "points": nan}))  # fmt: skip
        bad_points = await error_of(c, ErrorCode.BAD_POINTS)  # docs/protocol.md §8.6
        assert (bad_points.session, bad_points.seq) == ("ids", 7)
        await c.send(Frame("nosuch", 9, np.zeros((1, 3), np.float32)))
        no_session = await error_of(c, ErrorCode.UNKNOWN_SESSION)
        assert (no_session.session, no_session.seq) == ("nosuch", 9)
        await c.ws.send(codec.encode(Opened("ids", (), id=113)))  # a server message
        wrong_way = await error_of(c, ErrorCode.NOT_ALLOWED)
        assert (wrong_way.id, wrong_way.session) == (113, "ids")
        await c.send(open_msg(scene, "ids", id=114))
        exists = await error_of(c, ErrorCode.SESSION_EXISTS)
        assert (exists.id, exists.session) == (114, "ids")
        await c.send(Close("ids", id=115))
        assert (await c.expect(Closed)).id == 115
