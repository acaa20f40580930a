"""The ingest recorder on its own: open + frames round trip, failures never raise."""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
import pytest

from mocaplabel.errors import FileFormatError, InputError
from mocaplabel.io import read_stream
from mocaplabel.protocol.messages import Frame, Open, messages_equal
from mocaplabel.server.recorder import IngestRecorder, ingest_path


def _open() -> Open:
    return Open(
        "lab:1", 120.0, mode="lossless", labels=("a:x",), first_points=np.zeros((1, 3), np.float32)
    )


def _frame(t: int, session: str = "lab:1") -> Frame:
    return Frame(session, t, np.full((2, 3), float(t), np.float32), source_frame=t)


def test_ingest_path_is_a_safe_file_name(tmp_path: Path) -> None:
    path = ingest_path(tmp_path, "lab:1", 1_765_752_000_000_000)
    assert path == tmp_path / "lab_1-20251214T224000.stream"


def test_ingest_path_never_gives_a_name_taken_on_disk_or_given_out(tmp_path: Path) -> None:
    """The same session and second again: a file there, or a path given out and not yet
    closed, is skipped (-2, -3...)."""
    first = ingest_path(tmp_path, "lab", 1_765_752_000_000_000)
    first.write_bytes(b"")
    second = ingest_path(tmp_path, "lab", 1_765_752_000_500_000)
    assert second == tmp_path / "lab-20251214T224000-2.stream"
    third = ingest_path(tmp_path, "lab", 1_765_752_000_900_000, taken={second})
    assert third == tmp_path / "lab-20251214T224000-3.stream"


def test_records_open_then_frames_with_receive_times(tmp_path: Path) -> None:
    path = tmp_path / "s.stream"
    rec = IngestRecorder.open(path, _open(), 100)
    assert not path.exists()  # a hidden .partial file until closed
    for t in range(5):
        rec.frame(_frame(t), 1000 + t)
    rec.frame(_frame(9, "other"), 5)  # another session's frame is not recorded
    rec.close()
    rec.close()
    rec.frame(_frame(6), 7)  # after close: ignored, no error
    records = read_stream(path)
    assert messages_equal(records[0].message, _open()) and records[0].receive_time_us == 100
    assert [r.receive_time_us for r in records[1:]] == [1000 + t for t in range(5)]
    assert all(messages_equal(r.message, _frame(t)) for t, r in enumerate(records[1:]))
    assert rec.frames == 5 and not rec.failed


def test_size_limit_stops_recording_quietly(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    path = tmp_path / "s.stream"
    rec = IngestRecorder.open(path, _open(), max_bytes=400)
    with caplog.at_level(logging.WARNING, "mocaplabel.server.recorder"):
        for t in range(10):
            rec.frame(_frame(t), t)
    rec.close()
    assert 0 < rec.frames < 10
    assert len(read_stream(path)) == rec.frames + 1
    assert sum("recording full" in m for m in caplog.messages) == 1


def test_bad_place_and_bad_first_message(tmp_path: Path) -> None:
    with pytest.raises(FileFormatError, match="cannot write"):
        IngestRecorder.open(tmp_path / "missing" / "s.stream", _open())
    with pytest.raises(InputError, match="starts with an Open"):
        IngestRecorder.open(tmp_path / "s.stream", _frame(0))  # type: ignore[arg-type]
