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
from numba import njit
from scipy.optimize import linear_sum_assignment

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
        gate = float(self.params.gate_mm)
        rows = cols = np.zeros(0, dtype=np.intp)
        dist = np.zeros((k, n))
        if n and k:
            dist, cost = _gated(self.positions_, self.velocity_, pts, gate)
            rows, cols = linear_sum_assignment(cost)
        ids, self.positions_, self.velocity_, self.ids_, self.missed_, self._next_id = _advance(
            pts,
            np.asarray(rows, dtype=np.intp),
            np.asarray(cols, dtype=np.intp),
            dist,
            self.positions_,
            self.velocity_,
            self.ids_,
            self.missed_,
            gate,
            int(self.params.max_missed),
            int(self._next_id),
            MAX_ID,
        )
        if self.ids_.shape[0] > self.params.max_tracks:
            order = np.argsort(self.missed_, kind="stable")[: self.params.max_tracks]
            self.positions_ = self.positions_[order]
            self.velocity_ = self.velocity_[order]
            self.ids_ = self.ids_[order]
            self.missed_ = self.missed_[order]
        return ids


@njit(cache=True)
def _gated(
    positions: FloatArray, velocity: FloatArray, points: FloatArray, gate: float
) -> tuple[FloatArray, FloatArray]:
    """``(K, U)`` distances from each track's constant-velocity prediction to each point
    (``cdist``'s, its squares added in order), and the costs: the distance within ``gate``,
    ``1000 gate`` beyond."""
    k, n = positions.shape[0], points.shape[0]
    dist = np.empty((k, n))
    cost = np.empty((k, n))
    for t in range(k):
        p0 = positions[t, 0] + velocity[t, 0]
        p1 = positions[t, 1] + velocity[t, 1]
        p2 = positions[t, 2] + velocity[t, 2]
        for u in range(n):
            d = (p0 - points[u, 0]) ** 2
            d += (p1 - points[u, 1]) ** 2
            d += (p2 - points[u, 2]) ** 2
            dist[t, u] = np.sqrt(d)
            cost[t, u] = dist[t, u] if dist[t, u] <= gate else gate * 1e3
    return dist, cost


@njit(cache=True)
def _advance(
    points: FloatArray,
    rows: npt.NDArray[np.intp],
    cols: npt.NDArray[np.intp],
    dist: FloatArray,
    positions: FloatArray,
    velocity: FloatArray,
    ids_: Int32Array,
    missed_: npt.NDArray[np.intp],
    gate: float,
    max_missed: int,
    next_id: int,
    max_id: int,
) -> tuple[Int32Array, FloatArray, FloatArray, Int32Array, npt.NDArray[np.intp], int]:
    """:meth:`UnlabeledTracker.update` once the tracks are matched to the points (``rows``,
    ``cols``, kept within ``gate``): the points' ids, then the tracks (matched ones in the
    points' order, then those coasting, then the new ones) and the next fresh id."""
    n, k = points.shape[0], positions.shape[0]
    point_track = np.full(n, -1, dtype=np.intp)
    for i in range(rows.shape[0]):
        if dist[rows[i], cols[i]] <= gate:
            point_track[cols[i]] = rows[i]
    ids = np.empty(n, dtype=np.int32)
    hit = np.zeros(k, dtype=np.bool_)
    n_new = 0
    for u in range(n):
        if point_track[u] >= 0:
            ids[u] = ids_[point_track[u]]
            hit[point_track[u]] = True
        else:
            ids[u] = np.int32((next_id + n_new) % (max_id + 1))  # fresh, in the points' order
            n_new += 1
    next_id = (next_id + n_new) % (max_id + 1)
    n_keep = 0
    for t in range(k):
        if not hit[t] and missed_[t] + 1 <= max_missed:
            n_keep += 1
    size = (n - n_new) + n_keep + n_new
    out_pos = np.empty((size, 3))
    out_vel = np.empty((size, 3))
    out_ids = np.empty(size, dtype=np.int32)
    out_missed = np.empty(size, dtype=np.intp)
    j = 0
    for u in range(n):  # matched tracks, in the points' order
        t = point_track[u]
        if t < 0:
            continue
        for a in range(3):
            out_vel[j, a] = points[u, a] - positions[t, a]
            out_pos[j, a] = points[u, a]
        out_ids[j] = ids_[t]
        out_missed[j] = 0
        j += 1
    for t in range(k):  # coasting on their velocity
        if hit[t] or missed_[t] + 1 > max_missed:
            continue
        for a in range(3):
            out_vel[j, a] = velocity[t, a]
            out_pos[j, a] = positions[t, a] + velocity[t, a]
        out_ids[j] = ids_[t]
        out_missed[j] = missed_[t] + 1
        j += 1
    for u in range(n):  # new
        if point_track[u] >= 0:
            continue
        for a in range(3):
            out_vel[j, a] = 0.0
            out_pos[j, a] = points[u, a]
        out_ids[j] = ids[u]
        out_missed[j] = 0
        j += 1
    return ids, out_pos, out_vel, out_ids, out_missed, next_id
