"""Make the inputs of ``mocaplabel label`` from any labeled take (``mocaplabel strip``).

The unlabeled take is the labeled one with its channel names taken away: every channel becomes
``*0``, ``*1``, ... in its order, with its positions and residuals as they were (``label`` takes
each frame's channels with data as that frame's points and ignores their names). Taken whole
(no start frame), a C3D take keeps everything else of it as well (groups, parameters, analog
samples, first-frame number: :func:`mocaplabel.io.write_c3d` with ``take``). The first-frame file
is the labeled channels of the take's first frame (or of the start frame), numbered as in the
take.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

from mocaplabel.errors import InputError
from mocaplabel.io import check_output, read, write, write_c3d
from mocaplabel.io.recording import UNLABELED_PREFIX, Recording

PathLike = str | os.PathLike[str]


@dataclass(frozen=True)
class StripSummary:
    """What :func:`strip_file` wrote: ``frames`` frames numbered from ``first_frame`` of
    ``channels`` unnamed channels to ``output``, and the ``labeled`` channels of its first
    frame to ``first_frame_path`` (empty when not asked for); ``kept_take``: the rest of the
    C3D take went with it."""

    output: str
    frames: int
    first_frame: int
    channels: int
    first_frame_path: str
    labeled: int
    kept_take: bool


def strip_file(
    labeled_path: PathLike,
    output: PathLike,
    *,
    first_frame_path: PathLike | None = None,
    start: int | None = None,
) -> StripSummary:
    """Write the unlabeled take of ``labeled_path`` (C3D or TRC) to ``output`` (by suffix) and,
    with ``first_frame_path``, its labeled first frame; ``start`` is the take's frame number
    (as ``mocaplabel inspect`` shows it) to begin at. Outputs are checked before anything is
    read (:func:`~mocaplabel.io.check_output`); :class:`InputError` when the take has no
    labeled channel or ``start`` is outside it."""
    if first_frame_path is not None and Path(first_frame_path).resolve() == Path(output).resolve():
        raise InputError(
            f"-o and --first-frame name the same file {str(output)!r}: the unlabeled take and "
            "its first frame are two files"
        )
    outputs = [output] + ([first_frame_path] if first_frame_path is not None else [])
    for path in outputs:
        check_output(path, inputs=[labeled_path])
    rec = read(labeled_path)
    if not rec.labeled.any():
        raise InputError(f"{labeled_path}: no labeled channel: it is not a labeled take")
    whole = start is None or start == rec.first_frame
    if not whole:
        assert start is not None
        last = rec.first_frame + rec.n_frames - 1
        if not rec.first_frame <= start <= last:
            raise InputError(
                f"{labeled_path}: --from {start} is outside its frames {rec.first_frame}-{last}"
            )
        rec = rec.frames(start - rec.first_frame)
    bare = Recording(
        tuple(f"{UNLABELED_PREFIX}{i}" for i in range(rec.n_points)),
        rec.positions,
        rec.rate,
        rec.residuals,
        str(output),
        rec.first_frame,
    )
    take = Path(labeled_path).suffix.lower() == ".c3d" and Path(output).suffix.lower() == ".c3d"
    kept = take and whole
    if kept:
        write_c3d(output, bare, take=labeled_path)
    else:
        write(output, bare)
    n_labeled = 0
    if first_frame_path is not None:
        first = rec.select([i for i, keep in enumerate(rec.labeled) if keep]).frames(0, 1)
        n_labeled = first.n_points
        write(first_frame_path, first)
    return StripSummary(
        str(output),
        rec.n_frames,
        rec.first_frame,
        rec.n_points,
        "" if first_frame_path is None else str(first_frame_path),
        n_labeled,
        kept,
    )


def format_strip(s: StripSummary, *, started: bool = False) -> str:
    """The lines ``mocaplabel strip`` prints (``started``: from ``--from``, a C3D take's analog
    samples, events and other groups are not carried, which it says)."""
    rest = "; the rest of the take kept" if s.kept_take else ""
    if started and not s.kept_take:
        rest = "; from --from on, the take's analog channels, events and groups are not kept"
    lines = [
        f"unlabeled: {s.output} ({s.frames} frames from frame {s.first_frame}, {s.channels} "
        f"channels{rest})"
    ]
    if s.first_frame_path:
        lines.append(f"first frame: {s.first_frame_path} ({s.labeled} labeled markers)")
    return "\n".join(lines)
