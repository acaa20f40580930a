"""A session's labeled frames as a C3D file, written in memory bounded whatever the take's length.

Channels: one per labeled marker (``Subject:Marker``, in the first frame's order; residual
``> 0`` measured, ``0`` recovered, ``-1`` missing, as ``mocaplabel label`` writes), then at most
``max_unlabeled`` channels ``*0``, ``*1``, ... for unlabeled points. An unlabeled channel is a
slot, not a track id: a track keeps its channel while it is seen, and a channel whose track has
gone is handed to a new track once it has been empty for a frame (the longest-empty channel
first), so two tracks in one channel are always separated by a gap. A new track that finds every
channel taken is not written; its points are counted in ``unlabeled_dropped``. The stable ids
themselves are in the stream file (``mocaplabel record -o FILE.stream``).

Timeline: each frame sits at its source frame number (``source_frame``; when the capture system
sent none, one after the previous plus the frames the server ``skipped``), the first frame added
being the file's first frame (C3D header), so frames the server skipped (realtime mode) or never
got are gaps (every channel missing) and the file lasts as long as the take. A frame numbered
at or before the previous one, or more than :data:`MAX_GAP_S` seconds after it (the capture
restarted its count), is placed right after the previous one, the frames after it by their
numbers' distance to it, and counted in ``renumbered``.

:class:`LabeledC3DBuilder` takes frames one at a time. It keeps the frames in two temporary
files beside the output (the labeled channels, fixed width; the unlabeled points, one record
each) and :meth:`~LabeledC3DBuilder.finish` writes the C3D from them in blocks of
:data:`BLOCK_FRAMES` frames through :class:`mocaplabel.io.c3d.C3DWriter`, so memory holds one
block of ``markers + max_unlabeled`` channels, never the whole take.
:func:`stream_to_c3d` does the same from a labeled stream file.
"""

from __future__ import annotations

import logging
import os
import re
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import BinaryIO

import numpy as np
import numpy.typing as npt

from mocaplabel.errors import ConfigError, FileFormatError, InputError
from mocaplabel.io.c3d import C3DWriter
from mocaplabel.io.stream import iter_stream
from mocaplabel.protocol.limits import MAX_POINTS_PER_FRAME
from mocaplabel.protocol.messages import (
    FLAG_MEASURED,
    FLAG_RECOVERED,
    Description,
    LabeledFrame,
    Opened,
)

from .results import LabeledResult

log = logging.getLogger("mocaplabel.client.record")

#: Residual written for measured markers and unlabeled points (``mocaplabel.jobs`` uses the same).
MEASURED_RESIDUAL = 1.0
#: Longest gap (seconds of frames at the session's rate) kept as a gap in the timeline; a longer
#: jump of the source frame number is taken for a restarted count (see the module docstring).
MAX_GAP_S = 600.0
#: Default number of unlabeled channels in a recorded C3D (``--max-unlabeled``; channels, 0 to
#: :data:`MAX_UNLABELED_LIMIT`). Enough for the ghosts and unlabeled markers of several people
#: at once; beyond it, points of new tracks are dropped and counted.
DEFAULT_MAX_UNLABELED = 64
#: Largest ``max_unlabeled`` accepted: a frame never has more points than this.
MAX_UNLABELED_LIMIT = MAX_POINTS_PER_FRAME
#: Frames per block when the C3D is written at the end (the memory it takes: about
#: ``BLOCK_FRAMES x channels x 64`` bytes).
BLOCK_FRAMES = 2048
_NO_TRACK = -(2**40)  # no int32 track id
_UNLABELED_RECORD = np.dtype([("frame", "<i8"), ("channel", "<i4"), ("xyz", "<f4", (3,))])


def check_max_unlabeled(value: int) -> int:
    """``value`` as a valid ``max_unlabeled`` (an integer in 0..MAX_UNLABELED_LIMIT), else
    :class:`ConfigError`."""
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
        raise ConfigError(f"--max-unlabeled must be an integer, got {value!r}")
    if not 0 <= value <= MAX_UNLABELED_LIMIT:
        raise ConfigError(
            f"--max-unlabeled must be between 0 and {MAX_UNLABELED_LIMIT} channels, got {value}"
        )
    return int(value)


class UnlabeledChannels:
    """Assigns the unlabeled track ids of successive frames to at most ``capacity`` reusable
    channels (the rule is in the module docstring). :attr:`used` channels so far,
    :attr:`dropped` points not given a channel."""

    def __init__(self, capacity: int) -> None:
        self.capacity = check_max_unlabeled(capacity)
        self.dropped = 0
        self._frame = -1
        self._owner: dict[int, int] = {}  # track id -> its channel
        self._holder = np.full(self.capacity, _NO_TRACK, dtype=np.int64)  # channel -> track id
        self._last = np.full(self.capacity, -2, dtype=np.int64)  # channel -> frame last seen
        self._used = 0

    @property
    def used(self) -> int:
        """Channels opened so far (they are never closed)."""
        return self._used

    def skip(self, frames: int) -> None:
        """``frames`` frames with no point (a gap in the timeline) pass."""
        self._frame += frames

    def assign(self, ids: npt.ArrayLike) -> npt.NDArray[np.intp]:
        """Channels ``(U,)`` of the next frame's unlabeled points, given their track ``ids``
        ``(U,)``; -1 for a point dropped (no channel free, or an id twice in the frame)."""
        track = np.asarray(ids, dtype=np.int64).reshape(-1)
        self._frame += 1
        t = self._frame
        out = np.full(track.shape[0], -1, dtype=np.intp)
        new: list[int] = []
        for j, tid in enumerate(track.tolist()):
            ch = self._owner.get(tid)
            if ch is None:
                new.append(j)
            elif self._last[ch] < t:
                out[j] = ch
                self._last[ch] = t
            else:
                self.dropped += 1  # the same id twice in one frame
        for j in new:
            tid = int(track[j])
            if tid in self._owner:  # a new id twice in one frame
                self.dropped += 1
                continue
            ch = self._free_channel(t)
            if ch < 0:
                self.dropped += 1
                continue
            old = int(self._holder[ch])
            if old != _NO_TRACK and self._owner.get(old) == ch:
                del self._owner[old]
            self._holder[ch] = tid
            self._owner[tid] = ch
            self._last[ch] = t
            out[j] = ch
        return out

    def _free_channel(self, t: int) -> int:
        """A channel empty in the previous frame (the longest empty), a new one while under
        capacity, else -1."""
        if self._used:
            last = self._last[: self._used]
            best = int(np.argmin(last))
            if last[best] <= t - 2:
                return best
        if self._used < self.capacity:
            self._used += 1
            return self._used - 1
        return -1


@dataclass(frozen=True)
class C3DSummary:
    """What :meth:`LabeledC3DBuilder.finish` wrote: ``frames`` frames (``received`` labeled
    frames and the gaps between them) numbered from ``first_frame``, of ``markers`` labeled
    channels and ``unlabeled_channels`` ``*N`` channels to ``path``; ``unlabeled_dropped``
    unlabeled points that found no channel; ``renumbered`` frames placed after the previous one
    (module docstring)."""

    path: str
    frames: int
    markers: int
    unlabeled_channels: int
    unlabeled_dropped: int
    first_frame: int = 1
    received: int = 0
    renumbered: int = 0

    @property
    def gaps(self) -> int:
        """Frames of the file with no labeled frame (skipped or lost)."""
        return self.frames - self.received


class LabeledC3DBuilder:
    """Collect labeled frames (:meth:`add`) and write them as a C3D file to ``path``
    (:meth:`finish`) at ``rate`` Hz, with at most ``max_unlabeled`` unlabeled channels.

    The frames wait in two temporary files beside ``path`` (``.NAME.XXXX.labeled`` and
    ``.NAME.XXXX.unlabeled``), removed by :meth:`finish` and :meth:`discard`; nothing
    appears at ``path`` until the C3D is complete. Every frame must have the markers of the
    first (:class:`InputError` otherwise, and the frame is not taken).
    """

    def __init__(
        self,
        path: str | os.PathLike[str],
        rate: float,
        *,
        max_unlabeled: int = DEFAULT_MAX_UNLABELED,
    ) -> None:
        if not np.isfinite(rate) or rate <= 0:
            raise InputError(f"frame rate must be a positive number, got {rate!r}")
        self.path = Path(path)
        self.rate = float(rate)
        self.channels = UnlabeledChannels(max_unlabeled)
        self.labels: tuple[str, ...] | None = None
        #: Frames of the file so far (received and gaps), its first frame's number, frames taken
        self.frames = 0
        self.first_frame: int | None = None
        self.received = 0
        self.renumbered = 0
        self._base = 0  # the source number of file frame 0 (moves when a count restarts)
        self._max_gap = max(1, round(MAX_GAP_S * self.rate))
        self._block_points: list[int] = []  # unlabeled points kept, per block of BLOCK_FRAMES
        self._files: list[tuple[Path, BinaryIO]] = []
        for suffix in (".labeled", ".unlabeled"):
            try:
                fd, name = tempfile.mkstemp(
                    dir=self.path.parent, prefix=f".{self.path.name}.", suffix=suffix
                )
            except OSError as exc:
                self.discard()
                raise FileFormatError(self.path, f"cannot write: {exc.strerror or exc}") from exc
            self._files.append((Path(name), os.fdopen(fd, "w+b")))

    def add(self, result: LabeledResult) -> None:
        """Take one labeled frame as a subscriber received it, at its source frame number."""
        frame = result.source_frame
        if frame < 0:  # the capture system numbers no frame: count the skipped ones
            last = -1 if self.first_frame is None else self.first_frame + self.frames - 1
            frame = last + 1 + result.skipped
        self.add_arrays(
            result.labels,
            result.positions,
            result.flags,
            result.unlabeled,
            result.unlabeled_ids,
            frame=frame,
        )

    def add_arrays(
        self,
        labels: tuple[str, ...],
        positions: npt.ArrayLike,
        flags: npt.ArrayLike,
        unlabeled: npt.ArrayLike,
        unlabeled_ids: npt.ArrayLike,
        *,
        frame: int | None = None,
    ) -> None:
        """Take one frame: ``labels`` (M,) ``Subject:Marker``, ``positions`` (M, 3) and
        ``flags`` (M,) NatNet bits of its markers, ``unlabeled`` (U, 3) points and their track
        ids ``unlabeled_ids`` (U,); ``frame`` its number (default: the one after the last)."""
        if not self._files:
            raise InputError(f"{self.path}: the C3D builder is closed")
        if self.labels is None:
            self.labels = tuple(labels)
        elif labels != self.labels:
            raise InputError(f"frame {self.frames} has other markers than the first one")
        m = len(self.labels)
        p = np.asarray(positions, dtype=np.float32).reshape(m, 3)
        f = np.asarray(flags, dtype=np.uint8).reshape(m)
        finite = np.all(np.isfinite(p), axis=1)
        measured = ((f & FLAG_MEASURED) != 0) & finite
        recovered = ((f & FLAG_RECOVERED) != 0) & finite & ~measured
        row = np.empty((m, 4), dtype="<f4")
        row[:, :3] = p
        row[:, 3] = np.where(measured, MEASURED_RESIDUAL, np.where(recovered, 0.0, -1.0))
        upts = np.asarray(unlabeled, dtype=np.float32).reshape(-1, 3)
        self._gap(m, self._place(frame))
        cols = self.channels.assign(unlabeled_ids)
        if cols.shape[0] != upts.shape[0]:
            raise InputError(f"{upts.shape[0]} unlabeled points but {cols.shape[0]} ids")
        keep = cols >= 0
        rec = np.empty(int(np.count_nonzero(keep)), dtype=_UNLABELED_RECORD)
        rec["frame"] = self.frames
        rec["channel"] = cols[keep]
        rec["xyz"] = upts[keep]
        self._put(0, row.tobytes())
        if rec.size:
            self._put(1, rec.tobytes())
        block = self.frames // BLOCK_FRAMES
        if block == len(self._block_points):
            self._block_points.append(0)
        self._block_points[block] += rec.size
        self.frames += 1
        self.received += 1

    def _place(self, frame: int | None) -> int:
        """How many gap frames come before ``frame`` (numbered as the source numbers them)."""
        if self.first_frame is None:
            self.first_frame = max(0, frame if frame is not None else 1)
            self._base = self.first_frame
            return 0
        if frame is None:
            return 0
        gap = frame - (self._base + self.frames)
        if 0 <= gap <= self._max_gap:
            return gap
        self.renumbered += 1
        if self.renumbered == 1:
            log.warning(
                "%s: frame %d does not follow frame %d: placed after it, and the frames after "
                "it by their distance to it (the capture system restarted its frame count?)",
                self.path,
                frame,
                self._base + self.frames - 1,
            )
        self._base = frame - self.frames
        return 0

    def _gap(self, m: int, frames: int) -> None:
        """Write ``frames`` frames with every channel missing."""
        if frames <= 0:
            return
        row = np.zeros((m, 4), dtype="<f4")
        row[:, 3] = -1.0
        chunk = 4096
        for a in range(0, frames, chunk):
            self._put(0, np.tile(row, (min(chunk, frames - a), 1)).tobytes())
        self.channels.skip(frames)
        self.frames += frames
        while len(self._block_points) <= (self.frames - 1) // BLOCK_FRAMES:
            self._block_points.append(0)

    def _put(self, which: int, data: bytes) -> None:
        try:
            self._files[which][1].write(data)
        except OSError as exc:
            raise FileFormatError(self.path, f"cannot write: {exc.strerror or exc}") from exc

    def finish(self) -> C3DSummary:
        """Write the C3D file (atomically) and remove the temporary files. :class:`InputError`
        when no frame was added; :class:`FileFormatError` when the file cannot be written (the
        file at ``path``, if any, is then left as it was)."""
        try:
            if self.labels is None or self.frames == 0:
                raise InputError("no labeled frame was received: nothing to write")
            m, c = len(self.labels), self.channels.used
            labels = self.labels + tuple(f"*{i}" for i in range(c))
            (_, lab_fh), (_, unl_fh) = self._files
            try:
                lab_fh.flush()
                unl_fh.flush()
                lab_fh.seek(0)
                unl_fh.seek(0)
            except OSError as exc:
                raise FileFormatError(self.path, f"cannot write: {exc.strerror or exc}") from exc
            first = 1 if self.first_frame is None else self.first_frame
            with C3DWriter(self.path, labels, self.rate, self.frames, first_frame=first) as writer:
                for b, points in enumerate(self._block_points):
                    a = b * BLOCK_FRAMES
                    k = min(BLOCK_FRAMES, self.frames - a)
                    lab = np.fromfile(lab_fh, dtype="<f4", count=k * m * 4).reshape(k, m, 4)
                    unl = np.fromfile(unl_fh, dtype=_UNLABELED_RECORD, count=points)
                    if lab.shape[0] != k or unl.shape[0] != points:  # pragma: no cover
                        raise FileFormatError(self.path, "a temporary file was cut short")
                    pos = np.full((k, m + c, 3), np.nan)
                    res = np.full((k, m + c), -1.0)
                    pos[:, :m] = lab[:, :, :3]
                    res[:, :m] = lab[:, :, 3]
                    rows, cols = unl["frame"] - a, m + unl["channel"]
                    pos[rows, cols] = unl["xyz"]
                    res[rows, cols] = MEASURED_RESIDUAL
                    writer.write(pos, res)
        finally:
            self.discard()
        summary = C3DSummary(
            str(self.path),
            self.frames,
            m,
            c,
            self.channels.dropped,
            first,
            self.received,
            self.renumbered,
        )
        if summary.unlabeled_dropped:
            log.warning(
                "%s: %d unlabeled points found none of the %d unlabeled channels free "
                "(--max-unlabeled) and were not written",
                self.path,
                summary.unlabeled_dropped,
                self.channels.capacity,
            )
        return summary

    def discard(self) -> None:
        """Remove the temporary files (nothing is written). Idempotent."""
        files, self._files = self._files, []
        for path, fh in files:
            try:
                fh.close()
            finally:
                path.unlink(missing_ok=True)


def builder_leftovers(path: str | os.PathLike[str]) -> list[Path]:
    """The temporary files that a :class:`LabeledC3DBuilder` writing ``path`` left beside it
    (``.NAME.XXXXXXXX.labeled`` / ``.unlabeled``: a builder that was killed before
    :meth:`~LabeledC3DBuilder.finish` or :meth:`~LabeledC3DBuilder.discard`), sorted."""
    p = Path(path)
    pattern = re.compile(re.escape(f".{p.name}.") + r"[A-Za-z0-9_]{8}\.(labeled|unlabeled)")
    try:
        entries = list(p.parent.iterdir())
    except OSError:
        return []
    return sorted(e for e in entries if pattern.fullmatch(e.name) and e.is_file())


def stream_to_c3d(
    stream: str | os.PathLike[str],
    output: str | os.PathLike[str],
    *,
    max_unlabeled: int = DEFAULT_MAX_UNLABELED,
    rate: float | None = None,
) -> C3DSummary:
    """Write the labeled stream file ``stream`` (``opened``, ``description``, then the
    ``labeled_frame`` messages of one session, as ``mocaplabel record`` writes) as a C3D file
    at ``output``. The frame rate is the ``description``'s, else ``rate`` (Hz). A truncated last
    record (a writer that was killed) is skipped."""
    opened: Opened | None = None
    builder: LabeledC3DBuilder | None = None
    try:
        for record in iter_stream(stream, allow_truncated=True):
            msg = record.message
            if isinstance(msg, Opened) and opened is None:
                opened = msg
            elif isinstance(msg, Description) and rate is None:
                rate = msg.rate
            elif isinstance(msg, LabeledFrame):
                if opened is None:
                    raise FileFormatError(stream, "a labeled_frame comes before opened")
                if builder is None:
                    if rate is None:
                        raise FileFormatError(
                            stream, "no description message gives the frame rate: pass rate"
                        )
                    builder = LabeledC3DBuilder(output, rate, max_unlabeled=max_unlabeled)
                builder.add(LabeledResult.from_message(msg, opened.subjects))
        if builder is None:
            raise FileFormatError(stream, "no labeled frame in this stream file")
        return builder.finish()
    finally:
        if builder is not None:
            builder.discard()
