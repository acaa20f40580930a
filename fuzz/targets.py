"""The fuzz targets: one function per input a stranger can hand mocaplabel, bytes in.

Each target feeds its bytes to the real code and lets through only the errors that code
documents (:data:`Target.allowed`, from :mod:`mocaplabel.errors`); any other exception, a failed
invariant (a message that decodes must encode and decode back to itself) or a hang is a crash.
Nothing here imports atheris: the same functions replay the seed corpus and the crashes found
in the test suite (``tests/test_fuzz_corpus.py``), and :mod:`fuzz.run` drives them with atheris.

Targets (the module that owns each input in brackets):

- ``msgpack``: one WebSocket binary message [:func:`mocaplabel.protocol.codec.decode`];
- ``json``: one WebSocket text message, as bytes and as text [``decode_json``];
- ``datagram``: one UDP datagram [``decode_datagram``];
- ``stream``: a stream file handed to ``mocaplabel replay``, ``mocaplabel recover`` (also to
  C3D) or left as a ``.partial`` in a server's ``record_dir`` [:mod:`mocaplabel.io.stream`,
  :mod:`mocaplabel.io.recover`, :mod:`mocaplabel.client.recover`,
  :mod:`mocaplabel.client.replay`, :mod:`mocaplabel.server.recorder`];
- ``recording``: a C3D or TRC file handed to ``mocaplabel replay`` or ``eval``
  [:mod:`mocaplabel.io`];
- ``model``: a subject model file (``--model``) and the model text an ``open`` carries
  [:mod:`mocaplabel.io.model`, :meth:`mocaplabel.core.model.SubjectModel.from_dict`].

A stream file's records carry a CRC-32, which random mutation almost never gets right, so the
``stream`` target reads its input as a recipe (:func:`stream_file`): a first byte of flags, then
records (u16 length, payload) that it frames with a valid header and checksums; flag bit 0 adds
the bytes left over as a cut-off last record, bit 1 takes the rest of the input as the file
itself, as it is.
"""

from __future__ import annotations

import atexit
import contextlib
import json
import logging
import os
import shutil
import struct
import tempfile
import zlib
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from mocaplabel.errors import (
    FileFormatError,
    InputError,
    MocapLabelError,
    ModelError,
    ProtocolError,
)
from mocaplabel.protocol import codec
from mocaplabel.protocol.messages import Message, messages_equal

#: Flag bits of the ``stream`` target's first byte.
STREAM_TAIL = 0x01  # the bytes after the last whole record become a record cut short
STREAM_RAW = 0x02  # the rest of the input is the file, as it is

#: A folder the file targets' scratch folders go in (set by fuzz.run, which removes it).
SCRATCH_ENV = "MOCAPLABEL_FUZZ_SCRATCH"

_HEADER = struct.Struct("<8sII").pack(b"MLSTREAM", 1, 1)
_RECORD = struct.Struct("<Iq")
_CHUNK = struct.Struct("<H")


class Invariant(AssertionError):
    """Input the code accepted but then mishandled (e.g. a decoded message that does not
    encode back to itself): a crash like an undocumented exception."""


@dataclass(frozen=True)
class Target:
    """One fuzz target: ``run(data)`` returns when the input decoded or was refused with one of
    the ``allowed`` errors; ``max_len`` bounds the inputs the fuzzer makes (bytes)."""

    name: str
    run: Callable[[bytes], None]
    allowed: tuple[type[BaseException], ...]
    max_len: int
    doc: str
    dictionary: str = ""  # fuzz/dicts/NAME.dict: words the mutations splice in


def _roundtrip(msg: Message) -> None:
    """A message that decoded encodes, in both wire forms, and decodes back to itself."""
    again = codec.decode(codec.encode(msg))
    if not messages_equal(msg, again):
        raise Invariant(f"{type(msg).__name__} changed through msgpack: {msg!r} -> {again!r}")
    again = codec.decode_json(codec.encode_json(msg))
    if not messages_equal(msg, again):
        raise Invariant(f"{type(msg).__name__} changed through JSON: {msg!r} -> {again!r}")


def fuzz_msgpack(data: bytes) -> None:
    _roundtrip(codec.decode(data))


def fuzz_json(data: bytes) -> None:
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError:
        text = None
    try:
        msg = codec.decode_json(data)
    except ProtocolError:
        msg = None
    if text is not None:  # the str form must agree with the bytes form
        try:
            again: Message | None = codec.decode_json(text)
        except ProtocolError:
            again = None
        if (msg is None) != (again is None) or (msg is not None and not messages_equal(msg, again)):
            raise Invariant("decode_json gives different results for bytes and str")
    if msg is not None:
        _roundtrip(msg)


def fuzz_datagram(data: bytes) -> None:
    _roundtrip(codec.decode_datagram(data))


def stream_file(data: bytes) -> bytes:
    """The stream file the ``stream`` target's input describes (module docstring)."""
    if not data:
        return b""
    flags, rest = data[0], data[1:]
    if flags & STREAM_RAW:
        return rest
    out = bytearray(_HEADER)
    pos, index = 0, 0
    while pos + _CHUNK.size <= len(rest):
        (length,) = _CHUNK.unpack_from(rest, pos)
        payload = rest[pos + _CHUNK.size : pos + _CHUNK.size + length]
        if len(payload) < length:
            break
        head = _RECORD.pack(len(payload), 1_700_000_000_000_000 + index * 8333)
        out += head + payload + struct.pack("<I", zlib.crc32(payload, zlib.crc32(head)))
        pos += _CHUNK.size + length
        index += 1
    if flags & STREAM_TAIL:
        out += rest[pos:]
    return bytes(out)


class _Scratch:
    """A folder (in RAM where there is one) the file targets write their inputs to."""

    def __init__(self) -> None:
        shm = Path("/dev/shm")
        base = os.environ.get(SCRATCH_ENV) or (shm if shm.is_dir() else None)
        self.root = Path(tempfile.mkdtemp(prefix="mocaplabel-fuzz-", dir=base))
        # (libFuzzer ends the process without atexit: fuzz.run removes SCRATCH_ENV's folder.)
        atexit.register(shutil.rmtree, self.root, ignore_errors=True)

    def fresh(self, name: str) -> Path:
        """An empty folder ``name`` under the root (emptied if it was used before)."""
        folder = self.root / name
        shutil.rmtree(folder, ignore_errors=True)
        folder.mkdir()
        return folder


_scratch: _Scratch | None = None


def scratch() -> _Scratch:
    global _scratch
    if _scratch is None:
        _scratch = _Scratch()
    return _scratch


def fuzz_stream(data: bytes) -> None:
    from mocaplabel.client.recover import recover
    from mocaplabel.client.replay import load_replay
    from mocaplabel.io.recover import recover_stream
    from mocaplabel.io.stream import check_stream, iter_stream
    from mocaplabel.server.recorder import recover_unfinished

    content = stream_file(data)
    folder = scratch().fresh("stream")
    path = folder / "take.stream"
    path.write_bytes(content)
    steps: list[Callable[[], object]] = [
        lambda: check_stream(path),
        lambda: list(iter_stream(path)),
        lambda: list(iter_stream(path, allow_truncated=True)),
        lambda: load_replay(path),
        lambda: recover_stream(path, folder / "copy.stream", exists="rename"),
    ]
    for step in steps:
        with contextlib.suppress(FileFormatError, InputError):
            step()
    # What a killed writer leaves: `mocaplabel recover --c3d` and a server starting up.
    partial = folder / ".take.c3d.stream.ABCDEFGH.partial"
    partial.write_bytes(content)
    with contextlib.suppress(MocapLabelError):
        recover(partial, c3d=True)
    record_dir = scratch().fresh("record_dir")
    (record_dir / ".s1.stream.ABCDEFGH.partial").write_bytes(content)
    recover_unfinished(record_dir)  # documented never to raise


def fuzz_recording(data: bytes) -> None:
    from mocaplabel.io import read

    suffix = ".trc" if data[:1] == b"P" else ".c3d"  # "PathFileType" starts a TRC file
    path = scratch().fresh("recording") / f"take{suffix}"
    path.write_bytes(data)
    read(path)


def fuzz_model(data: bytes) -> None:
    from mocaplabel.core.model import SubjectModel
    from mocaplabel.io.model import read_model

    path = scratch().fresh("model") / "subject.json"
    path.write_bytes(data)
    with contextlib.suppress(FileFormatError):
        read_model(path)
    # The text an open's `models` carries, as the worker parses it.
    try:
        value = json.loads(data)
    except (ValueError, RecursionError):
        return
    SubjectModel.from_dict(value)


TARGETS: dict[str, Target] = {
    t.name: t
    for t in (
        Target(
            "msgpack",
            fuzz_msgpack,
            (ProtocolError,),
            16_384,
            "a WebSocket binary message",
            "msgpack",
        ),
        Target("json", fuzz_json, (ProtocolError,), 16_384, "a WebSocket text message", "json"),
        Target(
            "datagram", fuzz_datagram, (ProtocolError,), 65_507, "a UDP frame datagram", "msgpack"
        ),
        Target(
            "stream",
            fuzz_stream,
            (),
            16_384,
            "a stream file to replay, recover (and to C3D) or find in record_dir",
            "msgpack",
        ),
        Target("recording", fuzz_recording, (FileFormatError,), 16_384, "a C3D or TRC file"),
        Target("model", fuzz_model, (ModelError,), 16_384, "a subject model file / open text"),
    )
}


def run_one(target: Target, data: bytes) -> BaseException | None:
    """Run ``target`` on ``data``: None when it decoded or raised an allowed error, else the
    exception (the crash)."""
    try:
        target.run(data)
    except target.allowed:
        return None
    except Exception as exc:
        return exc
    return None


def quiet_logs() -> None:
    """The code under test logs every refused file; a fuzzer would print millions of lines."""
    logging.getLogger("mocaplabel").setLevel(logging.CRITICAL + 1)
