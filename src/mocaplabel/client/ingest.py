"""Forward a capture system's frames into a session open on a running server (``ingest``).

:func:`run_ingest` connects to the server (WebSocket; frames over UDP when asked), checks
that the session is open (it was opened by any client, from a first frame or models), starts
the source (:mod:`mocaplabel.sources`) and sends every frame it yields as a ``Frame``: the
points, the source's frame number as ``source_frame`` and its time stamp as
``source_time_us``; with ``source_ids`` the source's own point ids as ``track_ids`` (only in
frames where they are usable: non-negative and unique). It returns when the source ends
(its capture system gone for longer than its reconnect window) or ``stop`` is set; an
unreachable server or source, a session not open, a lost connection, or a session closed
meanwhile raise (the session is asked after every :data:`STALL_SECONDS`, so that frames
over UDP, which get no answer, do not go on into nothing).
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import time
from collections.abc import Callable
from dataclasses import dataclass, field

from mocaplabel.errors import (
    AccessDenied,
    ClientError,
    ConnectionLost,
    InputError,
    ProtocolError,
    ServerError,
)
from mocaplabel.protocol.limits import ErrorCode
from mocaplabel.sources import Source, usable_ids

from .session import AsyncClient, Transport

log = logging.getLogger("mocaplabel.client.ingest")

#: No frame from a started source for this long (s) is logged as a stall (and its end).
STALL_SECONDS = 2.0
#: Errors about frames that end an ingest (every next frame would get them too); others are
#: counted in ``refused`` and the next frame goes.
_FATAL = (ErrorCode.UNKNOWN_SESSION, ErrorCode.NOT_ALLOWED, ErrorCode.FORBIDDEN)


@dataclass(frozen=True)
class IngestReport:
    """What an ingest did: frames sent, frames refused (``refused``: invalid, e.g. too many
    points or too large for UDP, or refused by the server), the source's counters (``packets``,
    ``frames``, ``malformed``, ``dropped``, ``reconnects`` ...), and ``stopped`` when ``stop``
    ended it rather than the source."""

    source: str
    session: str
    frames_sent: int
    refused: int
    counters: dict[str, int] = field(default_factory=dict)
    stopped: bool = False
    wall_seconds: float = 0.0

    def format(self) -> str:
        c = self.counters
        how = "stopped" if self.stopped else "the source ended"
        return (
            f"ingest {self.source} -> {self.session!r}: {how} after {self.wall_seconds:.1f} s; "
            f"{self.frames_sent} frames sent, {self.refused} refused; source: "
            f"{c.get('frames', 0)} frames, {c.get('malformed', 0)} malformed packets, "
            f"{c.get('dropped', 0)} dropped, {c.get('reconnects', 0)} reconnects"
        )


async def run_ingest(
    source: Source,
    url: str,
    session: str,
    *,
    udp: str | tuple[str, int] | None = None,
    token: str | None = None,
    session_token: str | None = None,
    source_ids: bool = False,
    stop: asyncio.Event | None = None,
    on_start: Callable[[Source], None] | None = None,
) -> IngestReport:
    """Forward ``source``'s frames to ``session`` on the server at ``url`` (see the module
    docstring). ``udp``: send the frames to the server's UDP ingest there. ``token``: the
    server's token (default ``$MOCAPLABEL_TOKEN``); ``session_token``: the session's own token,
    which a server with a token wants with frames from a connection that did not open it.
    ``on_start`` is called once the source is started (its rate known)."""
    stop = stop or asyncio.Event()
    transport: Transport = "udp" if udp is not None else "ws"
    sent = refused = 0
    t0 = time.perf_counter()
    async with await AsyncClient.connect(url, udp=udp, transport=transport, token=token) as client:
        try:
            if session_token is not None:
                desc = await client.attach(session, session_token)
            else:
                desc = await client.describe(session)
        except ServerError as exc:
            if exc.code != ErrorCode.UNKNOWN_SESSION:
                raise
            raise ClientError(
                f"session {session!r} is not open on {url}: open it first (from a first frame "
                "or models, e.g. 'mocaplabel replay FILE --keep-open'), then start ingest"
            ) from exc
        await source.start()
        if source.rate is not None and abs(source.rate - desc.rate) > 1e-6 * desc.rate:
            log.warning(
                "%s sends %g Hz but session %r was opened at %g Hz",
                source.url,
                source.rate,
                session,
                desc.rate,
            )
        if on_start is not None:
            on_start(source)
        watch = asyncio.create_task(_watch(source, stop, client, session))

        def refuse(exc: Exception, what: str) -> None:
            nonlocal refused
            if isinstance(exc, AccessDenied) or (
                isinstance(exc, ServerError) and exc.code in _FATAL
            ):
                raise exc
            refused += 1
            if refused <= 5 or refused % 100 == 0:
                log.warning("%s refused: %s", what, exc)

        try:
            async for frame in source.frames():
                ids = usable_ids(frame) if source_ids else None
                while True:  # a server error raised here is about an earlier frame
                    try:
                        await client.send(
                            frame.points,
                            session=session,
                            source_frame=frame.source_frame,
                            source_time_us=frame.source_time_us,
                            track_ids=ids,
                        )
                        sent += 1
                    except ServerError as exc:
                        refuse(exc, "a frame")
                        continue
                    except (ProtocolError, InputError) as exc:  # this frame only
                        refuse(exc, f"frame {frame.source_frame}")
                    break
            if not stop.is_set() and not watch.done():  # answers to the last frames first
                await client.describe(session)
                for error in client.frame_errors():
                    refuse(error, "a frame")
        finally:
            if not watch.done():
                watch.cancel()
            gone = (await asyncio.gather(watch, return_exceptions=True))[0]
            await source.close()
        if isinstance(gone, ClientError):
            raise gone
    return IngestReport(
        source=source.url,
        session=session,
        frames_sent=sent,
        refused=refused,
        counters=dict(source.counters),
        stopped=stop.is_set(),
        wall_seconds=time.perf_counter() - t0,
    )


async def _watch(source: Source, stop: asyncio.Event, client: AsyncClient, session: str) -> None:
    """Close ``source`` once ``stop`` is set, or once the session or the server is gone
    (raising the :class:`ClientError` saying so); log when its frames stall and resume."""
    last, since, stalled = source.counters.get("frames", 0), time.monotonic(), False
    asked = time.monotonic()
    while not stop.is_set():
        with contextlib.suppress(TimeoutError):
            await asyncio.wait_for(stop.wait(), STALL_SECONDS / 4)
        now, frames = time.monotonic(), source.counters.get("frames", 0)
        if now - asked >= STALL_SECONDS:
            asked = now
            try:
                await client.describe(session)
            except (ServerError, ConnectionLost) as exc:
                await source.close()
                if isinstance(exc, ServerError) and exc.code == ErrorCode.UNKNOWN_SESSION:
                    raise ClientError(f"session {session!r} was closed: {exc.message}") from exc
                raise
        if frames != last:
            if stalled:
                log.warning("frames from %s again", source.url)
            last, since, stalled = frames, now, False
        elif not stalled and now - since >= STALL_SECONDS:
            log.warning("no frame from %s for %g s", source.url, STALL_SECONDS)
            stalled = True
    await source.close()
