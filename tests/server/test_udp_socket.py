"""The UDP socket's kernel side through a real server: the receive buffer asked for and what
the kernel granted, and datagrams the kernel dropped (a flood while the server cannot read)
counted in the server's stats, their sequence numbers counted missing in the session's."""

from __future__ import annotations

import logging
import socket

import pytest

from mocaplabel.protocol import codec
from mocaplabel.protocol.messages import GetStats, Opened, Stats
from mocaplabel.server.config import MAX_UDP_RECEIVE_BUFFER, MIN_UDP_RECEIVE_BUFFER
from mocaplabel.sim.scene import Scene
from tests.server.conftest import client, frame_msg, make_config, open_msg, running, until


def _granted(size: int) -> int:
    """What the kernel reports for a UDP socket of this machine asked for ``size`` bytes."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, size)
        return int(sock.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF))


async def test_the_receive_buffer_granted_is_reported(caplog: pytest.LogCaptureFixture) -> None:
    """The buffer asked for is set; stats report what the kernel granted; asking for more than
    the kernel allows is a warning that names both sizes."""
    asked = 256 * 1024
    async with running(make_config(udp_receive_buffer=asked)) as server, client(server) as c:
        await c.send(GetStats(id=1))
        values = (await c.expect(Stats)).values
    assert values["udp_receive_buffer"] == _granted(asked) >= asked
    huge = MAX_UDP_RECEIVE_BUFFER
    if _granted(huge) >= huge:
        pytest.skip("this kernel grants a 1 GiB receive buffer: no cap to report")
    with caplog.at_level(logging.WARNING, "mocaplabel.server"):
        async with running(make_config(udp_receive_buffer=huge)) as server:
            assert server.stats()["udp_receive_buffer"] == _granted(huge) < huge
    assert any(
        f"asked for {huge} bytes, the kernel granted {_granted(huge)}" in m for m in caplog.messages
    ), caplog.messages


async def test_datagrams_the_kernel_dropped_are_counted(scene: Scene) -> None:
    """200 frames sent while the server's event loop cannot read (this test sends them without
    yielding to it) into the smallest buffer: the kernel keeps the first few and drops the rest.
    The server counts those drops (udp_kernel_drops), and once a later frame arrives the
    session counts their sequence numbers as missing."""
    n = 200
    config = make_config(udp_receive_buffer=MIN_UDP_RECEIVE_BUFFER)
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    async with running(config) as server, client(server) as c:
        if "udp_kernel_drops" not in server.stats():
            pytest.skip("this operating system does not give a UDP socket's drop count")
        assert server.stats()["udp_kernel_drops"] == 0
        await c.send(open_msg(scene, "flood"))
        await c.expect(Opened)
        address = ("127.0.0.1", server.udp_port)
        try:
            for t in range(1, n + 1):  # no await: the server reads nothing meanwhile
                sock.sendto(codec.encode(frame_msg(scene, "flood", t)), address)

            def accounted() -> bool:
                values = server.stats()
                return values["udp_datagrams"] + values["udp_kernel_drops"] == n

            await until(accounted, "every datagram was read or dropped by the kernel")
            received = server.stats("flood")["frames_in"]
            assert 0 < received < n
            sock.sendto(codec.encode(frame_msg(scene, "flood", n + 1)), address)
            await until(lambda: server.stats("flood")["frames_in"] == received + 1, "it came")
        finally:
            sock.close()
        await c.send(GetStats("flood", id=1))
        session = (await c.expect(Stats)).values
        await c.send(GetStats(id=2))
        total = (await c.expect(Stats)).values
    dropped = n - received
    assert total["udp_kernel_drops"] == dropped
    assert session["frames_missing"] == dropped == total["frames_missing"]
    assert session["frames_dropped"] == 0  # the lossless queue had room: the kernel dropped them
