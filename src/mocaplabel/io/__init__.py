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
import tempfile
from collections.abc import Iterable
from pathlib import Path

from mocaplabel.errors import FileFormatError, InputError
from mocaplabel.io.c3d import read_c3d, write_c3d
from mocaplabel.io.model import read_model, write_model
from mocaplabel.io.recording import Recording, is_unlabeled, split_label
from mocaplabel.io.stream import StreamRecord, StreamWriter, iter_stream, read_stream
from mocaplabel.io.trc import read_trc, write_trc

__all__ = [
    "WRITABLE_SUFFIXES",
    "Recording",
    "StreamRecord",
    "StreamWriter",
    "check_output",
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

#: The recording files :func:`write` makes, by suffix (case-insensitive).
WRITABLE_SUFFIXES = (".c3d", ".trc")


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


def check_output(
    path: str | os.PathLike[str], *, inputs: Iterable[str | os.PathLike[str]] = ()
) -> Path:
    """Check, before any work is done, that :func:`write` can make ``path``: a ``.c3d`` or
    ``.trc`` name in a folder that exists and takes a new file (tried with an empty temporary
    file, removed), else :class:`FileFormatError` naming it; and none of ``inputs`` (the files
    it is made from, which it would replace), else :class:`InputError`."""
    p = Path(path)
    suffix = p.suffix.lower()
    if suffix not in WRITABLE_SUFFIXES:
        raise FileFormatError(
            path,
            f"cannot write file type {suffix or '(no suffix)'!r}: the output must end in "
            + " or ".join(WRITABLE_SUFFIXES),
        )
    for source in inputs:
        if _same_file(p, Path(source)):
            raise InputError(
                f"the output {str(path)!r} is the input {str(source)!r}: it would be replaced; "
                "write the output to another file"
            )
    if p.is_dir():
        raise FileFormatError(path, "cannot write file: it is a folder")
    if not p.parent.is_dir():
        raise FileFormatError(
            path, f"cannot write file: the folder {str(p.parent)!r} does not exist"
        )
    try:
        fd, probe = tempfile.mkstemp(dir=p.parent, prefix=f".{p.name}.", suffix=".check")
        os.close(fd)
        os.unlink(probe)
    except OSError as exc:
        raise FileFormatError(path, f"cannot write file: {exc.strerror or exc}") from exc
    return p


def _same_file(a: Path, b: Path) -> bool:
    try:
        return os.path.samefile(a, b)
    except OSError:  # one of them does not exist (yet)
        return a.resolve() == b.resolve()
