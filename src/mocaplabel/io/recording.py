"""The one in-memory type for a marker recording, whatever file it came from."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt

from mocaplabel.errors import InputError

FloatArray = npt.NDArray[np.float64]

#: Prefix of channels that carry no label (Vicon's convention for unlabeled reconstructions).
UNLABELED_PREFIX = "*"


def split_label(label: str) -> tuple[str, str]:
    """Split a ``Subject:Marker`` label into ``(subject, marker)``; subject is ``""`` if absent."""
    subject, sep, marker = label.partition(":")
    if not sep:
        return "", label
    return subject, marker


def is_unlabeled(label: str) -> bool:
    """True for channels such as ``*12`` (and empty labels) that name no marker."""
    return label == "" or split_label(label)[1].startswith(UNLABELED_PREFIX)


@dataclass(frozen=True, eq=False)
class Recording:
    """Marker trajectories: ``positions[t, n]`` is marker ``labels[n]`` at frame ``t``.

    Positions are millimetres, shape ``(T, N, 3)``, NaN where the marker is missing.
    ``residuals`` has shape ``(T, N)`` and follows the C3D convention: ``> 0`` measured,
    ``0`` recovered/interpolated, ``-1`` missing. ``first_frame`` is the source's number of
    frame 0 (the C3D header's first frame, 1-based by the standard; a TRC file's first Frame#),
    so frame ``t`` is the take's frame ``first_frame + t``.
    """

    labels: tuple[str, ...]
    positions: FloatArray
    rate: float
    residuals: FloatArray = field(default=None)  # type: ignore[arg-type]
    source: str = ""
    first_frame: int = 1

    def __post_init__(self) -> None:
        pos = np.asarray(self.positions, dtype=np.float64)
        if pos.ndim != 3 or pos.shape[2] != 3:
            raise InputError(f"positions must have shape (T, N, 3), got {pos.shape}")
        if pos.shape[1] != len(self.labels):
            raise InputError(
                f"{len(self.labels)} labels for {pos.shape[1]} point channels in positions"
            )
        if not np.isfinite(self.rate) or self.rate <= 0:
            raise InputError(f"frame rate must be a positive number, got {self.rate!r}")
        if int(self.first_frame) != self.first_frame or self.first_frame < 0:
            raise InputError(f"first frame must be a whole number >= 0, got {self.first_frame!r}")
        object.__setattr__(self, "first_frame", int(self.first_frame))
        object.__setattr__(self, "positions", pos)
        object.__setattr__(self, "labels", tuple(str(x) for x in self.labels))
        if self.residuals is None:
            res = np.where(np.isnan(pos).any(axis=2), -1.0, 1.0)
        else:
            res = np.asarray(self.residuals, dtype=np.float64)
            if res.shape != pos.shape[:2]:
                raise InputError(f"residuals must have shape {pos.shape[:2]}, got {res.shape}")
        object.__setattr__(self, "residuals", res)

    # --- shape ---------------------------------------------------------------------------
    @property
    def n_frames(self) -> int:
        return int(self.positions.shape[0])

    @property
    def n_points(self) -> int:
        """Number of point channels (labeled markers and unlabeled ones)."""
        return int(self.positions.shape[1])

    @property
    def duration(self) -> float:
        return self.n_frames / self.rate

    # --- labels --------------------------------------------------------------------------
    @property
    def subjects(self) -> tuple[str, ...]:
        """Subject of each channel (``""`` when the label has no ``Subject:`` prefix)."""
        return tuple(split_label(x)[0] for x in self.labels)

    @property
    def marker_names(self) -> tuple[str, ...]:
        """Marker name of each channel, without the subject prefix."""
        return tuple(split_label(x)[1] for x in self.labels)

    @property
    def labeled(self) -> npt.NDArray[np.bool_]:
        """Mask of channels that name a marker (not ``*N`` or empty)."""
        return np.array([not is_unlabeled(x) for x in self.labels], dtype=bool)

    def subject_names(self) -> tuple[str, ...]:
        """Distinct subjects of the labeled channels, in order of first appearance."""
        seen: dict[str, None] = {}
        for label, keep in zip(self.labels, self.labeled, strict=True):
            if keep:
                seen.setdefault(split_label(label)[0], None)
        return tuple(seen)

    def select(self, channels: Sequence[int] | npt.NDArray[np.integer]) -> Recording:
        """A recording of only the given channels (in that order)."""
        idx = np.asarray(channels, dtype=np.intp)
        return Recording(
            labels=tuple(self.labels[i] for i in idx),
            positions=self.positions[:, idx],
            rate=self.rate,
            residuals=self.residuals[:, idx],
            source=self.source,
            first_frame=self.first_frame,
        )

    def subject(self, name: str) -> Recording:
        """The labeled channels of one subject."""
        idx = [
            i
            for i, (label, keep) in enumerate(zip(self.labels, self.labeled, strict=True))
            if keep and split_label(label)[0] == name
        ]
        if not idx:
            raise InputError(f"no subject {name!r} in {self.source or 'recording'}")
        return self.select(idx)

    def frames(self, start: int, stop: int | None = None) -> Recording:
        """A recording of frames ``start:stop`` (``first_frame`` follows ``start``)."""
        offset = range(self.n_frames)[start:stop].start if self.n_frames else 0
        return Recording(
            labels=self.labels,
            positions=self.positions[start:stop],
            rate=self.rate,
            residuals=self.residuals[start:stop],
            source=self.source,
            first_frame=self.first_frame + offset,
        )

    def with_subject(self, name: str) -> Recording:
        """The same channels renamed ``name:Marker`` (unlabeled channels are kept as they are)."""
        labels = tuple(x if is_unlabeled(x) else f"{name}:{split_label(x)[1]}" for x in self.labels)
        return Recording(
            labels, self.positions, self.rate, self.residuals, self.source, self.first_frame
        )
