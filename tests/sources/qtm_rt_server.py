"""A test QTM real-time server: the RT protocol 1.2x over TCP as QTM's documentation gives it.

Little-endian packets, each a header ``<II`` (size including the header, type) and a body:
type 0 error, 1 command (text, NUL-terminated), 2 XML, 3 data, 4 no more data, 6 event (one
byte). On connect the server says ``QTM RT Interface connected``; it answers ``Version n.n``
(``Version set to n.n``, or an error ``Version NOT supported`` for a version it does not
speak), ``Version`` (``Version is n.n``), ``QTMVersion``, ``ByteOrder``, ``GetParameters
General`` (XML with ``General/Frequency``) and ``StreamFrames AllFrames 3DNoLabels`` /
``StreamFrames Stop``. A data packet body is ``<qII`` (time stamp in microseconds, frame
number, component count), then per component ``<II`` (size including these 8 bytes, type; 2 is
3DNoLabels) and, for 3DNoLabels, ``<IHH`` (marker count, 2D drop rate, 2D out-of-sync rate)
followed per marker by ``<fffI`` (x, y, z in mm, id).

It streams a fixed list of frames at ``pace_hz`` (None: as fast as the client reads), with
``inject`` raw packets sent once before given frame indices (malformed ones, events), and closes
the connection after the last frame, and stops listening, when ``hang_up`` is set (QTM was
closed).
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

ERROR, COMMAND, XML, DATA, NO_MORE_DATA, EVENT = 0, 1, 2, 3, 4, 6
COMPONENT_3D_NO_LABELS = 2
EVENT_QTM_SHUTTING_DOWN = 12


def packet(kind: int, body: bytes) -> bytes:
    return struct.pack("<II", 8 + len(body), kind) + body


def text_packet(kind: int, text: str) -> bytes:
    return packet(kind, text.encode() + b"\0")


def nolabels_packet(
    frame_number: int, time_us: int, points: NDArray[np.float32], ids: NDArray[np.int32]
) -> bytes:
    """A data packet with one 3DNoLabels component."""
    markers = np.empty(len(points), dtype=[("xyz", "<f4", 3), ("id", "<u4")])
    markers["xyz"] = points
    markers["id"] = ids
    comp = struct.pack("<IHH", len(points), 0, 0) + markers.tobytes()
    comp = struct.pack("<II", 8 + len(comp), COMPONENT_3D_NO_LABELS) + comp
    return packet(DATA, struct.pack("<qII", time_us, frame_number, 1) + comp)


@dataclass
class SourceFrames:
    """What the server streams: per frame the points, ids, frame number and time stamp."""

    points: Sequence[NDArray[np.float32]]
    ids: Sequence[NDArray[np.int32]]
    numbers: Sequence[int]
    times_us: Sequence[int]


@dataclass
class QtmRtServer:
    frames: SourceFrames
    rate: float = 120.0
    versions: tuple[str, ...] = ("1.25", "1.24", "1.23", "1.22", "1.21", "1.20")
    qtm_version: str = "QTM Version is 2024.2 (build 11000), mocaplabel test server"
    pace_hz: float | None = None
    inject: dict[int, bytes] = field(default_factory=dict)
    hang_up: bool = False
    port: int = 0
    #: frames sent over all connections, connections accepted, commands received
    sent: int = 0
    connections: int = 0
    commands: list[str] = field(default_factory=list)
    #: time.perf_counter() when each frame was written, by frame index (the last connection's)
    sent_at: dict[int, float] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self._server: asyncio.Server | None = None
        self._tasks: set[asyncio.Task[None]] = set()
        self._writers: set[asyncio.StreamWriter] = set()
        self._handlers: set[asyncio.Task[object]] = set()

    @property
    def clients(self) -> int:
        """Connections open now."""
        return len(self._writers)

    async def start(self) -> QtmRtServer:
        self._server = await asyncio.start_server(self._serve, "127.0.0.1", self.port)
        self.port = self._server.sockets[0].getsockname()[1]
        return self

    async def stop(self) -> None:
        """Stop listening and hang up on every client (as QTM does when it closes)."""
        if self._server is not None:
            self._server.close()
        for w in list(self._writers):
            w.close()
        for t in list(self._tasks):
            t.cancel()
        await asyncio.gather(*self._tasks, return_exceptions=True)
        # each connection's handler ends by itself once its socket is closed
        await asyncio.wait_for(asyncio.gather(*self._handlers, return_exceptions=True), 10)
        if self._server is not None:
            await self._server.wait_closed()
            self._server = None

    async def __aenter__(self) -> QtmRtServer:
        return await self.start()

    async def __aexit__(self, *exc: object) -> None:
        await self.stop()

    async def _serve(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        self.connections += 1
        self._writers.add(writer)
        me = asyncio.current_task()
        if me is not None:
            self._handlers.add(me)
        stream: asyncio.Task[None] | None = None
        version = self.versions[0]
        try:
            writer.write(text_packet(COMMAND, "QTM RT Interface connected"))
            while True:
                size, kind = struct.unpack("<II", await reader.readexactly(8))
                body = await reader.readexactly(size - 8)
                if kind != COMMAND:
                    writer.write(text_packet(ERROR, "Parse error"))
                    continue
                text = body.rstrip(b"\0").decode()
                self.commands.append(text)
                words = text.lower().split()
                if words[:1] == ["version"] and len(words) == 2:
                    if words[1] in self.versions:
                        version = words[1]
                        writer.write(text_packet(COMMAND, f"Version set to {version}"))
                    else:
                        writer.write(text_packet(ERROR, "Version NOT supported"))
                elif words == ["version"]:
                    writer.write(text_packet(COMMAND, f"Version is {version}"))
                elif words == ["qtmversion"]:
                    writer.write(text_packet(COMMAND, self.qtm_version))
                elif words == ["byteorder"]:
                    writer.write(text_packet(COMMAND, "Byte order is little endian"))
                elif words[:1] == ["getparameters"]:
                    writer.write(text_packet(XML, self._parameters(version)))
                elif words == ["streamframes", "stop"]:
                    if stream is not None:
                        stream.cancel()
                elif words[:1] == ["streamframes"] and "3dnolabels" in words[2:]:
                    stream = asyncio.create_task(self._stream(writer))
                    self._tasks.add(stream)
                    stream.add_done_callback(self._tasks.discard)
                else:
                    writer.write(text_packet(ERROR, "Parse error"))
                await writer.drain()
        except (asyncio.IncompleteReadError, ConnectionError):
            pass
        finally:
            if stream is not None:
                stream.cancel()
            self._writers.discard(writer)
            writer.close()
            if me is not None:
                self._handlers.discard(me)

    def _parameters(self, version: str) -> str:
        tag = f"QTM_Parameters_Ver_{version}"
        return (
            f'<?xml version="1.0"?><{tag}><General><Frequency>{self.rate:g}</Frequency>'
            f"<Capture_Time>10</Capture_Time><Start_On_External_Trigger>False"
            f"</Start_On_External_Trigger></General></{tag}>"
        )

    async def _stream(self, writer: asyncio.StreamWriter) -> None:
        f = self.frames
        loop = asyncio.get_running_loop()
        t0 = loop.time()
        with contextlib.suppress(ConnectionError):
            for i in range(len(f.points)):
                raw = self.inject.pop(i, None)  # once, on whichever connection gets there
                if raw is not None:
                    writer.write(raw)
                data = nolabels_packet(f.numbers[i], f.times_us[i], f.points[i], f.ids[i])
                self.sent_at[i] = time.perf_counter()
                writer.write(data)
                self.sent += 1
                await writer.drain()
                if self.pace_hz is not None:
                    delay = t0 + (i + 1) / self.pace_hz - loop.time()
                    if delay > 0:
                        await asyncio.sleep(delay)
            if self.hang_up:  # QTM closes: no more connections either
                if self._server is not None:
                    self._server.close()
                writer.close()
