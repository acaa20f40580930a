"""Stable ids for unlabeled points across frames (docs/design.md §3: users complain when ids churn).

Each frame's unlabeled points are matched one-to-one to the tracks of the previous frames by the
optimal assignment (Hungarian, :func:`scipy.optimize.linear_sum_assignment`) of distances between
each track's constant-velocity prediction and the points, within a gate. A matched point keeps
its track's id; an unmatched point starts a new track with a fresh id. A track that finds no
point coasts for ``max_missed`` frames, then ends. Ids increase (wrapping only after 2**31 - 1),
so an id is not reused soon.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt
from scipy.optimize import linear_sum_assignment
from scipy.spatial.distance import cdist

from mocaplabel.errors import InputError

FloatArray = npt.NDArray[np.float64]
Int32Array = npt.NDArray[np.int32]

#: Largest id before the counter wraps to 0.
MAX_ID = 2**31 - 1


@dataclass(frozen=True)
class TrackParams:
    """``gate_mm``: largest distance (mm) between a track's prediction and its next point.
    ``max_missed``: frames a track without a point survives (its id is kept if it reappears).
    ``max_tracks``: bound on live tracks (the oldest-missed are dropped first)."""

    gate_mm: float = 60.0
    max_missed: int = 2
    max_tracks: int = 8192

    def __post_init__(self) -> None:
        if not np.isfinite(self.gate_mm) or self.gate_mm <= 0:
            raise InputError(f"gate_mm must be a positive distance, got {self.gate_mm!r}")
        if self.max_missed < 0:
            raise InputError(f"max_missed must be >= 0, got {self.max_missed}")
        if self.max_tracks < 1:
            raise InputError(f"max_tracks must be at least 1, got {self.max_tracks}")


class UnlabeledTracker:
    """Gives the unlabeled points of successive frames stable ``int32`` ids.

    Learned state (trailing underscore): ``positions_`` ``(K, 3)`` last position of each live
    track (mm), ``velocity_`` ``(K, 3)`` per-frame displacement, ``ids_`` ``(K,)``,
    ``missed_`` ``(K,)`` frames since each track last had a point.
    """

    def __init__(self, params: TrackParams | None = None, *, first_id: int = 0) -> None:
        self.params = params or TrackParams()
        if not 0 <= first_id <= MAX_ID:
            raise InputError(f"first_id must be in 0..{MAX_ID}, got {first_id}")
        self._next_id = first_id
        self.reset()

    def reset(self) -> None:
        """Forget every track (ids keep increasing, so old ids are not handed out again)."""
        self.positions_: FloatArray = np.empty((0, 3))
        self.velocity_: FloatArray = np.empty((0, 3))
        self.ids_: Int32Array = np.empty(0, dtype=np.int32)
        self.missed_: npt.NDArray[np.intp] = np.empty(0, dtype=np.intp)

    def _fresh(self, n: int) -> Int32Array:
        ids = (self._next_id + np.arange(n, dtype=np.int64)) % (MAX_ID + 1)
        self._next_id = int((self._next_id + n) % (MAX_ID + 1))
        return ids.astype(np.int32)

    def update(self, points: npt.ArrayLike) -> Int32Array:
        """Ids ``(U,)`` of this frame's unlabeled points ``(U, 3)`` (mm, finite, any order)."""
        pts = np.asarray(points, dtype=np.float64)
        if pts.ndim != 2 or pts.shape[1] != 3:
            raise InputError(f"unlabeled points must have shape (U, 3), got {pts.shape}")
        if not np.all(np.isfinite(pts)):
            raise InputError("unlabeled points must be finite")
        n, k = pts.shape[0], self.ids_.shape[0]
        ids = np.full(n, -1, dtype=np.int32)
        point_track = np.full(n, -1, dtype=np.intp)
        if n and k:
            predicted = self.positions_ + self.velocity_
            dist: FloatArray = cdist(predicted, pts)  # (K, U) distances, mm
            gate = self.params.gate_mm
            cost = np.where(dist <= gate, dist, gate * 1e3)
            rows, cols = linear_sum_assignment(cost)
            ok = dist[rows, cols] <= gate
            rows, cols = rows[ok], cols[ok]
            point_track[cols] = rows
            ids[cols] = self.ids_[rows]
        matched = point_track >= 0
        new = ~matched
        ids[new] = self._fresh(int(np.count_nonzero(new)))
        # Update matched tracks; carry unmatched ones (coasting on their velocity).
        track_hit = np.zeros(k, dtype=bool)
        track_hit[point_track[matched]] = True
        rows = point_track[matched]
        velocity = self.velocity_.copy()
        positions = self.positions_ + self.velocity_
        velocity[rows] = pts[matched] - self.positions_[rows]
        positions[rows] = pts[matched]
        missed = self.missed_ + 1
        missed[rows] = 0
        keep = ~track_hit & (missed <= self.params.max_missed)
        self.positions_ = np.concatenate([positions[rows], positions[keep], pts[new]])
        self.velocity_ = np.concatenate(
            [velocity[rows], velocity[keep], np.zeros((int(new.sum()), 3))]
        )
        self.ids_ = np.concatenate([self.ids_[rows], self.ids_[keep], ids[new]]).astype(np.int32)
        self.missed_ = np.concatenate(
            [missed[rows], missed[keep], np.zeros(int(new.sum()), dtype=np.intp)]
        )
        if self.ids_.shape[0] > self.params.max_tracks:
            order = np.argsort(self.missed_, kind="stable")[: self.params.max_tracks]
            self.positions_ = self.positions_[order]
            self.velocity_ = self.velocity_[order]
            self.ids_ = self.ids_[order]
            self.missed_ = self.missed_[order]
        return ids
