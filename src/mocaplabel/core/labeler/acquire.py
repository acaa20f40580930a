"""Markers nothing else places (absent from the labeled frame, or lost with neither a body nor
distances to find them by), acquired from the points nobody explains.

A point left unlabeled is followed from frame to frame (:class:`~mocaplabel.core.tracks.
UnlabeledTracker`). Once it has been followed for ``frames`` frames in a row keeping its distance
to at least three measured markers of one subject within ``rigid_sd_mm``, it moves with that
subject's body: it is one of the subject's markers not yet placed. Which one: the only one left,
by elimination; or, among several, the one whose left/right counterpart, mirrored through the
subject's plane of symmetry (fitted to its measured left/right pairs), lies nearest to it
(within :data:`MIRROR_MM`).
"""

from __future__ import annotations

from collections import deque
from collections.abc import Sequence

import numpy as np
import numpy.typing as npt
from numba import njit
from scipy.optimize import linear_sum_assignment

from mocaplabel.core.labeler.numeric import norm3, pairwise_sum
from mocaplabel.core.labeler.params import AcquireParams
from mocaplabel.core.labeler.state import BoolArray
from mocaplabel.core.tracks import TrackParams, UnlabeledTracker
from mocaplabel.core.types import FloatArray, IntArray

#: A mirrored counterpart must lie this close to the point (mm) to name it.
MIRROR_MM = 150.0
#: Fewest measured left/right pairs that fit a subject's plane of symmetry.
MIRROR_PAIRS = 3
_FLIP = {"L": "R", "R": "L"}


def counterpart(name: str, names: Sequence[str]) -> str | None:
    """The left/right counterpart of a marker name among ``names``: ``LKNE``/``RKNE``,
    ``L_IAS``/``R_IAS``, ``L.ASIS``/``R.ASIS`` (prefix) or ``PVUL``/``PVUR`` (suffix)."""
    options = []
    if len(name) > 1 and name[0] in _FLIP and (name[1].isupper() or name[1] in "_.0123456789"):
        options.append(_FLIP[name[0]] + name[1:])
    if len(name) > 1 and name[-1] in _FLIP and name[-2].isupper():
        options.append(name[:-1] + _FLIP[name[-1]])
    present = set(names)
    return next((c for c in options if c in present), None)


def mirror_plane(left: FloatArray, right: FloatArray) -> tuple[FloatArray, FloatArray] | None:
    """Plane of symmetry ``(point, unit normal)`` of measured left/right pairs ``(n, 3)``."""
    if left.shape[0] < MIRROR_PAIRS:
        return None
    normal = (left - right).sum(axis=0)
    size = float(np.linalg.norm(normal))
    if size == 0.0:
        return None
    return 0.5 * (left + right).mean(axis=0), normal / size


@njit(cache=True)
def _rigid_to(paths: FloatArray, history: FloatArray, rigid_sd_mm: float) -> BoolArray:
    """``(n, M)`` whether each path ``(n, F, 3)`` kept its distance to each marker of
    ``history`` ``(F, M, 3)`` (NaN: not measured in a frame, never rigid) within
    ``rigid_sd_mm`` (the sd over the frames, as ``np.std`` of the ``(n, F, M)`` distances:
    its sums over the frames in order, or pairwise when there is one marker)."""
    n, f = paths.shape[0], paths.shape[1]
    n_markers = history.shape[1]
    out = np.zeros((n, n_markers), dtype=np.bool_)
    d = np.empty(f)
    dev = np.empty(f)
    for t in range(n):
        for m in range(n_markers):
            for k in range(f):
                d[k] = norm3(
                    paths[t, k, 0] - history[k, m, 0],
                    paths[t, k, 1] - history[k, m, 1],
                    paths[t, k, 2] - history[k, m, 2],
                )
            mean = _frame_sum(d, f, n_markers) / f
            for k in range(f):
                dev[k] = (d[k] - mean) * (d[k] - mean)
            sd = np.sqrt(_frame_sum(dev, f, n_markers) / f)
            out[t, m] = np.isfinite(sd) and sd <= rigid_sd_mm
    return out


@njit(cache=True, inline="always")
def _frame_sum(x: FloatArray, f: int, n_markers: int) -> float:
    """A sum over the frames as numpy's over axis 1 of ``(n, F, M)``: in order, or its
    pairwise summation when ``M`` is 1 (the frames then lie contiguous)."""
    if n_markers == 1:
        return pairwise_sum(x, f)
    total = 0.0
    for k in range(f):
        total += x[k]
    return total


@njit(cache=True)
def _moves_with(rigid: BoolArray, subject_of: IntArray, n_subjects: int) -> BoolArray:
    """``(n, S)`` whether each path is rigid to at least three markers of each subject."""
    n, n_markers = rigid.shape
    count = np.zeros((n, n_subjects), dtype=np.intp)
    for t in range(n):
        for m in range(n_markers):
            if rigid[t, m]:
                count[t, subject_of[m]] += 1
    return count >= 3


class Acquirer:
    """Follows the unexplained points and hands out the markers they turn out to be."""

    def __init__(self, marker_names: Sequence[str], subject_of: IntArray, p: AcquireParams) -> None:
        self.p = p
        self.subject_of = subject_of
        self.names = list(marker_names)
        # the left/right counterpart of each marker within its subject (-1: none)
        self.mate = np.full(len(self.names), -1, dtype=np.intp)
        for s in np.unique(subject_of):
            idx = np.flatnonzero(subject_of == s)
            local = [self.names[i] for i in idx]
            for i in idx:
                other = counterpart(self.names[i], local)
                if other is not None:
                    self.mate[i] = idx[local.index(other)]
        # the left one of each pair: where the two names differ, it has the "L"
        self.left = np.array(
            [
                m >= 0 and next(a == "L" for a, b in zip(n, self.names[m], strict=False) if a != b)
                for n, m in zip(self.names, self.mate.tolist(), strict=True)
            ],
            dtype=bool,
        )
        self.tracker = UnlabeledTracker(TrackParams(gate_mm=60.0, max_missed=0))
        self.paths: dict[int, deque[FloatArray]] = {}
        self.paths_of: dict[int, FloatArray] = {}

    @property
    def window(self) -> int:
        """How many frames of labeled positions :meth:`acquire` reads (its ``history``, this
        frame last): the latest ``frames``."""
        return int(self.p.frames)

    def follow(self, points: FloatArray) -> npt.NDArray[np.int32]:
        """Track this frame's unexplained points; their ids."""
        ids = self.tracker.update(points)
        alive = set(ids.tolist())
        for gone in [k for k in self.paths if k not in alive]:
            del self.paths[gone]
        for i, pid in enumerate(ids.tolist()):
            self.paths.setdefault(pid, deque(maxlen=self.p.frames)).append(points[i])
        return ids

    def acquire(
        self,
        points: FloatArray,
        free: IntArray,
        history: FloatArray,
        unplaced: BoolArray,
    ) -> list[tuple[int, int]]:
        """``(marker, point)`` pairs to acquire this frame. ``free`` indexes this frame's
        unexplained points (in :meth:`follow`'s order); ``history`` ``(F, M, 3)`` holds the
        last ``frames`` frames' measured positions, this one last. :attr:`paths_of` then
        holds each acquired marker's path over those frames ``(frames, 3)``, this one last."""
        self.paths_of = {}
        ids = self.follow(points[free])
        f = self.p.frames
        ready = [i for i, pid in enumerate(ids.tolist()) if len(self.paths[pid]) == f]
        if not ready or not unplaced.any() or history.shape[0] < f:
            return []
        paths = np.stack([np.stack(list(self.paths[int(ids[i])])) for i in ready])  # (n, F, 3)
        window = np.ascontiguousarray(history[-f:], dtype=np.float64)
        rigid = _rigid_to(paths, window, float(self.p.rigid_sd_mm))  # (n, M)
        # subjects each point moves with (rigid to three of their markers): a point that moves
        # with two (a hand resting on another person) is nobody's yet
        n_subjects = int(self.subject_of.max()) + 1
        moves_with = _moves_with(rigid, self.subject_of, n_subjects)
        alone = moves_with.sum(axis=1) == 1
        out: list[tuple[int, int]] = []
        taken: set[int] = set()
        for s in np.unique(self.subject_of[unplaced]):  # the few subjects with unplaced markers
            members = self.subject_of == s
            count = (rigid & members).sum(axis=1)
            tracks = [t for t in range(len(ready)) if moves_with[t, s] and alone[t]]
            wanted = np.flatnonzero(unplaced & members)
            if not tracks or wanted.size == 0:
                continue
            cost = self._costs(paths[tracks, -1], count[tracks], wanted, history[-1], members)
            if not np.isfinite(cost).any():
                continue
            rows, cols = linear_sum_assignment(np.where(np.isfinite(cost), cost, 1e9))
            for r, c in zip(rows, cols, strict=True):
                if not cost[r, c] < MIRROR_MM:
                    continue
                point = int(free[ready[tracks[r]]])
                if point not in taken:
                    taken.add(point)
                    out.append((int(wanted[c]), point))
                    self.paths_of[int(wanted[c])] = paths[tracks[r]]
        return out

    def _costs(
        self,
        where: FloatArray,
        count: IntArray,
        wanted: IntArray,
        now: FloatArray,
        members: BoolArray,
    ) -> FloatArray:
        """``(tracks, wanted)`` costs: with one marker left, it is every track's (the track
        rigid to most markers first); with several, each one's distance to its mirrored
        counterpart, where that can be had (else it cannot be named)."""
        cost = np.full((where.shape[0], wanted.size), np.inf)
        if wanted.size == 1:
            cost[:, 0] = -count.astype(np.float64)
            return cost
        seen = members & np.all(np.isfinite(now), axis=1)
        mate = self.mate
        left = np.flatnonzero(seen & self.left)
        left = left[seen[mate[left]]]
        plane = mirror_plane(now[left], now[mate[left]]) if left.size else None
        if plane is None:
            return cost
        c, n = plane
        for k, m in enumerate(wanted):  # a few unplaced markers
            if mate[m] < 0 or not seen[mate[m]]:
                continue
            mirrored = now[mate[m]] - 2.0 * float((now[mate[m]] - c) @ n) * n
            cost[:, k] = np.linalg.norm(where - mirrored, axis=1)
        return cost
