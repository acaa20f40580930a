"""ingest end to end on loopback: a shared recording, labels stripped, streamed by a test QTM RT
server, read by the real qtm-rt client and forwarded into a session of a real server, gives the
labels that replaying the same frames gives; source frame numbers and time stamps come through;
malformed packets and a QTM restart cost no frame; a session not open is one clear error."""

from __future__ import annotations

import asyncio
import struct
from dataclasses import replace

import numpy as np
import pytest

from mocaplabel.client import AsyncClient, LabeledResult
from mocaplabel.client.ingest import run_ingest
from mocaplabel.client.replay import ReplayPlan, load_replay, run_replay
from mocaplabel.errors import AccessDenied, ClientError, SourceUnreachable
from mocaplabel.sources import Backoff, open_source
from mocaplabel.sources.qtm import QtmSource
from tests.conftest import require_shared
from tests.server.conftest import make_config, open_msg, running, small_scene
from tests.sources.natnet_server import NAT_FRAMEOFDATA, NatNetServer
from tests.sources.natnet_server import packet as natnet_packet
from tests.sources.qtm_rt_server import DATA, QtmRtServer, SourceFrames, packet

SHARED_FILE = "cmu_02_05_punch_strike.c3d"
#: QTM's frame numbers and time stamps in these tests start here (not at the replay's seq).
FIRST_QTM_FRAME = 5000
#: Reconnect quickly; a QTM away for over half a second has ended.
QUICK = Backoff(first_s=0.05, max_s=0.1, give_up_s=0.5)


def _url(port: int) -> str:
    return f"ws://127.0.0.1:{port}"


def qtm_frames(plan: ReplayPlan) -> SourceFrames:
    """The plan's frames (labels stripped, points shuffled) as QTM would stream them."""
    n = len(plan.frames)
    return SourceFrames(
        points=[f.points for f in plan.frames],
        ids=[np.arange(len(f.points), dtype=np.int32) for f in plan.frames],
        numbers=[FIRST_QTM_FRAME + i for i in range(n)],
        times_us=[round(1e6 * i / plan.rate) for i in range(n)],
    )


async def collect(sub_client: AsyncClient, session: str, n: int) -> list[LabeledResult]:
    sub = await sub_client.subscribe(session)
    return [await sub.next(timeout=60) for _ in range(n)]


def assert_same_labels(got: list[LabeledResult], ref: list[LabeledResult]) -> None:
    assert len(got) == len(ref)
    for a, b in zip(got, ref, strict=True):
        assert a.seq == b.seq
        for sa, sb in zip(a.subjects, b.subjects, strict=True):
            assert sa.name == sb.name
            np.testing.assert_array_equal(sa.point_index, sb.point_index)
            np.testing.assert_array_equal(sa.positions, sb.positions)
            np.testing.assert_array_equal(sa.flags, sb.flags)
        np.testing.assert_array_equal(a.unlabeled_index, b.unlabeled_index)
        np.testing.assert_array_equal(a.unlabeled_ids, b.unlabeled_ids)


async def test_qtm_ingest_labels_equal_replay_labels() -> None:
    """300 frames of a real recording through QTM's RT protocol -> ingest -> a lossless
    session: the labeled frames equal those of the same frames replayed; each carries QTM's
    frame number and time stamp; the malformed packets QTM sent midway are counted, and no
    frame is lost to them."""
    plan = load_replay(require_shared() / SHARED_FILE, frames=(0, 300), mode="lossless", seed=4)
    n = len(plan.frames)
    want = qtm_frames(plan)
    bad = {
        40: packet(DATA, b"\x01\x02"),  # too short for a data packet's header
        120: packet(DATA, struct.pack("<qIIII", 0, 1, 1, 8, 99)),  # a component of type 99
    }
    ref: list[LabeledResult] = []
    async with running() as server:
        await run_replay(plan, _url(server.ws_port), fast=True, collect=ref)
        async with (
            await AsyncClient.connect(_url(server.ws_port)) as owner,
            QtmRtServer(want, rate=plan.rate, hang_up=True, inject=bad) as qtm,
        ):
            await owner.open_message(replace(plan.open, session="live"))
            results = asyncio.create_task(collect(owner, "live", n))
            await asyncio.sleep(0.2)  # subscribed before the first frame
            source = QtmSource("127.0.0.1", qtm.port, backoff=QUICK, queue_size=n)
            report = await run_ingest(source, _url(server.ws_port), "live")
            got = await results
            stats = await owner.stats("live")
    assert report.frames_sent == n and not report.stopped
    assert report.counters["malformed"] == 2 and report.counters["dropped"] == 0
    assert stats["frames_in"] == n and stats["frames_labeled"] == n
    assert [r.source_frame for r in got] == list(want.numbers)
    assert [r.source_time_us for r in got] == list(want.times_us)
    assert_same_labels(got, ref)


async def test_natnet_ingest_labels_equal_replay_labels() -> None:
    """The same through Motive's NatNet (a test server, unicast UDP, NatNet 4.1, positions in
    mm): the labels of the replay; NatNet's frame numbers and time stamps come through."""
    plan = load_replay(require_shared() / SHARED_FILE, frames=(0, 200), mode="lossless", seed=4)
    n = len(plan.frames)
    want = qtm_frames(plan)
    times = [t / 1e6 for t in want.times_us]
    bad = {60: natnet_packet(NAT_FRAMEOFDATA, b"\x01\x02\x03")}
    ref: list[LabeledResult] = []
    async with running() as server:
        await run_replay(plan, _url(server.ws_port), fast=True, collect=ref)
        async with (
            await AsyncClient.connect(_url(server.ws_port)) as owner,
            NatNetServer(want.points, want.numbers, times, inject=bad, hang_up=True) as motive,
        ):
            await owner.open_message(replace(plan.open, session="motive"))
            results = asyncio.create_task(collect(owner, "motive", n))
            await asyncio.sleep(0.2)
            url = f"natnet://127.0.0.1:{motive.port}?local=127.0.0.1&units=mm"
            source = open_source(url, backoff=QUICK, queue_size=n, silence_s=0.3, timeout=2.0)
            report = await run_ingest(source, _url(server.ws_port), "motive")
            got = await results
    assert report.frames_sent == n and report.counters["malformed"] == 1
    assert [r.source_frame for r in got] == list(want.numbers)
    assert [r.source_time_us for r in got] == list(want.times_us)
    assert_same_labels(got, ref)


async def test_ingest_goes_on_after_qtm_restarts() -> None:
    """QTM restarts mid-take: ingest reconnects and every frame of both runs reaches the
    session, with the frame numbers of the QTM that sent it."""
    plan = load_replay(require_shared() / SHARED_FILE, frames=(0, 80), mode="lossless", seed=4)
    frames = qtm_frames(plan)
    half = len(plan.frames) // 2

    def part(a: int, b: int) -> SourceFrames:
        return SourceFrames(
            frames.points[a:b], frames.ids[a:b], frames.numbers[a:b], frames.times_us[a:b]
        )

    async with running() as server, await AsyncClient.connect(_url(server.ws_port)) as owner:
        await owner.open_message(replace(plan.open, session="restart"))
        results = asyncio.create_task(collect(owner, "restart", len(plan.frames)))
        await asyncio.sleep(0.2)
        first = await QtmRtServer(part(0, half), rate=plan.rate).start()
        source = QtmSource("127.0.0.1", first.port, backoff=Backoff(0.05, 2.0, 0.2, give_up_s=1.0))
        ingest = asyncio.create_task(run_ingest(source, _url(server.ws_port), "restart"))
        while first.sent < half:
            await asyncio.sleep(0.01)
        await asyncio.sleep(0.2)
        await first.stop()
        await asyncio.sleep(0.3)
        async with QtmRtServer(
            part(half, len(plan.frames)), rate=plan.rate, port=first.port, hang_up=True
        ):
            report = await asyncio.wait_for(ingest, 60)
        got = await results
    assert report.counters["reconnects"] == 1
    assert [r.source_frame for r in got] == list(frames.numbers)


async def test_unreachable_ends_and_sessions_not_open() -> None:
    async with running() as server:
        with pytest.raises(ClientError, match="session 'nope' is not open"):
            await run_ingest(QtmSource("127.0.0.1", 1), _url(server.ws_port), "nope")
        plan = load_replay(require_shared() / SHARED_FILE, frames=(0, 5), mode="lossless")
        async with await AsyncClient.connect(_url(server.ws_port)) as owner:
            await owner.open_message(plan.open)
            with pytest.raises(
                SourceUnreachable, match=r"cannot connect to QTM at 127\.0\.0\.1:1\b"
            ):
                await run_ingest(QtmSource("127.0.0.1", 1), _url(server.ws_port), plan.session)


def scene_stream(n: int) -> SourceFrames:
    scene = small_scene()
    pts = [scene.frame(1 + t % (scene.n_frames - 1)).astype(np.float32) for t in range(n)]
    ids = [np.arange(len(p), dtype=np.int32) for p in pts]
    return SourceFrames(pts, ids, list(range(1, n + 1)), [0] * n)


async def test_a_session_closed_meanwhile_ends_ingest_over_udp_too() -> None:
    """Frames over UDP get no answer: ingest asks after the session and stops, saying so."""
    async with running() as server, await AsyncClient.connect(_url(server.ws_port)) as owner:
        await owner.open_message(open_msg(small_scene(), "short"))
        async with QtmRtServer(scene_stream(1000), pace_hz=100.0) as qtm:
            source = QtmSource("127.0.0.1", qtm.port, backoff=QUICK)
            ingest = asyncio.create_task(
                run_ingest(
                    source, _url(server.ws_port), "short", udp=f"127.0.0.1:{server.udp_port}"
                )
            )
            while source.counters["frames"] < 20:
                await asyncio.sleep(0.02)
            await owner.close_session("short")
            with pytest.raises(ClientError, match="session 'short' was closed"):
                await asyncio.wait_for(ingest, 30)


async def test_a_server_with_a_token_wants_the_session_token() -> None:
    token = "the-server-token-of-the-ingest-tests"
    async with running(make_config(token=token)) as server:
        url = _url(server.ws_port)
        async with await AsyncClient.connect(url, token=token) as owner:
            await owner.open_message(open_msg(small_scene(), "guarded"))
            session_token = owner.session_token()
            assert session_token is not None
            async with QtmRtServer(scene_stream(10), hang_up=True) as qtm:
                source = QtmSource("127.0.0.1", qtm.port, backoff=QUICK)
                with pytest.raises(AccessDenied, match="FORBIDDEN"):
                    await run_ingest(source, url, "guarded", token=token)
            async with QtmRtServer(scene_stream(10), hang_up=True) as qtm:
                source = QtmSource("127.0.0.1", qtm.port, backoff=QUICK)
                report = await run_ingest(
                    source, url, "guarded", token=token, session_token=session_token
                )
            assert report.frames_sent == 10
            stats = await owner.stats("guarded")
            assert stats["frames_in"] == 10
