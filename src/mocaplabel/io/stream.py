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
which :func:`iter_stream` can skip with ``allow_truncated=True`` (and
:mod:`mocaplabel.io.recover` turns into a finished file). While a writer is open it holds a lock
on its temporary file (``flock``, where the system has it), so a file still being written is
told from one left behind (:func:`is_locked`). A write the operating system
refuses (disk full, a file size limit, an I/O error) loses only what it did not take: the file
is cut after its last complete record and renamed into place, and the error says how many
records it holds. Its size is bounded by ``max_bytes``. :func:`iter_stream` /
:func:`read_stream` raise only :class:`~mocaplabel.errors.FileFormatError` naming the file and
what is wrong; :func:`check_stream` says how much of a file is whole, and what follows.

>>> with StreamWriter("take.stream") as w:                           # doctest: +SKIP
...     w.write(open_msg, receive_time_us)
>>> for rec in iter_stream("take.stream"):                           # doctest: +SKIP
...     print(rec.receive_time_us, type(rec.message).__name__)
"""

from __future__ import annotations

import contextlib
import errno
import logging
import os
import struct
import tempfile
import zlib
from collections import Counter
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from types import TracebackType
from typing import BinaryIO, NoReturn

from mocaplabel.errors import FileFormatError, InputError, ProtocolError
from mocaplabel.protocol import codec
from mocaplabel.protocol.limits import MAX_MESSAGE_BYTES, PROTOCOL_VERSION
from mocaplabel.protocol.messages import Message

try:  # POSIX: a writer locks its temporary file (a file left behind is not locked)
    import fcntl
except ImportError:  # pragma: no cover - Windows has no flock: files are never seen locked
    fcntl = None  # type: ignore[assignment]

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
#: Bytes buffered at most before they are handed to the operating system (besides
#: ``flush_every`` records): 1 MiB.
FLUSH_BYTES = 1024 * 1024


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
    :attr:`refused`) a record that would exceed it. At most ``flush_every`` records (and
    :data:`FLUSH_BYTES` bytes) are buffered before they are handed to the operating system.

    When the operating system refuses the data (disk full, file size limit, I/O error), what it
    took is kept: the file is cut after its last complete record and renamed to ``path`` as by
    :meth:`close`, and :class:`FileFormatError` says so (how many records, where). The writer
    is then closed: :attr:`records` counts the records kept, :attr:`lost` those accepted but not
    kept (they were still buffered), :attr:`error` says what failed (empty while all is well).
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
        self.lost = 0
        self.error = ""
        self.bytes_written = 0
        self._flush_every = int(flush_every)
        self._buffer = bytearray()
        self._ends: list[int] = []  # byte offset where each buffered record ends
        self._on_disk = 0  # bytes the operating system took (a prefix of what was written)
        self._complete = 0  # where the header or the last record known wholly on disk ends
        try:
            fd, name = tempfile.mkstemp(
                dir=self.path.parent or Path("."), prefix=f".{self.path.name}.", suffix=".partial"
            )
        except OSError as exc:
            raise FileFormatError(self.path, f"cannot write file: {exc.strerror or exc}") from exc
        self.temp_path = Path(name)
        _lock(fd)
        self._fh: BinaryIO | None = os.fdopen(fd, "wb", buffering=0)
        self._buffer += _HEADER.pack(MAGIC, FORMAT_VERSION, PROTOCOL_VERSION)
        self.bytes_written = HEADER_BYTES
        self.flush()

    @property
    def closed(self) -> bool:
        return self._fh is None

    def write(self, message: Message, receive_time_us: int = -1) -> bool:
        """Append ``message`` received at ``receive_time_us`` (µs since the Unix epoch, -1 =
        unknown). False (and nothing written) when the file would exceed ``max_bytes``;
        :class:`FileFormatError` when the operating system refuses the data (what it took is
        kept, see the class docstring)."""
        if self._fh is None:
            raise InputError(f"{self.path}: the stream writer is closed")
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
        self._buffer += head
        self._buffer += payload
        self._buffer += _CRC.pack(crc)
        self.bytes_written += len(payload) + RECORD_OVERHEAD
        self._ends.append(self.bytes_written)
        self.records += 1
        if len(self._ends) >= self._flush_every or len(self._buffer) >= FLUSH_BYTES:
            self.flush()
        return True

    def flush(self) -> None:
        """Hand the buffered records to the operating system (the temporary file stays a valid
        stream file). :class:`FileFormatError` when it refuses them (see the class docstring)."""
        fh = self._fh
        if fh is None or not self._buffer:
            return
        done = 0
        with memoryview(self._buffer) as view:
            try:
                while done < len(view):
                    n = fh.write(view[done:])
                    if not n:  # pragma: no cover - a regular file takes something or raises
                        raise OSError(errno.EIO, "the file took no data")
                    done += n
            except OSError as exc:
                self._on_disk += done
                failure: OSError | None = exc
            else:
                self._on_disk += done
                failure = None
        if failure is not None:
            self._keep(f"cannot write file: {failure.strerror or failure}", failure)
        self._complete = self._on_disk
        self._buffer.clear()
        self._ends.clear()

    def close(self) -> None:
        """Finish the file: flush, fsync, and rename it to :attr:`path`. Idempotent.
        :class:`FileFormatError` when the data cannot all be written (what the operating
        system took is kept, see the class docstring)."""
        if self._fh is None:
            return
        self.flush()
        fh = self._fh
        try:
            os.fsync(fh.fileno())
        except OSError as exc:
            self._keep(f"cannot write file to disk: {exc.strerror or exc}", exc)
        self._fh = None
        fh.close()
        self._rename()
        log.debug("%s: %d records, %d bytes", self.path, self.records, self.bytes_written)

    def _rename(self, problem: str = "") -> None:
        """Move the temporary file to :attr:`path` (``problem``: why it was cut short)."""
        try:
            os.chmod(self.temp_path, _FILE_MODE & ~_umask())
            os.replace(self.temp_path, self.path)
        except OSError as exc:
            why = f"cannot rename the file into place: {exc.strerror or exc}"
            self.error = f"{problem}; {why}" if problem else why
            raise FileFormatError(
                self.path,
                f"{self.error}; its {self.records} complete records are kept in {self.temp_path}",
            ) from exc

    def _keep(self, problem: str, cause: OSError) -> NoReturn:
        """The operating system refused data: keep the records it took whole (cut the file
        after the last of them and rename it into place), close, and raise saying so."""
        fh, self._fh = self._fh, None
        assert fh is not None
        complete = [e for e in self._ends if e <= self._on_disk]
        end = complete[-1] if complete else self._complete
        kept = self.records - len(self._ends) + len(complete)
        self.lost = self.records - kept
        self.records = kept
        self.bytes_written = end
        self.error = problem
        self._buffer.clear()
        self._ends.clear()
        try:
            os.ftruncate(fh.fileno(), end)
        except OSError as exc:  # its last record may be cut: readers can skip it
            log.error("%s: cannot cut the file after its last record: %s", self.path, exc)
        with contextlib.suppress(OSError):
            fh.close()
        if end < HEADER_BYTES:  # not even the header was written: nothing to keep
            self.temp_path.unlink(missing_ok=True)
            raise FileFormatError(self.path, problem) from cause
        self._rename(problem)
        lost = f"; the {self.lost} records after them are lost" if self.lost else ""
        message = (
            f"{problem}; the {kept} complete records written before are kept there "
            f"({end} bytes, a valid stream file){lost}"
        )
        log.error("%s: %s", self.path, message)
        raise FileFormatError(self.path, message) from cause

    def abort(self) -> None:
        """Discard what was written; the file at :attr:`path` (if any) is left as it was. A
        writer already closed (or that kept its records after a failed write) is left so."""
        fh, self._fh = self._fh, None
        if fh is None:
            return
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


def _lock(fd: int) -> None:
    """Hold an exclusive lock on the open file ``fd`` until it is closed (best effort: a file
    system without locks is left unlocked)."""
    if fcntl is not None:
        with contextlib.suppress(OSError):
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)


def is_locked(path: str | os.PathLike[str]) -> bool:
    """True when a :class:`StreamWriter` (of any process) holds ``path`` open: its temporary
    file is being written. False for a file left behind by a writer that died (the system
    drops the lock with the process), and where the system has no file locks."""
    if fcntl is None:  # pragma: no cover - Windows
        return False
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return False
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        return True
    except OSError:  # no locks on this file system
        return False
    finally:
        os.close(fd)  # drops the lock taken here too
    return False


def _umask() -> int:
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def _read_exact(fh: BinaryIO, n: int) -> bytes:
    data = fh.read(n)
    return data if isinstance(data, bytes) else b""


class _Stop(Exception):
    """Where the records of a file stop being whole: ``problem`` says why; ``truncated`` when
    the file only ends inside a record (what a writer killed mid-record leaves)."""

    def __init__(self, problem: str, *, truncated: bool) -> None:
        super().__init__(problem)
        self.problem = problem
        self.truncated = truncated


def _read_header(fh: BinaryIO, p: Path) -> None:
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


def _walk(fh: BinaryIO) -> Iterator[tuple[StreamRecord, int]]:
    """The records after the header, each with the byte offset where it ends; :class:`_Stop`
    where they stop being whole (a clean end of file just ends the iteration)."""
    offset = HEADER_BYTES
    index = 0
    while True:
        rhead = _read_exact(fh, _RECORD.size)
        if not rhead:
            return
        if len(rhead) < _RECORD.size:
            raise _Stop(f"truncated record {index} at byte {offset}", truncated=True)
        length, receive_us = _RECORD.unpack(rhead)
        if length > MAX_MESSAGE_BYTES:
            raise _Stop(
                f"record {index} at byte {offset} claims {length} bytes (damaged file)",
                truncated=False,
            )
        body = _read_exact(fh, length + _CRC.size)
        if len(body) < length + _CRC.size:
            raise _Stop(f"truncated record {index} at byte {offset}", truncated=True)
        payload = body[:length]
        (crc,) = _CRC.unpack(body[length:])
        if zlib.crc32(payload, zlib.crc32(rhead)) != crc:
            raise _Stop(
                f"record {index} at byte {offset} is damaged (checksum mismatch)", truncated=False
            )
        try:
            message = codec.decode(payload)
        except ProtocolError as exc:
            raise _Stop(
                f"record {index} at byte {offset} is not a valid message: {exc}", truncated=False
            ) from exc
        end = offset + _RECORD.size + length + _CRC.size
        yield StreamRecord(int(receive_us), message, offset), end
        offset = end
        index += 1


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
        _read_header(fh, p)
        try:
            for record, _ in _walk(fh):
                yield record
        except _Stop as stop:
            if not (stop.truncated and allow_truncated):
                raise FileFormatError(p, stop.problem) from stop.__cause__
            log.warning("%s: %s skipped", p, stop.problem)
    except OSError as exc:
        raise FileFormatError(p, f"cannot read file: {exc.strerror or exc}") from exc
    finally:
        fh.close()


@dataclass(frozen=True)
class StreamCheck:
    """What :func:`check_stream` found in the file at ``path`` (``size`` bytes): its first
    ``records`` records are whole and valid, and end at byte ``end``. ``problem`` says what
    comes at ``end`` instead of another record (empty when the file ends there);
    ``truncated``: that is only a record cut short, as a writer killed mid-record leaves (else
    damage: a bad checksum, an impossible length, a payload that is no message). ``types``
    counts the whole records by message type (``{"open": 1, "frame": 120}``), ``first`` is the
    first one's message (None without records)."""

    path: Path
    size: int
    records: int
    end: int
    problem: str
    truncated: bool
    types: dict[str, int]
    first: Message | None

    @property
    def complete(self) -> bool:
        """The file ends after its last whole record: nothing to cut."""
        return not self.problem and self.end == self.size


def check_stream(path: str | os.PathLike[str]) -> StreamCheck:
    """How much of the stream file at ``path`` is whole (reading every record, as
    :func:`iter_stream` does), and what follows. :class:`FileFormatError` only when the file
    cannot be read or is not a stream file of this version (its header is wrong)."""
    p = Path(path)
    try:
        with open(p, "rb") as fh:
            size = os.fstat(fh.fileno()).st_size
            _read_header(fh, p)
            types: Counter[str] = Counter()
            first: Message | None = None
            end, problem, truncated = HEADER_BYTES, "", False
            try:
                for record, record_end in _walk(fh):
                    end = record_end
                    types[codec.TYPE_NAMES[type(record.message)]] += 1
                    if first is None:
                        first = record.message
            except _Stop as stop:
                problem, truncated = stop.problem, stop.truncated
    except OSError as exc:
        raise FileFormatError(p, f"cannot read file: {exc.strerror or exc}") from exc
    return StreamCheck(p, size, types.total(), end, problem, truncated, dict(types), first)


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
