"""A session whose frames the server pulls from a capture system (``open`` with ``source``).

:class:`SourcePull` runs beside the session once it is open: it connects to the source
(:mod:`mocaplabel.sources`), retrying with :data:`SERVER_BACKOFF` for as long as the session
is open (the server never gives up on a source: a capture system that restarts is taken up
again by itself), and submits every frame it yields to the session as a ``Frame`` with the
source's frame number and time stamp, as the WebSocket ingest does (a lossless session waits
for room). A source that stops sending is logged (and its return), and said in the session's
stats: ``source_connected``, ``source_stalled``, ``source_idle_s``, ``source_frames``,
``source_malformed``, ``source_dropped``, ``source_reconnects``, ``source_refused`` (frames
that were no valid frame, e.g. too many points) and ``source_failed`` (1: the source speaks
no version the adapter does, logged; the session gets no frames from it).
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import time

from mocaplabel.errors import ProtocolError, SourceError, SourceVersionError
from mocaplabel.protocol.messages import Frame
from mocaplabel.server.session import Session, SessionClosed, now_us
from mocaplabel.sources import Backoff, Source

log = logging.getLogger("mocaplabel.server.pull")

#: How the server (re)connects to a session's source: from 0.1 s up to every 5 s, forever.
SERVER_BACKOFF = Backoff(first_s=0.1, factor=2.0, max_s=5.0, give_up_s=None)
#: No frame from a connected source for this long (s): the session's source is stalled.
STALL_SECONDS = 2.0


class SourcePull:
    """Pulls ``session``'s frames from ``source`` (see the module docstring); :meth:`start`
    once the session is open, :meth:`stop` when it closes."""

    def __init__(self, session: Session, source: Source, *, stall_s: float = STALL_SECONDS):
        self.session = session
        self.source = source
        self.stall_s = stall_s
        self.refused = 0
        self.failed = False
        self._seq = 0
        self._last_frame = time.monotonic()
        self._stalled = False
        self._task: asyncio.Task[None] | None = None

    def start(self) -> None:
        self._task = asyncio.get_running_loop().create_task(
            self._run(), name=f"mocaplabel-pull-{self.session.name}"
        )

    async def stop(self) -> None:
        """Stop pulling and disconnect from the source (idempotent)."""
        if self._task is not None:
            self._task.cancel()
            await asyncio.gather(self._task, return_exceptions=True)
        await self.source.close()

    def stats(self) -> dict[str, int | float]:
        c = self.source.counters
        idle = time.monotonic() - self._last_frame
        return {
            "source_connected": int(self.source.connected),
            "source_stalled": int(self._stalled),
            "source_idle_s": idle,
            "source_frames": c.get("frames", 0),
            "source_malformed": c.get("malformed", 0),
            "source_dropped": c.get("dropped", 0),
            "source_reconnects": c.get("reconnects", 0),
            "source_refused": self.refused,
            "source_failed": int(self.failed),
        }

    async def _run(self) -> None:
        name = self.session.name
        watch = asyncio.get_running_loop().create_task(self._watch())
        try:
            while self.session.accepting:
                if not await self._connect():
                    return
                await self._forward()
                if self.session.accepting:  # the source ended (its own window): start again
                    log.warning("session %s: %s ended; connecting again", name, self.source.url)
        except SessionClosed:
            pass
        finally:
            watch.cancel()
            await asyncio.gather(watch, return_exceptions=True)

    async def _connect(self) -> bool:
        """Connect to the source, retrying while the session is open; False if it cannot be."""
        name, url = self.session.name, self.source.url
        for attempt, delay in enumerate(SERVER_BACKOFF.delays()):
            try:
                await self.source.start()
                log.info("session %s: frames from %s (%s Hz)", name, url, self.source.rate)
                return True
            except SourceVersionError as exc:
                self.failed = True
                log.error("session %s: no frames from its source: %s", name, exc)
                return False
            except SourceError as exc:
                (log.warning if attempt == 0 else log.debug)("session %s: %s; retrying", name, exc)
            await asyncio.sleep(delay)
            if not self.session.accepting:
                return False
        return False  # pragma: no cover - delays() never ends

    async def _forward(self) -> None:
        session = self.session
        async for got in self.source.frames():
            if not session.accepting:
                return
            try:
                frame = Frame(
                    session.name,
                    self._seq,
                    got.points,
                    source_frame=got.source_frame,
                    source_time_us=got.source_time_us,
                )
            except ProtocolError as exc:
                self.refused += 1
                if self.refused <= 5 or self.refused % 100 == 0:
                    log.warning("session %s: source frame refused: %s", session.name, exc)
                continue
            self._seq = (self._seq + 1) % 2**32
            await session.submit_wait(frame, now_us())
            self._last_frame = time.monotonic()

    async def _watch(self) -> None:
        """Log when the source stops sending while connected, and when it sends again."""
        name, url = self.session.name, self.source.url
        while True:
            await asyncio.sleep(self.stall_s / 4)
            idle = time.monotonic() - self._last_frame
            if not self._stalled and idle >= self.stall_s:
                self._stalled = True
                log.warning("session %s: no frame from %s for %.1f s", name, url, idle)
            elif self._stalled and idle < self.stall_s:
                self._stalled = False
                log.warning("session %s: frames from %s again", name, url)


async def close_all(pulls: dict[Session, SourcePull]) -> None:
    """Stop every pull (the server stops)."""
    for pull in list(pulls.values()):
        with contextlib.suppress(Exception):
            await pull.stop()
    pulls.clear()
