"""A server with ``record_dir`` writes each session's ingest to a stream file."""

from __future__ import annotations

from pathlib import Path

from mocaplabel.io import read_stream
from mocaplabel.protocol.limits import ErrorCode
from mocaplabel.protocol.messages import (
    Close,
    Closed,
    Error,
    Frame,
    LabeledFrame,
    Open,
    Opened,
    Subscribe,
    Subscribed,
    messages_equal,
)
from mocaplabel.sim.scene import Scene
from tests.server.conftest import client, frame_msg, make_config, open_msg, running


async def test_server_records_the_ingest_of_a_session(tmp_path: Path, scene: Scene) -> None:
    """Every accepted frame is recorded, also those sent before `opened`; a session that
    could not open leaves no recording."""
    msg = open_msg(scene, "rec")
    async with running(make_config(record_dir=str(tmp_path))) as server, client(server) as c:
        await c.send(msg)
        await c.send(Subscribe("rec"))  # answered after opened, before any frame is labeled
        for t in range(1, 11):
            await c.send(frame_msg(scene, "rec", t))
        await c.expect(Opened)
        await c.expect(Subscribed)
        got = [await c.expect(LabeledFrame) for _ in range(10)]
        await c.send(Close("rec"))
        await c.expect(Closed)
        await c.send(open_msg(scene, "refused", train_frames=1))  # the labeler refuses it
        await c.send(frame_msg(scene, "refused", 1))
        assert (await c.expect(Error)).code == ErrorCode.BAD_OPEN
    assert not list(tmp_path.glob("refused-*")) and not list(tmp_path.glob(".refused-*"))
    (path,) = tmp_path.glob("rec-*.stream")
    records = read_stream(path)
    assert isinstance(records[0].message, Open) and messages_equal(records[0].message, msg)
    frames = [r.message for r in records[1:]]
    assert all(isinstance(f, Frame) for f in frames)
    assert all(messages_equal(f, frame_msg(scene, "rec", t)) for t, f in enumerate(frames, 1))
    assert [r.receive_time_us for r in records[1:]] == [f.receive_time_us for f in got]
