"""record keeps the timeline: frames at their source frame number, the ones never labeled as
gaps, at the session's rate; and a recording armed before its session exists misses nothing."""

from __future__ import annotations

import asyncio
import dataclasses
from pathlib import Path

import msgpack
import numpy as np
import pytest

from mocaplabel.client import AsyncClient
from mocaplabel.client.labeled_c3d import LabeledC3DBuilder
from mocaplabel.client.record import record_session
from mocaplabel.client.replay import plan_from_scene
from mocaplabel.io import read_c3d
from mocaplabel.protocol.messages import FLAG_MEASURED
from mocaplabel.sim.scene import Scene
from tests.server.conftest import TIMEOUT, TRAIN, make_config, running

#: The capture system's number of the scene's frame 0, and the frames it "lost" (never sent).
FIRST = 311
LOST = {5, 6, 7, 12, 30, 31}
N_FRAMES = 40


async def test_armed_recording_keeps_first_frame_gaps_and_rate(
    tmp_path: Path, scene: Scene
) -> None:
    plan = plan_from_scene(scene, "take", mode="lossless", train_frames=TRAIN)
    sent = [
        dataclasses.replace(f, source_frame=FIRST + f.source_frame)
        for f in plan.frames[:N_FRAMES]
        if f.seq not in LOST
    ]
    out = tmp_path / "take.c3d"
    armed = asyncio.Event()
    async with running() as server:
        url = f"ws://127.0.0.1:{server.ws_port}"
        task = asyncio.create_task(
            record_session(url, "take", out, wait=True, waiting=lambda _name: armed.set())
        )
        await asyncio.wait_for(armed.wait(), TIMEOUT)  # armed: the session does not exist yet
        async with await AsyncClient.connect(url) as client:
            await client.open_message(plan.open)
            for frame in sent:  # at once: the recorder has not described the session yet
                await client.send_frame(frame)
            await client.close_session("take")
        summary = await asyncio.wait_for(task, TIMEOUT)

    assert summary.frames == len(sent)
    assert f"C3D frames {FIRST + 1}-{FIRST + N_FRAMES} ({len(LOST)} skipped" in summary.format()
    rec = read_c3d(out)
    first, last = sent[0].source_frame, sent[-1].source_frame
    assert rec.first_frame == first == FIRST + 1  # the first frame after the open's is there
    assert rec.n_frames == last - first + 1
    assert rec.rate == plan.rate
    m = len(plan.open.labels)
    held = np.zeros(rec.n_frames, dtype=bool)
    held[[f.source_frame - first for f in sent]] = True
    assert (rec.residuals[~held, :m] < 0).all()  # the lost frames are gaps
    assert (rec.residuals[held, :m] >= 0).any(axis=1).all()
    for f in sent[:3]:  # a labeled frame sits at its own number
        t = f.source_frame - first
        marker_points = rec.positions[t, :m][rec.residuals[t, :m] > 0]
        assert np.isin(marker_points.astype(np.float32), f.points).all()


def test_a_restarted_frame_count_is_placed_after_the_previous_frame(
    tmp_path: Path,
) -> None:
    labels = ("S:A", "S:B")
    builder = LabeledC3DBuilder(tmp_path / "t.c3d", 100.0)
    flags = np.array([FLAG_MEASURED, FLAG_MEASURED], dtype=np.uint8)
    none = np.zeros((0, 3), dtype=np.float32)
    ids = np.zeros(0, dtype=np.int32)
    for frame in (50, 51, 55, 30, 32):  # the count restarts at 30: placed after 55
        xyz = np.full((2, 3), float(frame), dtype=np.float32)
        builder.add_arrays(labels, xyz, flags, none, ids, frame=frame)
    summary = builder.finish()
    rec = read_c3d(tmp_path / "t.c3d")
    assert (summary.first_frame, summary.frames, summary.received) == (50, 9, 5)
    assert summary.renumbered == 1 and summary.gaps == 4
    assert rec.first_frame == 50
    np.testing.assert_array_equal(rec.positions[[0, 1, 5, 6, 8], 0, 0], [50, 51, 55, 30, 32])
    assert (rec.residuals[[2, 3, 4, 7]] < 0).all()


async def test_an_armed_recording_outwaits_the_refusal_limit_and_times_from_the_open(
    tmp_path: Path, scene: Scene
) -> None:
    """Armed 3 s before the take on a server that closes a connection after a few refused
    requests, the recorder is not closed; its --duration counts from the session's opening, so
    the frames of the take's first second are all recorded."""
    plan = plan_from_scene(scene, "late", mode="lossless", train_frames=TRAIN)
    armed = asyncio.Event()

    def say(_name: str) -> None:
        armed.set()

    config = make_config(ws_refused_rate=1.0, ws_refused_burst=2)
    async with running(config) as server:
        url = f"ws://127.0.0.1:{server.ws_port}"
        task = asyncio.create_task(
            record_session(url, "late", tmp_path / "late.c3d", wait=True, duration=2.0, waiting=say)
        )
        await asyncio.wait_for(armed.wait(), TIMEOUT)
        await asyncio.sleep(3.0)
        async with await AsyncClient.connect(url) as client:
            await client.open_message(plan.open)
            for frame in plan.frames[:20]:
                await client.send_frame(frame)
            summary = await asyncio.wait_for(task, TIMEOUT)
    assert not summary.interrupted
    assert summary.frames == 20
    assert 1.5 < summary.seconds < 2.0 + TIMEOUT / 2


async def test_wait_against_a_server_before_revision_4_says_so() -> None:
    """A server of revision 3 refuses subscribe's ``wait`` as an unknown field, as it did: the
    client says that the server cannot wait, and what to do."""
    from websockets.asyncio.server import ServerConnection, serve

    from mocaplabel.errors import ClientError
    from mocaplabel.protocol import codec
    from mocaplabel.protocol.limits import ErrorCode
    from mocaplabel.protocol.messages import Error

    async def revision_3(ws: ServerConnection) -> None:
        async for data in ws:
            request = msgpack.unpackb(data)
            await ws.send(codec.encode(Error(
                ErrorCode.BAD_FIELD, "subscribe has unknown field(s) 'wait'",
                session=request.get("session"), id=request.get("id"),
            )))  # fmt: skip

    async with serve(revision_3, "127.0.0.1", 0) as old:
        port = next(iter(old.sockets)).getsockname()[1]
        async with await AsyncClient.connect(f"ws://127.0.0.1:{port}") as client:
            with pytest.raises(ClientError, match="revision 3 or earlier"):
                await client.subscribe("take", wait=True)
