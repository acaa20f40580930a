"""Outputs seen by third-party programs: OSC received by liblo's ``oscdump``, and JSON labeled
frames read by the ``websockets`` command-line client."""

from __future__ import annotations

import asyncio
import contextlib
import re
import shutil
import socket
import sys
from collections.abc import AsyncIterator

import numpy as np
import pytest

from mocaplabel.core.types import FLAG_OCCLUDED
from mocaplabel.protocol import codec
from mocaplabel.protocol.messages import LabeledFrame, Opened, Subscribe, Subscribed
from mocaplabel.sim.scene import Scene
from tests.server.conftest import TIMEOUT, client, frame_msg, make_config, open_msg, running


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@contextlib.asynccontextmanager
async def process(*argv: str) -> AsyncIterator[asyncio.subprocess.Process]:
    proc = await asyncio.create_subprocess_exec(
        *argv,
        stdin=asyncio.subprocess.PIPE,
        stdout=asyncio.subprocess.PIPE,
        stderr=asyncio.subprocess.PIPE,
    )
    try:
        yield proc
    finally:
        if proc.returncode is None:
            proc.terminate()
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(proc.wait(), 10)
            if proc.returncode is None:
                proc.kill()
                await proc.wait()


async def read_line(proc: asyncio.subprocess.Process) -> str:
    assert proc.stdout is not None
    line = await asyncio.wait_for(proc.stdout.readline(), TIMEOUT)
    assert line, "the program ended early"
    return line.decode("utf-8", "replace")


async def wait_until_listening(dump: asyncio.subprocess.Process, port: int) -> None:
    """Send a probe message until oscdump prints it (it has no other sign of being ready)."""
    from pythonosc.osc_message_builder import OscMessageBuilder

    probe = OscMessageBuilder("/probe").build().dgram
    assert dump.stdout is not None
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        for _ in range(200):
            s.sendto(probe, ("127.0.0.1", port))
            with contextlib.suppress(TimeoutError):
                line = await asyncio.wait_for(dump.stdout.readline(), 0.1)
                if b"/probe" in line:
                    return
    raise AssertionError("oscdump did not start listening")


async def test_osc_reaches_oscdump_with_the_spec_layout(scene: Scene) -> None:
    oscdump = shutil.which("oscdump")
    if oscdump is None:
        pytest.skip("oscdump not found: install Debian's liblo-tools (make test does it)")
    dump_port, raw_port = free_udp_port(), free_udp_port()
    raw = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    raw.bind(("127.0.0.1", raw_port))
    raw.setblocking(False)
    n = 8
    config = make_config(
        osc_targets=(f"127.0.0.1:{dump_port}", f"127.0.0.1:{raw_port}"), osc_preset="unity"
    )
    async with process(oscdump, "-L", str(dump_port)) as dump, running(config) as server:
        await wait_until_listening(dump, dump_port)
        async with client(server) as c:
            await c.send(open_msg(scene, "osc"))
            await c.expect(Opened)
            await c.send(Subscribe("osc"))
            await c.expect(Subscribed)
            for t in range(1, n + 1):
                await c.send(frame_msg(scene, "osc", t))
            frames = [await c.expect(LabeledFrame) for _ in range(n)]
        # oscdump's lines: "<timetag> <address> <type tags> <args...>"
        messages: list[list[str]] = []
        ends = 0
        while ends < n:
            fields = (await read_line(dump)).split()
            at = next(i for i, f in enumerate(fields) if f.startswith("/"))
            if fields[at] == "/probe":  # late echoes of wait_until_listening
                continue
            messages.append(fields[at:])
            ends += fields[at] == "/mocap/osc/frame/end"
        datagrams: list[bytes] = []
        loop = asyncio.get_running_loop()
        while len([d for d in datagrams if b"/mocap/osc/frame/end" in d]) < n:
            datagrams.append(await asyncio.wait_for(loop.sock_recv(raw, 65536), TIMEOUT))
        raw.close()
    # Datagram sizes: the default profile, several datagrams per frame, all bundles.
    assert all(len(d) <= 1472 for d in datagrams)
    assert len(datagrams) > n
    assert all(d.startswith(b"#bundle\0") for d in datagrams)
    # Per frame: header, one message per visible marker, unlabeled, end.
    subjects = {s.name for s in frames[0].subjects}
    markers_of: dict[str, list[str]] = {}
    for label in scene.labels:
        subject, marker = label.split(":")
        markers_of.setdefault(subject, []).append(marker)
    by_frame: list[list[list[str]]] = [[]]
    for m in messages:
        by_frame[-1].append(m)
        if m[0] == "/mocap/osc/frame/end":
            by_frame.append([])
    for frame, msgs in zip(frames, by_frame, strict=False):
        header = msgs[0]
        assert header[:2] == ["/mocap/osc/frame", "iiii"]
        assert int(header[2]) == frame.source_frame
        assert (int(header[3]) << 32) | (int(header[4]) & 0xFFFFFFFF) == frame.source_time_us
        assert int(header[5]) == len(frame.subjects)
        assert msgs[-1] == ["/mocap/osc/frame/end", "i", str(frame.source_frame)]
        markers = [m for m in msgs if m[1] == "fffi"]
        unlabeled = [m for m in msgs if m[0] == "/mocap/osc/unlabeled"]
        assert all(m[1] == "iibb" for m in unlabeled)
        assert len(markers) + len(unlabeled) + 2 == len(msgs)
        expected = {}
        for s in frame.subjects:
            for name, pos, flag in zip(markers_of[s.name], s.positions, s.flags, strict=True):
                if not flag & FLAG_OCCLUDED:
                    expected[f"/mocap/osc/{s.name}/{name}"] = (pos, int(flag))
        assert {m[0] for m in markers} == set(expected)
        for m in markers:
            pos, flag = expected[m[0]]
            unity = np.array([pos[0], pos[2], pos[1]]) / 1000.0
            np.testing.assert_allclose([float(v) for v in m[2:5]], unity, atol=2e-6)
            assert int(m[5]) == flag
            assert m[0].split("/")[3] in subjects


async def test_websockets_command_line_client_subscribes_and_reads_json(scene: Scene) -> None:
    n = 5
    async with running() as server, client(server) as c:
        await c.send(open_msg(scene, "cli"))
        await c.expect(Opened)
        await c.send(Subscribe("cli"))
        await c.expect(Subscribed)
        url = f"ws://127.0.0.1:{server.ws_port}"
        async with process(sys.executable, "-m", "websockets", url) as cli:
            assert cli.stdin is not None
            cli.stdin.write(b'{"v": 1, "type": "subscribe", "session": "cli", "format": "json"}\n')
            await cli.stdin.drain()
            received: list[str] = []
            while not received:
                received += re.findall(r"< (\{.*\})", await read_line(cli))
            assert isinstance(codec.decode_json(received[0]), Subscribed)
            for t in range(1, n + 1):
                await c.send(frame_msg(scene, "cli", t))
            mine = [await c.expect(LabeledFrame) for _ in range(n)]
            while len(received) < n + 1:
                received += re.findall(r"< (\{.*\})", await read_line(cli))
            cli.stdin.close()
    theirs = [codec.decode_json(text) for text in received[1:]]
    for a, b in zip(mine, theirs, strict=True):
        assert isinstance(b, LabeledFrame)
        assert codec.encode(a) == codec.encode(b)
