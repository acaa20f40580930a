"""Stream files: round trip, bounded size, damage gives FileFormatError, existing files kept."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from mocaplabel.errors import FileFormatError, InputError
from mocaplabel.io import StreamWriter, iter_stream, read_stream
from mocaplabel.io.stream import HEADER_BYTES, MAGIC, RECORD_OVERHEAD, is_stream_file
from mocaplabel.protocol import Frame, Message, Open, codec, messages_equal
from tests.conftest import file_size_limit


def _messages(n: int = 5) -> list[Message]:
    rng = np.random.default_rng(1)
    first = rng.normal(size=(3, 3)).astype(np.float32)
    out: list[Message] = [Open("s1", 120.0, labels=("a:x", "a:y", "a:z"), first_points=first)]
    for t in range(n):
        pts = rng.normal(size=(int(rng.integers(0, 6)), 3)).astype(np.float32)
        out.append(Frame("s1", t, pts, source_frame=t, source_time_us=t * 8333))
    return out


def _write(path: Path, msgs: list[Message]) -> None:
    with StreamWriter(path) as w:
        for i, m in enumerate(msgs):
            assert w.write(m, 1_000_000 + i)


def test_round_trip(tmp_path: Path) -> None:
    msgs = _messages()
    path = tmp_path / "take.stream"
    _write(path, msgs)
    records = read_stream(path)
    assert [r.receive_time_us for r in records] == [1_000_000 + i for i in range(len(msgs))]
    assert all(messages_equal(r.message, m) for r, m in zip(records, msgs, strict=True))
    assert records[0].offset == HEADER_BYTES
    assert is_stream_file(path)
    assert not any(p.name.endswith(".partial") for p in tmp_path.iterdir())


def test_empty_file_has_a_header(tmp_path: Path) -> None:
    path = tmp_path / "empty.stream"
    StreamWriter(path).close()
    assert path.read_bytes()[:8] == MAGIC and path.stat().st_size == HEADER_BYTES
    assert read_stream(path) == []


def test_max_bytes_refuses_extra_records(tmp_path: Path) -> None:
    msgs = _messages(3)
    size = HEADER_BYTES + sum(len(codec.encode(m)) + RECORD_OVERHEAD for m in msgs[:2])
    path = tmp_path / "small.stream"
    with StreamWriter(path, max_bytes=size) as w:
        results = [w.write(m) for m in msgs]
    assert results == [True, True, False, False] and w.refused == 2
    assert len(read_stream(path)) == 2


def test_existing_file_untouched_until_close_and_on_abort(tmp_path: Path) -> None:
    path = tmp_path / "take.stream"
    path.write_bytes(b"precious")
    w = StreamWriter(path)
    w.write(_messages(1)[1])
    w.flush()
    assert path.read_bytes() == b"precious"
    w.abort()
    assert path.read_bytes() == b"precious"
    assert os.listdir(tmp_path) == ["take.stream"]
    with pytest.raises(RuntimeError), StreamWriter(path) as w2:
        w2.write(_messages(1)[1])
        raise RuntimeError("boom")
    assert path.read_bytes() == b"precious"
    _write(path, _messages(2))
    assert len(read_stream(path)) == 3


def test_killed_writer_leaves_a_recoverable_temp_file(tmp_path: Path) -> None:
    """The temporary file of a writer that never closed is a stream file; a cut last record is
    an error unless allow_truncated."""
    msgs = _messages(4)
    w = StreamWriter(tmp_path / "take.stream")
    for m in msgs:
        w.write(m, 5)
    w.flush()
    data = w.temp_path.read_bytes()
    w.abort()
    cut = tmp_path / "cut.stream"
    cut.write_bytes(data[:-7])
    with pytest.raises(FileFormatError, match="truncated record 4"):
        read_stream(cut)
    assert len(read_stream(cut, allow_truncated=True)) == 4


@pytest.mark.parametrize(
    ("damage", "match"),
    [
        (lambda d: b"NOTSTRM!" + d[8:], "not a mocaplabel stream file"),
        (lambda d: b"", "not a mocaplabel stream file"),
        (lambda d: d[:8] + (2).to_bytes(4, "little") + d[12:], "format version 2"),
        (lambda d: d[:12] + (9).to_bytes(4, "little") + d[16:], "protocol version 9"),
        (lambda d: d[:40] + bytes([d[40] ^ 0xFF]) + d[41:], "checksum"),
        (lambda d: d[:16] + (2**31).to_bytes(4, "little") + d[20:], "claims"),
        (lambda d: d[:-3], "truncated record"),
        (lambda d: d + b"\x01", "truncated record"),
    ],
)
def test_damage_is_a_file_format_error(tmp_path: Path, damage: object, match: str) -> None:
    path = tmp_path / "take.stream"
    _write(path, _messages(2))
    bad = tmp_path / "bad.stream"
    bad.write_bytes(damage(path.read_bytes()))  # type: ignore[operator]
    with pytest.raises(FileFormatError, match=match) as info:
        read_stream(bad)
    assert str(bad) in str(info.value)


def test_valid_framing_of_an_invalid_message(tmp_path: Path) -> None:
    """A record with a correct checksum whose payload is not a message names the record."""
    import struct
    import zlib

    payload = b"\x81\xa1v\x07"  # {"v": 7}
    head = struct.pack("<Iq", len(payload), 0)
    crc = struct.pack("<I", zlib.crc32(payload, zlib.crc32(head)))
    path = tmp_path / "bad.stream"
    path.write_bytes(MAGIC + struct.pack("<II", 1, 1) + head + payload + crc)
    with pytest.raises(FileFormatError, match="record 0 at byte 16 is not a valid message"):
        list(iter_stream(path))


def test_missing_file_and_bad_folder(tmp_path: Path) -> None:
    with pytest.raises(FileFormatError, match="cannot read"):
        read_stream(tmp_path / "nope.stream")
    with pytest.raises(FileFormatError, match="cannot write"):
        StreamWriter(tmp_path / "no" / "such" / "dir.stream")
    with pytest.raises(InputError):
        StreamWriter(tmp_path / "x.stream", max_bytes=3)


def test_write_after_close_is_an_error(tmp_path: Path) -> None:
    w = StreamWriter(tmp_path / "x.stream")
    w.close()
    w.close()
    assert w.closed
    with pytest.raises(InputError, match="closed"):
        w.write(_messages(1)[1])


_LIMITED_WRITER = """
import json, sys
import numpy as np
from mocaplabel.errors import FileFormatError
from mocaplabel.io import StreamWriter
from mocaplabel.protocol import Frame
path, n, flush_every = sys.argv[1], int(sys.argv[2]), int(sys.argv[3])
try:
    w = StreamWriter(path, flush_every=flush_every)
except FileFormatError as exc:
    print(json.dumps({"records": 0, "lost": 0, "error": str(exc), "why": ""}))
    sys.exit(0)
error = ""
try:
    for t in range(n):
        w.write(Frame("s1", t, np.full((20, 3), t, np.float32), source_frame=t), 1000 + t)
    w.close()
except FileFormatError as exc:
    error = str(exc)
print(json.dumps({"records": w.records, "lost": w.lost, "error": error, "why": w.error}))
"""


def _write_limited(path: Path, n: int, limit: int, flush_every: int = 64) -> dict[str, Any]:
    """Write ``n`` frames to ``path`` in a process that may write no file beyond ``limit``
    bytes (a real refusal by the kernel); what the writer said, as a dict."""
    done = subprocess.run(
        [sys.executable, "-c", _LIMITED_WRITER, str(path), str(n), str(flush_every)],
        capture_output=True,
        text=True,
        timeout=120,
        preexec_fn=file_size_limit(limit),
        check=False,
    )
    assert done.returncode == 0, done.stderr
    out: dict[str, Any] = json.loads(done.stdout)
    return out


@pytest.mark.parametrize("flush_every", [64, 1])
def test_a_refused_write_keeps_every_complete_record(tmp_path: Path, flush_every: int) -> None:
    """The file size limit is reached mid-take: the file holds the frames written before it,
    cut after the last complete record, at its own name, readable without allow_truncated."""
    path = tmp_path / "take.stream"
    path.write_bytes(b"an older take")
    limit = 20_000
    said = _write_limited(path, 1000, limit, flush_every)
    assert "File too large" in said["error"] and str(path) in said["error"]
    assert f"the {said['records']} complete records" in said["error"]
    assert said["why"] and said["records"] > 0
    assert said["lost"] >= 1 and (flush_every > 1 or said["lost"] == 1)  # those still buffered
    records = read_stream(path)
    assert len(records) == said["records"]
    frames = [r.message for r in records]
    assert [f.seq for f in frames if isinstance(f, Frame)] == list(range(len(records)))
    assert [r.receive_time_us for r in records] == [1000 + t for t in range(len(records))]
    size = path.stat().st_size
    assert size <= limit and size == records[-1].offset + RECORD_OVERHEAD + len(
        codec.encode(records[-1].message)
    )
    assert limit - size < RECORD_OVERHEAD + len(codec.encode(records[-1].message))
    assert os.listdir(tmp_path) == ["take.stream"]


def test_a_refused_write_on_close_keeps_the_records(tmp_path: Path) -> None:
    """The last records are refused when the writer closes: the ones the kernel took stay."""
    path = tmp_path / "take.stream"
    said = _write_limited(path, 40, 5_000)  # all 40 buffered until close, about 10 fit
    assert said["error"] and 0 < said["records"] < 40 and said["lost"] == 40 - said["records"]
    assert len(read_stream(path)) == said["records"]


def test_nothing_written_leaves_no_file(tmp_path: Path) -> None:
    """Not even the header fits: an error and no file (nor a temporary one)."""
    path = tmp_path / "take.stream"
    said = _write_limited(path, 3, 8)
    assert "File too large" in said["error"] and said["records"] == 0
    assert os.listdir(tmp_path) == []
