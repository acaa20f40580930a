"""Finishing the stream files a killed writer left behind.

A :class:`~mocaplabel.io.stream.StreamWriter` writes to a hidden temporary file beside its
target, ``.NAME.XXXXXXXX.partial``, and renames it to ``NAME`` when it is closed. A process
killed before that (SIGKILL, the machine losing power, the out-of-memory killer) leaves the
``.partial`` file: a valid stream file up to its last whole record, perhaps followed by a record
cut short. :func:`recover_stream` makes it a finished stream file: it cuts the file after its
last whole record and gives it its name, without ever replacing a file silently (``exists``
says what to do when the name is taken, and the :class:`Recovery` says what was done).

A ``.partial`` file that a writer still holds open (a running server's recording, a running
``mocaplabel record``) is locked (:func:`~mocaplabel.io.stream.is_locked`) and is never
touched. Everything here raises only :class:`~mocaplabel.errors.FileFormatError`, naming the
file and saying what is wrong (not a stream file, a name taken, the file being written).

>>> for partial in find_partials("takes"):                  # doctest: +SKIP
...     print(recover_stream(partial, exists="rename").format())
"""

from __future__ import annotations

import contextlib
import errno
import os
import re
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

from mocaplabel.errors import FileFormatError
from mocaplabel.io.stream import HEADER_BYTES, StreamCheck, check_stream, is_locked
from mocaplabel.protocol.codec import TYPE_NAMES

#: What :func:`recover_stream` does when the file's name is taken: refuse (``"error"``),
#: replace that file (``"replace"``, and the :class:`Recovery` says so), or give the recovered
#: file a free name beside it (``"rename"``: ``NAME-recovered.stream``, ``-recovered-2``, ...).
Exists = Literal["error", "replace", "rename"]
#: ``.NAME.XXXXXXXX.partial``: a writer's temporary file (``tempfile.mkstemp`` adds 8 characters).
_PARTIAL = re.compile(r"\.(?P<name>.+)\.[A-Za-z0-9_]{8}\.partial")
_FILE_MODE = 0o666
#: Most ``-recovered-N`` names tried before giving up.
_MAX_NAMES = 1000


def partial_target(path: str | os.PathLike[str]) -> Path | None:
    """The file the writer's temporary file at ``path`` was to become (``.NAME.XXXXXXXX.partial``
    → ``NAME``, in the same folder), or None when ``path`` is not named so."""
    p = Path(path)
    found = _PARTIAL.fullmatch(p.name)
    return None if found is None else p.with_name(found.group("name"))


def find_partials(folder: str | os.PathLike[str]) -> list[Path]:
    """The writers' temporary files in ``folder`` (not in its subfolders), sorted by name; none
    when the folder does not exist."""
    try:
        entries = list(Path(folder).iterdir())
    except OSError:
        return []
    return sorted(p for p in entries if partial_target(p) is not None and p.is_file())


@dataclass(frozen=True)
class Recovery:
    """What :func:`recover_stream` did with ``source``.

    ``path``: the finished stream file, None when nothing could be kept (no whole record:
    ``source`` was removed). It holds ``records`` records, ``frames`` of them frames
    (``frame`` or ``labeled_frame``), of a ``kind`` of recording: ``"ingest"`` (an ``open``
    first: a server's recording of a session's input), ``"labeled"`` (an ``opened`` first:
    ``mocaplabel record``), or ``"stream"``. ``session``: the session named by that first
    message. ``cut`` bytes after the last whole record were dropped: ``problem`` says what they
    were. ``wanted``: the name it was to have, when that was taken and ``path`` is another;
    ``replaced``: a file at ``path`` was replaced (asked for)."""

    source: Path
    path: Path | None
    records: int
    frames: int
    kind: str
    session: str
    cut: int
    problem: str
    wanted: Path | None = None
    replaced: bool = False

    def format(self) -> str:
        """One line saying what was recovered, where, and what was lost."""
        if self.path is None:
            return f"{self.source}: no whole record to recover ({self.problem}); removed"
        what, held = {
            "ingest": ("ingest recording", f"its open and {self.frames} frames"),
            "labeled": ("labeled recording", f"{self.frames} labeled frames"),
        }.get(self.kind, ("stream file", f"{self.records} records, {self.frames} frames"))
        of = f" of session {self.session!r}" if self.session else ""
        text = f"{self.path}: recovered {what}{of}, {held}"
        if self.path != self.source:
            text += f", from {self.source.name}"
        if self.cut:
            text += (
                f"; the {self.cut} bytes after its last whole record were dropped ({self.problem})"
            )
        if self.wanted is not None:
            text += f"; {self.wanted.name} exists and was left as it is"
        if self.replaced:
            text += "; the file that had this name was replaced"
        return text


def recover_stream(
    source: str | os.PathLike[str],
    output: str | os.PathLike[str] | None = None,
    *,
    exists: Exists = "error",
) -> Recovery:
    """Make the stream file ``source`` a finished one at ``output``, keeping every whole record.

    ``source`` is a writer's temporary file (``.NAME.XXXXXXXX.partial``: it is cut after its
    last whole record and moved to ``output``, by default ``NAME``) or any stream file (it is
    left as it is and its whole records are copied to ``output``; without ``output`` it is cut
    in place, which needs ``exists="replace"`` when there is something to cut). ``exists``:
    what to do when ``output`` is taken (:data:`Exists`). A temporary file with no whole record
    is removed (nothing in it can be read). :class:`FileFormatError` when ``source`` is not a
    stream file, is still being written (locked), or ``output`` is taken with
    ``exists="error"``."""
    src = Path(source)
    target = partial_target(src)
    if is_locked(src):
        raise FileFormatError(
            src, "is being written by a running process (it holds the file's lock): left as it is"
        )
    check = _check(src, temporary=target is not None)
    if check.records == 0:
        if target is None:
            raise FileFormatError(src, f"holds no whole record ({check.problem or 'empty'})")
        src.unlink(missing_ok=True)
        return _recovery(check, None, cut=check.size - HEADER_BYTES)
    cut = check.size - check.end
    dest = Path(output) if output is not None else (target or src)
    if dest == src:
        if target is not None:
            raise FileFormatError(src, "a writer's temporary file cannot be its own output")
        if cut and exists != "replace":
            raise FileFormatError(
                src,
                f"{cut} bytes after its last whole record ({check.problem}): give an output "
                "to write its whole records there, or allow replacing the file itself to cut it",
            )
        if cut:
            _truncate(src, check.end)
        return _recovery(check, src, cut=cut, replaced=bool(cut))
    if target is not None:
        _truncate(src, check.end)
        _chmod(src)
        placed, replaced = _place(src, dest, exists)
    else:
        temp = _copy_prefix(src, dest, check.end)
        try:
            placed, replaced = _place(temp, dest, exists)
        finally:
            temp.unlink(missing_ok=True)
    return _recovery(
        check, placed, cut=cut, wanted=dest if placed != dest else None, replaced=replaced
    )


def _check(src: Path, *, temporary: bool) -> StreamCheck:
    """``check_stream``, also for a temporary file too short for its header (a writer killed
    before it wrote it): that one holds no record."""
    try:
        size = src.stat().st_size
    except OSError as exc:
        raise FileFormatError(src, f"cannot read file: {exc.strerror or exc}") from exc
    if temporary and size < HEADER_BYTES:
        return StreamCheck(src, size, 0, 0, "the writer stopped before its header", False, {}, None)
    return check_stream(src)


def _recovery(
    check: StreamCheck,
    path: Path | None,
    *,
    cut: int,
    wanted: Path | None = None,
    replaced: bool = False,
) -> Recovery:
    first = check.first
    name = "" if first is None else TYPE_NAMES[type(first)]
    kind = {"open": "ingest", "opened": "labeled"}.get(name, "stream")
    frames = check.types.get("frame", 0) + check.types.get("labeled_frame", 0)
    session = str(getattr(first, "session", "") or "")
    problem = check.problem or ("" if not cut else "bytes after the last record")
    return Recovery(
        check.path, path, check.records, frames, kind, session, max(cut, 0), problem, wanted,
        replaced,
    )  # fmt: skip


def _truncate(path: Path, end: int) -> None:
    try:
        with open(path, "r+b") as fh:
            fh.truncate(end)
            fh.flush()
            os.fsync(fh.fileno())
    except OSError as exc:
        raise FileFormatError(path, f"cannot cut the file: {exc.strerror or exc}") from exc


def _chmod(path: Path) -> None:
    """The mode a finished stream file gets (a writer's temporary file is private)."""
    mask = os.umask(0o022)
    os.umask(mask)
    with contextlib.suppress(OSError):
        os.chmod(path, _FILE_MODE & ~mask)


def _copy_prefix(src: Path, dest: Path, end: int) -> Path:
    """The first ``end`` bytes of ``src`` in a new temporary file beside ``dest``."""
    try:
        fd, name = tempfile.mkstemp(dir=dest.parent, prefix=f".{dest.name}.", suffix=".recover")
        with os.fdopen(fd, "wb") as out, open(src, "rb") as fh:
            left = end
            while left:
                chunk = fh.read(min(left, 1 << 20))
                if not chunk:
                    raise OSError(errno.EIO, "the file got shorter while it was copied")
                out.write(chunk)
                left -= len(chunk)
            out.flush()
            os.fsync(out.fileno())
    except OSError as exc:
        raise FileFormatError(dest, f"cannot write file: {exc.strerror or exc}") from exc
    temp = Path(name)
    _chmod(temp)
    return temp


def _place(src: Path, dest: Path, exists: Exists) -> tuple[Path, bool]:
    """Move ``src`` to ``dest`` (or, with ``exists="rename"``, to the first free name beside
    it); returns where it went and whether a file there was replaced."""
    if exists == "replace":
        replaced = dest.exists()
        try:
            os.replace(src, dest)
        except OSError as exc:
            raise FileFormatError(dest, f"cannot write file: {exc.strerror or exc}") from exc
        return dest, replaced
    for candidate in _names(dest, exists):
        if _link(src, candidate):
            src.unlink(missing_ok=True)
            return candidate, False
    if exists == "error":
        raise FileFormatError(
            dest, "exists: not replaced (allow replacing it, or choose another output)"
        )
    raise FileFormatError(dest, f"no free name beside it after {_MAX_NAMES} tries")


def _names(dest: Path, exists: Exists) -> list[Path]:
    if exists == "error":
        return [dest]
    stem, suffix = (dest.stem, dest.suffix) if dest.suffix else (dest.name, "")
    return [dest] + [
        dest.with_name(f"{stem}-recovered{'' if k == 1 else f'-{k}'}{suffix}")
        for k in range(1, _MAX_NAMES)
    ]


def _link(src: Path, dest: Path) -> bool:
    """Give ``src`` the name ``dest`` if no file has it (atomically where the file system has
    hard links); False when the name is taken."""
    try:
        os.link(src, dest)
        return True
    except FileExistsError:
        return False
    except OSError as exc:
        if dest.exists():
            return False
        if exc.errno not in (errno.EPERM, errno.EXDEV, errno.ENOTSUP, errno.EMLINK, errno.EACCES):
            raise FileFormatError(dest, f"cannot write file: {exc.strerror or exc}") from exc
    try:  # no hard links here: a rename (the name was free a moment ago)
        os.rename(src, dest)
    except OSError as exc:
        raise FileFormatError(dest, f"cannot write file: {exc.strerror or exc}") from exc
    return True
