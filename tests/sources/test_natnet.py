"""The NatNet adapter through the real natnet client against a test NatNet server (unicast UDP
on loopback): frames as Motive sends them (NatNet 4.1 and 3.1), units, versions it does not
speak, Motive unreachable, malformed packets, Motive restarting, the source ending."""

from __future__ import annotations

import asyncio
import socket
import struct
from typing import Any

import numpy as np
import pytest

from mocaplabel.errors import ConfigError, SourceUnreachable, SourceVersionError
from mocaplabel.sources import Backoff, SourceFrame, open_source
from mocaplabel.sources.natnet import NatNetSource, parse_natnet_url
from tests.sources.natnet_server import NAT_FRAMEOFDATA, NatNetServer, packet

FAST = Backoff(first_s=0.05, max_s=0.2, give_up_s=5.0)


def server(n: int, start: int = 0, seed: int = 0, **kw: Any) -> NatNetServer:
    rng = np.random.default_rng(seed)
    pts = [rng.normal(0, 500, (4 + i % 3, 3)).astype(np.float32) for i in range(start, n)]
    return NatNetServer(
        pts, [50 + i for i in range(start, n)], [i / 120 for i in range(start, n)], **kw
    )


def source(port: int, **kw: Any) -> NatNetSource:
    kw.setdefault("backoff", FAST)
    return NatNetSource("127.0.0.1", "127.0.0.1", command_port=port, units="mm", **kw)


async def take(src: NatNetSource, n: int, timeout: float = 20.0) -> list[SourceFrame]:
    out: list[SourceFrame] = []

    async def run() -> None:
        async for frame in src.frames():
            out.append(frame)
            if len(out) == n:
                return

    await asyncio.wait_for(run(), timeout)
    assert len(out) == n, f"the source ended after {len(out)} frames"
    return out


def assert_frames(got: list[SourceFrame], want: NatNetServer, offset: int = 0) -> None:
    for k, frame in enumerate(got):
        i = k + offset
        np.testing.assert_array_equal(frame.points, want.points[i])
        assert frame.source_frame == want.numbers[i]
        assert frame.source_time_us == round(want.times_s[i] * 1e6)


@pytest.mark.parametrize("version", [(4, 1), (3, 1)])
async def test_frames_as_motive_sends_them(version: tuple[int, int]) -> None:
    async with server(20, version=version) as motive:
        src = source(motive.port)
        await src.start()
        assert src.natnet_version == f"{version[0]}.{version[1]}"
        got = await take(src, 20)
        await src.close()
    assert_frames(got, motive)
    assert got[0].ids is not None and list(got[0].ids) == [1, 2, 3, 4]
    assert src.counters["malformed"] == 0 and src.counters["labeled_by_source"] == 0


async def test_metres_become_millimetres() -> None:
    motive = server(3)
    motive.points = [(p / 1000).astype(np.float32) for p in motive.points]
    async with motive:
        src = NatNetSource("127.0.0.1", "127.0.0.1", command_port=motive.port)  # units m
        got = await take(src, 3)
        await src.close()
    np.testing.assert_allclose(got[0].points, motive.points[0] * 1000, rtol=1e-6)


async def test_a_version_it_does_not_speak_names_both() -> None:
    async with server(3, version=(2, 10)) as motive:
        with pytest.raises(SourceVersionError) as info:
            await source(motive.port).start()
    assert "speaks NatNet 2.10" in str(info.value) and "3.0 to 4.x" in str(info.value)


async def test_nothing_answering_is_one_clear_error() -> None:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    with pytest.raises(SourceUnreachable, match=f"cannot connect to Motive at 127.0.0.1:{port}"):
        await source(port, timeout=0.5).start()


async def test_malformed_packets_are_counted_and_skipped() -> None:
    bad_size = struct.pack("<HH", NAT_FRAMEOFDATA, 500) + b"\0" * 8
    truncated = packet(NAT_FRAMEOFDATA, struct.pack("<II", 7, 3))
    async with server(12, inject={3: bad_size, 6: truncated}) as motive:
        src = source(motive.port)
        got = await take(src, 12)
        await src.close()
    assert_frames(got, motive)
    assert src.counters["malformed"] == 2


async def test_reconnects_after_motive_restarts_and_ends_when_it_stays_away() -> None:
    first = await server(10).start()
    src = source(
        first.port, timeout=1.0, silence_s=0.3, backoff=Backoff(0.05, 2.0, 0.2, give_up_s=4.0)
    )
    assert_frames(await take(src, 10), first)
    port = first.port
    await first.stop()
    task = asyncio.create_task(take(src, 10))
    await asyncio.sleep(0.8)  # Motive away: reconnects fail
    second = server(20, start=10, seed=1, port=port)
    async with second:
        got = await task
        assert_frames(got, second)
    assert src.counters["reconnects"] == 1

    async def rest() -> None:
        async for _ in src.frames():
            pass

    await asyncio.wait_for(rest(), 20)  # gone for good: the source ends by itself


def test_urls() -> None:
    kw = parse_natnet_url("natnet://10.0.0.2?local=10.0.0.9&multicast=239.255.42.99")
    assert kw == {
        "server": "10.0.0.2",
        "local": "10.0.0.9",
        "command_port": 1510,
        "multicast": "239.255.42.99",
    }
    assert parse_natnet_url("natnet://h:1600?local=l&units=cm&data_port=1700")["data_port"] == 1700
    for bad in ("natnet://h", "natnet://h?local=l&colour=red", "natnet://h:x?local=l"):
        with pytest.raises(ConfigError):
            parse_natnet_url(bad)
    assert isinstance(open_source("natnet://h?local=l"), NatNetSource)
    with pytest.raises(ConfigError, match="units"):
        NatNetSource("h", "l", units="ft")
