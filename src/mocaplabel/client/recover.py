"""``mocaplabel recover``: finishing the files a killed ``mocaplabel record`` (or server) left.

A recorder that is killed (SIGKILL, the machine losing power) never renames its stream file
into place: it stays as a hidden ``.NAME.XXXXXXXX.partial`` file beside the output (for
``record -o take.c3d``, the spool ``.take.c3d.stream.XXXXXXXX.partial``; the C3D, built only at
the end, was never written). :func:`recover` finishes such a file
(:func:`mocaplabel.io.recover.recover_stream`: cut after its last whole record, at the name it
was to have) and, when asked, writes the C3D of the labeled frames it holds
(:func:`mocaplabel.client.labeled_c3d.stream_to_c3d`), removing the temporary files the killed
recorder's C3D builder left beside it. The same works on a server's ingest recordings
(``record_dir``), which a server also finishes itself when it starts, and on any stream file
(its whole records copied to ``output``).

An existing file is never replaced unless ``force`` is given, and then the result says so.
Everything raises only :class:`~mocaplabel.errors.MocapLabelError` subclasses with a message
naming the file.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

from mocaplabel.errors import FileFormatError, InputError, MocapLabelError
from mocaplabel.io.recover import Recovery, find_partials, partial_target, recover_stream

from .labeled_c3d import DEFAULT_MAX_UNLABELED, C3DSummary, builder_leftovers, stream_to_c3d


@dataclass(frozen=True)
class Recovered:
    """What :func:`recover` did with one file: its ``recovery`` (the stream file), the ``c3d``
    written from it (when asked), whether that replaced a file (``c3d_replaced``), the
    temporary files of a killed C3D builder it ``removed``, and ``problem``: why the C3D asked
    for could not be written."""

    recovery: Recovery
    c3d: C3DSummary | None = None
    c3d_replaced: bool = False
    removed: tuple[Path, ...] = ()
    #: why the C3D asked for was not written (empty when all that was asked was done)
    problem: str = ""

    def format(self) -> str:
        lines = [self.recovery.format()]
        if self.problem:
            lines.append(f"the C3D was not written: {self.problem}")
        c3d = self.c3d
        if c3d is not None:
            extra = f" + {c3d.unlabeled_channels} unlabeled" if c3d.unlabeled_channels else ""
            line = (
                f"{c3d.path}: wrote the C3D of {c3d.frames} frames ({c3d.markers} markers{extra})"
            )
            if c3d.unlabeled_dropped:
                line += (
                    f"; {c3d.unlabeled_dropped} unlabeled points beyond --max-unlabeled not written"
                )
            if self.c3d_replaced:
                line += "; the file that had this name was replaced (--force)"
            lines.append(line)
        if self.removed:
            names = ", ".join(p.name for p in self.removed)
            lines.append(f"removed the killed recorder's temporary files: {names}")
        return "\n".join(lines)


def default_c3d(stream: str | os.PathLike[str]) -> Path:
    """The C3D a labeled stream file's recovery writes by default: ``take.c3d`` for the spool
    ``take.c3d.stream`` of ``record -o take.c3d``, else the stream file's name with ``.c3d``."""
    p = Path(stream)
    if p.name.lower().endswith(".c3d.stream"):
        return p.with_name(p.name[: -len(".stream")])
    return p.with_suffix(".c3d")


def recover(
    path: str | os.PathLike[str],
    output: str | os.PathLike[str] | None = None,
    *,
    c3d: str | os.PathLike[str] | bool = False,
    force: bool = False,
    max_unlabeled: int = DEFAULT_MAX_UNLABELED,
) -> Recovered:
    """Finish the stream file ``path`` (a writer's ``.partial`` file, or any stream file whose
    whole records go to ``output``) and, with ``c3d`` (True: :func:`default_c3d`, or a path),
    write the C3D of the labeled frames it holds. ``force``: replace files already at the
    outputs (else :class:`FileFormatError` naming them, and nothing is changed). A C3D that
    cannot be written (an ingest recording has no labels, a disk full) leaves the recovered
    stream file and says why in :attr:`Recovered.problem`."""
    src = Path(path)
    if not src.exists():
        raise FileFormatError(src, "no such file")
    target = Path(output) if output is not None else partial_target(src) or src
    c3d_path = None if c3d is False else default_c3d(target) if c3d is True else Path(c3d)
    if c3d_path is not None and c3d_path.exists() and not force:
        raise FileFormatError(c3d_path, "exists: not replaced (--force replaces it)")
    recovery = recover_stream(src, output, exists="replace" if force else "error")
    if c3d_path is None or recovery.path is None:
        return Recovered(recovery)
    if recovery.kind == "ingest":
        return Recovered(
            recovery,
            problem="this is an ingest recording (the unlabeled frames a server received), and "
            "a C3D needs labeled frames: replay it to a server (mocaplabel replay) and record "
            "that (mocaplabel record)",
        )
    replaced = c3d_path.exists()
    try:
        summary = stream_to_c3d(recovery.path, c3d_path, max_unlabeled=max_unlabeled)
    except MocapLabelError as exc:
        return Recovered(recovery, problem=str(exc))
    removed: list[Path] = []
    if partial_target(src) is not None:  # a killed recorder: its C3D builder's files are stale
        for leftover in builder_leftovers(c3d_path):
            leftover.unlink(missing_ok=True)
            removed.append(leftover)
    return Recovered(recovery, summary, replaced, tuple(removed))


def targets(paths: list[str]) -> list[Path]:
    """The files ``paths`` name: a file as it is, a folder as the writers' temporary files in
    it (:func:`~mocaplabel.io.recover.find_partials`). :class:`InputError` for a path that does
    not exist or a folder with nothing to recover."""
    out: list[Path] = []
    for text in paths:
        p = Path(text)
        if p.is_dir():
            found = find_partials(p)
            if not found:
                raise InputError(f"{p}: no file left by a killed writer (.NAME.XXXXXXXX.partial)")
            out.extend(found)
        elif p.exists():
            out.append(p)
        else:
            raise FileFormatError(p, "no such file or folder")
    return out
