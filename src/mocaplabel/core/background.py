"""Identification off the labeling path: jobs, the identifier interface, and catching up.

Two kinds of job leave the labeling path: identification searches (:class:`IdentifyJob`) and
the fits of the subject models they search with (:class:`FitJob`, tens of milliseconds per
subject, as long as several frames at 120 Hz).

Identification from nothing costs tens of milliseconds per subject, several frames of a
120 Hz budget. :class:`~mocaplabel.core.online.OnlineLabeler` given an :class:`Identifier`
does not wait for it: it hands an :class:`IdentifyJob` (the frame's points, what to look for)
to the identifier and goes on labeling; when the result comes back, frames later, the points it
found are followed through the frames since (:func:`follow_points`) and taken in the current
frame. One job is in flight at a time, so the work never piles up.

This module has no processes or threads of its own: :class:`LaggedIdentifier` runs each job at
once and returns it a fixed number of frames later (a deterministic stand-in for a background
worker, to measure what the delay costs); ``mocaplabel.server.identifier.ProcessIdentifier``
runs jobs in a worker process, on another core.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Protocol

import numpy as np
import numpy.typing as npt
from numba import njit

from mocaplabel.core.types import FloatArray, IntArray
from mocaplabel.errors import InputError

if TYPE_CHECKING:
    from mocaplabel.core.identify import Identification, IdentifyParams
    from mocaplabel.core.model import SubjectModel

BoolArray = npt.NDArray[np.bool_]


@dataclass(frozen=True, eq=False)
class IdentifyJob:
    """One identification request: :meth:`run` is
    ``identify([models[k] for k in looked], points, params=..., exclude=..., wanted=...,
    known=...)``.

    ``tag`` names the job (a result is matched to its job by it); ``models`` are all the
    labeler's subject models (the same tuple object until they change, so a worker in another
    process is sent them only then).
    """

    tag: int
    models: tuple[SubjectModel, ...]
    looked: tuple[int, ...]
    points: FloatArray
    params: IdentifyParams | None
    exclude: BoolArray
    wanted: tuple[BoolArray, ...]
    known: tuple[FloatArray | None, ...]

    def run(self) -> Identification:
        return run_job(self.models, self)


def run_job(models: Sequence[SubjectModel], job: IdentifyJob) -> Identification:
    """Run ``job`` against ``models`` (a worker passes the models it was sent)."""
    from mocaplabel.core.identify import identify

    return identify(
        [models[k] for k in job.looked],
        job.points,
        params=job.params,
        exclude=job.exclude,
        wanted=list(job.wanted),
        known=list(job.known),
    )


@dataclass(frozen=True, eq=False)
class FitJob:
    """One subject model to fit: :meth:`run` is
    ``fit_subject_model(positions, markers, name, rate)``; ``subject`` is the labeler's index of
    the subject, ``tag`` names the job."""

    tag: int
    subject: int
    positions: FloatArray
    markers: tuple[str, ...]
    name: str
    rate: float

    def run(self) -> Fitted:
        """The fitted model, or why there is none (too few frames of a marker: not an error
        of the labeler, the subject is then not re-found by a model)."""
        from mocaplabel.core.model import fit_subject_model
        from mocaplabel.errors import MocapLabelError

        try:
            model = fit_subject_model(self.positions, list(self.markers), self.name, self.rate)
        except MocapLabelError as exc:
            return Fitted(self.tag, self.subject, None, str(exc))
        return Fitted(self.tag, self.subject, model, "")


@dataclass(frozen=True)
class Fitted:
    """The result of a :class:`FitJob`: its model, or ``None`` and the reason."""

    tag: int
    subject: int
    model: SubjectModel | None
    reason: str


class Identifier(Protocol):
    """Where an :class:`~mocaplabel.core.online.OnlineLabeler` sends its identification jobs.

    :meth:`submit` must not wait for the job; :meth:`poll` returns ``(tag, result)`` of a
    finished job, or ``None``; it is called once per labeled frame. A job that failed, or an
    identifier that can no longer run jobs, raises :class:`~mocaplabel.errors.MocapLabelError`
    from :meth:`poll` (the labeler then identifies in its own thread).
    """

    def prepare(self, models: tuple[SubjectModel, ...], params: IdentifyParams | None) -> None:
        """The models the next jobs will name (the same tuple object), and their parameters:
        build their identification tables now (:func:`~mocaplabel.core.identify.prepare`), so
        the first job does not pay for them. Must not wait either."""

    def submit(self, job: IdentifyJob) -> None: ...

    def poll(self) -> tuple[int, Identification] | None: ...

    def fit(self, job: FitJob) -> None:
        """Fit a subject model (must not wait either)."""

    def fitted(self) -> Fitted | None:
        """A finished fit, or ``None``; raises like :meth:`poll`."""


class LaggedIdentifier:
    """Runs each job at once and hands its result back ``lag`` polls (labeled frames) later.

    Deterministic: what a background worker that takes ``lag`` frames would give, for tests
    and for measuring the cost of the delay. ``lag`` 0 returns the result at the next poll.
    """

    def __init__(self, lag: int) -> None:
        if int(lag) != lag or lag < 0:
            raise InputError(f"lag must be a whole number of frames >= 0, got {lag!r}")
        self.lag = int(lag)
        self._queue: deque[tuple[int, int, Identification]] = deque()
        self._fits: deque[tuple[int, Fitted]] = deque()
        self._polls = 0
        self._fit_polls = 0
        self.jobs = 0  #: jobs run so far

    def prepare(self, models: tuple[SubjectModel, ...], params: IdentifyParams | None) -> None:
        from mocaplabel.core.identify import prepare

        prepare(models, params)

    def submit(self, job: IdentifyJob) -> None:
        self._queue.append((self._polls + self.lag, job.tag, job.run()))
        self.jobs += 1

    def poll(self) -> tuple[int, Identification] | None:
        self._polls += 1
        if self._queue and self._queue[0][0] < self._polls:
            _, tag, result = self._queue.popleft()
            return tag, result
        return None

    def fit(self, job: FitJob) -> None:
        self._fits.append((self._fit_polls + self.lag, job.run()))

    def fitted(self) -> Fitted | None:
        self._fit_polls += 1
        if self._fits and self._fits[0][0] < self._fit_polls:
            return self._fits.popleft()[1]
        return None


def follow_points(
    start: FloatArray,
    frames: Sequence[tuple[FloatArray, BoolArray]],
    first_gate_mm: float,
    gate_mm: float,
) -> IntArray:
    """Follow points found in an earlier frame through later ones; their last frame's indices.

    ``start`` ``(F, 3)``: where each was (NaN: nothing to follow). ``frames``: per later frame,
    its points ``(P, 3)`` and which of them are free ``(P,)``. In each frame a followed point
    takes the nearest free point to where it is expected (its last position, plus its last
    step once it has one), within ``first_gate_mm`` while it has no step yet and ``gate_mm``
    after; two that want one point: the nearer gets it (the first, at the same distance). One
    that finds none coasts on. Returns ``(F,)`` the index of its point in the last frame, -1
    where it has none there. The frames' free points are gathered here and followed by a
    compiled pass (a few dozen followers, dozens of frames when a slow result comes back).
    """
    n = start.shape[0]
    if len(frames) == 0:
        return np.full(n, -1, dtype=np.intp)
    sizes = np.array([len(pts) for pts, _ in frames], dtype=np.intp)
    offsets = np.concatenate([[0], np.cumsum(sizes)]).astype(np.intp)
    points = np.concatenate([np.asarray(pts, dtype=np.float64).reshape(-1, 3) for pts, _ in frames])
    free = np.concatenate([np.asarray(f, dtype=bool).reshape(-1) for _, f in frames])
    return _follow(np.array(start, dtype=np.float64), points, free, offsets, first_gate_mm, gate_mm)


@njit(cache=True)
def _follow(
    pos: FloatArray,
    points: FloatArray,
    free: BoolArray,
    offsets: IntArray,
    first_gate_mm: float,
    gate_mm: float,
) -> IntArray:
    """:func:`follow_points` over the frames' points laid end to end (frame ``f``'s: rows
    ``offsets[f]`` to ``offsets[f + 1]``, ``free`` where they may be taken); each follower's
    point in the last frame (-1)."""
    n = pos.shape[0]
    vel = np.zeros((n, 3))
    stepped = np.zeros(n, dtype=np.bool_)
    alive = np.empty(n, dtype=np.bool_)
    for i in range(n):
        alive[i] = np.isfinite(pos[i, 0]) and np.isfinite(pos[i, 1]) and np.isfinite(pos[i, 2])
    last = np.full(n, -1, dtype=np.intp)
    near = np.full(n, -1, dtype=np.intp)
    dist = np.empty(n)
    expect = np.empty((n, 3))
    winner = np.full(points.shape[0], -1, dtype=np.intp)
    usable = np.empty(points.shape[0], dtype=np.bool_)
    for j in range(points.shape[0]):
        usable[j] = (
            free[j]
            and np.isfinite(points[j, 0])
            and np.isfinite(points[j, 1])
            and np.isfinite(points[j, 2])
        )
    for f in range(offsets.shape[0] - 1):
        lo, hi = offsets[f], offsets[f + 1]
        for i in range(n):
            last[i] = -1
            near[i] = -1
            for a in range(3):
                expect[i, a] = pos[i, a] + vel[i, a]
        # the nearest free point of each (as a k-d tree's: squares added in order), within
        # its gate; one point, one follower: the nearest of those that want it (the first
        # follower on a tie)
        for i in range(n):
            if not alive[i]:
                continue
            best, at = np.inf, -1
            for j in range(lo, hi):
                if not usable[j]:
                    continue
                d2 = (expect[i, 0] - points[j, 0]) ** 2
                d2 += (expect[i, 1] - points[j, 1]) ** 2
                d2 += (expect[i, 2] - points[j, 2]) ** 2
                if d2 < best:
                    best, at = d2, j
            if at < 0:
                continue
            dist[i] = np.sqrt(best)
            if dist[i] <= (gate_mm if stepped[i] else first_gate_mm):
                near[i] = at
                w = winner[at]
                if w < 0 or dist[i] < dist[w]:
                    winner[at] = i
        for i in range(n):
            if not alive[i]:
                continue
            at = near[i]
            if at >= 0 and winner[at] == i:
                for a in range(3):
                    new = points[at, a]
                    vel[i, a] = new - pos[i, a]
                    pos[i, a] = new
                stepped[i] = True
                last[i] = at - lo
            else:  # coasts on
                for a in range(3):
                    pos[i, a] = expect[i, a]
    return last
