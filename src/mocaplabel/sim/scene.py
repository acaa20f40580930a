"""A multi-person test scene with ground truth: what the labelers see and what is true."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
import numpy.typing as npt

from mocaplabel.errors import InputError
from mocaplabel.io.recording import split_label

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.intp]

#: ``point_marker`` value of a ghost point.
GHOST = -1
#: ``point_marker`` value of padding beyond a frame's ``n_points``.
PAD = -2


@dataclass(frozen=True, eq=False)
class Scene:
    """Emitted unlabeled frames plus the truth about every point and every hidden marker.

    ``truth[t, m]`` is the true position of marker ``labels[m]`` at frame ``t`` whether or not it
    was emitted (NaN only where the source recording itself had no data). Frame ``t`` emitted
    ``n_points[t]`` points, stored in ``points[t, :n_points[t]]`` (the rest is NaN padding) in
    arbitrary order; ``point_marker[t, p]`` is the marker index of point ``p`` or :data:`GHOST`;
    ``point_noise[t, p]`` is the noise drawn for it, so ``points = truth[marker] + noise`` exactly.
    """

    labels: tuple[str, ...]
    rate: float
    truth: FloatArray
    points: FloatArray
    n_points: IntArray
    point_marker: IntArray
    point_noise: FloatArray
    params: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        t, m, _ = self.truth.shape
        if len(self.labels) != m:
            raise InputError(f"{len(self.labels)} labels for {m} markers in truth")
        if self.points.shape[:1] != (t,) or self.points.shape[2:] != (3,):
            raise InputError(f"points must be (T, P, 3) with T={t}, got {self.points.shape}")
        p = self.points.shape[1]
        if self.point_marker.shape != (t, p) or self.point_noise.shape != (t, p, 3):
            raise InputError("point_marker/point_noise do not match points")
        if self.n_points.shape != (t,):
            raise InputError("n_points must have one entry per frame")

    @property
    def n_frames(self) -> int:
        return int(self.truth.shape[0])

    @property
    def n_markers(self) -> int:
        return int(self.truth.shape[1])

    @property
    def subjects(self) -> tuple[str, ...]:
        """Distinct subject names, in marker order."""
        return tuple(dict.fromkeys(split_label(x)[0] for x in self.labels))

    @property
    def marker_subject(self) -> IntArray:
        """Index into :attr:`subjects` of each marker."""
        index = {s: i for i, s in enumerate(self.subjects)}
        return np.array([index[split_label(x)[0]] for x in self.labels], dtype=np.intp)

    def frame(self, t: int) -> FloatArray:
        """The unlabeled points emitted at frame ``t``, shape ``(P_t, 3)``."""
        return self.points[t, : self.n_points[t]]

    def frame_truth(self, t: int) -> IntArray:
        """Marker index (or :data:`GHOST`) of each point of :meth:`frame`."""
        return self.point_marker[t, : self.n_points[t]]

    @property
    def visible(self) -> npt.NDArray[np.bool_]:
        """``(T, M)``: marker ``m`` was emitted as a point at frame ``t``."""
        vis = np.zeros((self.n_frames, self.n_markers), dtype=bool)
        tt, pp = np.nonzero(self.point_marker >= 0)
        vis[tt, self.point_marker[tt, pp]] = True
        return vis

    def first_frame(self) -> FloatArray:
        """The labeled first frame a labeler starts from: true positions of visible markers."""
        first: FloatArray = self.truth[0].copy()
        first[~self.visible[0]] = np.nan
        idx = self.point_marker[0, : self.n_points[0]]
        real = idx >= 0
        first[idx[real]] = self.points[0, : self.n_points[0]][real]
        return first
