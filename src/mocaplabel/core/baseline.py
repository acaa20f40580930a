"""The closest-point baseline: the comparison method of Yu, Li & Deng (2007), Section IV.

Each frame, the last known position of every marker is matched one-to-one to the new points by
the optimal assignment (minimum total distance) of the distance matrix, within a gate. A marker
with no point inside the gate stays unassigned and keeps its last known position, so it can be
picked up again when a point comes back near it. There is no motion, structure or recovery
model: this is the method the paper shows losing tracks once two people's markers come close.

Forbidden pairs are handled by the "large cost" formulation rather than a sparse matcher:
``scipy.sparse.csgraph.min_weight_full_bipartite_matching`` needs a matching that covers every
row (or column), which usually does not exist once the gate removes pairs (a marker whose point
is occluded has no candidate at all). Instead, out-of-gate pairs get a cost ``BIG`` larger than
the sum of all in-gate costs, so the dense Hungarian solve (``linear_sum_assignment``) first
maximises the number of in-gate pairs and then minimises their total distance; the out-of-gate
pairs it is forced to return are then dropped. Rows and columns with no in-gate partner are
removed before the solve, which keeps the matrix small when many markers are occluded or many
points are ghosts far from any marker.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from scipy.optimize import linear_sum_assignment
from scipy.spatial.distance import cdist

from mocaplabel.core.types import FloatArray, FrameResult, check_points
from mocaplabel.errors import InputError, LabelingError


class ClosestPointLabeler:
    """Optimal one-to-one closest-point tracking from a labeled first frame.

    Parameters
    ----------
    gate_mm:
        Largest distance (mm) between a marker's last known position and a point it may take.
    report_last:
        If true, an unassigned marker is reported as *recovered* at its last known position
        (a naive "hold" estimate, handy as a reference curve for recovery error). The paper's
        baseline recovers nothing, so the default is false: unassigned markers are occluded.
    """

    name: str = "closest-point"

    def __init__(self, gate_mm: float = 100.0, *, report_last: bool = False) -> None:
        if not np.isfinite(gate_mm) or gate_mm <= 0:
            raise InputError(f"gate_mm must be a positive number, got {gate_mm!r}")
        self.gate_mm = float(gate_mm)
        self.report_last = bool(report_last)
        self.labels_: tuple[str, ...] | None = None
        self.last_: FloatArray | None = None
        self.rate_: float | None = None

    @property
    def labels(self) -> tuple[str, ...]:
        """``Subject:Marker`` of each output marker (empty until :meth:`start`)."""
        return () if self.labels_ is None else self.labels_

    def start(self, labels: Sequence[str], first_frame: FloatArray, rate: float) -> None:
        """Start from a labeled frame: ``first_frame[m]`` is marker ``labels[m]`` (NaN = absent)."""
        first = np.asarray(first_frame, dtype=np.float64)
        if first.ndim != 2 or first.shape != (len(labels), 3):
            raise InputError(
                f"first_frame must have shape ({len(labels)}, 3) for {len(labels)} labels, "
                f"got {first.shape}"
            )
        if not np.isfinite(rate) or rate <= 0:
            raise InputError(f"frame rate must be a positive number, got {rate!r}")
        first = first.copy()
        first[~np.isfinite(first).all(axis=1)] = np.nan  # a partly-NaN row is absent
        self.labels_ = tuple(str(x) for x in labels)
        self.last_ = first
        self.rate_ = float(rate)

    def label(self, points: FloatArray) -> FrameResult:
        """Assign this frame's points to markers by optimal gated closest point."""
        if self.last_ is None:
            raise LabelingError("label() called before start(): start from a labeled frame first")
        pts = check_points(points)  # raises InputError on bad shape, type or values
        last = self.last_
        n_markers = last.shape[0]
        point_index = np.full(n_markers, -1, dtype=np.intp)

        known = np.flatnonzero(np.isfinite(last[:, 0]))
        if known.size and pts.shape[0]:
            dist = cdist(last[known], pts)  # (K, P) Euclidean, mm
            inside = dist <= self.gate_mm
            rows = np.flatnonzero(inside.any(axis=1))
            cols = np.flatnonzero(inside.any(axis=0))
            if rows.size:
                sub = dist[np.ix_(rows, cols)]
                sub_inside = inside[np.ix_(rows, cols)]
                # BIG exceeds any sum of in-gate costs: cardinality first, then total distance.
                big = self.gate_mm * (min(sub.shape) + 1.0) + 1.0
                cost = np.where(sub_inside, sub, big)
                r, c = linear_sum_assignment(cost)
                ok = sub_inside[r, c]
                point_index[known[rows[r[ok]]]] = cols[c[ok]]

        has = point_index >= 0
        recovered: FloatArray | None = None
        if self.report_last:
            recovered = last.copy()  # unassigned markers: hold the last known position
        confidence = np.zeros(n_markers)
        if has.any():
            d = np.linalg.norm(pts[point_index[has]] - last[has], axis=1)
            confidence[has] = 1.0 - d / self.gate_mm
        result = FrameResult.from_assignment(pts, point_index, recovered, confidence)
        # Update: assigned markers move to their point; the others keep their last position.
        new_last = last.copy()
        new_last[has] = pts[point_index[has]]
        self.last_ = new_last
        return result


__all__ = ["ClosestPointLabeler"]
