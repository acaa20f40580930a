"""Recording a session's ingest to a stream file (``docs/stream-format.md``).

An :class:`IngestRecorder` writes the session's ``open`` message and then every frame the
session accepted, each with the server's receive time (and without its session ``token``).
``mocaplabel replay FILE.stream`` sends exactly those frames again, so a lossless session
replayed from its recording labels exactly as the original did. Recording never disturbs the
session: a write error (disk full, size limit) is logged once and recording stops, the session
goes on; the file keeps the ``open`` and every frame the disk took whole
(:class:`~mocaplabel.io.stream.StreamWriter`), at its name, and the log line says how many.

Each record is handed to the operating system as it is written, so a server that is killed
(SIGKILL, the out-of-memory killer) loses none of the frames it accepted: its recordings stay
behind as hidden ``.partial`` files, and :func:`recover_unfinished` (run by the server when it
starts) makes each one a finished stream file at the name it was to have.

The server calls, for a session with recording on::

    rec = IngestRecorder.open(ingest_path(record_dir, name, now_us), open_msg, receive_us)
    rec.frame(frame, receive_us)   # for each frame the session accepted (also while it opens)
    rec.close()                    # when the session closes (or the server stops)
    rec.discard()                  # instead, when the session could not open
    recover_unfinished(record_dir) # at start: finish what a killed server left
"""

from __future__ import annotations

import dataclasses
import datetime as _dt
import logging
import os
import re
from collections.abc import Container
from pathlib import Path

from mocaplabel.errors import FileFormatError, InputError
from mocaplabel.io.recover import Recovery, find_partials, recover_stream
from mocaplabel.io.stream import DEFAULT_MAX_BYTES, StreamWriter, is_locked
from mocaplabel.protocol.messages import Frame, Open

log = logging.getLogger("mocaplabel.server.recorder")

#: Records an ingest recording buffers before it hands them to the operating system: 1, each
#: frame as it is accepted (about 20 µs a frame), so a killed server loses none.
FLUSH_EVERY = 1


def ingest_path(
    record_dir: str | os.PathLike[str],
    session: str,
    time_us: int,
    taken: Container[Path] = (),
) -> Path:
    """Where a session's ingest recording goes: ``<record_dir>/<session>-<UTC time>.stream``
    (characters unsafe in file names replaced by ``_``; ``time_us`` µs since the Unix epoch).
    A name already on disk or in ``taken`` (the paths this server has given out: a recording
    is at its name only once it is closed) gets ``-2``, ``-3``... so that a session opened
    again within the same second never replaces the recording of the one before."""
    stamp = _dt.datetime.fromtimestamp(time_us / 1e6, tz=_dt.UTC).strftime("%Y%m%dT%H%M%S")
    safe = re.sub(r"[^A-Za-z0-9._-]", "_", session)[:64] or "session"
    folder = Path(record_dir)
    path = folder / f"{safe}-{stamp}.stream"
    n = 1
    while path in taken or path.exists():
        n += 1
        path = folder / f"{safe}-{stamp}-{n}.stream"
    return path


class IngestRecorder:
    """Writes one session's ingest to a stream file (see the module docstring).

    :attr:`frames` counts frames written (after a failed write: those the file kept),
    :attr:`failed` says whether recording stopped on an error. The file appears at
    :attr:`path` when :meth:`close` is called (until then it is a hidden ``.partial`` file
    beside it), or when a write fails (with what it kept).
    """

    def __init__(self, writer: StreamWriter, session: str) -> None:
        self._writer: StreamWriter | None = writer
        self.session = session
        self.path = writer.path
        self.frames = 0
        self.failed = False

    @classmethod
    def open(
        cls,
        path: str | os.PathLike[str],
        open_msg: Open,
        receive_us: int = -1,
        *,
        max_bytes: int = DEFAULT_MAX_BYTES,
    ) -> IngestRecorder:
        """Start recording session ``open_msg.session`` to ``path``. Raises
        :class:`FileFormatError` when the file cannot be created (the caller decides whether
        that refuses the session or only logs)."""
        if not isinstance(open_msg, Open):
            raise InputError(f"an ingest recording starts with an Open, got {open_msg!r}")
        writer = StreamWriter(path, max_bytes=max_bytes, flush_every=FLUSH_EVERY)
        writer.write(open_msg, receive_us)
        log.info("session %s: recording ingest to %s", open_msg.session, writer.path)
        return cls(writer, open_msg.session)

    def frame(self, msg: Frame, receive_us: int) -> None:
        """Record one accepted frame (never raises: errors stop the recording, logged once)."""
        writer = self._writer
        if writer is None:
            return
        if msg.session != self.session:
            log.warning("recorder of %s given a frame of %s: ignored", self.session, msg.session)
            return
        if msg.token is not None:  # a secret, and useless once the session is gone: not kept
            msg = dataclasses.replace(msg, token=None)
        try:
            if writer.write(msg, receive_us):
                self.frames += 1
            elif writer.refused == 1:
                log.warning(
                    "session %s: ingest recording full (%d bytes): frames after %d not recorded",
                    self.session,
                    writer.max_bytes,
                    self.frames,
                )
        except (FileFormatError, InputError) as exc:
            self._stopped(writer, exc)

    def _stopped(self, writer: StreamWriter, exc: Exception) -> None:
        """A write failed: the writer kept what the disk took (its ``open`` and first frames)."""
        self.failed = True
        self._writer = None
        self.frames = max(writer.records - 1, 0)
        kept = (
            f"{self.path} keeps its open and first {self.frames} frames"
            if writer.records
            else "nothing was kept"
        )
        log.error("session %s: ingest recording stopped (%s); %s", self.session, exc, kept)

    def discard(self) -> None:
        """Delete what was written (the session never opened). Never raises."""
        writer, self._writer = self._writer, None
        if writer is None:
            return
        try:
            writer.abort()
        except OSError as exc:  # the temporary file could not be removed
            log.error("session %s: ingest recording not removed: %s", self.session, exc)
        else:
            log.info("session %s: ingest recording discarded (it did not open)", self.session)

    def close(self) -> None:
        """Finish the file (rename it into place). Idempotent; never raises."""
        writer, self._writer = self._writer, None
        if writer is None:
            return
        try:
            writer.close()
            log.info(
                "session %s: ingest recording %s closed (%d frames)",
                self.session,
                self.path,
                self.frames,
            )
        except FileFormatError as exc:
            self._stopped(writer, exc)


def recover_unfinished(record_dir: str | os.PathLike[str]) -> list[Recovery]:
    """Finish the recordings a server that was killed left in ``record_dir`` (hidden
    ``.NAME.XXXXXXXX.partial`` files): each becomes a valid stream file at the name it was to
    have, cut after its last whole record (another name beside it when that one is taken: an
    existing file is never replaced). One log line per file names it and says how many frames
    it holds, or why it could not be recovered (it is then left as it is). Files still being
    written (another server recording into the same folder) are left alone. Never raises."""
    done: list[Recovery] = []
    for partial in find_partials(record_dir):
        if is_locked(partial):
            log.info("%s: being written by another running process: left alone", partial)
            continue
        try:
            recovery = recover_stream(partial, exists="rename")
        except FileFormatError as exc:
            log.error("%s: a recording left unfinished could not be recovered: %s", partial, exc)
            continue
        log.warning("a recording was left unfinished (its server stopped without closing it): %s",
                    recovery.format())  # fmt: skip
        done.append(recovery)
    return done
