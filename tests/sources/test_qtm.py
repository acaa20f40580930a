"""The QTM adapter through the real qtm-rt client against a test QTM RT server on loopback:
frames, rate and versions as QTM gives them; reconnecting after QTM restarts; the source
ending when QTM stays away; version mismatches and malformed packets."""

from __future__ import annotations

import asyncio
import socket
import struct

import numpy as np
import pytest

from mocaplabel.errors import ConfigError, SourceError, SourceUnreachable, SourceVersionError
from mocaplabel.sources import Backoff, SourceFrame, open_source, usable_ids
from mocaplabel.sources.qtm import QtmSource, parse_qtm_url, rate_from_parameters
from tests.sources.qtm_rt_server import (
    DATA,
    QtmRtServer,
    SourceFrames,
    nolabels_packet,
    packet,
)

FAST = Backoff(first_s=0.05, max_s=0.2, give_up_s=5.0)


def synthetic(n: int, start: int = 0, seed: int = 0) -> SourceFrames:
    rng = np.random.default_rng(seed)
    points = [rng.normal(0, 500, (5 + i % 4, 3)).astype(np.float32) for i in range(start, n)]
    ids = [np.arange(len(p), dtype=np.int32) + 7 for p in points]
    return SourceFrames(
        points, ids, list(range(start + 100, n + 100)), [i * 8333 for i in range(start, n)]
    )


async def take(source: QtmSource, n: int, timeout: float = 20.0) -> list[SourceFrame]:
    out: list[SourceFrame] = []

    async def run() -> None:
        async for frame in source.frames():
            out.append(frame)
            if len(out) == n:
                return

    await asyncio.wait_for(run(), timeout)
    assert len(out) == n, f"the source ended after {len(out)} frames"
    return out


def assert_frames(got: list[SourceFrame], want: SourceFrames, offset: int = 0) -> None:
    for k, frame in enumerate(got):
        i = k + offset
        np.testing.assert_array_equal(frame.points, want.points[i])
        assert frame.ids is not None
        np.testing.assert_array_equal(frame.ids, want.ids[i])
        assert (frame.source_frame, frame.source_time_us) == (want.numbers[i], want.times_us[i])


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


async def test_frames_rate_and_version_as_qtm_gives_them() -> None:
    """Points, ids, frame numbers and time stamps of every 3dnolabels packet, the rate from
    General/Frequency, the newest protocol version both speak, QTM's version text."""
    want = synthetic(30)
    async with QtmRtServer(want, rate=240.0) as server:
        source = QtmSource("127.0.0.1", server.port, backoff=FAST)
        await source.start()
        assert source.rate == 240.0 and source.protocol_version == "1.25"
        assert source.qtm_version is not None and "2024.2" in source.qtm_version
        got = await take(source, 30)
        await source.close()
    assert_frames(got, want)
    assert got[0].points.dtype == np.float32 and got[0].ids is not None
    assert source.counters["frames"] == 30 and source.counters["malformed"] == 0
    assert any(c.lower().startswith("streamframes allframes 3dnolabels") for c in server.commands)


async def test_an_older_qtm_gets_the_newest_version_it_speaks() -> None:
    async with QtmRtServer(synthetic(3), versions=("1.21", "1.20")) as server:
        source = QtmSource("127.0.0.1", server.port)
        await source.start()
        assert source.protocol_version == "1.21"
        assert len(await take(source, 3)) == 3
        await source.close()


async def test_a_version_mismatch_names_both_versions() -> None:
    async with QtmRtServer(synthetic(3), versions=("2.0",)) as server:
        source = QtmSource("127.0.0.1", server.port)
        with pytest.raises(SourceVersionError) as info:
            await source.start()
    text = str(info.value)
    assert "RT protocol 2.0" in text and "1.20 to 1.25" in text
    assert f"127.0.0.1:{server.port}" in text and "Version NOT supported" in text


async def test_nothing_listening_is_one_clear_error() -> None:
    port = _free_port()
    with pytest.raises(SourceUnreachable, match=f"cannot connect to QTM at 127.0.0.1:{port}"):
        await QtmSource("127.0.0.1", port, timeout=2.0).start()


async def test_reconnects_after_qtm_restarts() -> None:
    """QTM hangs up and comes back on the same port: the frames go on from the new QTM,
    one reconnect counted."""
    first, second = synthetic(10), synthetic(20, start=10, seed=1)
    server = await QtmRtServer(first).start()
    source = QtmSource("127.0.0.1", server.port, backoff=FAST)
    got = await take(source, 10)
    assert_frames(got, first)
    port = server.port
    await server.stop()
    task = asyncio.create_task(take(source, 10))
    await asyncio.sleep(0.3)  # QTM is away for a while: some reconnects fail
    async with QtmRtServer(second, port=port):
        got = await task
        await source.close()
    assert_frames(got, second)
    assert source.counters["reconnects"] == 1


async def test_the_source_ends_when_qtm_stays_away() -> None:
    server = await QtmRtServer(synthetic(5), hang_up=True).start()
    source = QtmSource("127.0.0.1", server.port, backoff=Backoff(0.05, 2.0, 0.1, give_up_s=0.5))
    got: list[SourceFrame] = []

    async def run() -> None:
        async for frame in source.frames():
            got.append(frame)

    task = asyncio.create_task(run())
    while len(got) < 5:
        await asyncio.sleep(0.01)
    await server.stop()
    await asyncio.wait_for(task, 10)  # ends by itself
    assert len(got) == 5 and source.counters["reconnects"] == 0


async def test_malformed_packets_are_counted_and_skipped() -> None:
    """A data packet with an unknown component, and one whose marker count overruns it, are
    logged and counted; every good frame still arrives, on the same connection."""
    want = synthetic(12)
    unknown = packet(DATA, struct.pack("<qII", 0, 1, 1) + struct.pack("<II", 8, 99))
    good = nolabels_packet(5, 0, want.points[0], want.ids[0])
    header, body = good[:8], bytearray(good[8:])
    struct.pack_into("<I", body, 24, 1000)  # the marker count, past the component's end
    overrun = header + bytes(body)
    async with QtmRtServer(want, inject={3: unknown, 7: overrun}) as server:
        source = QtmSource("127.0.0.1", server.port, backoff=FAST)
        got = await take(source, 12)
        await source.close()
    assert_frames(got, want)
    assert source.counters["malformed"] == 2 and source.counters["reconnects"] == 0
    assert server.connections == 1


async def test_a_broken_header_drops_the_connection_and_reconnects() -> None:
    want = synthetic(8)
    async with QtmRtServer(want, inject={4: struct.pack("<II", 3, DATA)}) as server:
        source = QtmSource("127.0.0.1", server.port, backoff=FAST)
        got = await take(source, 4 + 8)  # the second connection streams from the start
        await source.close()
    assert_frames(got[:4], want)
    assert_frames(got[4:], want)
    assert source.counters["malformed"] == 1 and source.counters["reconnects"] == 1


def test_urls_parameters_and_settings() -> None:
    assert parse_qtm_url("qtm://studio-pc") == ("studio-pc", 22223)
    assert parse_qtm_url("qtm://10.0.0.5:22224") == ("10.0.0.5", 22224)
    for bad in ("qtm://", "tcp://host", "qtm://host:x", "qtm://host/path"):
        with pytest.raises(ConfigError, match="qtm://HOST"):
            parse_qtm_url(bad)
    assert isinstance(open_source("qtm://host"), QtmSource)
    with pytest.raises(ConfigError, match="unknown source"):
        open_source("vicon://host")
    tag = b"QTM_Parameters_Ver_1.25"
    xml = b"<" + tag + b"><General><Frequency>100</Frequency></General></" + tag + b">"
    assert rate_from_parameters(xml) == 100.0
    for bad_xml in (
        b"<x><General/></x>",
        b"<x",
        b"<x><General><Frequency>-1</Frequency></General></x>",
    ):
        with pytest.raises(SourceError, match="General/Frequency"):
            rate_from_parameters(bad_xml)
    with pytest.raises(ConfigError):
        Backoff(first_s=0)
    with pytest.raises(ConfigError):
        QtmSource("h", queue_size=0)
    assert list(zip(range(5), Backoff(0.1, 2.0, 0.5).delays(), strict=False))[-1][1] == 0.5


def test_source_ids_are_hints() -> None:
    pts = np.zeros((3, 3), np.float32)
    assert usable_ids(SourceFrame(pts, np.array([4, 5, 6], np.int32), 0, 0)) is not None
    assert usable_ids(SourceFrame(pts, np.array([4, 4, 6], np.int32), 0, 0)) is None
    assert usable_ids(SourceFrame(pts, np.array([-1, 4, 6], np.int32), 0, 0)) is None
    assert usable_ids(SourceFrame(pts, None, 0, 0)) is None
