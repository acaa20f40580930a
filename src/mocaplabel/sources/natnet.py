"""OptiTrack Motive as a source: its NatNet stream (UDP) through the ``natnet`` package.

:class:`NatNetSource` connects to Motive's command port (1510 by default) with NatNet's
``NAT_CONNECT``, checks the NatNet version in its ``NAT_SERVERINFO`` answer (3.0 to 4.x, else a
:class:`~mocaplabel.errors.SourceVersionError` naming both), asks for the model descriptions,
and takes every ``NAT_FRAMEOFDATA``: unicast (the frames come to the socket that connected) or,
with ``multicast``, from that group on the data port (1511). A frame's points are the positions
of its markers list (NatNet 3 and later list every reconstructed marker there, with Motive's
label and flags) without those flagged occluded, or, when that list is empty, the legacy
unlabeled-markers list; Motive's labels are dropped, never used as input (its marker ids stay
as hints). Positions arrive in ``units`` (Motive streams metres by default) and leave in mm.
The frame number is NatNet's; the time stamp is NatNet's (seconds) in microseconds.

UDP has no connection to lose: Motive is taken as gone after ``silence_s`` without a frame, and
connected to again with :class:`~mocaplabel.sources.base.Backoff` (a Motive that merely paused
answers at once, which is no reconnect); not back within the backoff's window, the source
ends. A packet that does not parse, or whose size disagrees with its header, is logged, counted
in ``counters["malformed"]`` and skipped.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import struct
import time
from collections import Counter, deque
from typing import Any
from urllib.parse import parse_qs, urlsplit

import numpy as np
from natnet import NatNetClient, Version

from mocaplabel.errors import ConfigError, SourceError, SourceUnreachable, SourceVersionError

from .base import Backoff, SourceFrame

log = logging.getLogger("mocaplabel.sources.natnet")

COMMAND_PORT = 1510
DATA_PORT = 1511
MULTICAST = "239.255.42.99"
#: NatNet versions this adapter speaks: from (inclusive) .. to (exclusive).
VERSIONS = ((3, 0), (5, 0))
#: Millimetres per unit of the positions Motive streams.
UNITS = {"m": 1000.0, "cm": 10.0, "mm": 1.0}
_OCCLUDED = 0x01


def parse_natnet_url(url: str) -> dict[str, Any]:
    """``natnet://SERVER[:PORT]?local=IP[&multicast=GROUP][&data_port=N][&units=m]`` as the
    keyword arguments of :class:`NatNetSource`."""
    parts = urlsplit(url)
    form = "natnet://SERVER[:PORT]?local=IP[&multicast=239.255.42.99][&units=m|cm|mm]"
    try:
        port = parts.port
    except ValueError:
        port = -1
    query = parse_qs(parts.query)
    if parts.scheme != "natnet" or not parts.hostname or port == -1 or "local" not in query:
        raise ConfigError(f"a NatNet source is {form}, got {url!r}")
    extra = set(query) - {"local", "multicast", "data_port", "units"}
    if extra:
        raise ConfigError(f"unknown NatNet setting(s) {', '.join(sorted(extra))} in {url!r}")
    out: dict[str, Any] = {
        "server": parts.hostname,
        "local": query["local"][-1],
        "command_port": port or COMMAND_PORT,
    }
    if "multicast" in query:
        out["multicast"] = query["multicast"][-1] or MULTICAST
    if "data_port" in query:
        try:
            out["data_port"] = int(query["data_port"][-1])
        except ValueError as exc:
            raise ConfigError(f"data_port must be a port number in {url!r}") from exc
    if "units" in query:
        out["units"] = query["units"][-1]
    return out


class _Client(NatNetClient):  # type: ignore[misc]  # natnet has no type hints
    """The natnet client, each packet checked and parsed apart so that one that does not
    parse is reported instead of ending the receiving thread (natnet would print and die)."""

    def __init__(self, on_malformed: Any, **kw: Any) -> None:
        super().__init__(**kw)
        self.on_malformed = on_malformed

    def _NatNetClient__process_message(self, buffer: Any) -> None:
        data = buffer.data
        if len(data) < 4 or struct.unpack_from("<H", data, 2)[0] != len(data) - 4:
            self.on_malformed(f"a packet of {len(data)} bytes whose header gives another size")
            return
        try:
            super()._NatNetClient__process_message(buffer)
        except Exception as exc:  # natnet raises struct.error, ValueError, its own ...
            self.on_malformed(f"{type(exc).__name__}: {exc}")


class NatNetSource:
    """Frames from Motive at ``server`` (see the module docstring). ``local``: this machine's
    address on Motive's network. ``multicast``: the data group (None: unicast). ``units``:
    those of Motive's stream, ``m``, ``cm`` or ``mm``. ``silence_s``: seconds without a frame
    after which Motive is taken as gone, in (0, 600]. ``timeout``: seconds to wait for Motive's
    answer to a connect, in (0, 600]."""

    def __init__(
        self,
        server: str,
        local: str,
        *,
        command_port: int = COMMAND_PORT,
        data_port: int = DATA_PORT,
        multicast: str | None = None,
        units: str = "m",
        timeout: float = 2.0,
        silence_s: float = 2.0,
        backoff: Backoff | None = None,
        queue_size: int = 256,
    ) -> None:
        if units not in UNITS:
            raise ConfigError(f"NatNet units must be one of {', '.join(UNITS)}, got {units!r}")
        if not (0 < timeout <= 600 and 0 < silence_s <= 600):
            raise ConfigError("the NatNet timeout and silence must be in (0, 600] s")
        if not 1 <= queue_size <= 65536:
            raise ConfigError(f"the frame queue must hold 1 to 65536 frames, got {queue_size}")
        self.server, self.local = server, local
        self.command_port, self.data_port, self.multicast = command_port, data_port, multicast
        self.url = f"natnet://{server}:{command_port}"
        self.scale = UNITS[units]
        self.timeout, self.silence_s = timeout, silence_s
        self.backoff = backoff or Backoff()
        self.rate: float | None = None  # NatNet does not say it
        self.natnet_version: str | None = None
        self.application: str | None = None
        self.counters: dict[str, int] = Counter(
            packets=0, frames=0, malformed=0, dropped=0, reconnects=0, labeled_by_source=0
        )
        self._pending: deque[SourceFrame] = deque(maxlen=queue_size)
        self._wake = asyncio.Event()
        self._closing = asyncio.Event()
        self._client: _Client | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._last_frame = 0.0

    @classmethod
    def from_url(cls, url: str, **settings: Any) -> NatNetSource:
        return cls(**parse_natnet_url(url), **settings)

    @property
    def connected(self) -> bool:
        recent = time.monotonic() - self._last_frame < self.silence_s
        return self._client is not None and recent

    # ---------------------------------------------------------------- connecting ----------
    async def start(self) -> None:
        """Connect (NAT_CONNECT), check the version, ask for the models, start receiving."""
        self._loop = asyncio.get_running_loop()
        client = _Client(
            self._malformed_from_thread,
            server_ip_address=self.server,
            local_ip_address=self.local,
            multicast_address=self.multicast or MULTICAST,
            command_port=self.command_port,
            data_port=self.data_port,
            use_multicast=self.multicast is not None,
        )
        where = f"Motive at {self.server}:{self.command_port}"
        try:
            await asyncio.to_thread(client.connect, self.timeout)
        except TimeoutError as exc:
            raise SourceUnreachable(
                f"cannot connect to {where}: no answer in {self.timeout:g} s (is Motive "
                "streaming, to this address, in the same unicast/multicast mode?)"
            ) from exc
        except Exception as exc:  # NatNetNetworkError, OSError: a socket that cannot bind
            raise SourceUnreachable(f"cannot connect to {where}: {exc}") from exc
        info = client.server_info
        theirs = info.nat_net_protocol_version
        low, high = Version(*VERSIONS[0]), Version(*VERSIONS[1])
        if not (theirs >= low and theirs < high):
            await asyncio.to_thread(client.shutdown)
            raise SourceVersionError(
                f"{where} speaks NatNet {theirs.truncate(2)}; mocaplabel's NatNet adapter "
                f"speaks {VERSIONS[0][0]}.{VERSIONS[0][1]} to {VERSIONS[1][0] - 1}.x"
            )
        self.natnet_version = str(theirs.truncate(2))
        self.application = str(info.application_name)
        client.on_data_frame_received_event.handlers.append(self._frame_from_thread)
        client.run_async()
        client.request_modeldef()
        self._client = client
        self._last_frame = time.monotonic()
        log.info("%s: %s, NatNet %s", where, self.application, self.natnet_version)

    async def _stop_client(self) -> None:
        client, self._client = self._client, None
        if client is not None:
            await asyncio.to_thread(client.shutdown)

    # ------------------------------------------------------------------ receiving --------
    def _frame_from_thread(self, frame: Any) -> None:
        if self._loop is not None and not self._loop.is_closed():
            with contextlib.suppress(RuntimeError):  # the loop closed meanwhile
                self._loop.call_soon_threadsafe(self._on_frame, frame)

    def _malformed_from_thread(self, why: str) -> None:
        if self._loop is not None and not self._loop.is_closed():
            with contextlib.suppress(RuntimeError):
                self._loop.call_soon_threadsafe(self._malformed, why)

    def _on_frame(self, frame: Any) -> None:
        self.counters["packets"] += 1
        markers = frame.labeled_markers or ()
        if markers:
            keep = [m for m in markers if not (m.param or 0) & _OCCLUDED]
            xyz = np.array([m.pos for m in keep], dtype=np.float64).reshape(-1, 3)
            ids = np.array([m.id_num for m in keep], dtype=np.uint32).view(np.int32)
            self.counters["labeled_by_source"] += sum(1 for m in keep if m.model_id != 0)
        else:
            xyz = np.array(frame.unlabeled_marker_pos or (), dtype=np.float64).reshape(-1, 3)
            ids = None
        finite = np.isfinite(xyz).all(axis=1)
        if not finite.all():
            xyz = xyz[finite]
            ids = None if ids is None else ids[finite]
        points = (xyz * self.scale).astype(np.float32)
        stamp = frame.suffix.timestamp
        out = SourceFrame(
            points,
            ids,
            int(frame.prefix.frame_number),
            round(float(stamp) * 1e6) if stamp is not None and stamp >= 0 else -1,
        )
        if len(self._pending) == self._pending.maxlen:
            self.counters["dropped"] += 1
        self._pending.append(out)
        self.counters["frames"] += 1
        self._last_frame = time.monotonic()
        self._wake.set()

    def _malformed(self, why: str) -> None:
        self.counters["malformed"] += 1
        n = self.counters["malformed"]
        if n <= 5 or n % 100 == 0:
            log.warning("%s: malformed packet #%d skipped: %s", self.url, n, why)

    # ---------------------------------------------------------------- the frames ----------
    async def frames(self) -> Any:
        """The frames, oldest first, until the source ends or :meth:`close`."""
        if self._client is None:
            await self.start()
        while True:
            if self._pending:
                yield self._pending.popleft()
                continue
            if self._closing.is_set():
                return
            if time.monotonic() - self._last_frame >= self.silence_s:
                if not await self._reconnect():
                    return
                continue
            self._wake.clear()
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(self._wake.wait(), self.silence_s / 4)

    async def _reconnect(self) -> bool:
        await self._stop_client()
        t0, failed = time.monotonic(), False
        for delay in self.backoff.delays():
            if self._closing.is_set():
                return False
            try:
                await self.start()
            except SourceVersionError:
                raise
            except SourceError as exc:
                if not failed:
                    log.warning("%s went away: reconnecting (%s)", self.url, exc)
                failed = True
                window = self.backoff.give_up_s
                if window is not None and time.monotonic() - t0 + delay > window:
                    log.warning("%s not back after %g s: the source ends", self.url, window)
                    return False
                with contextlib.suppress(TimeoutError):
                    await asyncio.wait_for(self._closing.wait(), delay)
                continue
            if failed:
                self.counters["reconnects"] += 1
            return True
        return False  # pragma: no cover - delays() never ends

    async def close(self) -> None:
        """Stop receiving (idempotent); :meth:`frames` ends."""
        self._closing.set()
        self._wake.set()
        await self._stop_client()
