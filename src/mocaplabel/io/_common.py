"""Helpers shared by the C3D and TRC codecs: label clean-up and atomic file replacement."""

from __future__ import annotations

import logging
import os
import tempfile
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path

from mocaplabel.errors import FileFormatError, InputError
from mocaplabel.io.recording import UNLABELED_PREFIX

#: The one logger of the io package.
logger = logging.getLogger("mocaplabel.io")


def _current_umask() -> int:
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


#: Mode of the files written (0o666 less the umask).
FILE_MODE = 0o666 & ~_current_umask()


def clean_labels(raw: Sequence[str], source: object) -> tuple[str, ...]:
    """Strip labels, name empty ones ``*N`` (N = channel index) and make duplicates unique.

    Duplicates get ``_2``, ``_3``, ... in channel order (``LFHD``, ``LFHD_2``), skipping any
    name already taken, so the result is deterministic; each rename is logged as a warning.
    """
    labels = [str(x).strip() for x in raw]
    for i, label in enumerate(labels):
        if not label:
            labels[i] = f"{UNLABELED_PREFIX}{i}"
            logger.warning("%s: channel %d has no label, named it %s", source, i, labels[i])
    taken = set(labels)
    seen: set[str] = set()
    for i, label in enumerate(labels):
        if label not in seen:
            seen.add(label)
            continue
        n = 2
        while f"{label}_{n}" in taken:
            n += 1
        new = f"{label}_{n}"
        taken.add(new)
        seen.add(new)
        labels[i] = new
        logger.warning("%s: duplicate label %r on channel %d renamed %r", source, label, i, new)
    return tuple(labels)


def check_labels_writable(labels: Sequence[str], fmt: str) -> None:
    """Labels must survive a write and a read unchanged: ASCII, no surrounding or control
    whitespace, not empty, unique."""
    seen: set[str] = set()
    for i, label in enumerate(labels):
        if not label or label != label.strip():
            raise InputError(f"label {i} ({label!r}) is empty or has surrounding whitespace")
        if not label.isascii() or not label.isprintable():
            raise InputError(f"label {i} ({label!r}) must be printable ASCII for {fmt}")
        if label in seen:
            raise InputError(f"label {label!r} appears twice; labels must be unique")
        seen.add(label)


@contextmanager
def atomic_target(path: Path, suffix: str) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; on success it replaces ``path`` atomically
    (``os.replace``), on any error it is removed and ``path`` is left as it was."""
    try:
        fd, name = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=suffix)
        os.close(fd)
    except OSError as exc:
        raise FileFormatError(path, f"cannot write file: {exc.strerror or exc}") from exc
    tmp = Path(name)
    try:
        yield tmp
        os.chmod(tmp, FILE_MODE)
        os.replace(tmp, path)
    except OSError as exc:
        tmp.unlink(missing_ok=True)
        raise FileFormatError(path, f"cannot write file: {exc.strerror or exc}") from exc
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
