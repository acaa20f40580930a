"""``open`` with ``source`` (revision 7): the server pulls the session's frames from a test QTM
RT server itself; its labels equal a replay's of the same frames; QTM's frame numbers and time
stamps come through; a QTM that goes away is said in the stats and taken up again when it is
back; a source the server does not know, or one that speaks no version of ours, is said so."""

from __future__ import annotations

import asyncio
from dataclasses import replace
from typing import Any

import numpy as np
import pytest

from mocaplabel.client import AsyncClient, LabeledResult, OpenRefused
from mocaplabel.client.replay import plan_from_scene, run_replay
from tests.server.conftest import TRAIN, running, small_scene
from tests.sources.natnet_server import NatNetServer
from tests.sources.qtm_rt_server import QtmRtServer, SourceFrames


def scene_frames(a: int, b: int) -> SourceFrames:
    plan = plan_from_scene(small_scene(), "x", mode="lossless", train_frames=TRAIN)
    pts = [f.points for f in plan.frames[a:b]]
    return SourceFrames(
        pts,
        [np.arange(len(p), dtype=np.int32) for p in pts],
        [7000 + i for i in range(a, b)],
        [1000 * i for i in range(a, b)],
    )


async def wait_stats(client: AsyncClient, name: str, key: str, value: float) -> dict[str, Any]:
    for _ in range(400):
        stats = await client.stats(name)
        if stats.get(key) == value:
            return stats
        await asyncio.sleep(0.05)
    raise AssertionError(f"{key} never became {value}: {stats}")


async def test_the_server_pulls_a_session_from_qtm() -> None:
    plan = plan_from_scene(small_scene(), "ref", mode="lossless", train_frames=TRAIN)
    plan = replace(plan, frames=plan.frames[:60], truth=None)
    ref: list[LabeledResult] = []
    async with running() as server:
        url = f"ws://127.0.0.1:{server.ws_port}"
        await run_replay(plan, url, fast=True, collect=ref)
        qtm = await QtmRtServer(scene_frames(0, 40)).start()
        async with await AsyncClient.connect(url) as client:
            sub = await client.subscribe("pulled", wait=True)
            source = f"qtm://127.0.0.1:{qtm.port}"
            await client.open_message(replace(plan.open, session="pulled", source=source))
            got = [await sub.next(timeout=60) for _ in range(40)]
            stats = await wait_stats(client, "pulled", "source_frames", 40)
            assert stats["source_connected"] == 1 and stats["frames_in"] == 40
            await qtm.stop()  # QTM goes away: said so, and the session stays open
            await wait_stats(client, "pulled", "source_connected", 0)
            await wait_stats(client, "pulled", "source_stalled", 1)
            async with QtmRtServer(scene_frames(40, 60), port=qtm.port) as restarted:
                got += [await sub.next(timeout=60) for _ in range(20)]
                stats = await wait_stats(client, "pulled", "source_stalled", 0)
                assert stats["source_reconnects"] == 1 and stats["frames_labeled"] == 60
                await client.close_session("pulled")  # the server lets go of QTM
                for _ in range(100):
                    if restarted.clients == 0:
                        break
                    await asyncio.sleep(0.05)
                assert restarted.clients == 0
    assert [r.source_frame for r in got] == [7000 + i for i in range(60)]
    assert [r.source_time_us for r in got] == [1000 * i for i in range(60)]
    for a, b in zip(got, ref, strict=True):
        for sa, sb in zip(a.subjects, b.subjects, strict=True):
            np.testing.assert_array_equal(sa.point_index, sb.point_index)
            np.testing.assert_array_equal(sa.positions, sb.positions)


async def test_sources_the_server_cannot_use() -> None:
    plan = plan_from_scene(small_scene(), "s", mode="lossless", train_frames=TRAIN)
    async with (
        running() as server,
        await AsyncClient.connect(f"ws://127.0.0.1:{server.ws_port}") as client,
    ):
        with pytest.raises(OpenRefused, match="unknown source 'vicon://host'"):
            await client.open_message(replace(plan.open, source="vicon://host"))
        async with QtmRtServer(scene_frames(0, 5), versions=("2.0",)) as qtm:
            source = f"qtm://127.0.0.1:{qtm.port}"
            await client.open_message(replace(plan.open, session="old", source=source))
            stats = await wait_stats(client, "old", "source_failed", 1)
            assert stats["source_frames"] == 0
            await client.close_session("old")


async def test_the_server_pulls_a_session_from_motive() -> None:
    """The same through NatNet (a test Motive, unicast, mm): every frame labeled, in order,
    with NatNet's frame numbers."""
    plan = plan_from_scene(small_scene(), "m", mode="lossless", train_frames=TRAIN)
    stream = scene_frames(0, 30)
    times = [t / 1e6 for t in stream.times_us]
    async with (
        running() as server,
        await AsyncClient.connect(f"ws://127.0.0.1:{server.ws_port}") as client,
        NatNetServer(stream.points, stream.numbers, times) as motive,
    ):
        sub = await client.subscribe("motive", wait=True)
        source = f"natnet://127.0.0.1:{motive.port}?local=127.0.0.1&units=mm"
        await client.open_message(replace(plan.open, session="motive", source=source))
        got = [await sub.next(timeout=60) for _ in range(30)]
        stats = await wait_stats(client, "motive", "source_frames", 30)
        await client.close_session("motive")
    assert [r.source_frame for r in got] == list(stream.numbers)
    assert stats["source_malformed"] == 0 and stats["frames_labeled"] == 30
