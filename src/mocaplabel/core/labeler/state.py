"""What the labeler keeps from frame to frame, apart from one frame's working set.

- :class:`Tracks`: each marker's motion model (a Kalman filter, Eq. 3-4) and how long it has
  gone unseen;
- :class:`Structure`: each marker's candidate partners with their pair-distance statistics
  (Eq. 1-2), its chosen rigid neighbourhood and that neighbourhood's reference shape, and how
  well the neighbourhood has predicted the marker;
- :class:`History`: the last frames' labeled positions (for acquisition and window models).

:class:`Frame` is one frame's working set; it lives for one call of ``label()``.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt
from numba import njit

from mocaplabel.core.motion import KalmanBank
from mocaplabel.core.types import (
    FLAG_HAS_MODEL,
    FLAG_MEASURED,
    FLAG_OCCLUDED,
    FLAG_RECOVERED,
    FloatArray,
    FrameResult,
    IntArray,
)

BoolArray = npt.NDArray[np.bool_]

#: Candidate partners tracked per marker: its nearest markers of the same subject.
CANDIDATES = 12
#: A pair's variance is judged as though this many frames had also shown the prior's.
PRIOR_OBSERVATIONS = 20.0


@dataclass
class Tracks:
    """Motion state: the filters, frames unseen, whether each marker was ever measured, each
    one's running normalised innovation ``nis`` and the least ``q`` it may have."""

    kalman: KalmanBank
    unseen: IntArray
    ever: BoolArray
    nis: FloatArray
    q_floor: FloatArray

    @classmethod
    def start(cls, first: FloatArray, q: FloatArray, r: float) -> Tracks:
        """Filters at ``first`` ``(M, 3)`` (NaN rows: not yet seen), at rest."""
        kal = KalmanBank.create(first, np.zeros_like(first), q, r)
        seen = np.all(np.isfinite(first), axis=1)
        unseen = np.where(seen, 0, 1 << 30).astype(np.intp)
        return cls(kal, unseen, seen.copy(), np.ones(first.shape[0]), kal.q.copy())


@dataclass
class Structure:
    """Rigid neighbourhoods, learned from tracked motion.

    ``cand`` ``(M, C)``: candidate partners (-1: none), with the running statistics of their
    distance to the marker: ``n`` observations (capped), ``mean`` and ``var`` (mm, mm²).
    ``partners`` ``(M, K)``: the chosen neighbourhood (-1: none); ``ref`` ``(M, K + 1, 3)``: its
    reference shape, the marker first, then its partners (``ref_ok`` marks known rows);
    ``link`` ``(M, K)``: each partner's slot in ``cand``; ``pose_r`` ``(M, 3, 3)`` the rotation
    of each neighbourhood's last full fit and ``pose_age`` ``(M,)`` how long ago that was (s).
    """

    cand: IntArray
    n: FloatArray
    mean: FloatArray
    var: FloatArray
    partners: IntArray
    link: IntArray
    ref: FloatArray
    ref_ok: BoolArray
    pose_r: FloatArray
    pose_age: FloatArray
    prior_var: float = 100.0
    built: bool = False
    _posterior: FloatArray | None = field(default=None, repr=False, compare=False)
    #: the last pose fit's inputs and outputs (:func:`~.pose.fit_poses`), compared by value
    _fits: object | None = field(default=None, repr=False, compare=False)

    @classmethod
    def empty(cls, n_markers: int, k: int, prior_var: float) -> Structure:
        c = CANDIDATES
        return cls(
            cand=np.full((n_markers, c), -1, dtype=np.intp),
            n=np.zeros((n_markers, c)),
            mean=np.full((n_markers, c), np.nan),
            var=np.full((n_markers, c), np.nan),
            partners=np.full((n_markers, k), -1, dtype=np.intp),
            link=np.full((n_markers, k), -1, dtype=np.intp),
            ref=np.full((n_markers, k + 1, 3), np.nan),
            ref_ok=np.zeros((n_markers, k + 1), dtype=bool),
            pose_r=np.tile(np.eye(3), (n_markers, 1, 1)),
            pose_age=np.full(n_markers, np.inf),
            prior_var=prior_var,
        )

    def posterior_var(self) -> FloatArray:
        """``(M, C)`` each candidate pair's distance variance ``A²`` shrunk towards
        ``prior_var`` as though :data:`PRIOR_OBSERVATIONS` frames had shown that much: a
        pair seen in a few calm frames is not yet known to be rigid (inf: never seen)."""
        if self._posterior is None:
            out = _posterior(self.n, self.var, self.cand, self.prior_var, PRIOR_OBSERVATIONS)
            out.flags.writeable = False  # shared until the statistics change
            self._posterior = out
        return self._posterior

    def statistics_changed(self) -> None:
        """Say that ``cand``, ``n`` or ``var`` changed: :meth:`posterior_var` is computed
        afresh (it is asked for several times a frame, the statistics change once)."""
        self._posterior = None

    def link_var(self) -> FloatArray:
        """``(M, K)`` the posterior variance ``A²`` of each partner's distance to the marker
        (mm²; inf where there is no partner)."""
        return _link_var(self.posterior_var(), self.partners, self.link)

    @property
    def has_body(self) -> BoolArray:
        """Markers with a neighbourhood of three or more partners and a known place in it."""
        enough: BoolArray = (self.ref_ok[:, 1:] & (self.partners >= 0)).sum(axis=1) >= 3
        return enough & self.ref_ok[:, 0]


@dataclass
class History:
    """The last ``F`` frames' labeled positions ``(F, M, 3)`` (NaN: not measured), a ring."""

    positions: FloatArray
    filled: int = 0
    at: int = 0

    @classmethod
    def empty(cls, frames: int, n_markers: int) -> History:
        return cls(np.full((frames, n_markers, 3), np.nan))

    def push(self, positions: FloatArray) -> None:
        self.positions[self.at] = positions
        self.at = (self.at + 1) % self.positions.shape[0]
        self.filled = min(self.filled + 1, self.positions.shape[0])

    def last(self, n: int) -> FloatArray:
        """The ``n`` latest stored frames (fewer while fewer are stored), oldest first (a
        copy)."""
        f = self.positions.shape[0]
        n = max(0, min(int(n), self.filled))
        first = (self.at - n) % f
        if first + n <= f:
            return self.positions[first : first + n].copy()
        return np.concatenate([self.positions[first:], self.positions[: first + n - f]])

    def ordered(self) -> FloatArray:
        """The stored frames, oldest first (a copy)."""
        f = self.positions.shape[0]
        first = (self.at - self.filled) % f
        if first + self.filled <= f:
            return self.positions[first : first + self.filled].copy()
        return np.concatenate([self.positions[first:], self.positions[: first + self.filled - f]])


@dataclass
class Prediction:
    """Where each marker is expected by one source: ``mu`` ``(M, 3)``, per-axis variance
    ``var`` ``(M,)`` (mm²), ``ok`` ``(M,)`` where the source predicts anything; ``wide``
    ``(M,)``: the variance if the marker jolted (motion only)."""

    mu: FloatArray
    var: FloatArray
    ok: BoolArray
    wide: FloatArray | None = None

    @classmethod
    def none(cls, n_markers: int) -> Prediction:
        return cls(
            np.full((n_markers, 3), np.nan),
            np.full(n_markers, np.inf),
            np.zeros(n_markers, dtype=bool),
        )


@dataclass
class Frame:
    """One frame's working set: its points and what the steps made of them."""

    points: FloatArray
    dt: float
    motion: Prediction
    body: Prediction | None = None
    found: Prediction | None = None
    assign: IntArray = field(default_factory=lambda: np.zeros(0, dtype=np.intp))
    cost: FloatArray = field(default_factory=lambda: np.zeros(0))
    positions: FloatArray = field(default_factory=lambda: np.zeros((0, 3)))
    measured: BoolArray = field(default_factory=lambda: np.zeros(0, dtype=bool))
    recovered: FloatArray = field(default_factory=lambda: np.zeros((0, 3)))
    recovered_conf: FloatArray = field(default_factory=lambda: np.zeros(0))

    def set_assignment(self, assign: IntArray, cost: FloatArray) -> None:
        self.assign = assign
        self.cost = cost
        self.measured = assign >= 0
        self.positions = _positions(self.points, assign)

    def result(self, confidence: FloatArray) -> FrameResult:
        """The frame's :class:`~mocaplabel.core.types.FrameResult`: each marker's point, or its
        recovered estimate, with ``confidence`` (what :meth:`FrameResult.from_assignment`
        makes of the assignment and the estimates, compiled)."""
        positions, flags, unlabeled = _result(
            self.points, self.assign, np.ascontiguousarray(self.recovered, dtype=np.float64)
        )
        return FrameResult(
            positions=positions,
            flags=flags,
            point_index=self.assign.astype(np.intp),
            confidence=np.asarray(confidence, dtype=np.float64),
            unlabeled=unlabeled,
        )


@njit(cache=True)
def _result(
    points: FloatArray, assign: IntArray, recovered: FloatArray
) -> tuple[FloatArray, npt.NDArray[np.uint8], IntArray]:
    """:meth:`Frame.result`'s positions, flags and unlabeled points."""
    n = assign.shape[0]
    positions = np.full((n, 3), np.nan)
    flags = np.empty(n, dtype=np.uint8)
    taken = np.zeros(points.shape[0], dtype=np.bool_)
    for m in range(n):
        if assign[m] >= 0:
            taken[assign[m]] = True
            flags[m] = FLAG_HAS_MODEL | FLAG_MEASURED
            for a in range(3):
                positions[m, a] = points[assign[m], a]
        elif (
            np.isfinite(recovered[m, 0])
            and np.isfinite(recovered[m, 1])
            and np.isfinite(recovered[m, 2])
        ):
            flags[m] = FLAG_HAS_MODEL | FLAG_RECOVERED
            for a in range(3):
                positions[m, a] = recovered[m, a]
        else:
            flags[m] = FLAG_HAS_MODEL | FLAG_OCCLUDED
    return positions, flags, np.flatnonzero(~taken)


@njit(cache=True)
def _positions(points: FloatArray, assign: IntArray) -> FloatArray:
    """``(M, 3)`` the point each marker was given (NaN: none)."""
    out = np.full((assign.shape[0], 3), np.nan)
    for m in range(assign.shape[0]):
        if assign[m] >= 0:
            for a in range(3):
                out[m, a] = points[assign[m], a]
    return out


@njit(cache=True)
def _posterior(
    n: FloatArray, var: FloatArray, cand: IntArray, prior_var: float, prior_n: float
) -> FloatArray:
    """:meth:`Structure.posterior_var`, pair by pair."""
    out = np.empty(n.shape)
    for m in range(n.shape[0]):
        for c in range(n.shape[1]):
            v = var[m, c] if np.isfinite(var[m, c]) else 0.0
            post = (n[m, c] * v + prior_n * prior_var) / (n[m, c] + prior_n)
            out[m, c] = post if n[m, c] > 0 and cand[m, c] >= 0 else np.inf
    return out


@njit(cache=True)
def _link_var(post: FloatArray, partners: IntArray, link: IntArray) -> FloatArray:
    """:meth:`Structure.link_var`, partner by partner."""
    out = np.empty(partners.shape)
    for m in range(partners.shape[0]):
        for j in range(partners.shape[1]):
            v = post[m, max(link[m, j], 0)]
            ok = partners[m, j] >= 0 and link[m, j] >= 0 and np.isfinite(v)
            out[m, j] = v if ok else np.inf
    return out
