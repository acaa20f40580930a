"""Marker recordings in and out: C3D and TRC files as :class:`Recording`.

>>> from mocaplabel.io import read, write_c3d
>>> rec = read("walk.c3d")          # doctest: +SKIP
>>> write_c3d("copy.c3d", rec)      # doctest: +SKIP

Every reader and writer raises only :class:`mocaplabel.errors.FileFormatError` (damaged or
unsupported file, naming it) or :class:`mocaplabel.errors.InputError` (a recording that cannot
be written). The C3D library (ezc3d) is an implementation detail of this package.
"""

from __future__ import annotations

import os
from pathlib import Path

from mocaplabel.errors import FileFormatError
from mocaplabel.io.c3d import read_c3d, write_c3d
from mocaplabel.io.model import read_model, write_model
from mocaplabel.io.recording import Recording, is_unlabeled, split_label
from mocaplabel.io.stream import StreamRecord, StreamWriter, iter_stream, read_stream
from mocaplabel.io.trc import read_trc, write_trc

__all__ = [
    "Recording",
    "StreamRecord",
    "StreamWriter",
    "is_unlabeled",
    "iter_stream",
    "read",
    "read_c3d",
    "read_model",
    "read_stream",
    "read_trc",
    "split_label",
    "write",
    "write_c3d",
    "write_model",
    "write_trc",
]


def read(path: str | os.PathLike[str]) -> Recording:
    """Read a ``.c3d`` or ``.trc`` file (chosen by suffix, case-insensitive)."""
    suffix = Path(path).suffix.lower()
    if suffix == ".c3d":
        return read_c3d(path)
    if suffix == ".trc":
        return read_trc(path)
    raise FileFormatError(path, f"unsupported file type {suffix or '(no suffix)'!r}")


def write(path: str | os.PathLike[str], recording: Recording) -> None:
    """Write a ``.c3d`` or ``.trc`` file (chosen by suffix, case-insensitive)."""
    suffix = Path(path).suffix.lower()
    if suffix == ".c3d":
        write_c3d(path, recording)
    elif suffix == ".trc":
        write_trc(path, recording)
    else:
        raise FileFormatError(path, f"cannot write file type {suffix or '(no suffix)'!r}")
