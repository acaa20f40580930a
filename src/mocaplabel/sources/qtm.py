"""Qualisys Track Manager as a source: its real-time (RT) protocol through the ``qtm-rt`` package.

:class:`QtmSource` connects to QTM's RT server (TCP, little-endian port 22223 by default),
agrees on a protocol version (the newest of :data:`PROTOCOL_VERSIONS` QTM accepts; none: a
:class:`~mocaplabel.errors.SourceVersionError` naming QTM's version and ours), reads the
capture rate from the ``General/Frequency`` parameter, and streams every frame's
``3dnolabels`` component: the unlabeled 3D points with QTM's trajectory ids, the frame number
and the time stamp (microseconds). When QTM goes away (restarted, network lost) it reconnects
with :class:`~mocaplabel.sources.base.Backoff`; when QTM is not back within the backoff's
window the source ends.

A data packet that does not parse, or lacks the component, is logged (the first few, then
every 100th), counted in ``counters["malformed"]`` and skipped; a packet header that breaks the
stream's framing drops the connection, which is then re-made. Frames wait in a bounded queue
(``queue_size``): when the reader falls behind, the oldest is dropped and counted, so the
newest frame wins.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import re
import struct
import time
from collections import Counter, deque
from collections.abc import AsyncIterator, Awaitable
from typing import Any, TypeVar

import numpy as np
from qtm_rt.packet import QRTEvent, QRTPacket
from qtm_rt.protocol import QRTCommandException
from qtm_rt.qrt import QRTConnection

from mocaplabel.errors import ConfigError, SourceError, SourceUnreachable, SourceVersionError

from .base import Backoff, SourceFrame
from .qtm_wire import (
    COMPONENT,
    DEFAULT_PORT,
    PROTOCOL_VERSIONS,
    GuardedProtocol,
    parse_qtm_url,
    rate_from_parameters,
)

__all__ = [
    "DEFAULT_PORT",
    "PROTOCOL_VERSIONS",
    "QtmSource",
    "parse_qtm_url",
    "rate_from_parameters",
]

log = logging.getLogger("mocaplabel.sources.qtm")

T = TypeVar("T")


class QtmSource:
    """Frames from QTM at ``host``:``port`` (see the module docstring).

    ``versions``: the RT protocol versions to offer, newest first. ``timeout``: seconds to wait
    for each answer of QTM, in (0, 600]. ``backoff``: the reconnect policy. ``queue_size``:
    frames kept while the reader is busy, in [1, 65536]. After :meth:`start`: ``rate`` (Hz),
    ``qtm_version`` (QTM's own words) and ``protocol_version``.
    """

    def __init__(
        self,
        host: str,
        port: int = DEFAULT_PORT,
        *,
        versions: tuple[str, ...] = PROTOCOL_VERSIONS,
        timeout: float = 5.0,
        backoff: Backoff | None = None,
        queue_size: int = 256,
    ) -> None:
        if not 0 < timeout <= 600:
            raise ConfigError(f"the QTM timeout must be in (0, 600] s, got {timeout}")
        if not 1 <= queue_size <= 65536:
            raise ConfigError(f"the QTM frame queue must hold 1 to 65536 frames, got {queue_size}")
        if not versions:
            raise ConfigError("give at least one RT protocol version")
        self.host, self.port = host, port
        self.url = f"qtm://{host}:{port}"
        self.versions = versions
        self.timeout = timeout
        self.backoff = backoff or Backoff()
        self.rate: float | None = None
        self.qtm_version: str | None = None
        self.protocol_version: str | None = None
        self.counters: dict[str, int] = Counter(
            packets=0, frames=0, malformed=0, dropped=0, bad_points=0, reconnects=0
        )
        self._pending: deque[SourceFrame] = deque(maxlen=queue_size)
        self._wake = asyncio.Event()
        self._closing = asyncio.Event()
        self._proto: GuardedProtocol | None = None
        self._lost: asyncio.Event | None = None
        self._stream: asyncio.Future[Any] | None = None

    @property
    def connected(self) -> bool:
        """Whether the connection to QTM is up now."""
        return self._proto is not None and self._lost is not None and not self._lost.is_set()

    @classmethod
    def from_url(cls, url: str, **settings: Any) -> QtmSource:
        host, port = parse_qtm_url(url)
        return cls(host, port, **settings)

    # ---------------------------------------------------------------- connecting ----------
    async def start(self) -> None:
        """Connect, agree on a version, read the rate and start streaming."""
        loop = asyncio.get_running_loop()
        lost = asyncio.Event()

        def disconnected(exc: Exception | None) -> None:
            lost.set()
            self._wake.set()

        where = f"QTM at {self.host}:{self.port}"
        try:
            _, proto = await asyncio.wait_for(
                loop.create_connection(
                    lambda: GuardedProtocol(
                        loop=loop,
                        on_event=self._on_event,
                        on_disconnect=disconnected,
                        on_malformed=self._malformed,
                    ),
                    self.host,
                    self.port,
                ),
                self.timeout,
            )
        except (OSError, TimeoutError) as exc:
            why = getattr(exc, "strerror", None) or str(exc) or "no answer in time"
            raise SourceUnreachable(
                f"cannot connect to {where}: {why} (is QTM running, its real-time output on?)"
            ) from exc
        try:
            version = await self._negotiate(proto, lost, where)
            conn = QRTConnection(proto, timeout=self.timeout)
            qtm_version = await self._answer(conn.qtm_version(), lost, where)
            rate = rate_from_parameters(
                await self._answer(conn.get_parameters(["general"]), lost, where)
            )
        except BaseException:
            if proto.transport is not None:
                proto.transport.close()
            raise
        self.protocol_version, self.rate = version, rate
        self.qtm_version = bytes(qtm_version).decode("utf-8", "replace")
        self._proto, self._lost = proto, lost
        # QTM answers streamframes with its first frame (or none while it is not measuring):
        # the answer is not waited for; frames are taken whenever they come.
        self._stream = asyncio.ensure_future(
            conn.stream_frames(components=[COMPONENT], on_packet=self._on_packet)
        )
        self._stream.add_done_callback(self._stream_answered)
        log.info("%s: %s, RT protocol %s, %g Hz", where, self.qtm_version, version, rate)

    async def _negotiate(self, proto: GuardedProtocol, lost: asyncio.Event, where: str) -> str:
        refusal = ""
        for version in self.versions:
            try:
                await self._answer(proto.set_version(version), lost, where)
                return version
            except QRTCommandException as exc:
                refusal = _text(exc.value)
        said = _text(await self._answer(proto.send_command("version"), lost, where))
        match = re.search(r"\d+(\.\d+)+", said)
        theirs = match.group(0) if match else f"unknown ({said!r})"
        ours = f"{self.versions[-1]} to {self.versions[0]}"
        if len(self.versions) == 1:
            ours = self.versions[0]
        raise SourceVersionError(
            f"{where} speaks RT protocol {theirs}; mocaplabel's QTM adapter speaks {ours} "
            f"(QTM answered {refusal!r})"
        )

    async def _answer(self, request: Awaitable[T], lost: asyncio.Event, where: str) -> T:
        """QTM's answer to ``request``, or SourceUnreachable if QTM hangs up or stays silent."""
        task = asyncio.ensure_future(request)
        gone = asyncio.ensure_future(lost.wait())
        try:
            await asyncio.wait({task, gone}, timeout=self.timeout, return_when="FIRST_COMPLETED")
        finally:
            gone.cancel()
        if not task.done():
            task.cancel()
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await task
            what = (
                "closed the connection" if lost.is_set() else f"did not answer in {self.timeout} s"
            )
            raise SourceUnreachable(f"{where} {what} during the handshake")
        try:
            return task.result()
        except TimeoutError as exc:
            raise SourceUnreachable(f"{where} did not answer in {self.timeout} s") from exc

    def _stream_answered(self, fut: asyncio.Future[Any]) -> None:
        if fut.cancelled():
            return
        exc = fut.exception()
        if isinstance(exc, QRTCommandException):
            log.warning("QTM at %s:%d refused to stream: %s", self.host, self.port, exc)
        elif exc is not None and not isinstance(exc, TimeoutError):
            log.warning("streaming from QTM at %s:%d: %s", self.host, self.port, exc)

    # ------------------------------------------------------------------ receiving --------
    def _on_packet(self, packet: QRTPacket) -> None:
        self.counters["packets"] += 1
        try:
            got = packet.get_3d_markers_no_label()
            if got is None:
                raise ValueError(f"no {COMPONENT} component in the packet")
            rows = np.array(got[1], dtype=np.float64).reshape(-1, 4)
        except (struct.error, ValueError, KeyError, TypeError) as exc:
            self._malformed(f"frame packet: {type(exc).__name__}: {exc}")
            return
        finite = np.isfinite(rows[:, :3]).all(axis=1)
        if not finite.all():
            self.counters["bad_points"] += int(np.count_nonzero(~finite))
            rows = rows[finite]
        frame = SourceFrame(
            points=rows[:, :3].astype(np.float32),
            ids=rows[:, 3].astype(np.int32),
            source_frame=int(packet.framenumber),
            source_time_us=max(int(packet.timestamp), -1),
        )
        if len(self._pending) == self._pending.maxlen:
            self.counters["dropped"] += 1
        self._pending.append(frame)
        self.counters["frames"] += 1
        self._wake.set()

    def _malformed(self, why: str) -> None:
        self.counters["malformed"] += 1
        n = self.counters["malformed"]
        if n <= 5 or n % 100 == 0:
            log.warning(
                "QTM at %s:%d: malformed packet #%d skipped: %s", self.host, self.port, n, why
            )

    def _on_event(self, event: QRTEvent) -> None:
        level = logging.INFO if event == QRTEvent.EventQTMShuttingDown else logging.DEBUG
        log.log(level, "QTM at %s:%d: %s", self.host, self.port, event.name)

    # ---------------------------------------------------------------- the frames ----------
    async def frames(self) -> AsyncIterator[SourceFrame]:
        """The frames, oldest first, until the source ends (QTM gone for longer than the
        backoff's window) or :meth:`close`; starts the source if needed."""
        if self._proto is None:
            await self.start()
        while True:
            if self._pending:
                yield self._pending.popleft()
                continue
            if self._closing.is_set():
                return
            if self._lost is not None and self._lost.is_set():
                if not await self._reconnect():
                    return
                continue
            self._wake.clear()
            await self._wake.wait()

    async def _reconnect(self) -> bool:
        """Reconnect with backoff; False when the window passed (or closed) first."""
        log.warning("QTM at %s:%d went away: reconnecting", self.host, self.port)
        self._proto = None
        t0 = time.monotonic()
        for delay in self.backoff.delays():
            window = self.backoff.give_up_s
            if window is not None and time.monotonic() - t0 + delay > window:
                log.warning("QTM at %s:%d not back after %g s: the source ends", self.host,
                            self.port, window)  # fmt: skip
                return False
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(self._closing.wait(), delay)
            if self._closing.is_set():
                return False
            try:
                await self.start()
            except SourceVersionError:
                raise
            except SourceError as exc:
                log.info("QTM not back yet: %s", exc)
                continue
            self.counters["reconnects"] += 1
            return True
        return False  # pragma: no cover - delays() never ends

    async def close(self) -> None:
        """Stop streaming and disconnect (idempotent); :meth:`frames` ends."""
        self._closing.set()
        self._wake.set()
        if self._stream is not None:
            self._stream.cancel()
        if self._proto is not None and self._proto.transport is not None:
            self._proto.transport.close()


def _text(value: object) -> str:
    if isinstance(value, bytes | bytearray):
        return bytes(value).decode("utf-8", "replace").rstrip("\0")
    return str(value)
