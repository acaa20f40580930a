"""A server with ``record_dir`` writes each session's ingest to a stream file, and finishes those
a killed server left when it starts."""

from __future__ import annotations

import asyncio
import os
import signal
from pathlib import Path

import numpy as np
from websockets.asyncio.client import connect

from mocaplabel.io import read_stream
from mocaplabel.io.recover import partial_target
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
from tests.conftest import file_size_limit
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


async def test_a_refused_write_keeps_the_recording_and_the_session(
    tmp_path: Path, scene: Scene
) -> None:
    """A server process that may write no file beyond 30 kB (the kernel refuses the write, as
    a full disk would): the long session's recording keeps its open and every frame written
    before, readable as it is, and the log says so; the session labels every frame, and a
    short session recorded beside it is whole."""
    limit = 30_000
    proc, url = await start_serve(
        "--record-dir", str(tmp_path), "--stats-interval", "0",
        stderr=asyncio.subprocess.PIPE, preexec_fn=file_size_limit(limit),
    )  # fmt: skip
    assert proc.stderr is not None
    log_text = asyncio.create_task(proc.stderr.read())
    n_long, n_short = 100, 5
    try:
        async with connect(url, max_size=None) as ws1, connect(url, max_size=None) as ws2:
            long, short = Client(ws1), Client(ws2)
            for c, name, n in ((long, "long", n_long), (short, "short", n_short)):
                await c.send(open_msg(scene, name))
                await c.send(Subscribe(name))
                for t in range(1, n + 1):
                    await c.send(frame_msg(scene, name, t))
            for c, n in ((long, n_long), (short, n_short)):
                await c.expect(Opened)
                await c.expect(Subscribed)
                got = [await c.expect(LabeledFrame) for _ in range(n)]
                assert [f.seq for f in got] == list(range(1, n + 1))  # nothing disturbed
            for c, name in ((long, "long"), (short, "short")):
                await c.send(Close(name))
                await c.expect(Closed)
    finally:
        os.killpg(proc.pid, signal.SIGTERM)
        await asyncio.wait_for(proc.wait(), TIMEOUT)
    text = (await log_text).decode()
    (long_path,) = tmp_path.glob("long-*.stream")
    records = read_stream(long_path)  # valid as it is: no truncated record to skip
    assert messages_equal(records[0].message, open_msg(scene, "long"))
    kept = [r.message for r in records[1:]]
    assert 0 < len(kept) < n_long and long_path.stat().st_size <= limit
    assert all(messages_equal(f, frame_msg(scene, "long", t)) for t, f in enumerate(kept, 1))
    assert "session long: ingest recording stopped" in text, text
    assert f"{long_path} keeps its open and first {len(kept)} frames" in text, text
    (short_path,) = tmp_path.glob("short-*.stream")
    assert len(read_stream(short_path)) == 1 + n_short
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted([long_path.name, short_path.name])


async def test_a_killed_servers_recordings_are_finished_when_it_starts_again(
    tmp_path: Path, scene: Scene
) -> None:
    """`mocaplabel serve --record-dir` killed (SIGKILL, with its workers) during two sessions:
    their recordings stay as hidden .partial files holding every frame accepted. The next
    server on that folder finishes them before it serves, one log line each naming the file and
    its frames: a last record cut short is dropped, an existing file of the same name is left
    as it is (the recovery goes beside it). The recovered file replays frame for frame: a new
    lossless session fed its frames labels them as the first one did."""
    n_kill, n_clash = 40, 5
    proc, url = await start_serve("--record-dir", str(tmp_path), "--stats-interval", "0")
    try:
        async with connect(url, max_size=None) as ws:
            c = Client(ws)
            for name, n in (("kill", n_kill), ("clash", n_clash)):
                await c.send(open_msg(scene, name))
                await c.expect(Opened)
                await c.send(Subscribe(name))
                await c.expect(Subscribed)
                for t in range(1, n + 1):
                    await c.send(frame_msg(scene, name, t))
                got = [await c.expect(LabeledFrame) for _ in range(n)]
                if name == "kill":
                    first_run = got
            os.killpg(proc.pid, signal.SIGKILL)
    finally:
        if proc.returncode is None:
            os.killpg(proc.pid, signal.SIGKILL)
        await proc.wait()
    partials = {p.name.split("-")[0].lstrip("."): p for p in tmp_path.glob(".*.partial")}
    assert sorted(partials) == ["clash", "kill"] and not list(tmp_path.glob("*.stream"))
    kill_path, clash_path = (partial_target(partials[k]) for k in ("kill", "clash"))
    assert kill_path is not None and clash_path is not None
    with open(partials["kill"], "ab") as fh:
        fh.write(b"\x40\x00\x00\x00\x01\x02\x03\x04\x05")  # a record cut short, 9 bytes
    clash_path.write_bytes(b"precious")

    proc, url = await start_serve(
        "--record-dir", str(tmp_path), "--stats-interval", "0", stderr=asyncio.subprocess.PIPE
    )
    assert proc.stderr is not None
    log_text = asyncio.create_task(proc.stderr.read())
    try:
        assert not list(tmp_path.glob(".*.partial"))  # finished before it serves
        records = read_stream(kill_path)  # whole: no allow_truncated
        recorded = [r.message for r in records]
        assert messages_equal(recorded[0], open_msg(scene, "kill"))
        assert len(recorded) == 1 + n_kill
        assert all(
            messages_equal(f, frame_msg(scene, "kill", t)) for t, f in enumerate(recorded[1:], 1)
        )
        moved = clash_path.with_name(clash_path.stem + "-recovered.stream")
        assert clash_path.read_bytes() == b"precious" and len(read_stream(moved)) == 1 + n_clash
        async with connect(url, max_size=None) as ws:  # replay the recovered recording
            c = Client(ws)
            assert isinstance(recorded[0], Open)
            await c.send(recorded[0])
            await c.expect(Opened)
            await c.send(Subscribe("kill"))
            await c.expect(Subscribed)
            for frame in recorded[1:]:
                await c.send(frame)
            again = [await c.expect(LabeledFrame) for _ in range(n_kill)]
        for before, after in zip(first_run, again, strict=True):
            assert before.seq == after.seq
            for a, b in zip(before.subjects, after.subjects, strict=True):
                np.testing.assert_array_equal(a.point_index, b.point_index)
                np.testing.assert_array_equal(a.positions, b.positions)
            np.testing.assert_array_equal(before.unlabeled_ids, after.unlabeled_ids)
    finally:
        os.killpg(proc.pid, signal.SIGTERM)
        await asyncio.wait_for(proc.wait(), TIMEOUT)
    text = (await log_text).decode()
    assert (
        f"{kill_path}: recovered ingest recording of session 'kill', its open and {n_kill} frames"
        in text
    ), text
    assert "the 9 bytes after its last whole record were dropped (truncated record" in text, text
    assert (
        f"{moved}: recovered ingest recording of session 'clash', its open and {n_clash} frames"
        in text
    )
    assert f"{clash_path.name} exists and was left as it is" in text, text


async def test_a_session_opened_again_at_once_keeps_both_recordings(
    tmp_path: Path, scene: Scene
) -> None:
    """A session closed and opened again under the same name (within the same second, most
    likely): two recordings, each with its own frames; the second never replaces the first."""
    async with running(make_config(record_dir=str(tmp_path))) as server, client(server) as c:
        for frames in (3, 2):
            await c.send(open_msg(scene, "again", labeler="closest-point"))
            await c.expect(Opened)
            for t in range(1, frames + 1):
                await c.send(frame_msg(scene, "again", t))
            await c.send(Close("again"))
            await c.expect(Closed)
    counts = sorted(len(read_stream(p)) - 1 for p in tmp_path.glob("again-*.stream"))
    assert counts == [2, 3]
