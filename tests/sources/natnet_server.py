"""A test NatNet server (what Motive streams), unicast over UDP on loopback, NatNet 3.x/4.x.

Every packet is ``<HH`` (message id, size of the rest) and a body, little-endian. It answers
``NAT_CONNECT`` (0) with ``NAT_SERVERINFO`` (1: the application name in 256 bytes, its version
and the NatNet version in 4 bytes each, then the NatNet 3 fields: the high-resolution clock's
frequency, the data port, multicast or not, the multicast group), ``NAT_REQUEST_MODELDEF`` (4)
with ``NAT_MODELDEF`` (5: one marker-set description naming the markers), and streams
``NAT_FRAMEOFDATA`` (7) to the address that connected: the frame number; marker sets, the
legacy unlabeled markers, rigid bodies, skeletons, assets (4.1) each as a count (and, from 4.1,
the byte size of the list) with nothing in it; the markers list, per marker its id (model id <<
16 | marker id), x, y, z, size, flags (0x10 unlabeled) and residual; force plates and devices,
empty; the suffix: timecode, sub-timecode, the time stamp in seconds (float64), three
high-resolution stamps and the frame flags. ``inject`` sends raw datagrams before given frames;
``hang_up`` closes the server after the last frame.
"""

from __future__ import annotations

import asyncio
import contextlib
import struct
import time
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

NAT_CONNECT, NAT_SERVERINFO, NAT_REQUEST_MODELDEF, NAT_MODELDEF, NAT_FRAMEOFDATA = 0, 1, 4, 5, 7
UNLABELED = 0x10


def packet(message_id: int, body: bytes) -> bytes:
    return struct.pack("<HH", message_id, len(body)) + body


def _list(count: int, items: bytes, v41: bool) -> bytes:
    return struct.pack("<I", count) + (struct.pack("<I", len(items)) if v41 else b"") + items


def frame_packet(
    version: tuple[int, int], number: int, time_s: float, points: NDArray[np.float32]
) -> bytes:
    """A NAT_FRAMEOFDATA with ``points`` as unlabeled markers (ids 1..N, model 0)."""
    v41 = version >= (4, 1)
    markers = np.empty(
        len(points),
        dtype=[("id", "<u4"), ("xyz", "<f4", 3), ("size", "<f4"), ("param", "<u2"), ("res", "<f4")],
    )
    markers["id"] = np.arange(1, len(points) + 1)
    markers["xyz"] = points
    markers["size"] = 0.014
    markers["param"] = UNLABELED
    markers["res"] = 0.0002
    body = struct.pack("<I", number)
    body += _list(0, b"", v41)  # marker sets
    body += _list(0, b"", v41)  # legacy unlabeled markers
    body += _list(0, b"", v41)  # rigid bodies
    body += _list(0, b"", v41)  # skeletons
    if v41:
        body += _list(0, b"", v41)  # assets
    body += _list(len(points), markers.tobytes(), v41)
    body += _list(0, b"", v41)  # force plates
    body += _list(0, b"", v41)  # devices
    body += struct.pack("<IIdQQQH", 0, 0, time_s, 0, 0, 0, 0)
    return packet(NAT_FRAMEOFDATA, body)


@dataclass
class NatNetServer:
    points: Sequence[NDArray[np.float32]]
    numbers: Sequence[int]
    times_s: Sequence[float]
    version: tuple[int, int] = (4, 1)
    marker_names: tuple[str, ...] = ("a", "b")
    pace_hz: float = 240.0
    inject: dict[int, bytes] = field(default_factory=dict)
    #: after the last frame, stop answering (Motive was closed); else a new connect streams
    #: the frames again
    hang_up: bool = False
    port: int = 0
    sent: int = 0
    connects: int = 0
    #: time.perf_counter() when each frame was sent, by frame index
    sent_at: dict[int, float] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self._transport: asyncio.DatagramTransport | None = None
        self._stream: asyncio.Task[None] | None = None

    async def start(self) -> NatNetServer:
        loop = asyncio.get_running_loop()
        self._transport, _ = await loop.create_datagram_endpoint(
            lambda: _Protocol(self), local_addr=("127.0.0.1", self.port)
        )
        self.port = self._transport.get_extra_info("sockname")[1]
        return self

    async def stop(self) -> None:
        if self._stream is not None:
            self._stream.cancel()
            await asyncio.gather(self._stream, return_exceptions=True)
        if self._transport is not None:
            self._transport.close()
            self._transport = None

    async def __aenter__(self) -> NatNetServer:
        return await self.start()

    async def __aexit__(self, *exc: object) -> None:
        await self.stop()

    def _server_info(self) -> bytes:
        name = b"Motive (mocaplabel test server)".ljust(256, b"\0")
        body = name + bytes((3, 1, 0, 0)) + bytes((*self.version, 0, 0))
        body += struct.pack("<QHB4s", 10_000_000, 1511, 0, bytes((239, 255, 42, 99)))
        return packet(NAT_SERVERINFO, body)

    def _model_def(self) -> bytes:
        names = b"".join(n.encode() + b"\0" for n in self.marker_names)
        desc = b"all\0" + struct.pack("<I", len(self.marker_names)) + names
        size = struct.pack("<I", len(desc)) if self.version >= (4, 1) else b""
        return packet(NAT_MODELDEF, struct.pack("<II", 1, 0) + size + desc)

    def received(self, data: bytes, addr: tuple[str, int]) -> None:
        if len(data) < 4 or self._transport is None:
            return
        message_id = struct.unpack_from("<H", data)[0]
        if message_id == NAT_CONNECT:
            self.connects += 1
            self._transport.sendto(self._server_info(), addr)
            if self._stream is None or self._stream.done():
                self._stream = asyncio.ensure_future(self._send_frames(addr))
        elif message_id == NAT_REQUEST_MODELDEF:
            self._transport.sendto(self._model_def(), addr)

    async def _send_frames(self, addr: tuple[str, int]) -> None:
        loop = asyncio.get_running_loop()
        t0 = loop.time()
        with contextlib.suppress(OSError):
            for i in range(len(self.points)):
                if self._transport is None:
                    return
                raw = self.inject.pop(i, None)
                if raw is not None:
                    self._transport.sendto(raw, addr)
                data = frame_packet(self.version, self.numbers[i], self.times_s[i], self.points[i])
                self.sent_at[i] = time.perf_counter()
                self._transport.sendto(data, addr)
                self.sent += 1
                delay = t0 + (i + 1) / self.pace_hz - loop.time()
                await asyncio.sleep(max(delay, 0))
            if self.hang_up and self._transport is not None:
                self._transport.close()
                self._transport = None


class _Protocol(asyncio.DatagramProtocol):
    def __init__(self, server: NatNetServer) -> None:
        self.server = server

    def datagram_received(self, data: bytes, addr: tuple[str, int]) -> None:
        self.server.received(data, addr)
