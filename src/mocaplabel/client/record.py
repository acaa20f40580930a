"""Record a session's labeled output: a C3D file (residual convention) or a stream file.

Every labeled frame received goes to a stream file as it arrives: the session's ``opened``
message and ``description`` (its subjects, markers and rate), then every ``labeled_frame`` with
its arrival time here. With ``-o FILE.stream`` that file is the output. With ``-o FILE.c3d`` it
is a spool beside it (``FILE.c3d.stream``) while the C3D is built
(:mod:`mocaplabel.client.labeled_c3d`: one channel per labeled marker, at most
``max_unlabeled`` reusable ``*N`` channels for unlabeled points, one C3D frame per labeled frame
received, at the session's rate, positions in the session's units, memory bounded whatever the
length); the spool is removed once the C3D is written and kept if it cannot be.

A take that the session's failure or a lost connection cuts short is written all the same, up
to the last frame received: :attr:`RecordSummary.interrupted` then says why it stopped
(``mocaplabel record`` exits with status 1). A stream file the disk refuses (full, a file size
limit) also cuts the take short: the file keeps every frame the disk took whole
(:class:`~mocaplabel.io.stream.StreamWriter`), the C3D is still built from every frame
received when it can be, and :attr:`RecordSummary.unwritten` counts the frames received but in
neither. Ctrl-C, ``--frames``, ``--duration`` and the session closing end a take normally.

Each frame is handed to the operating system as it arrives, so a recorder that is killed
(SIGKILL, a power cut) loses none: it leaves its stream file as a hidden ``.partial`` file, which
``mocaplabel recover`` (:mod:`mocaplabel.client.recover`) finishes, and writes the C3D of.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import os
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from mocaplabel.errors import (
    ClientError,
    ConfigError,
    ConnectionLost,
    FileFormatError,
    InputError,
    MocapLabelError,
    ServerError,
)
from mocaplabel.io.stream import StreamWriter
from mocaplabel.protocol.limits import ErrorCode
from mocaplabel.protocol.messages import Description, Opened

from .labeled_c3d import DEFAULT_MAX_UNLABELED, LabeledC3DBuilder, check_max_unlabeled
from .results import LabeledResult
from .session import AsyncClient

log = logging.getLogger("mocaplabel.client.record")

#: Records the stream file buffers before it hands them to the operating system: 1, each
#: labeled frame as it arrives (about 20 µs a frame), so a recorder that is killed loses none
#: (``mocaplabel recover`` finishes the file it leaves).
FLUSH_EVERY = 1
#: Seconds between two questions whether a session armed for has opened (its frames wait in the
#: subscription meanwhile, so none is lost however long it takes). Each question is refused
#: (``UNKNOWN_SESSION``) until it opens, and a server closes a connection that floods refused
#: requests (20 a second by default), so they are few.
ARMED_POLL_S = 1.0


@dataclass(frozen=True)
class RecordSummary:
    """What :func:`record_session` wrote: ``frames`` labeled frames of ``session`` to ``path``,
    with ``markers`` labeled channels and ``unlabeled_channels`` ``*N`` channels (C3D; and
    ``unlabeled_dropped`` unlabeled points that found no channel), in ``seconds``. ``ended``
    says how the take ended; ``interrupted`` is why it was cut short (the session failed, the
    connection was lost, the file could not be written), empty when it ended normally.
    ``unwritten``: labeled frames received that the file could not take (``frames`` counts
    only those written)."""

    session: str
    path: str
    frames: int
    markers: int
    unlabeled_channels: int
    seconds: float
    ended: str
    unlabeled_dropped: int = 0
    interrupted: str = ""
    unwritten: int = 0
    #: C3D: the number of its first frame, and its frames with no labeled frame (skipped, lost)
    first_frame: int = -1
    gaps: int = 0

    def format(self) -> str:
        extra = f" + {self.unlabeled_channels} unlabeled" if self.unlabeled_channels else ""
        dropped = (
            f"; {self.unlabeled_dropped} unlabeled points beyond --max-unlabeled not written"
            if self.unlabeled_dropped
            else ""
        )
        unwritten = (
            f"; {self.unwritten} labeled frames received could not be written"
            if self.unwritten
            else ""
        )
        timeline = (
            f"; C3D frames {self.first_frame}-{self.first_frame + self.frames + self.gaps - 1} "
            f"({self.gaps} skipped or lost frames as gaps)"
            if self.first_frame >= 0
            else ""
        )
        return (
            f"recorded {self.frames} labeled frames of session {self.session!r} to {self.path} "
            f"({self.markers} markers{extra}) in {self.seconds:.1f} s; {self.ended}{dropped}"
            f"{unwritten}{timeline}"
        )


def output_kind(path: str | os.PathLike[str]) -> str:
    """``"c3d"`` or ``"stream"`` from the output's suffix (ConfigError otherwise)."""
    suffix = Path(path).suffix.lower()
    if suffix in (".c3d", ".stream"):
        return suffix[1:]
    raise ConfigError(f"-o must end in .c3d or .stream, got {str(path)!r}")


def spool_path(output: str | os.PathLike[str]) -> Path:
    """The stream file a C3D take is spooled to while it is recorded: ``OUTPUT.stream``."""
    p = Path(output)
    return p.with_name(p.name + ".stream")


async def record_session(
    url: str,
    session: str,
    output: str | os.PathLike[str],
    *,
    frames: int | None = None,
    duration: float | None = None,
    stop: asyncio.Event | None = None,
    progress: Callable[[int], None] | None = None,
    max_unlabeled: int = DEFAULT_MAX_UNLABELED,
    token: str | None = None,
    wait: bool = False,
    waiting: Callable[[str], None] | None = None,
) -> RecordSummary:
    """Subscribe to ``session`` on the server at ``url`` and write its labeled frames to
    ``output`` (``.c3d`` or ``.stream``) until ``frames`` were received, ``duration`` seconds
    passed, the session closed, ``stop`` was set, or the take was cut short (the session
    failed or the connection was lost: what was received is written and
    :attr:`RecordSummary.interrupted` says why). ``max_unlabeled``: unlabeled channels of a C3D
    (:data:`~mocaplabel.client.labeled_c3d.DEFAULT_MAX_UNLABELED`). ``token``: the server's
    token (default ``$MOCAPLABEL_TOKEN``); subscribing needs no session token.

    With ``wait`` the recording may be armed before the session exists: it subscribes at once
    (waiting for the session, protocol revision 4), so the session's first frame is recorded
    however soon after its ``open`` it comes; ``waiting`` is called once while it waits.
    Without it a session that does not exist is a :class:`ServerError` (``UNKNOWN_SESSION``).
    The C3D keeps the timeline: each frame at its source frame number (the first received is
    the file's first frame), frames the server skipped or never got as gaps, at the session's
    rate.

    Raises (nothing written) when the session cannot be subscribed to, and when a C3D take
    has no frame. An error while writing the C3D keeps the frames received in the stream file
    (its name is in the message)."""
    kind = output_kind(output)
    if frames is not None and frames < 1:
        raise ConfigError(f"--frames must be at least 1, got {frames}")
    if duration is not None and not duration > 0:
        raise ConfigError(f"--duration must be a positive number of seconds, got {duration}")
    max_unlabeled = check_max_unlabeled(max_unlabeled)
    stop = stop or asyncio.Event()
    count = 0
    ended = "stopped"
    interrupted = ""
    stream_path = Path(output) if kind == "stream" else spool_path(output)
    async with await AsyncClient.connect(url, token=token) as client:
        sub = await client.subscribe(session, wait=wait)
        armed = (waiting or _quiet) if wait else None
        desc = await _when_open(client, session, stop, None, armed)
        if desc is None:
            raise InputError(f"session {session!r} was not opened: nothing recorded")
        t0 = time.perf_counter()  # --duration counts from the session's opening, not the wait
        deadline = None if duration is None else t0 + duration
        writer = StreamWriter(stream_path, flush_every=FLUSH_EVERY)
        builder = None
        try:
            writer.write(Opened(session, desc.subjects))
            writer.write(desc)
            if kind == "c3d":
                builder = LabeledC3DBuilder(output, desc.rate, max_unlabeled=max_unlabeled)
            while not stop.is_set():
                if frames is not None and count >= frames:
                    ended = f"{frames} frames"
                    break
                poll = 0.25
                if deadline is not None:
                    left = deadline - time.perf_counter()
                    if left <= 0:
                        ended = f"{duration:g} s"
                        break
                    poll = min(poll, left)
                try:
                    result = await asyncio.wait_for(sub.__anext__(), poll)
                    # named by the description (a frame may have come before it, armed)
                    result = LabeledResult.from_message(
                        result.message, desc.subjects, result.arrival_time_us
                    )
                except TimeoutError:
                    continue
                except StopAsyncIteration:
                    ended = f"session closed ({sub.closed_reason})"
                    break
                except (ServerError, ConnectionLost) as exc:
                    interrupted = str(exc)
                    ended = f"cut short: {interrupted}"
                    log.warning(
                        "session %s: recording cut short after %d frames: %s",
                        session,
                        count,
                        exc,
                    )
                    break
                try:
                    writer.write(result.message, result.arrival_time_us)
                except FileFormatError as exc:  # the file keeps the frames the disk took
                    interrupted = str(exc)
                    ended = f"cut short: {interrupted}"
                    log.error(
                        "session %s: recording cut short after %d frames: %s", session, count, exc
                    )
                    if builder is not None:  # the C3D still gets it: it was received
                        builder.add(result)
                    count += 1
                    break
                if builder is not None:
                    builder.add(result)
                count += 1
                if progress is not None:
                    progress(count)
        except BaseException:
            _keep(writer, count)
            if builder is not None:
                builder.discard()
            raise
    seconds = time.perf_counter() - t0
    if builder is None:
        try:
            writer.close()
        except FileFormatError as exc:  # the file keeps the frames the disk took
            interrupted = interrupted or str(exc)
            ended = f"cut short: {interrupted}"
        markers = sum(len(s.markers) for s in desc.subjects)
        kept = _frames_kept(writer)
        return RecordSummary(
            session,
            str(output),
            kept,
            markers,
            0,
            seconds,
            ended,
            interrupted=interrupted,
            unwritten=count - kept,
        )
    if count == 0:
        if writer.closed:  # it failed: what it kept holds no frame
            stream_path.unlink(missing_ok=True)
        writer.abort()
        builder.discard()
        why = f" ({interrupted})" if interrupted else ""
        raise InputError(f"no labeled frame was received{why}: nothing to write")
    try:
        written = builder.finish()
    except BaseException as exc:
        _keep(writer, count)
        if isinstance(exc, MocapLabelError):
            raise ClientError(
                f"{output}: the C3D was not written ({exc}); {_frames_kept(writer)} of the "
                f"{count} labeled frames received are kept in {stream_path}"
            ) from exc
        raise
    # The C3D holds the take (every frame received): the spool goes.
    if writer.closed:  # it failed and kept what the disk took
        stream_path.unlink(missing_ok=True)
    else:
        writer.abort()
    return RecordSummary(
        session,
        str(output),
        count,
        written.markers,
        written.unlabeled_channels,
        seconds,
        ended,
        unlabeled_dropped=written.unlabeled_dropped,
        interrupted=interrupted,
        first_frame=written.first_frame,
        gaps=written.gaps,
    )


def _quiet(session: str) -> None:
    """Say nothing while waiting for a session."""


async def _when_open(
    client: AsyncClient,
    session: str,
    stop: asyncio.Event,
    deadline: float | None,
    waiting: Callable[[str], None] | None,
) -> Description | None:
    """The session's description once it is open (a session still opening is waited for by
    the server); ``None`` when ``stop`` is set or the deadline passes first. Without
    ``waiting`` (not armed) a session that does not exist is the server's error."""
    told = False
    while True:
        try:
            return await client.describe(session)
        except ServerError as exc:
            if exc.code != ErrorCode.UNKNOWN_SESSION or waiting is None:
                raise
        if not told:
            told = True
            log.info("session %s is not open yet: waiting for it", session)
            if waiting is not None:
                waiting(session)
        if stop.is_set() or (deadline is not None and time.perf_counter() >= deadline):
            return None
        with contextlib.suppress(TimeoutError):
            await asyncio.wait_for(stop.wait(), ARMED_POLL_S)


def _frames_kept(writer: StreamWriter) -> int:
    """Labeled frames in the stream file (its records after ``opened`` and ``description``)."""
    return max(writer.records - 2, 0)


def _keep(writer: StreamWriter, count: int) -> None:
    """Keep what the stream writer holds (an error happened): close it into place, quietly."""
    if writer.closed:
        return
    try:
        writer.close()
    except MocapLabelError as exc:
        log.error("%s: the %d frames received could not be kept: %s", writer.path, count, exc)
    else:
        log.warning(
            "%s: %d of the %d labeled frames received are kept there",
            writer.path,
            _frames_kept(writer),
            count,
        )
