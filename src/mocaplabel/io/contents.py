"""What a recording file holds, per label: measured, recovered and missing samples, and the
frames where the label has a position (``mocaplabel inspect``).

A sample follows the C3D residual convention (:class:`~mocaplabel.io.recording.Recording`):
measured when its residual is ``> 0``, recovered (interpolated) when it is ``0``, missing when it
is negative or the position is NaN. A TRC file has no residuals: its samples are measured or
missing.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from mocaplabel.io import _c3dbin, read
from mocaplabel.io.recording import Recording


@dataclass(frozen=True)
class LabelCounts:
    """One channel: its samples by kind, and the first and last frame numbers where it has a
    position (measured or recovered; ``-1`` when it has none)."""

    label: str
    measured: int
    recovered: int
    missing: int
    first: int
    last: int


@dataclass(frozen=True)
class FileContents:
    """A recording file: its kind, frames (numbered from ``first_frame``), rate, every
    channel's :class:`LabelCounts`, and for a C3D its analog channels and parameter groups."""

    path: str
    kind: str
    frames: int
    first_frame: int
    rate: float
    labels: tuple[LabelCounts, ...]
    analog_channels: int = 0
    groups: tuple[str, ...] = ()

    @property
    def last_frame(self) -> int:
        return self.first_frame + self.frames - 1


def label_counts(recording: Recording) -> tuple[LabelCounts, ...]:
    """Every channel's :class:`LabelCounts`, in channel order."""
    finite = np.isfinite(recording.positions).all(axis=2)
    res = recording.residuals
    measured = finite & (res > 0)
    recovered = finite & (res == 0)
    present = measured | recovered
    frames = recording.first_frame + np.arange(recording.n_frames)
    out = []
    for j, label in enumerate(recording.labels):
        seen = frames[present[:, j]]
        out.append(
            LabelCounts(
                label,
                int(measured[:, j].sum()),
                int(recovered[:, j].sum()),
                int(recording.n_frames - present[:, j].sum()),
                int(seen[0]) if seen.size else -1,
                int(seen[-1]) if seen.size else -1,
            )
        )
    return tuple(out)


def file_contents(path: str | os.PathLike[str]) -> FileContents:
    """Read ``path`` (C3D or TRC) and count what it holds (errors as :func:`mocaplabel.io.read`)."""
    p = Path(path)
    rec = read(p)
    analog = 0
    groups: tuple[str, ...] = ()
    kind = p.suffix.lower().lstrip(".").upper()
    if kind == "C3D":
        layout = _c3dbin.inspect(p)
        used = layout.ints("ANALOG", "USED")
        analog = used[0] & 0xFFFF if used else 0
        groups = tuple(g.name for g in layout.groups)
    return FileContents(
        str(p), kind, rec.n_frames, rec.first_frame, rec.rate, label_counts(rec), analog, groups
    )
