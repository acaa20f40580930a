"""Stream files: protocol messages as they were received, with their receive times.

The format (``docs/stream-format.md``) is a 16-byte header, then records::

    header  = b"MLSTREAM" | u32 format version (1) | u32 protocol version (1)
    record  = u32 payload length L | i64 receive time (us) | L bytes | u32 CRC-32
    payload = one msgpack protocol message (mocaplabel.protocol.codec.encode)

All integers little-endian; the CRC-32 (zlib) covers the length, the time and the payload. A
session's *ingest* recording holds its ``open`` then every ``frame``; a *labeled* recording holds
``opened`` then ``labeled_frame`` messages. Any protocol message may appear.

:class:`StreamWriter` writes to a temporary file beside the target and renames it into place
on :meth:`~StreamWriter.close`, so an existing file is never left half-overwritten; if the
process dies the temporary file is a valid stream file with at most a truncated last record,
which :func:`iter_stream` can skip with ``allow_truncated=True``. Its size is bounded by
``max_bytes``. :func:`iter_stream` / :func:`read_stream` raise only
:class:`~mocaplabel.errors.FileFormatError` naming the file and what is wrong.

>>> with StreamWriter("take.stream") as w:                           # doctest: +SKIP
...     w.write(open_msg, receive_time_us)
>>> for rec in iter_stream("take.stream"):                           # doctest: +SKIP
...     print(rec.receive_time_us, type(rec.message).__name__)
"""

from __future__ import annotations

import logging
import os
import struct
import tempfile
import zlib
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from types import TracebackType
from typing import BinaryIO

from mocaplabel.errors import FileFormatError, InputError, ProtocolError
from mocaplabel.protocol import codec
from mocaplabel.protocol.limits import MAX_MESSAGE_BYTES, PROTOCOL_VERSION
from mocaplabel.protocol.messages import Message

log = logging.getLogger("mocaplabel.io.stream")

MAGIC = b"MLSTREAM"
#: Version of the stream file layout (header and record framing).
FORMAT_VERSION = 1
_HEADER = struct.Struct("<8sII")
_RECORD = struct.Struct("<Iq")
_CRC = struct.Struct("<I")
HEADER_BYTES = _HEADER.size
#: Bytes a record adds around its payload (length, time, CRC).
RECORD_OVERHEAD = _RECORD.size + _CRC.size
#: Default bound on a stream file's size: 4 GiB (about 3 hours of 10 people at 120 Hz).
DEFAULT_MAX_BYTES = 4 * 1024**3
_FILE_MODE = 0o666


@dataclass(frozen=True, eq=False)
class StreamRecord:
    """One record: ``message`` and when it was received (``receive_time_us``, microseconds
    since the Unix epoch, the server's clock; -1 = unknown). ``offset`` is its byte offset."""

    receive_time_us: int
    message: Message
    offset: int = -1


class StreamWriter:
    """Append protocol messages to a stream file at ``path``.

    The data goes to a temporary file in the same folder (``.NAME.XXXX.partial``), renamed to
    ``path`` by :meth:`close` (replacing any file there atomically); :meth:`abort` deletes it
    instead. Used as a context manager it closes on success and aborts on an exception.
    ``max_bytes`` bounds the file: :meth:`write` refuses (returns False, counts
    :attr:`refused`) a record that would exceed it. ``flush_every`` records are buffered at most
    before a flush to the operating system.
    """

    def __init__(
        self,
        path: str | os.PathLike[str],
        *,
        max_bytes: int = DEFAULT_MAX_BYTES,
        flush_every: int = 64,
    ) -> None:
        if max_bytes < HEADER_BYTES:
            raise InputError(f"max_bytes must be at least {HEADER_BYTES}, got {max_bytes}")
        if flush_every < 1:
            raise InputError(f"flush_every must be at least 1, got {flush_every}")
        self.path = Path(path)
        self.max_bytes = int(max_bytes)
        self.records = 0
        self.refused = 0
        self.bytes_written = 0
        self._flush_every = int(flush_every)
        self._since_flush = 0
        try:
            fd, name = tempfile.mkstemp(
                dir=self.path.parent or Path("."), prefix=f".{self.path.name}.", suffix=".partial"
            )
        except OSError as exc:
            raise FileFormatError(self.path, f"cannot write file: {exc.strerror or exc}") from exc
        self.temp_path = Path(name)
        self._fh: BinaryIO | None = os.fdopen(fd, "wb")
        self._put(_HEADER.pack(MAGIC, FORMAT_VERSION, PROTOCOL_VERSION))

    @property
    def closed(self) -> bool:
        return self._fh is None

    def _put(self, data: bytes) -> None:
        if self._fh is None:
            raise InputError(f"{self.path}: the stream writer is closed")
        try:
            self._fh.write(data)
        except OSError as exc:
            self.abort()
            raise FileFormatError(self.path, f"cannot write file: {exc.strerror or exc}") from exc
        self.bytes_written += len(data)

    def write(self, message: Message, receive_time_us: int = -1) -> bool:
        """Append ``message`` received at ``receive_time_us`` (µs since the Unix epoch, -1 =
        unknown). False (and nothing written) when the file would exceed ``max_bytes``."""
        payload = codec.encode(message)
        if len(payload) > MAX_MESSAGE_BYTES:  # pragma: no cover - the codec bounds messages
            raise InputError(f"a message of {len(payload)} bytes is too large to record")
        if self.bytes_written + len(payload) + RECORD_OVERHEAD > self.max_bytes:
            self.refused += 1
            if self.refused == 1:
                log.warning("%s: size limit of %d bytes reached", self.path, self.max_bytes)
            return False
        head = _RECORD.pack(len(payload), int(receive_time_us))
        crc = zlib.crc32(payload, zlib.crc32(head))
        self._put(head + payload + _CRC.pack(crc))
        self.records += 1
        self._since_flush += 1
        if self._since_flush >= self._flush_every:
            self.flush()
        return True

    def flush(self) -> None:
        """Hand buffered records to the operating system (the temporary file stays valid)."""
        if self._fh is not None:
            try:
                self._fh.flush()
            except OSError as exc:
                self.abort()
                raise FileFormatError(self.path, f"cannot write: {exc.strerror or exc}") from exc
            self._since_flush = 0

    def close(self) -> None:
        """Finish the file: flush, fsync, and rename it to :attr:`path`. Idempotent."""
        fh, self._fh = self._fh, None
        if fh is None:
            return
        try:
            fh.flush()
            os.fsync(fh.fileno())
            fh.close()
            os.chmod(self.temp_path, _FILE_MODE & ~_umask())
            os.replace(self.temp_path, self.path)
        except OSError as exc:
            fh.close()
            self.temp_path.unlink(missing_ok=True)
            raise FileFormatError(self.path, f"cannot write file: {exc.strerror or exc}") from exc
        log.debug("%s: %d records, %d bytes", self.path, self.records, self.bytes_written)

    def abort(self) -> None:
        """Discard what was written; the file at :attr:`path` (if any) is left as it was."""
        fh, self._fh = self._fh, None
        if fh is not None:
            fh.close()
        self.temp_path.unlink(missing_ok=True)

    def __enter__(self) -> StreamWriter:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        if exc_type is None:
            self.close()
        else:
            self.abort()


def _umask() -> int:
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def _read_exact(fh: BinaryIO, n: int) -> bytes:
    data = fh.read(n)
    return data if isinstance(data, bytes) else b""


def iter_stream(
    path: str | os.PathLike[str], *, allow_truncated: bool = False
) -> Iterator[StreamRecord]:
    """The records of the stream file at ``path``, in order.

    Raises :class:`FileFormatError` for a file that is not a stream file, of an unsupported
    version, or damaged (a bad checksum, an impossible length, a payload that is not a valid
    message, a truncated last record). ``allow_truncated`` stops quietly at a truncated last
    record instead (what a writer killed mid-record leaves).
    """
    p = Path(path)
    try:
        fh = open(p, "rb")  # noqa: SIM115 - closed in the finally below (a generator)
    except OSError as exc:
        raise FileFormatError(p, f"cannot read file: {exc.strerror or exc}") from exc
    try:
        head = _read_exact(fh, HEADER_BYTES)
        if len(head) < HEADER_BYTES or head[:8] != MAGIC:
            raise FileFormatError(p, "not a mocaplabel stream file (bad magic bytes)")
        _, version, protocol = _HEADER.unpack(head)
        if version != FORMAT_VERSION:
            raise FileFormatError(
                p, f"stream format version {version} is not supported (only {FORMAT_VERSION})"
            )
        if protocol != PROTOCOL_VERSION:
            raise FileFormatError(
                p, f"recorded with protocol version {protocol}; this reader speaks only "
                f"{PROTOCOL_VERSION}",
            )  # fmt: skip
        offset = HEADER_BYTES
        index = 0
        while True:
            rhead = _read_exact(fh, _RECORD.size)
            if not rhead:
                return
            if len(rhead) < _RECORD.size:
                if allow_truncated:
                    log.warning("%s: truncated record %d at byte %d skipped", p, index, offset)
                    return
                raise FileFormatError(p, f"truncated record {index} at byte {offset}")
            length, receive_us = _RECORD.unpack(rhead)
            if length > MAX_MESSAGE_BYTES:
                raise FileFormatError(
                    p, f"record {index} at byte {offset} claims {length} bytes (damaged file)"
                )
            body = _read_exact(fh, length + _CRC.size)
            if len(body) < length + _CRC.size:
                if allow_truncated:
                    log.warning("%s: truncated record %d at byte %d skipped", p, index, offset)
                    return
                raise FileFormatError(p, f"truncated record {index} at byte {offset}")
            payload = body[:length]
            (crc,) = _CRC.unpack(body[length:])
            if zlib.crc32(payload, zlib.crc32(rhead)) != crc:
                raise FileFormatError(
                    p, f"record {index} at byte {offset} is damaged (checksum mismatch)"
                )
            try:
                message = codec.decode(payload)
            except ProtocolError as exc:
                raise FileFormatError(
                    p, f"record {index} at byte {offset} is not a valid message: {exc}"
                ) from exc
            yield StreamRecord(int(receive_us), message, offset)
            offset += _RECORD.size + length + _CRC.size
            index += 1
    except OSError as exc:
        raise FileFormatError(p, f"cannot read file: {exc.strerror or exc}") from exc
    finally:
        fh.close()


def read_stream(
    path: str | os.PathLike[str], *, allow_truncated: bool = False
) -> list[StreamRecord]:
    """Every record of the stream file at ``path`` (see :func:`iter_stream`)."""
    return list(iter_stream(path, allow_truncated=allow_truncated))


def is_stream_file(path: str | os.PathLike[str]) -> bool:
    """True when ``path`` starts with the stream file magic bytes (False if unreadable)."""
    try:
        with open(path, "rb") as fh:
            return fh.read(len(MAGIC)) == MAGIC
    except OSError:
        return False
