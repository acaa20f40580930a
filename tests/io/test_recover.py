"""Finishing the stream files a killed writer left behind: every whole record kept, at the name
the file was to have, an existing file never replaced silently, a file being written left alone,
bad input a clear error."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from mocaplabel.errors import FileFormatError
from mocaplabel.io import StreamWriter, read_stream
from mocaplabel.io.recover import find_partials, partial_target, recover_stream
from mocaplabel.io.stream import HEADER_BYTES, check_stream, is_locked
from mocaplabel.protocol import Frame, Message, Open, codec, messages_equal

N = 6  # frames after the open

WRITER = """
import sys, time
import numpy as np
from mocaplabel.io import StreamWriter
from mocaplabel.protocol import Frame, Open
first = np.arange(9, dtype=np.float32).reshape(3, 3)
w = StreamWriter(sys.argv[1], flush_every=1)
w.write(Open("s1", 120.0, labels=("a:x", "a:y", "a:z"), first_points=first), 7)
for t in range(int(sys.argv[2])):
    w.write(Frame("s1", t, first + t, source_frame=t), 100 + t)
print(w.temp_path, flush=True)
time.sleep(120)
"""


def _messages(n: int = N) -> list[Message]:
    first = np.arange(9, dtype=np.float32).reshape(3, 3)
    out: list[Message] = [Open("s1", 120.0, labels=("a:x", "a:y", "a:z"), first_points=first)]
    out += [Frame("s1", t, first + t, source_frame=t) for t in range(n)]
    return out


def _killed_writer(path: Path, n: int = N) -> Path:
    """A real process writing ``n`` frames to ``path``, killed (SIGKILL) before it closed the
    file: returns the temporary file it left (checked locked while the process lived)."""
    proc = subprocess.Popen(
        [sys.executable, "-c", WRITER, str(path), str(n)], stdout=subprocess.PIPE, text=True
    )
    try:
        assert proc.stdout is not None
        partial = Path(proc.stdout.readline().strip())
        assert is_locked(partial)  # being written
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait(60)
    assert not is_locked(partial)  # the system dropped the lock with the process
    return partial


def _assert_holds(path: Path, n: int = N) -> None:
    records = read_stream(path)  # whole: no allow_truncated
    assert len(records) == 1 + n
    assert all(messages_equal(r.message, m) for r, m in zip(records, _messages(n), strict=True))
    assert [r.receive_time_us for r in records] == [7] + [100 + t for t in range(n)]


def test_a_killed_writers_file_is_finished_at_its_name(tmp_path: Path) -> None:
    """Killed, and its last record cut short as a kill mid-write leaves it: the file becomes
    the stream file it was to be, every whole record kept, readable without allow_truncated,
    with the mode a closed writer gives."""
    target = tmp_path / "take.stream"
    partial = _killed_writer(target)
    with open(partial, "ab") as fh:  # a record cut short
        fh.write(codec.encode(_messages(1)[1])[:10])
    assert partial_target(partial) == target and find_partials(tmp_path) == [partial]
    done = recover_stream(partial)
    assert (done.path, done.source) == (target, partial)
    assert (done.records, done.frames, done.kind, done.session) == (1 + N, N, "ingest", "s1")
    assert done.cut == 10 and "truncated record" in done.problem
    _assert_holds(target)
    assert not partial.exists() and find_partials(tmp_path) == []
    mask = os.umask(0o022)
    os.umask(mask)
    assert target.stat().st_mode & 0o777 == 0o666 & ~mask
    line = done.format()
    assert str(target) in line and f"its open and {N} frames" in line and "10 bytes" in line


def test_a_taken_name_is_never_replaced_silently(tmp_path: Path) -> None:
    target = tmp_path / "take.stream"
    target.write_bytes(b"precious")
    first = _killed_writer(target)
    with pytest.raises(FileFormatError, match="exists: not replaced"):
        recover_stream(first)
    assert target.read_bytes() == b"precious" and first.exists()
    done = recover_stream(first, exists="rename")
    assert done.path == tmp_path / "take-recovered.stream" and done.wanted == target
    assert "take.stream exists and was left as it is" in done.format()
    _assert_holds(tmp_path / "take-recovered.stream")
    again = recover_stream(_killed_writer(target), exists="rename")
    assert again.path == tmp_path / "take-recovered-2.stream"
    replaced = recover_stream(_killed_writer(target, 2), exists="replace")
    assert replaced.path == target and replaced.replaced
    assert "replaced" in replaced.format()
    _assert_holds(target, 2)


def test_a_file_being_written_is_left_alone(tmp_path: Path) -> None:
    w = StreamWriter(tmp_path / "live.stream")
    w.write(_messages(1)[0])
    w.flush()
    assert find_partials(tmp_path) == [w.temp_path]
    with pytest.raises(FileFormatError, match="being written by a running process"):
        recover_stream(w.temp_path)
    w.close()
    assert len(read_stream(tmp_path / "live.stream")) == 1


def test_damage_keeps_the_records_before_it(tmp_path: Path) -> None:
    partial = _killed_writer(tmp_path / "take.stream")
    check = check_stream(partial)
    assert check.complete and check.types == {"open": 1, "frame": N}
    data = bytearray(partial.read_bytes())
    offsets = [HEADER_BYTES]
    for m in _messages():
        offsets.append(offsets[-1] + len(codec.encode(m)) + 16)
    data[offsets[3] + 14] ^= 0xFF  # inside record 3
    partial.write_bytes(bytes(data))
    done = recover_stream(partial)
    assert done.records == 3 and "record 3" in done.problem and "checksum" in done.problem
    assert done.cut == len(data) - offsets[3]
    assert len(read_stream(tmp_path / "take.stream")) == 3


def test_a_stream_file_is_copied_or_cut_only_when_asked(tmp_path: Path) -> None:
    """A finished stream file with a cut tail (not a writer's temporary file) is left as it is:
    its whole records go to the output given; cutting it in place must be asked for."""
    partial = _killed_writer(tmp_path / "orig.stream")
    copy = tmp_path / "copy.stream"
    copy.write_bytes(partial.read_bytes() + b"\x05\x00")
    size = copy.stat().st_size
    with pytest.raises(FileFormatError, match="give an output"):
        recover_stream(copy)
    done = recover_stream(copy, tmp_path / "out.stream")
    assert done.path == tmp_path / "out.stream" and copy.stat().st_size == size
    _assert_holds(tmp_path / "out.stream")
    cut = recover_stream(copy, exists="replace")
    assert cut.path == copy and cut.cut == 2
    _assert_holds(copy)
    whole = recover_stream(copy)  # nothing to cut: nothing done
    assert whole.path == copy and whole.cut == 0 and not whole.replaced


@pytest.mark.parametrize(
    ("content", "match"),
    [(b"not a stream at all", "not a mocaplabel stream file"), (None, "cannot read")],
)
def test_bad_input_gets_a_clear_error(tmp_path: Path, content: bytes | None, match: str) -> None:
    path = tmp_path / ".take.stream.abcd1234.partial"
    if content is not None:
        path.write_bytes(content)
    with pytest.raises(FileFormatError, match=match) as info:
        recover_stream(path)
    assert str(path) in str(info.value)
    assert not (tmp_path / "take.stream").exists()
    if content is not None:
        assert path.read_bytes() == content


@pytest.mark.parametrize("keep", [0, 8, HEADER_BYTES, HEADER_BYTES + 9])
def test_a_file_with_no_whole_record_is_removed(tmp_path: Path, keep: int) -> None:
    """Killed before its first record was whole (even before its header): nothing to read, so
    the temporary file goes, and the recovery says so."""
    partial = _killed_writer(tmp_path / "take.stream")
    partial.write_bytes(partial.read_bytes()[:keep])
    done = recover_stream(partial)
    assert done.path is None and done.records == 0 and not partial.exists()
    assert "no whole record" in done.format()
    assert not (tmp_path / "take.stream").exists()


def test_partial_names() -> None:
    assert partial_target("/d/.take.c3d.stream.k2_9xq0a.partial") == Path("/d/take.c3d.stream")
    assert partial_target("/d/take.stream") is None
    assert partial_target("/d/.take.stream.short.partial") is None
