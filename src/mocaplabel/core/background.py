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
from scipy.spatial import cKDTree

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
    after; two that want one point: the nearer gets it. One that finds none coasts on.
    Returns ``(F,)`` the index of its point in the last frame, -1 where it has none there.
    """
    n = start.shape[0]
    pos = np.array(start, dtype=np.float64)
    vel = np.zeros((n, 3))
    stepped = np.zeros(n, dtype=bool)
    alive = np.all(np.isfinite(pos), axis=1)
    last = np.full(n, -1, dtype=np.intp)
    for pts, free in frames:
        last = np.full(n, -1, dtype=np.intp)
        ok_pts = np.asarray(free, dtype=bool) & np.all(np.isfinite(pts), axis=1)
        fidx = np.flatnonzero(ok_pts)
        rows = np.flatnonzero(alive)
        expect = pos + vel
        if fidx.size == 0 or rows.size == 0:
            pos = np.where(alive[:, None], expect, pos)
            continue
        # the nearest free point of each (a k-d tree: hundreds of followers over dozens of
        # frames when a slow result comes back)
        dn, near = cKDTree(pts[fidx]).query(expect[rows], k=1)
        ok = dn <= np.where(stepped[rows], gate_mm, first_gate_mm)
        # one point, one follower: the nearest of those that want it
        order = np.lexsort((dn, near))
        order = order[ok[order]]
        first = np.ones(order.size, dtype=bool)
        first[1:] = near[order][1:] != near[order][:-1]
        win = rows[order[first]]
        got = fidx[near[order[first]]]
        new = pts[got]
        vel[win] = new - pos[win]
        stepped[win] = True
        coast = np.setdiff1d(rows, win)
        pos[coast] = expect[coast]
        pos[win] = new
        last[win] = got
    return last
