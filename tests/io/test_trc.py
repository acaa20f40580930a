"""TRC reading and writing: round trips, units, empty cells and damaged files."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from mocaplabel.errors import FileFormatError
from mocaplabel.io import read, read_trc, write_trc

from ._make import make_recording

HEADER = (
    "PathFileType\t4\t(X/Y/Z)\tx.trc\n"
    "DataRate\tCameraRate\tNumFrames\tNumMarkers\tUnits\tOrigDataRate\tOrigDataStartFrame\t"
    "OrigNumFrames\n"
    "{rate}\t{rate}\t{frames}\t2\t{units}\t{rate}\t1\t{frames}\n"
    "Frame#\tTime\tS:A\t\t\tS:B\t\t\n"
    "\t\tX1\tY1\tZ1\tX2\tY2\tZ2\n"
    "\n"
)


def _trc(path: Path, rows: list[str], frames: int = 2, units: str = "mm", rate: str = "60") -> Path:
    path.write_text(HEADER.format(rate=rate, frames=frames, units=units) + "\n".join(rows) + "\n")
    return path


def test_round_trip_exact_to_float32(tmp_path: Path) -> None:
    """write_trc then read_trc gives the labels, rate, positions and NaN gaps back exactly
    (float32); residuals become 1 for present points and -1 for missing ones."""
    rec = make_recording(n_frames=30, n_points=5, seed=7, rate=119.88)
    write_trc(tmp_path / "a.trc", rec)
    back = read_trc(tmp_path / "a.trc")
    assert back.labels == rec.labels and back.rate == rec.rate
    np.testing.assert_array_equal(np.float32(back.positions), np.float32(rec.positions))
    np.testing.assert_array_equal(back.residuals, np.where(rec.residuals < 0, -1.0, 1.0))


def test_empty_cells_are_nan_and_metres_converted(tmp_path: Path) -> None:
    """Units m are converted to mm; an empty cell makes its whole point missing; a trailing
    tab at the end of each row is accepted."""
    rows = ["1\t0\t1\t2\t3\t\t\t\t", "2\t0.0167\t1.5\t2\t3\t4\t\t6\t"]
    rec = read(_trc(tmp_path / "m.trc", rows, units="m"))
    assert rec.labels == ("S:A", "S:B") and rec.subjects == ("S", "S") and rec.rate == 60.0
    np.testing.assert_allclose(rec.positions[:, 0], [[1000, 2000, 3000], [1500, 2000, 3000]])
    assert np.isnan(rec.positions[:, 1]).all()


def test_ragged_row(tmp_path: Path) -> None:
    """A data row with a missing column is a FileFormatError naming the file and the line."""
    rows = ["1\t0\t1\t2\t3\t4\t5\t6", "2\t0.1\t1\t2\t3\t4\t5"]
    with pytest.raises(FileFormatError, match=r"ragged\.trc: line 8: 7 columns, expected 8"):
        read_trc(_trc(tmp_path / "ragged.trc", rows))


def test_frame_count_mismatch(tmp_path: Path) -> None:
    """Fewer rows than NumFrames (a truncated file) is a FileFormatError."""
    with pytest.raises(FileFormatError, match="NumFrames is 3"):
        read_trc(_trc(tmp_path / "short.trc", ["1\t0\t1\t2\t3\t4\t5\t6"], frames=3))


@pytest.mark.parametrize(
    ("change", "message"),
    [
        (lambda h: h.replace("PathFileType", "Hello"), "not a TRC file"),
        (lambda h: h.replace("\n60\t60\t", "\nfast\t60\t"), "not a number"),
        (lambda h: h.replace("\t2\tmm", "\t3\tmm"), "NumMarkers is 3"),
        (lambda h: h.replace("mm\t", "furlong\t"), "Units"),
        (lambda h: h.replace("Frame#", "Frame"), "Frame#"),
        (lambda h: h.split("\n", 2)[0], "truncated"),
    ],
)
def test_bad_header(tmp_path: Path, change: object, message: str) -> None:
    """Damaged headers (wrong magic, non-numeric rate, marker count not matching the names,
    unknown units, bad column line, truncated header) raise FileFormatError naming the file."""
    path = _trc(tmp_path / "bad.trc", ["1\t0\t1\t2\t3\t4\t5\t6", "2\t0.1\t1\t2\t3\t4\t5\t6"])
    assert callable(change)
    path.write_text(change(path.read_text()))
    with pytest.raises(FileFormatError, match=rf"bad\.trc.*{message}"):
        read_trc(path)


def test_non_numeric_cell(tmp_path: Path) -> None:
    """A cell that is not a number is a FileFormatError."""
    rows = ["1\t0\t1\t2\t3\t4\t5\t6", "2\t0.1\t1\tabc\t3\t4\t5\t6"]
    with pytest.raises(FileFormatError, match="not numeric"):
        read_trc(_trc(tmp_path / "nan.trc", rows))


def test_binary_and_missing_files(tmp_path: Path) -> None:
    """Bytes that are not UTF-8 text, and a missing file, raise FileFormatError."""
    (tmp_path / "bin.trc").write_bytes(b"\xff\xfe\x00garbage")
    with pytest.raises(FileFormatError, match=r"bin\.trc"):
        read_trc(tmp_path / "bin.trc")
    with pytest.raises(FileFormatError, match=r"gone\.trc"):
        read_trc(tmp_path / "gone.trc")


def test_duplicate_trc_labels_made_unique(tmp_path: Path) -> None:
    """Two markers with the same name read as NAME and NAME_2."""
    path = _trc(tmp_path / "d.trc", ["1\t0\t1\t2\t3\t4\t5\t6", "2\t0.1\t1\t2\t3\t4\t5\t6"])
    path.write_text(path.read_text().replace("S:B", "S:A"))
    assert read_trc(path).labels == ("S:A", "S:A_2")


def test_write_replaces_atomically(tmp_path: Path) -> None:
    """An existing file is replaced whole and no temporary file is left beside it."""
    target = tmp_path / "out.trc"
    target.write_text("old")
    write_trc(target, make_recording(n_frames=3, n_points=2))
    assert read_trc(target).n_frames == 3
    assert [p.name for p in tmp_path.iterdir()] == ["out.trc"]
