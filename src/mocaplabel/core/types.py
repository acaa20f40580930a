"""Types shared by every labeler: the per-frame result and the labeler interface.

Flag bits follow OptiTrack NatNet's marker ``params`` so users recognise them (docs/design.md §3).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np
import numpy.typing as npt

from mocaplabel.errors import InputError

FLAG_OCCLUDED = 0x01  #: no data this frame
FLAG_MEASURED = 0x02  #: position is an input point
FLAG_RECOVERED = 0x04  #: position estimated by the model
FLAG_HAS_MODEL = 0x08  #: marker belongs to a trained model
FLAG_UNLABELED = 0x10  #: point carries no label

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.intp]


@dataclass(frozen=True, eq=False)
class FrameResult:
    """What a labeler says about one frame.

    For each of the labeler's ``M`` markers (in the order of :attr:`Labeler.labels`):
    ``positions`` ``(M, 3)`` (NaN when occluded), ``flags`` ``(M,)`` NatNet bits,
    ``point_index`` ``(M,)`` index of the input point the marker took (``-1`` if none),
    ``confidence`` ``(M,)`` in ``[0, 1]``. ``unlabeled`` lists the input point indices that got
    no label.
    """

    positions: FloatArray
    flags: npt.NDArray[np.uint8]
    point_index: IntArray
    confidence: FloatArray
    unlabeled: IntArray

    def __post_init__(self) -> None:
        m = self.positions.shape[0]
        if self.positions.shape != (m, 3):
            raise InputError(f"positions must be (M, 3), got {self.positions.shape}")
        for name in ("flags", "point_index", "confidence"):
            if getattr(self, name).shape != (m,):
                raise InputError(f"{name} must have shape ({m},)")

    @property
    def measured(self) -> npt.NDArray[np.bool_]:
        return (self.flags & FLAG_MEASURED) != 0

    @property
    def recovered(self) -> npt.NDArray[np.bool_]:
        return (self.flags & FLAG_RECOVERED) != 0

    @staticmethod
    def from_assignment(
        points: FloatArray,
        point_index: IntArray,
        recovered: FloatArray | None = None,
        confidence: FloatArray | None = None,
    ) -> FrameResult:
        """Build a result from a marker→point assignment (``-1`` = none).

        ``recovered`` ``(M, 3)`` gives model estimates for unassigned markers (NaN where none).
        """
        m = point_index.shape[0]
        has = point_index >= 0
        pos = np.full((m, 3), np.nan)
        pos[has] = points[point_index[has]]
        flags = np.full(m, FLAG_HAS_MODEL | FLAG_OCCLUDED, dtype=np.uint8)
        flags[has] = FLAG_HAS_MODEL | FLAG_MEASURED
        if recovered is not None:
            rec = ~has & np.isfinite(recovered).all(axis=1)
            pos[rec] = recovered[rec]
            flags[rec] = FLAG_HAS_MODEL | FLAG_RECOVERED
        if confidence is None:
            confidence = has.astype(np.float64)
        taken = np.zeros(points.shape[0], dtype=bool)
        taken[point_index[has]] = True
        return FrameResult(
            positions=pos,
            flags=flags,
            point_index=point_index.astype(np.intp),
            confidence=np.asarray(confidence, dtype=np.float64),
            unlabeled=np.flatnonzero(~taken).astype(np.intp),
        )


@runtime_checkable
class Labeler(Protocol):
    """The interface every labeler implements, so evaluations run them side by side.

    Hyperparameters go to the constructor; :meth:`start` binds the labeler to a labeled first
    frame; :meth:`label` is then called once per following frame with that frame's unlabeled
    points ``(P, 3)`` in millimetres (rows in arbitrary order).
    """

    name: str

    @property
    def labels(self) -> tuple[str, ...]:
        """``Subject:Marker`` label of each output marker."""
        ...

    def start(self, labels: Sequence[str], first_frame: FloatArray, rate: float) -> None:
        """Start from a labeled frame: ``first_frame[m]`` is marker ``labels[m]`` (NaN = absent)."""
        ...

    def label(self, points: FloatArray) -> FrameResult:
        """Label the next frame's points."""
        ...


def check_points(points: object) -> FloatArray:
    """Validate one frame's point cloud: a finite ``(P, 3)`` float array."""
    try:
        arr = np.asarray(points, dtype=np.float64)
    except (TypeError, ValueError) as exc:  # strings, ragged rows
        raise InputError(f"a frame's points must be a (P, 3) float array: {exc}") from exc
    if arr.ndim != 2 or arr.shape[1] != 3:
        raise InputError(f"a frame's points must have shape (P, 3), got {arr.shape}")
    if not np.isfinite(arr).all():
        raise InputError("a frame's points must be finite (no NaN or Inf)")
    return arr
